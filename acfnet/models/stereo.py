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

``sigma`` uses the ``s`` / ``eps`` given to :func:`build_model` (their one source is the loss config: docs/model.md,
"Variants and σ"). The stages :meth:`StereoModel.low_resolution_costs`, :meth:`StereoModel.head`,
:meth:`StereoModel.full_size` and :meth:`StereoModel.head_parameters` are public for the memory-saving training
step (:class:`acfnet.engine.step.EagerHeadStep`; docs/model.md, "Memory-saving design").
"""

from __future__ import annotations

import shutil
import warnings

import torch
from torch import nn

import acfnet.functional as AF
from acfnet.models.aggregation import StackedHourglass
from acfnet.models.config import ModelConfig
from acfnet.models.cost_volume import concat_cost_volume
from acfnet.models.features import PSMNetFeatures, init_psmnet_weights
from acfnet.models.gcnet import GCNetAggregation, GCNetFeatures
from acfnet.models.heads import ConfidenceNet, TransposedConvUpsample, bilinear_kernel_
from acfnet.models.upsample import CostUpsampler, FastDeconvUpsample, TrilinearUpsample
from acfnet.objective.sigma import sigma_from_logit

Output = dict[str, torch.Tensor]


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
            self.aggregation: nn.Module = StackedHourglass(2 * c, a, cfg.hourglass3_presqu)
            init_psmnet_weights(self)  # the trunk: the heads below have their own initialisation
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
            init_psmnet_weights(self)
            if mode == "deconv":
                upsamplers = [TransposedConvUpsample(a, kernel=3, stride=2, padding=1)]
            else:
                upsamplers = [TrilinearUpsample(cfg.align_corners, scale=2)]
        self.upsample = nn.ModuleList(upsamplers)
        self.cenet = (nn.ModuleList([ConfidenceNet(cfg.max_disp, cfg.cenet_channels, cfg.cenet_bias)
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
    def full_size(self, left: torch.Tensor) -> tuple[int, int, int]:
        """``(D, H, W)`` of the full-resolution cost for an image batch ``left`` ``[B, 3, H, W]``."""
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
            out["sigma"] = sigma_from_logit(logit, self.s, self.eps)
        if compute_disp:
            out["disp"] = AF.soft_argmin(cost)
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
                pieces["sigma"].append(sigma_from_logit(logit, self.s, self.eps))
            pieces["disp"].append(AF.soft_argmin(band_cost))
            del band, band_cost
        return {key: torch.cat(value, dim=-2) for key, value in pieces.items() if value}

    # ------------------------------------------------------------------ forward
    def forward(self, left: torch.Tensor, right: torch.Tensor, *, keep_cost: bool = True) -> list[Output]:
        """``left``, ``right`` ``[B, 3, H, W]`` → list of per-output dicts (first → last; eval: the last only).

        ``keep_cost=False`` drops the ``[B, D, H, W]`` cost from the dicts (evaluation that only needs
        ``disp`` / ``sigma``). The loss is not the model's business: see :mod:`acfnet.engine.step`.
        """
        low = self.low_resolution_costs(left, right)
        size = self.full_size(left)
        if not self.training:
            last = low[-1]
            del low
            return [self.head(self.num_outputs - 1, last, size, keep_cost=keep_cost)]
        return [self.head(i, x, size, keep_cost=keep_cost) for i, x in enumerate(low)]

    def head_parameters(self, index: int) -> list[nn.Parameter]:
        """The parameters of output ``index``'s full-resolution stage (its upsampler and CENet)."""
        params = list(self.upsample[index].parameters())
        if self.cenet is not None:
            params += list(self.cenet[index].parameters())
        return params


def build_model(cfg: ModelConfig, *, s: float = 1.0, eps: float = 1.0) -> StereoModel:
    """Validate ``cfg`` (ConfigError on a bad field) and build the model; ``s``/``eps`` as in Eq. 5."""
    return StereoModel(cfg, s=s, eps=eps)


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameter elements (buffers such as BN running statistics excluded)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def prepare_model(model: StereoModel, device: torch.device | str = "cpu") -> nn.Module:
    """Apply the runtime options of ``model.cfg`` for ``device``; returns the module to call.

    - moves the model to ``device``;
    - ``channels_last``: 5D weights (3D convs) in ``torch.channels_last_3d`` (the cost volume is built in
      that format by the model itself), the 2D feature network and the CENets in ``torch.channels_last``, and
      the learned upsamplers write the full-resolution cost ``[B, D, H, W]`` in ``torch.channels_last``
      (D innermost), which the CENet reads and the banded loss walks without a layout copy;
    - ``cudnn_benchmark``: ``torch.backends.cudnn.benchmark`` on CUDA (input sizes of a run are fixed);
    - ``compile``: ``torch.compile(model, mode=cfg.compile_mode)``; skipped with a warning on a CPU without a C++
      compiler.
      The compiled module forwards to the same parameters (checkpoints save ``model``, not the wrapper).
    """
    device = torch.device(device)
    cfg = model.cfg
    model = model.to(device)
    if cfg.channels_last:
        for param in model.parameters():
            if param.dim() == 5:
                param.data = param.data.contiguous(memory_format=torch.channels_last_3d)
        model.feature_extraction.to(memory_format=torch.channels_last)
        for cenet in model.cenet or ():
            cenet.use_channels_last()
        for upsampler in model.upsample:  # the learned upsampling writes the cost in the CENet's layout
            if isinstance(upsampler, FastDeconvUpsample):
                upsampler.use_channels_last()
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = cfg.cudnn_benchmark
    if cfg.compile:
        if device.type == "cpu" and shutil.which("c++") is None and shutil.which("g++") is None:
            warnings.warn("model.compile=true ignored: torch.compile on CPU needs a C++ compiler (none on PATH)",
                          RuntimeWarning, stacklevel=2)
            return model
        return torch.compile(model, mode=None if cfg.compile_mode == "default" else cfg.compile_mode)
    return model
