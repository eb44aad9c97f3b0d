"""Command line: ``python -m acfnet train | evaluate | predict | kitti-submit | convert-psmnet | convert-dmb``.

    python -m acfnet train CONFIG [key=value ...] [--out DIR] [--fresh] [--json]
    python -m acfnet evaluate CONFIG --checkpoint C [key=value ...] [--split val|test|train] [--out DIR] [--json]
    python -m acfnet predict --checkpoint C LEFT RIGHT --out DIR [--device cpu|cuda] [--precision fp32|bf16|fp16]
    python -m acfnet kitti-submit CONFIG --checkpoint C --out DIR [key=value ...] [--no-zip]
    python -m acfnet convert-psmnet IN OUT [--max-disp 192]
    python -m acfnet convert-dmb IN OUT         (the authors' AcfNet weights, DenseMatchingBenchmark)

``CONFIG`` is a YAML file or the name of a shipped config; ``key=value`` overrides use dotted keys and may come
anywhere on the line. A user error prints one line ``error: …`` and exits with 2 (``--debug``: the traceback),
Ctrl+C exits with 130. What each command checks and writes: docs/training.md, "Commands".
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import os
import sys
import time
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from acfnet.atomic import atomic_write_bytes, atomic_write_json
from acfnet.errors import AcfnetError, CheckpointError, ConfigError, DataError

if TYPE_CHECKING:  # pragma: no cover
    from acfnet.config import ExperimentConfig

EXIT_USER_ERROR = 2


# ----------------------------------------------------------------------------------------------------------
# Sub-commands
# ----------------------------------------------------------------------------------------------------------
def cmd_train(args: argparse.Namespace, cfg: ExperimentConfig) -> None:
    from acfnet.engine.build import train

    result = train(cfg, args.out, resume=not args.fresh)
    summary = {
        "out_dir": str(result.out_dir),
        "steps": result.steps,
        "last_checkpoint": str(result.last_checkpoint) if result.last_checkpoint else None,
        "best_checkpoint": str(result.best_checkpoint) if result.best_checkpoint else None,
        "best_metric": result.best_metric,
        "final_metrics": {k: v for k, v in result.final_metrics.items() if "/" not in k},
        "stopped_early": result.stopped_early,
    }
    print(json.dumps(summary, indent=2) if args.json else train_summary(cfg, summary))


def train_summary(cfg: ExperimentConfig, summary: dict[str, Any]) -> str:
    """The few lines ``train`` ends with: steps, final and best metric, checkpoints, where MLflow logged."""
    from acfnet.engine.hooks.progress import metrics_line
    from acfnet.tracking import read_tracking_state

    out = Path(summary["out_dir"])
    stopped = " (stopped early)" if summary["stopped_early"] else ""
    lines = [f"trained {cfg.name} to step {summary['steps']}{stopped} in {out}",
             f"  final validation: {metrics_line(summary['final_metrics']) or 'none'}"]
    if summary["best_metric"] is not None:
        lines.append(f"  best {cfg.train.best_metric}: {summary['best_metric']:.4g}  ({summary['best_checkpoint']})")
    lines.append(f"  last checkpoint: {summary['last_checkpoint']}")
    state = read_tracking_state(out) if cfg.tracking.enabled else {}
    lines.append(f"  MLflow: {state['tracking_uri']} run {state['run_id']} (experiment {state.get('experiment')!r})"
                 if state.get("run_id") else "  MLflow: not logged (tracking.enabled=false or unreachable)")
    return "\n".join(lines)


def cmd_evaluate(args: argparse.Namespace, cfg: ExperimentConfig) -> None:
    from acfnet.engine.build import default_benchmark
    from acfnet.engine.evaluate import evaluate
    from acfnet.evaluation.benchmarks import format_table
    from acfnet.models.record import overridden_keys

    # The model is the checkpoint's; only keys given here may change its recorded options (acfnet.models.record).
    metrics = evaluate(
        cfg, args.checkpoint, args.out, split=args.split, overridden=overridden_keys(args.overrides),
        config_name=f"the config {args.config}",
    )
    table = format_table(metrics, benchmark=default_benchmark(cfg), title=f"{cfg.name}: {args.checkpoint}")
    print(json.dumps(metrics, indent=2, default=float) if args.json else table)


def _pair_item(left_path: Path, right_path: Path, multiple: int) -> dict[str, Any]:
    """The test-time batch of one image pair (normalised, padded top/right to ``multiple``); DataError (naming
    both files and their sizes) for images of different sizes."""
    import numpy as np

    from acfnet.data import EvalTransform, StereoSample, collate, read_image

    left, right = read_image(left_path), read_image(right_path)
    disp = np.full(left.shape[:2], np.nan, dtype=np.float32)  # no ground truth
    sample = StereoSample(left=left, right=right, disp=disp, name=left_path.stem)
    return collate([EvalTransform(multiple)(sample.validate(f"{left_path}, {right_path}"))])  # one size


def check_output_folder(out: Path, flag: str) -> None:
    """Raise ConfigError (naming ``flag``) unless ``out`` is a writable folder or can be created as one.

    Checked before any work, so that a run does not compute for minutes and then fail to write."""
    if out.exists():
        if not out.is_dir():
            raise ConfigError(flag, f"{out} is an existing file, not a folder; give a folder (created if missing)",
                              "command line")
        if not os.access(out, os.W_OK | os.X_OK):
            raise ConfigError(flag, f"the folder {out} is not writable; give another folder", "command line")
        return
    ancestor = next(p for p in out.absolute().parents if p.exists())  # the root at the latest
    if not ancestor.is_dir():
        raise ConfigError(flag, f"cannot create the folder {out}: {ancestor} is a file, not a folder; give a path "
                          "under an existing folder", "command line")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise ConfigError(flag, f"cannot create the folder {out}: {ancestor} is not writable; give another folder",
                          "command line")


def _check_predict_args(args: argparse.Namespace) -> str:
    """Validate ``predict``'s arguments before the model is loaded; returns the resolved device name."""
    from acfnet.config import error_message
    from acfnet.engine.runtime import resolve_device
    from acfnet.precision import check_precision

    for role, value in (("left", args.left), ("right", args.right)):
        path = Path(value)
        if not path.is_file():
            what = "is a folder, not an image file" if path.is_dir() else "does not exist"
            raise DataError(f"{path}: the {role} image {what}")
    checkpoint = Path(args.checkpoint)
    if not checkpoint.is_file():
        what = " (it is a folder; give the .pt file)" if checkpoint.is_dir() else ""
        raise CheckpointError(f"{checkpoint}: checkpoint not found{what}")
    check_output_folder(Path(args.out), "--out")
    device = resolve_device(args.device, "--device", "command line")
    try:
        check_precision(args.precision, device.partition(":")[0], key="--precision")
    except ConfigError as exc:
        message = f"{error_message(exc)} (--device {args.device} is {device})"
        raise ConfigError(exc.key, message, "command line") from None
    return device


