"""The composer: ``build_model(cfg) -> StereoModel`` for every backbone × variant.

Data flow (``B`` batch, ``D`` = ``max_disp``, full resolution ``H × W``)::

    left, right [B, 3, H, W]
      → feature_extraction (shared weights)            [B, C, H/k, W/k]         k = 4 (PSMNet), 2 (GC-Net)
      → concatenation cost volume (no disparity loop)  [B, 2C, D/k, H/k, W/k]
      → aggregation                                    list of [B, C_u, D/k, H/k, W/k]   (3 PSMNet, 1 GC-Net)
      → per output i: upsample[i] → cost               [B, D, H, W]   (a cost: low = good match)
                      cenet[i] (adaptive)              confidence_logit [B, H, W], σ = s(1 − f) + ε (Eq. 5)
                      soft argmin (Eq. 1)              disp [B, H, W]

``model(left, right)`` returns the list of per-output dicts of ``docs/architecture.md`` (first → last)::

    {"cost": [B, D, H, W], "disp": [B, H, W], "confidence_logit": [B, H, W], "sigma": [B, H, W]}

with the last two only for the adaptive variant. In training mode every output is returned; in eval mode
only the last one, and the other outputs' full-resolution volumes are never built (their 1/k-resolution
costs are needed anyway: PSMNet's outputs are cumulative).

σ and the loss: the model computes ``sigma`` with the ``s`` and ``eps`` given to :func:`build_model`
(for evaluation, sparsification and logging); the **loss recomputes σ from ``confidence_logit``** with
``LossConfig.s`` / ``LossConfig.eps`` (``acfnet.functional.output_loss``), not detached, so the loss
hyper-parameters have one source of truth. Pass the same values to ``build_model`` so that the reported σ
matches the trained one (``build_model(cfg.model, s=cfg.loss.s, eps=cfg.loss.eps)``).

Memory-saving training (:meth:`StereoModel.forward_train_loss`): each output's full-resolution stage
(upsampling, CENet, soft argmin, loss) runs, and is differentiated, as soon as its low-resolution cost
exists; only the gradient with respect to that low-resolution cost (1/k³ of the volume) and the head's
parameter gradients are kept, so at most one output's full-resolution activations are alive at a time.
``total.backward()`` then only back-propagates through the trunk. The result (loss and every gradient)
equals the plain ``loss_fn(model(left, right), disp_gt)`` path; see ``docs/model.md``.
"""

from __future__ import annotations

import shutil
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn

from acfnet.models.aggregation import StackedHourglass
from acfnet.models.config import ModelConfig
from acfnet.models.cost_volume import concat_cost_volume
from acfnet.models.features import PSMNetFeatures, init_psmnet_weights
from acfnet.models.gcnet import GCNetAggregation, GCNetFeatures
from acfnet.models.heads import (
    ConfidenceNet,
    TransposedConvUpsample,
    bilinear_kernel_,
    confidence_to_sigma,
    disparity_head,
)
from acfnet.models.upsample import CostUpsampler, FastDeconvUpsample, TrilinearUpsample

Output = dict[str, torch.Tensor]

#: keys of the per-output dicts returned by forward_train_loss (detached; no full-resolution cost).
SUMMARY_KEYS = ("disp", "confidence_logit", "sigma")


