"""`fame-distill distill`: a ResNet-18 student learns the teacher's feature f frame by frame, through the one loop.

The target is f as the teacher's head consumes it (for a phase-3 teacher the gate's mixture of the adapters), so the
teacher's head applies to the student unchanged and the student can be evaluated, fine-tuned and deployed like any
policy. The student sees augmented frames (shifts, colour) while the targets come from the clean ones: it learns the
teacher's invariances, not just its outputs.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

import fame
from distill.augment import Augment, AugmentConfig
from distill.data import FrameDataset, FrameSet, attach_targets, data_hash, load_frame_sets
from distill.student import StudentConfig, build_student, distillation_parameters
from distill.teacher import TeacherFeatures, load_teacher, teacher_record
from fame.checkpoint import save_policy, write_json_atomic
from fame.errors import ConfigError
from fame.models.policy import DiffusionPolicy
from fame.training import TrainConfig, Trainer, TrainResult
from fame.training import dist as _dist

log = logging.getLogger(__name__)
REPORT_DIR = "report"


def _distill_training() -> TrainConfig:
    # The student's whole encoder trains from scratch (or from ImageNet): a larger step than a DP head's 1e-4.
    return TrainConfig(epochs=50, lr=3e-4, lr_warmup_steps=50)


@dataclass
class DistillConfig:
    """A distillation run: the student, its augmentation, the held-out split, the loss and the optimisation."""

    student: StudentConfig = field(default_factory=StudentConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    held_out: float = 0.2  # fraction of each folder's episodes kept out of training, for the held-out cosine
    cos_weight: float = 1.0  # loss = cos_weight * (1 - cosine) + l1_weight * smooth-L1, on standardised targets
    l1_weight: float = 1.0
    require_moe: bool = False  # refuse a teacher without a phase-3 gate
    recover: bool = False  # use the intact prefix of truncated episode files
    train: TrainConfig = field(default_factory=_distill_training)

    def __post_init__(self) -> None:
        if not 0 <= self.held_out < 1:
            raise ConfigError(f"held_out is a fraction of the episodes in [0, 1), got {self.held_out}")
        if self.cos_weight < 0 or self.l1_weight < 0 or self.cos_weight + self.l1_weight == 0:
            raise ConfigError("the loss weights must be >= 0 and not both 0")


def feature_loss(
    pred: Tensor, target: Tensor, mean: Tensor, std: Tensor, cos_weight: float, l1_weight: float
) -> Tensor:
    """Cosine distance plus smooth-L1 between predicted and target features (B, D), both standardised by the
    targets' statistics (so every dimension counts alike, whatever its scale in f)."""
    p, t = (pred - mean) / std, (target - mean) / std
    loss = pred.new_zeros(())
    if cos_weight:
        loss = loss + cos_weight * (1 - F.cosine_similarity(p, t, dim=-1)).mean()
    if l1_weight:
        loss = loss + l1_weight * F.smooth_l1_loss(p, t)
    return loss


class DistillModule(nn.Module):
    """What the loop trains: the student, and the loss of its features against the teacher's on a batch of frames
    {"image": (B, 3, h, w) uint8, "target": (B, D)}."""

    def __init__(self, student: DiffusionPolicy, cfg: DistillConfig) -> None:
        super().__init__()
        self.student = student
        self.augment = Augment(cfg.augment)
        self.weights = (cfg.cos_weight, cfg.l1_weight)
        d = student.feature_dim
        self.register_buffer("target_mean", torch.zeros(d))
        self.register_buffer("target_std", torch.ones(d))

    def set_target_stats(self, targets: Tensor) -> None:
        """Fit the standardisation to the training targets (N, D). A dimension that barely varies (a ReLU that is
        always off) keeps a tenth of the mean spread, so its noise cannot dominate the loss or the cosine."""
        std = targets.std(0)
        self.target_mean.copy_(targets.mean(0))
        self.target_std.copy_(std.clamp_min(max(0.1 * float(std.mean()), 1e-6)))

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """The batch's loss."""
        x = self.augment(batch["image"].float() / 255.0)
        pred = self.student.encode(x[:, None])[:, 0]
        return feature_loss(pred, batch["target"], self.target_mean, self.target_std, *self.weights)