def cmd_predict(args: argparse.Namespace) -> None:
    import numpy as np
    import torch

    from acfnet.data import unpad, write_image, write_kitti_disparity, write_pfm
    from acfnet.engine.evaluate import load_trained_model
    from acfnet.evaluation.colormaps import disp_to_color
    from acfnet.precision import autocast

    device = _check_predict_args(args)
    loaded = load_trained_model(args.checkpoint, device=device)
    pad_multiple = loaded.config.data.pad_multiple if loaded.config is not None else 16
    batch = _pair_item(Path(args.left), Path(args.right), pad_multiple)
    model_cfg = loaded.model_config
    if model_cfg.backbone == "psmnet":
        need = model_cfg.spp_min_side
        height, width = batch["left"].shape[-2:]
        if min(height, width) < need:
            raise DataError(
                f"{args.left}: the pair is {height}x{width} (padded), but this model (model.spp_pools="
                f"{list(model_cfg.spp_pools)}) needs at least {need} pixels per side; use larger images"
            )
    start = time.perf_counter()
    with torch.inference_mode(), autocast(args.precision, loaded.device.type):
        output = loaded.model(batch["left"].to(loaded.device), batch["right"].to(loaded.device))[-1]
    seconds = time.perf_counter() - start
    pad = batch["pad"][0]
    disp = unpad(output["disp"][0].float().cpu(), pad).numpy()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    max_disp = model_cfg.max_disp
    write_pfm(out / "disparity.pfm", disp.astype(np.float32))
    write_kitti_disparity(out / "disparity.png", np.clip(disp, 0.0, None))
    write_image(out / "disparity_color.png", disp_to_color(disp, max_disp=float(max_disp - 1)))
    encodings = {
        "disparity.pfm": "float32 disparity in pixels (x_right = x_left - d), rows as PFM stores them",
        "disparity.png": "KITTI 16-bit PNG: d = v / 256 (0 = unknown)",
        "disparity_color.png": f"KITTI colour map, black = 0 px, white = {max_disp - 1} px (max_disp - 1)",
    }
    previews = [("disparity", disp, 0.0, float(max_disp - 1))]
    if "confidence_logit" in output:
        confidence = torch.sigmoid(unpad(output["confidence_logit"][0].float().cpu(), pad)).numpy()
        write_image(out / "confidence.png", np.rint(confidence * 255.0).astype(np.uint8))
        encodings["confidence.png"] = ("value v = round(255 * f), f = sigmoid(CENet logit) in [0, 1] "
                                       "(bright = confident)")
        previews.append(("confidence", confidence, 0.0, 1.0))
    if "sigma" in output and loaded.s > 0:
        sigma = unpad(output["sigma"][0].float().cpu(), pad).numpy()
        scaled = np.clip((sigma - loaded.eps) / loaded.s, 0.0, 1.0)
        write_image(out / "sigma.png", np.rint(scaled * 255.0).astype(np.uint8))
        encodings["sigma.png"] = ("value v = round(255 * (sigma - eps) / s), i.e. sigma = eps + s * v / 255 "
                                  "(bright = uncertain)")
        previews.append(("sigma", sigma, loaded.eps, loaded.eps + loaded.s))
    from acfnet.evaluation.plots import plot_map

    for kind, values, low, high in previews:  # for the eye, with a colour bar; the files above hold the values
        plot_map(values, out / f"{kind}_preview.png", kind, low=low, high=high, title=f"{kind}: {args.left}")
        encodings[f"{kind}_preview.png"] = f"a coloured view of {kind} with a colour bar (not for reading back)"
    info = {
        "left": str(args.left),
        "right": str(args.right),
        "checkpoint": str(args.checkpoint),
        "step": loaded.step,
        "model": {key: getattr(model_cfg, key) for key in ("backbone", "variant", "max_disp")},
        "s": loaded.s,
        "eps": loaded.eps,
        "size": list(disp.shape),
        "disparity_range": [float(np.nanmin(disp)), float(np.nanmax(disp))],
        "device": str(loaded.device),
        "precision": args.precision,
        "seconds": seconds,
        "files": encodings,
    }
    atomic_write_json(out / "prediction.json", info)
    print(f"wrote {', '.join(encodings)} and prediction.json to {out} ({seconds:.2f} s on {loaded.device})")


