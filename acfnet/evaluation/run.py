"""Run a stereo model over a test loader and score it benchmark-exactly: :func:`evaluate_model`.

Per batch (the batch dict of docs/architecture.md): ``left``, ``right`` ``[B, 3, H, W]``; ``disp``
``[B, H, W]`` (NaN = unknown); optional ``disp_right`` ``[B, H, W]``, ``noc_mask`` ``[B, H, W]`` (True =
non-occluded), ``pad`` ``[B, 2]`` = (top, right) test-time padding, ``name`` (list of B str). The model's
**last** output dict is scored: ``"disp"`` ``[B, H, W]``, and ``"sigma"`` ``[B, H, W]`` and ``"cost"``
``[B, D, H, W]`` when present. The steps (precision, cropping the padding, occlusion, the files written to
``out_dir``): docs/evaluation.md, "evaluate_model".
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from acfnet.atomic import atomic_write_text
from acfnet.data.transforms import unpad
from acfnet.evaluation.benchmarks import MetricAccumulator, format_table, write_json
from acfnet.evaluation.occlusion import occlusion_from_disparities_torch
from acfnet.functional.disparity import valid_mask
from acfnet.precision import autocast, check_precision

LOGGER = logging.getLogger(__name__)

PER_SAMPLE_KEY = "per_sample"
"""Key of the nested ``name → {metric: value}`` rows in :func:`evaluate_model`'s result."""


def _match_size(tensor: torch.Tensor, padded_hw: tuple[int, int], pad: tuple[int, int], key: str) -> torch.Tensor:
    """Crop ``tensor`` ``[..., H, W]`` like the prediction if it has the padded size, keep it if it already
    has the original size, and refuse anything else."""
    hw = (tensor.shape[-2], tensor.shape[-1])
    original = (padded_hw[0] - pad[0], padded_hw[1] - pad[1])
    if hw == padded_hw:
        return unpad(tensor, pad)
    if hw == original:
        return tensor
    raise ValueError(
        f"evaluate_model: batch[{key!r}] has size {hw}, but the prediction is {padded_hw} with pad (top, right) "
        f"= {pad}, i.e. {original} unpadded; give {key} at the padded or the original size"
    )