@torch.no_grad()
def held_out_cosine(module: DistillModule, sets: list[FrameSet], batch_size: int = 256) -> dict[str, float]:
    """The mean cosine similarity of the student's f to the teacher's on each folder's held-out frames (1: the same;
    ~0: unrelated), in the loss's standardised units, centred on that folder's own mean target: so neither a
    constant prediction nor the offset between folders earns similarity, only following the teacher frame by frame."""
    student, out = module.student, {}
    was = student.training
    student.eval()
    device, std = module.target_mean.device, module.target_std
    for s in sets:
        idx = s.held_out.nonzero()[0]
        if len(idx) == 0:
            continue
        targets = s.targets[torch.from_numpy(idx)].to(device)
        preds = torch.cat(
            [
                student.frame_features(torch.from_numpy(s.images[j]).permute(0, 3, 1, 2).to(device))
                for j in np.array_split(idx, max(1, len(idx) // batch_size))
            ]
        )
        centre = targets.mean(0)
        out[s.name] = float(F.cosine_similarity((preds - centre) / std, (targets - centre) / std, dim=-1).mean())
    student.train(was)
    return out


@dataclass
class DistillResult:
    """What a distillation did: the student's checkpoint, held-out cosine before and after, the training record."""

    checkpoint: Path | None
    cosine_before: dict[str, float]
    cosine_after: dict[str, float]
    train: TrainResult
    frames: dict[str, dict[str, int]]
    report: list[Path] = field(default_factory=list)


def run_distill(
    teacher_path: str | Path, folders: list[str | Path], out: str | Path, cfg: DistillConfig | None = None
) -> DistillResult:
    """Distil the teacher at `teacher_path` into a new student on the frames of `folders`; writes the student's
    checkpoint (a normal policy checkpoint, its config naming the teacher) and a report to `out`. Resumable."""
    cfg = cfg or DistillConfig()
    out = Path(out)
    if out.resolve() == Path(teacher_path).resolve():
        raise ConfigError(f"--out {out} is the teacher's own directory: the student goes into a directory of its own")
    teacher = load_teacher(teacher_path, cfg.require_moe)
    _dist.seed_everything(cfg.train.seed)  # the student's initialisation follows the seed
    student = build_student(teacher, cfg.student, teacher_record(teacher_path, teacher))
    distillation_parameters(student)
    module = DistillModule(student, cfg)
    t = cfg.train
    sets = load_frame_sets(
        folders, cfg.student.image_size, teacher.config.image_size, cfg.held_out, t.seed, cfg.recover
    )
    identity = {
        "phase": "distill",
        "teacher": student.config.teacher["weights_sha256"],
        "folders": [str(Path(f).resolve()) for f in folders],
        "data_hash": data_hash(sets),
        "distill": {k: v for k, v in asdict(cfg).items() if k not in ("train", "recover")},
    }
    trainer = Trainer(module, t, out, lambda m, d: save_policy(m.student, d), identity, "distill", seed=False)
    teacher.to(trainer.device)
    features = TeacherFeatures(teacher)
    if trainer.is_main:  # rank 0 computes and caches the targets; the other ranks read them
        attach_targets(sets, features, t.cache_dir, trainer.device, t.progress, write=t.feature_cache)
    _dist.barrier(trainer.world)
    if not trainer.is_main:
        attach_targets(sets, features, t.cache_dir, trainer.device, False, write=False)
    train_set = FrameDataset(sets)
    sizes = {s.frame_size for s in sets}
    if len(sizes) == 1 and None not in sizes:  # evaluation renders at it; fine-tuning demos must match it
        student.config.frame_size = sizes.pop()
    module.set_target_stats(train_set.targets.to(trainer.device))
    frames = {
        s.name: {"train": s.train_frames, "held_out": int(s.held_out.sum()), "episodes": s.episodes} for s in sets
    }
    before = _cosine_before(out, module, sets, trainer)

    def hook(epoch: int, checkpoint: Path) -> dict[str, Any]:
        return {"held_out_cosine": held_out_cosine(module, sets)}

    def record(result: TrainResult) -> None:
        student.config.provenance.append(
            {
                "phase": "distill",
                "teacher": student.config.teacher["path"],
                "teacher_sha256": student.config.teacher["weights_sha256"],
                "datasets": [str(f) for f in folders],
                "frames": frames,
                "epochs": cfg.train.epochs,
                "seed": cfg.train.seed,
                "final_loss": result.epoch_losses[-1] if result.epoch_losses else None,
                "held_out_cosine": held_out_cosine(module, sets),
                "augment": asdict(cfg.augment),
                "loss_weights": {"cosine": cfg.cos_weight, "smooth_l1": cfg.l1_weight},
                "trainable": ["encoder", "projection"],
                "kit_version": fame.__version__,
                "finished": dt.datetime.now(dt.UTC).isoformat(),
                "train_config": asdict(cfg.train),
            }
        )

    result = trainer.fit(train_set, on_checkpoint=hook, on_finish=record, log_extra={"phase": "distill"})
    result.trainable = [n for n, p in student.named_parameters() if p.requires_grad]
    after = held_out_cosine(module, sets)
    report: list[Path] = []
    if trainer.is_main:
        from distill.report import distill_report

        report = distill_report(out / REPORT_DIR, result, before, after, frames, sets, teacher, student)
    return DistillResult(result.checkpoint, before, after, result, frames, report)


def _cosine_before(out: Path, module: DistillModule, sets: list[FrameSet], trainer: Trainer) -> dict[str, float]:
    """The untrained student's held-out cosine, measured before training (a resumed run reads it back)."""
    path = out / REPORT_DIR / "untrained_cosine.json"
    if trainer.resuming and path.is_file():
        return json.loads(path.read_text())
    before = held_out_cosine(module, sets)
    if trainer.is_main:
        write_json_atomic(path, before)
    return before