def cmd_kitti_submit(args: argparse.Namespace, cfg: ExperimentConfig) -> None:
    import torch

    from acfnet.data import build_dataset, make_loader, unpad_each, write_kitti_disparity
    from acfnet.engine.evaluate import build_checkpoint_model
    from acfnet.engine.runtime import setup_runtime
    from acfnet.models.record import overridden_keys
    from acfnet.precision import autocast

    if cfg.data.dataset not in ("kitti2015", "kitti2012"):
        raise ConfigError("data.dataset", f"kitti-submit needs kitti2015 or kitti2012, got {cfg.data.dataset!r}")
    runtime = setup_runtime(cfg.train)
    built = build_checkpoint_model(
        cfg, args.checkpoint, runtime.device, overridden=overridden_keys(args.overrides),
        config_name=f"the config {args.config}",
    )
    model, cfg = built.model, built.config
    dataset = build_dataset(cfg.data, "test", max_disp=cfg.model.max_disp)
    loader = make_loader(dataset, batch_size=1, shuffle=False, num_workers=cfg.data.num_workers, seed=0)
    out = Path(args.out)
    folder = out / "disp_0"
    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for batch in loader:
        with torch.inference_mode(), autocast(cfg.train.precision, runtime.device.type):
            disp = model(batch["left"].to(runtime.device), batch["right"].to(runtime.device))[-1]["disp"]
        for name, pred in zip(batch["name"], unpad_each(disp.float().cpu(), batch["pad"])):
            path = folder / f"{name}.png"
            write_kitti_disparity(path, pred.clamp(min=0).numpy())
            written.append(path)
    if not written:
        raise DataError(f"{cfg.data.root}: no test images found for {cfg.data.dataset} (split {cfg.data.test_split!r})")
    message = f"wrote {len(written)} disparity maps to {folder}"
    if not args.no_zip:
        archive = out / f"{cfg.data.dataset}_submission.zip"
        packed = io.BytesIO()  # a few MB of PNGs; written like every output: complete or not at all, and durable
        with zipfile.ZipFile(packed, "w", compression=zipfile.ZIP_DEFLATED) as bundle:
            for path in sorted(written):
                bundle.write(path, f"disp_0/{path.name}")
        atomic_write_bytes(archive, packed.getvalue())
        message += f" and {archive} (disp_0/ at the archive root, as the KITTI server expects)"
    print(message)


