"""The kit's one training loop (resumable, DDP, EMA, checkpoints, progress) and its distributed helpers."""

from fame.training.dist import is_main_process
from fame.training.loop import TrainConfig, Trainer, TrainResult

__all__ = ["TrainConfig", "TrainResult", "Trainer", "is_main_process"]