class StereoModel(nn.Module):
    """A stereo network: PSMNet or GC-Net backbone with the baseline / uniform / adaptive heads.

    Submodules (state-dict prefixes): ``feature_extraction``, ``aggregation``, ``upsample`` (one
    :class:`~acfnet.models.upsample.CostUpsampler` per output; parameters only for learned upsampling) and
    ``cenet`` (one :class:`~acfnet.models.heads.ConfidenceNet` per output, adaptive only). For PSMNet the
    keys below ``feature_extraction.`` and ``aggregation.`` are the official PSMNet ones.

    Attributes ``s`` and ``eps`` (Eq. 5) turn the CENet's confidence into the reported ``sigma`` map.
    """

    def __init__(self, cfg: ModelConfig, *, s: float = 1.0, eps: float = 1.0) -> None:
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.s = float(s)
        self.eps = float(eps)
        c, a = cfg.feature_channels, cfg.agg_channels
        mode = cfg.upsample_mode
        upsamplers: list[CostUpsampler]
        if cfg.backbone == "psmnet":
            self.resolution = 4
            self.feature_extraction = PSMNetFeatures(c, cfg.spp_pools, cfg.res_blocks, cfg.align_corners)
            self.aggregation: nn.Module = StackedHourglass(2 * c, a)
            init_psmnet_weights(self.feature_extraction)
            init_psmnet_weights(self.aggregation)
            if mode == "deconv":
                upsamplers = [FastDeconvUpsample() for _ in range(cfg.num_outputs)]
                for up in upsamplers:
                    bilinear_kernel_(up.weight, stride=4)
            else:
                upsamplers = [TrilinearUpsample(cfg.align_corners, scale=4) for _ in range(cfg.num_outputs)]
        else:
            self.resolution = 2
            self.feature_extraction = GCNetFeatures(c, cfg.gcnet_res_blocks)
            self.aggregation = GCNetAggregation(2 * c, a, final_conv=mode == "trilinear")
            init_psmnet_weights(self.feature_extraction)
            init_psmnet_weights(self.aggregation)
            if mode == "deconv":
                upsamplers = [TransposedConvUpsample(a, kernel=3, stride=2, padding=1)]
            else:
                upsamplers = [TrilinearUpsample(cfg.align_corners, scale=2)]
        self.upsample = nn.ModuleList(upsamplers)
        self.cenet = (nn.ModuleList([ConfidenceNet(cfg.max_disp, cfg.cenet_channels)
                                     for _ in range(cfg.num_outputs)]) if cfg.has_cenet else None)

    # ------------------------------------------------------------------ properties
    @property
    def num_outputs(self) -> int:
        """Outputs in training mode (3 PSMNet, 1 GC-Net); eval mode returns only the last."""
        return self.cfg.num_outputs

    @property
    def max_disp(self) -> int:
        return self.cfg.max_disp

    # ------------------------------------------------------------------ trunk
    def _check_inputs(self, left: torch.Tensor, right: torch.Tensor) -> None:
        if left.dim() != 4 or left.shape[1] != 3 or left.shape != right.shape:
            raise ValueError(f"StereoModel: left and right must both be [B, 3, H, W] with the same shape, got "
                             f"{tuple(left.shape)} and {tuple(right.shape)}")
        if self.cfg.backbone == "psmnet":
            height, width = left.shape[-2:]
            if height % 16 or width % 16:
                raise ValueError(
                    f"StereoModel (PSMNet): image height and width must be multiples of 16, got {height}×{width}; "
                    "pad top and right to a multiple of 16 (the test transform does) or crop"
                )

    def low_resolution_costs(self, left: torch.Tensor, right: torch.Tensor) -> list[torch.Tensor]:
        """Features → cost volume → aggregation: the per-output tensors before upsampling (first → last).

        PSMNet: three ``[B, 1, D/4, H/4, W/4]`` cumulative costs. GC-Net: one ``[B, a, D/2, H/2, W/2]``
        (learned final upsampling) or ``[B, 1, D/2, H/2, W/2]`` (trilinear).
        """
        self._check_inputs(left, right)
        # Two calls with shared weights, as the official PSMNet: in training the BN batch statistics cover
        # the left and the right images separately (one call on the concatenated batch would mix them).
        if self.cfg.channels_last:  # the 2D feature network runs in channels_last too (prepare_model)
            left = left.contiguous(memory_format=torch.channels_last)
            right = right.contiguous(memory_format=torch.channels_last)
        left_features = self.feature_extraction(left)
        right_features = self.feature_extraction(right)
        memory_format = torch.channels_last_3d if self.cfg.channels_last else torch.contiguous_format
        volume = concat_cost_volume(left_features, right_features, self.max_disp // self.resolution,
                                    memory_format=memory_format)
        del left_features, right_features
        return self.aggregation(volume)

    # ------------------------------------------------------------------ full-resolution heads
    def _full_size(self, left: torch.Tensor) -> tuple[int, int, int]:
        return (self.max_disp, left.shape[-2], left.shape[-1])

    def head(self, index: int, low: torch.Tensor, size: tuple[int, int, int], *, keep_cost: bool = True,
             compute_disp: bool = True) -> Output:
        """Output ``index``'s full-resolution stage on its low-resolution tensor ``low``.

        Returns ``{"cost", "disp"[, "confidence_logit", "sigma"]}`` (``cost`` dropped when ``keep_cost`` is
        False; ``disp`` left out with ``compute_disp=False``, for a loss that computes the soft argmin itself).
        In eval mode with ``cfg.inference_chunk_rows`` the stage runs over bands of rows.
        """
        rows = self.cfg.inference_chunk_rows
        if not self.training and rows is not None and rows < size[1]:
            return self._head_chunked(index, low, size, rows, keep_cost)
        cost = self.upsample[index](low, size).squeeze(1)          # [B, D, H, W]
        out: Output = {"cost": cost}
        if self.cenet is not None:
            logit = self.cenet[index](cost)
            out["confidence_logit"] = logit
            out["sigma"] = confidence_to_sigma(logit, self.s, self.eps)
        if compute_disp:
            out["disp"] = disparity_head(cost)
        if not keep_cost:
            del out["cost"]
        return out

    def _head_chunked(self, index: int, low: torch.Tensor, size: tuple[int, int, int], rows: int,
                      keep_cost: bool) -> Output:
        """Eval-mode head over bands of ``rows`` image rows; equals :meth:`head` (BN uses running stats).

        Each band upsamples its rows plus a one-row halo (the CENet's 3×3 conv; the image border keeps its
        zero padding), runs the CENet and the soft argmin on it and keeps only its own rows.
        """
        upsampler = self.upsample[index]
        height = size[1]
        halo = 1 if self.cenet is not None else 0
        pieces: dict[str, list[torch.Tensor]] = {"cost": [], "disp": [], "confidence_logit": [], "sigma": []}
        for start in range(0, height, rows):
            stop = min(start + rows, height)
            lo, hi = max(start - halo, 0), min(stop + halo, height)
            band = upsampler.upsample_rows(low, lo, hi, size).squeeze(1)     # [B, D, hi − lo, W]
            core = slice(start - lo, stop - lo)
            band_cost = band[:, :, core]
            if keep_cost:
                pieces["cost"].append(band_cost)
            if self.cenet is not None:
                logit = self.cenet[index](band)[:, core]
                pieces["confidence_logit"].append(logit)
                pieces["sigma"].append(confidence_to_sigma(logit, self.s, self.eps))
            pieces["disp"].append(disparity_head(band_cost))
            del band, band_cost
        return {key: torch.cat(value, dim=-2) for key, value in pieces.items() if value}

    # ------------------------------------------------------------------ forward
    def forward(self, left: torch.Tensor, right: torch.Tensor, *, keep_cost: bool = True,
                disp_gt: torch.Tensor | None = None, loss_fn: Any = None, mask: torch.Tensor | None = None,
                grad_scale: float = 1.0) -> Any:
        """``left``, ``right`` ``[B, 3, H, W]`` → list of per-output dicts (first → last; eval: last only).

        ``keep_cost=False`` drops the ``[B, D, H, W]`` cost from the dicts (evaluation that only needs
        ``disp`` / ``sigma``). With ``loss_fn`` (and ``disp_gt``) this is :meth:`forward_train_loss` — the
        form to use through ``DistributedDataParallel`` or ``torch.compile`` wrappers, which call ``forward``.
        """
        if loss_fn is not None:
            if disp_gt is None:
                raise ValueError("StereoModel.forward: loss_fn given without disp_gt")
            return self.forward_train_loss(left, right, disp_gt, loss_fn, mask=mask, grad_scale=grad_scale)
        low = self.low_resolution_costs(left, right)
        size = self._full_size(left)
        if not self.training:
            last = low[-1]
            del low
            return [self.head(self.num_outputs - 1, last, size, keep_cost=keep_cost)]
        return [self.head(i, x, size, keep_cost=keep_cost) for i, x in enumerate(low)]

    def forward_train_loss(self, left: torch.Tensor, right: torch.Tensor, disp_gt: torch.Tensor,
                           loss_fn: Any, mask: torch.Tensor | None = None, *, grad_scale: float = 1.0
                           ) -> tuple[torch.Tensor, dict[str, torch.Tensor], list[Output]]:
        """Memory-saving training step: ``(total, terms, summaries)`` with the plain path's values.

        ``loss_fn`` is an :class:`acfnet.losses.AcfLoss` (anything with ``output_loss(output, disp_gt,
        level, mask) -> (weighted_loss, terms)`` and ``num_levels``). Each output's head and loss are
        computed and differentiated immediately (module docstring); ``total`` is a scalar whose
        ``backward()`` completes the gradients of every parameter. ``terms`` are detached
        (``level{i}/focal`` …, ``total``); ``summaries`` are per-output dicts of detached ``disp`` (and
        ``confidence_logit``, ``sigma``) — no full-resolution cost is kept.

        ``grad_scale``: with fp16 autocast pass ``GradScaler.get_scale()`` and call
        ``scaler.scale(total).backward()`` as usual: the in-forward head gradients are computed on the
        loss multiplied by it (so fp16 gradients do not underflow) and stored divided by it.
        In eval mode (no gradients needed) this evaluates the last output's loss only.
        """
        low = self.low_resolution_costs(left, right)
        size = self._full_size(left)
        indices = list(range(len(low))) if self.training else [len(low) - 1]
        total: torch.Tensor | None = None
        terms: dict[str, torch.Tensor] = {}
        summaries: list[Output] = []
        for i in indices:
            x = low[i]
            info: dict[str, Any] = {}

            def run_head(leaf: torch.Tensor, i: int = i, info: dict[str, Any] = info) -> torch.Tensor:
                # The soft argmin is left to the loss: AcfLoss computes it in the same pass as Eq. 7.
                out = self.head(i, leaf, size, compute_disp=not getattr(loss_fn, "computes_disparity", False))
                loss, level_terms = loss_fn.output_loss(out, disp_gt, level=i, mask=mask)
                info["terms"] = {k: v.detach() for k, v in level_terms.items()}
                info["summary"] = {k: out[k].detach() for k in SUMMARY_KEYS if k in out}
                return loss

            params = [p for p in self._head_parameters(i) if p.requires_grad]
            needs_grad = torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in params))
            if needs_grad:
                loss = _EagerHeadLoss.apply(run_head, float(grad_scale), x, *params)
            else:
                loss = run_head(x)
            total = loss if total is None else total + loss
            terms.update(info["terms"])
            summaries.append(info["summary"])
            del x, info
        low.clear()
        assert total is not None
        terms["total"] = total.detach()
        return total, terms, summaries

    def _head_parameters(self, index: int) -> list[nn.Parameter]:
        params = list(self.upsample[index].parameters())
        if self.cenet is not None:
            params += list(self.cenet[index].parameters())
        return params