def cmd_convert_psmnet(args: argparse.Namespace) -> None:
    from acfnet.models.psmnet_import import convert_psmnet_checkpoint

    out = convert_psmnet_checkpoint(args.src, args.dst, max_disp=args.max_disp)
    print(
        f"wrote {out} (PSMNet baseline, max_disp={args.max_disp}, model.upsample=trilinear, model.align_corners=true, "
        f"recorded in the file); fine-tune with train.init_checkpoint={out} model.align_corners=true"
    )


def cmd_convert_dmb(args: argparse.Namespace) -> None:
    from acfnet.models.dmb_import import convert_dmb_checkpoint, describe

    out = convert_dmb_checkpoint(args.src, args.dst)
    print(f"wrote {out} ({describe(out)}); run it with predict / evaluate --checkpoint {out}")


# ----------------------------------------------------------------------------------------------------------
# Parser and entry point
# ----------------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    from acfnet.config import load_config, shipped_configs

    parser = argparse.ArgumentParser(prog="python -m acfnet", description="AcfNet: train, evaluate, predict.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks instead of one-line errors")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    shipped = ", ".join(p.stem for p in shipped_configs())

    def command(name: str, func: Callable[..., None], help: str, *examples: str, config: bool = True,
                checkpoint: bool = False, **kwargs: Any) -> argparse.ArgumentParser:
        """A sub-command running ``func(args)``, or ``func(args, cfg)`` with the loaded CONFIG where it takes one; its
        help ends with its examples and, where it takes a CONFIG, the shipped config names."""
        epilog = "examples:\n" + "".join(f"  python -m acfnet {example}\n" for example in examples)
        epilog += f"\nshipped configs (CONFIG): {shipped}\n" if config else ""
        sub = commands.add_parser(name, help=help, description=help, epilog=epilog,
                                  formatter_class=argparse.RawDescriptionHelpFormatter, **kwargs)
        sub.set_defaults(func=(lambda args: func(args, load_config(args.config, args.overrides))) if config else func)
        sub.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                         help="show tracebacks instead of one-line errors")
        if config:
            sub.add_argument("config", help="a YAML file or the name of a shipped config (listed below)")
            sub.add_argument("overrides", nargs="*", metavar="key=value",
                             help="dotted config overrides, anywhere on the line (train.lr=5e-4)")
        if checkpoint:
            sub.add_argument("--checkpoint", required=True,
                             help="a training checkpoint (.pt; it stores the config it was trained with)")
        return sub

    train = command("train", cmd_train, "train a config (resumes from the latest checkpoint of --out)",
                    "train synthetic_acfnet_adaptive train.max_steps=200 --out runs/try",
                    "train sceneflow_acfnet_adaptive --fresh train.lr=5e-4")
    train.add_argument("--out", default=None, help="run folder (default: the config's out_dir, runs/<name>)")
    train.add_argument("--fresh", "--no-resume", dest="fresh", action="store_true",
                       help="start from step 0 (previous checkpoints are moved to checkpoints.old-*)")
    train.add_argument("--json", action="store_true", help="print the result as JSON instead of a summary")

    evaluate = command("evaluate", cmd_evaluate, "evaluate a checkpoint on a split of the config's dataset",
                       "evaluate sceneflow_acfnet_adaptive --checkpoint runs/x/checkpoints/best.pt",
                       "evaluate kitti2015_acfnet_adaptive --checkpoint best.pt --split val eval.max_samples=20",
                       checkpoint=True)
    evaluate.add_argument("--split", choices=("train", "val", "test"), default=None,
                          help="which split of the config's dataset (default: eval.split)")
    evaluate.add_argument("--out", default=None,
                          help="folder for metrics and plots (default: <out_dir>/eval/<split>-<checkpoint>)")
    evaluate.add_argument("--json", action="store_true", help="print the metrics as JSON instead of a table")

    predict = command("predict", cmd_predict, "disparity (+ confidence, sigma) of one image pair",
                      "predict --checkpoint best.pt left.png right.png --out pred/ --device cpu", config=False,
                      checkpoint=True)
    predict.add_argument("left", help="the left image (PNG, JPEG, PPM ...)")
    predict.add_argument("right", help="the right image, of the same size")
    predict.add_argument("--out", required=True, help="output folder (created if missing)")
    predict.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N (default: auto)")
    predict.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "fp16"),
                         help="autocast precision of the forward pass (default: fp32)")

    submit = command("kitti-submit", cmd_kitti_submit, "KITTI test-server submission (disp_0/*.png + zip)",
                     "kitti-submit kitti2015_acfnet_adaptive --checkpoint best.pt --out submit/", checkpoint=True)
    submit.add_argument("--out", required=True, help="output folder: disp_0/*.png and <dataset>_submission.zip")
    submit.add_argument("--no-zip", action="store_true", help="write only the disp_0/ folder")

    convert = command("convert-psmnet", cmd_convert_psmnet, "import an official PSMNet checkpoint (alias: convert)",
                      "convert-psmnet pretrained_sceneflow.tar psmnet.pt --max-disp 192", config=False,
                      aliases=["convert"])
    convert.add_argument("src", help="official stackhourglass checkpoint ({'state_dict': ...})")
    convert.add_argument("dst", help="output checkpoint of our PSMNet baseline")
    convert.add_argument("--max-disp", type=int, default=192, help="the checkpoint's max disparity (default: 192)")
    dmb = command("convert-dmb", cmd_convert_dmb, "import the authors' AcfNet checkpoint (DenseMatchingBenchmark)",
                  "convert-dmb sceneflow_acfnet.pth acfnet_dmb.pt", config=False)
    dmb.add_argument("src", help="DMB AcfNet checkpoint (mmcv: {'meta', 'state_dict', ['optimizer']})")
    dmb.add_argument("dst", help="output checkpoint of our AcfNet with the authors' options recorded")
    return parser


def parse_args(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """``parser.parse_args`` that also takes ``key=value`` overrides after options (``--out D a.b=1``).

    argparse stops filling the ``overrides`` positional at the first option; what follows comes back as
    unrecognised and is appended here, in command-line order (a later override of a key wins)."""
    args, extra = parser.parse_known_args(argv)
    stray = [a for a in extra if a.startswith("-") or "=" not in a or not hasattr(args, "overrides")]
    if stray:
        parser.error(f"unrecognized arguments: {' '.join(stray)}")
    if extra:
        args.overrides = [*args.overrides, *extra]
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (0 ok, 2 user error)."""
    parser = build_parser()
    args = parse_args(parser, argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    try:
        args.func(args)
    except (AcfnetError, OSError) as exc:  # OSError: a file or folder that cannot be read / written
        if args.debug:
            raise
        print(f"error: {' '.join(str(exc).split()) or type(exc).__name__}", file=sys.stderr)  # one line
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        if args.debug:
            raise
        print("interrupted (Ctrl+C)", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
