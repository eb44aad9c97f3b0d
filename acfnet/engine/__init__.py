"""acfnet.engine — training and evaluation of every model from an :class:`acfnet.config.ExperimentConfig`.

    from acfnet.config import load_config
    from acfnet.engine import train, evaluate

    cfg = load_config("synthetic_acfnet_adaptive", ["train.max_steps=100"])
    result = train(cfg, "runs/demo")                 # TrainResult: checkpoints, final metrics, history
    metrics = evaluate(cfg, result.best_checkpoint)  # metrics of the eval split

Which module does what: docs/training.md, "The loop". Importing this package imports torch, never MLflow or Ray.
"""

from acfnet.engine.build import train
from acfnet.engine.checkpoint import load_checkpoint, save_checkpoint
from acfnet.engine.evaluate import evaluate, load_trained_model
from acfnet.engine.hooks import HookBase
from acfnet.engine.results import NonFiniteLossError, TrainResult
from acfnet.engine.trainer import Trainer

__all__ = [
    "HookBase",
    "NonFiniteLossError",
    "TrainResult",
    "Trainer",
    "evaluate",
    "load_checkpoint",
    "load_trained_model",
    "save_checkpoint",
    "train",
]