class _EagerHeadLoss(torch.autograd.Function):
    """Run a head + its loss and differentiate it at once; keep only the gradients.

    Inputs: ``run_head`` (closure ``leaf -> scalar loss``), ``grad_scale``, the low-resolution tensor and the
    head's parameters. Forward returns the (detached) loss and stores ``∂loss/∂low`` and ``∂loss/∂params``
    (computed on ``grad_scale · loss``, stored divided by it); backward multiplies them by the incoming
    gradient. BatchNorm running statistics are updated once (there is no recomputation). Not twice
    differentiable.
    """

    @staticmethod
    def forward(ctx: Any, run_head: Callable[[torch.Tensor], torch.Tensor], grad_scale: float,
                low: torch.Tensor, *params: torch.Tensor) -> torch.Tensor:
        with torch.enable_grad():
            leaf = low.detach().requires_grad_(True)
            loss = run_head(leaf)
            inputs = [leaf, *params]
            if loss.requires_grad:
                grads = torch.autograd.grad(loss * grad_scale, inputs, allow_unused=True)
            else:  # e.g. nothing valid and the loss is a constant 0
                grads = (None,) * len(inputs)
        ctx.grads = [None if g is None else g / grad_scale for g in grads]
        return loss.detach()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_loss: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        grads = [None if g is None else g * grad_loss.to(g.dtype) for g in ctx.grads]
        ctx.grads = None
        return (None, None, *grads)