def _safe_filename(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_") or "sample"


def _last_output(outputs: Any) -> Mapping[str, torch.Tensor]:
    if isinstance(outputs, Mapping):
        return outputs
    if isinstance(outputs, (list, tuple)) and outputs and isinstance(outputs[-1], Mapping):
        return outputs[-1]
    raise TypeError(
        "evaluate_model: the model must return a list of output dicts (docs/architecture.md, 'Model'); got "
        f"{type(outputs).__name__}"
    )


def evaluate_model(
    model: nn.Module,
    loader: Iterable[Mapping[str, Any]],
    *,
    benchmark: str,
    max_disp: int,
    device: str | torch.device,
    precision: str = "fp32",
    out_dir: str | os.PathLike[str] | None = None,
    plots: bool = True,
    max_plot_samples: int = 3,
    sparsification_max_pixels: int | None = 2_000_000,
    label_sigma: float = 1.0,
) -> dict[str, Any]:
    """Evaluate ``model`` on ``loader`` with the ``benchmark``'s protocol (steps: docs/evaluation.md).

    Returns the flat metrics (``str → float``, keys of :mod:`acfnet.evaluation.benchmarks`) plus the nested
    per-sample rows under :data:`PER_SAMPLE_KEY`. The model's train/eval mode is restored afterwards.

    ``sparsification_max_pixels`` bounds the pooled (σ, error) sample (None = exact, unbounded memory).
    ``label_sigma`` is the σ of the unimodal label drawn in Fig. 1 when the model outputs no σ map (the
    uniform variant's ``loss.sigma``); adaptive models use their own σ.
    """
    device = torch.device(device)
    check_precision(precision, device.type, key="precision")
    accumulator = MetricAccumulator(benchmark, max_disp, sparsification_max_pixels=sparsification_max_pixels)
    out_path = Path(out_dir) if out_dir is not None else None
    plot_dir = out_path / "plots" if out_path is not None else None
    make_plots = plots and plot_dir is not None
    plot_paths: list[str] = []
    plotted = 0
    was_training = model.training
    model.eval()
    try:
        for batch in loader:
            if "left" not in batch or "right" not in batch or "disp" not in batch:
                raise KeyError(
                    f"evaluate_model: a batch needs 'left', 'right' and 'disp' (got keys {sorted(batch)}); use the "
                    "test transform of acfnet.data"
                )
            left = batch["left"].to(device, non_blocking=True)
            right = batch["right"].to(device, non_blocking=True)
            with torch.inference_mode(), autocast(precision, device.type):
                output = _last_output(model(left, right))
            if "disp" not in output:
                raise KeyError(f"evaluate_model: the model's last output has no 'disp' (keys {sorted(output)})")
            disp = output["disp"].float()
            sigma = output["sigma"].float() if "sigma" in output else None
            cost = output.get("cost")
            batch_size, padded_hw = disp.shape[0], (disp.shape[-2], disp.shape[-1])
            pads = batch.get("pad")
            pads = pads.tolist() if isinstance(pads, torch.Tensor) else pads
            names = accumulator.sample_names(batch.get("name"), batch_size)
            gt_all = batch["disp"].to(device)
            for index in range(batch_size):
                pad = (int(pads[index][0]), int(pads[index][1])) if pads is not None else (0, 0)
                pred_i = unpad(disp[index], pad)
                gt_i = _match_size(gt_all[index], padded_hw, pad, "disp").float()
                sigma_i = unpad(sigma[index], pad) if sigma is not None else None
                noc_i = occ_i = None
                if batch.get("noc_mask") is not None:
                    noc_i = _match_size(batch["noc_mask"][index].to(device), padded_hw, pad, "noc_mask").bool()
                elif batch.get("disp_right") is not None:
                    right_gt = _match_size(batch["disp_right"][index].to(device), padded_hw, pad, "disp_right")
                    occ_i, noc_i = occlusion_from_disparities_torch(gt_i, right_gt.float())  # (occluded, non_occluded)
                accumulator.update(pred_i, gt_i, noc_mask=noc_i, occ_mask=occ_i, sigma=sigma_i, name=names[index])
                if make_plots and plotted < max_plot_samples:
                    plot_paths += _plot_one(
                        plot_dir,
                        names[index],
                        left=unpad(batch["left"][index], pad),
                        gt=gt_i,
                        pred=pred_i,
                        sigma=sigma_i,
                        cost=unpad(cost[index], pad) if cost is not None else None,
                        noc=noc_i,
                        max_disp=max_disp,
                        label_sigma=label_sigma,
                        dilate_radius=1 if benchmark.startswith("kitti") else 0,
                    )
                    plotted += 1
    finally:
        model.train(was_training)

    metrics = accumulator.compute()
    if out_path is not None:
        if make_plots and "sparsification/ause" in metrics:  # the model output σ
            from acfnet.evaluation.plots import plot_sigma_histogram, plot_sparsification

            plot_paths.append(str(plot_sigma_histogram(accumulator.sigma_sample(), plot_dir / "sigma_histogram.png")))
            plot_paths.append(str(plot_sparsification(accumulator.sparsification(), plot_dir / "sparsification.png")))
        report = {**accumulator.to_json_dict(), "precision": precision, "plots": plot_paths}
        write_json(report, out_path / "metrics.json")
        atomic_write_text(
            out_path / "metrics.md", format_table(metrics, benchmark=benchmark, title=f"{benchmark} evaluation")
        )
        LOGGER.info("evaluation of %d images written to %s", accumulator.num_images, out_path)
    return {**metrics, PER_SAMPLE_KEY: accumulator.per_sample()}


def _plot_one(
    plot_dir: Path,
    name: str,
    *,
    left: torch.Tensor,
    gt: torch.Tensor,
    pred: torch.Tensor,
    sigma: torch.Tensor | None,
    cost: torch.Tensor | None,
    noc: torch.Tensor | None,
    max_disp: int,
    label_sigma: float,
    dilate_radius: int,
) -> list[str]:
    """Fig. 9 of one sample and, when the model outputs a cost volume and the sample has ground truth in
    ``[0, D − 1]`` (the unimodal label's support), Fig. 1; returns the written paths."""
    from acfnet.evaluation.plots import plot_cost_distributions, plot_sample

    stem = _safe_filename(name)
    paths = [plot_sample(left, gt, pred, plot_dir / f"sample_{stem}.png", sigma=sigma, noc_mask=noc,
                         dilate_radius=dilate_radius, title=name)]
    labelled = valid_mask(gt, max_disp)
    if cost is not None and bool(labelled.any()):
        paths.append(plot_cost_distributions(cost, torch.where(labelled, gt, torch.nan), plot_dir / f"cost_{stem}.png",
                                             disp=pred, sigma=sigma if sigma is not None else label_sigma,
                                             title=f"{name}: predicted vs unimodal label distribution"))
    return [str(path) for path in paths]