def build_model(cfg: ModelConfig, *, s: float = 1.0, eps: float = 1.0) -> StereoModel:
    """Validate ``cfg`` (ConfigError on a bad field) and build the model; ``s``/``eps`` as in Eq. 5."""
    return StereoModel(cfg, s=s, eps=eps)


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameter elements (buffers such as BN running statistics excluded)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def _to_channels_last_3d(model: nn.Module) -> None:
    for param in model.parameters():
        if param.dim() == 5:
            param.data = param.data.contiguous(memory_format=torch.channels_last_3d)


def _compile_supported(device_type: str) -> tuple[bool, str]:
    if not hasattr(torch, "compile"):
        return False, "this torch has no torch.compile"
    if device_type == "cpu" and shutil.which("c++") is None and shutil.which("g++") is None:
        return False, "torch.compile on CPU needs a C++ compiler (none on PATH)"
    return True, ""


def prepare_model(model: StereoModel, device: torch.device | str = "cpu") -> nn.Module:
    """Apply the runtime options of ``model.cfg`` for ``device``; returns the module to call.

    - moves the model to ``device``;
    - ``channels_last``: 5D weights (3D convs) in ``torch.channels_last_3d`` (the cost volume is built in
      that format by the model itself), the 2D feature network and the CENets in ``torch.channels_last``, and
      the learned upsamplers write the full-resolution cost ``[B, D, H, W]`` in ``torch.channels_last``
      (D innermost), which the CENet reads and the banded loss walks without a layout copy;
    - ``cudnn_benchmark``: ``torch.backends.cudnn.benchmark`` on CUDA (input sizes of a run are fixed);
    - ``compile``: ``torch.compile(model, mode=cfg.compile_mode)``; skipped with a warning where unsupported.
      The compiled module forwards to the same parameters (checkpoints save ``model``, not the wrapper).
    """
    device = torch.device(device)
    cfg = model.cfg
    model = model.to(device)
    if cfg.channels_last:
        _to_channels_last_3d(model)
        model.feature_extraction.to(memory_format=torch.channels_last)
        if model.cenet is not None:
            for cenet in model.cenet:
                cenet.use_channels_last()
        for upsampler in model.upsample:  # the learned upsampling writes the cost in the CENet's layout
            if isinstance(upsampler, FastDeconvUpsample):
                upsampler.use_channels_last()
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = cfg.cudnn_benchmark
    if cfg.compile:
        ok, why = _compile_supported(device.type)
        if not ok:
            warnings.warn(f"model.compile=true ignored: {why}", RuntimeWarning, stacklevel=2)
            return model
        return torch.compile(model, mode=None if cfg.compile_mode == "default" else cfg.compile_mode)
    return model


def last_output(outputs: Sequence[Output]) -> Output:
    """The final (most refined) output of a forward: what evaluation scores."""
    return outputs[-1]
