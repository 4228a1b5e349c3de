"""`fame-distill finetune`: the student on robot demonstrations (end to end, or its head on the frozen encoder).

The head starts from the teacher's (copied in at distillation; `head="fresh"` for a new one), the encoder trains at
a lower learning rate than the head, the copied head keeps the teacher's action and proprio normalisation (a fresh
head fits its own on the demos), and an optional anchoring term keeps the student's features near the teacher's on
the demo frames.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

import fame
from distill.augment import Augment, AugmentConfig
from distill.distill import feature_loss
from distill.head import EncoderFeatures
from distill.teacher import TeacherFeatures, load_teacher
from fame.checkpoint import WEIGHTS_FILE, load_policy, save_policy
from fame.contracts import delta_dims
from fame.data.dataset import EpisodeArrays, SequenceDataset
from fame.data.normalize import MinMaxNormalizer
from fame.errors import CheckpointError, ConfigError, DatasetError
from fame.features import cached_features
from fame.models.policy import DiffusionPolicy
from fame.runtime import file_sha256
from fame.train import fraction_outside, param_group
from fame.training import TrainConfig, Trainer, TrainResult
from fame.training import dist as _dist

log = logging.getLogger(__name__)

HEADS = ("teacher", "fresh")
# The action and proprio normalisation to fine-tune in. teacher: the teacher's statistics exactly, the only frame in
# which the copied head's inputs and outputs keep their meaning (its normalised zero stays the teacher's "hold
# still"); demo actions beyond the teacher's range are clipped by the sampler, which caps speed along an axis but
# never turns a motion around. union: the union of the teacher's and the demos' ranges, for demos the teacher's range
# cannot reach; it rescales and shifts what the copied head's outputs mean, which fine-tuning must then undo.
# demos: fit on the demos alone, for a fresh head (nothing to keep).
STATS = ("teacher", "union", "demos")


def _finetune_training() -> TrainConfig:
    return TrainConfig(epochs=100, lr=1e-4, lr_warmup_steps=50)


# FinetuneConfig's settings that have no effect with freeze_encoder (the encoder's features cannot move).
FROZEN_IGNORES = ("anchor_weight", "augment", "encoder_lr_scale")


@dataclass
class FinetuneConfig:
    """Fine-tuning a student on demonstrations: the head, the encoder's learning rate, anchoring, augmentation."""

    head: str = "teacher"  # teacher: start from the copied head | fresh: a new one
    stats: str | None = None  # one of STATS; None: "teacher" for the copied head, "demos" for a fresh one
    encoder_lr_scale: float = 0.1  # the encoder and projection learn at this times the head's rate
    # The encoder and projection stay as distilled and only the head (and its feature standardisation's consumers)
    # trains, on their features of the demo frames computed once (cached): no encoder pass per step, so minutes on a
    # CPU where end to end takes an hour; no image augmentation and no anchoring then (the features cannot move).
    freeze_encoder: bool = False
    # Weight of the anchoring term (the distillation loss against the teacher's features of the demo frames); 0 off.
    # The kit's choice, not yet measured (the paper gives no fine-tuning details): small enough that the DP loss leads,
    # large enough to pull features back toward the teacher's. benchmarks/finetune_anchor.py compares 0, 0.1 and 1.
    anchor_weight: float = 0.1
    augment: AugmentConfig = field(default_factory=lambda: AugmentConfig(kind="shift"))
    recover: bool = False
    train: TrainConfig = field(default_factory=_finetune_training)

    @property
    def normalization(self) -> str:
        """The statistics fine-tuning uses (one of STATS), the default resolved for the head."""
        return self.stats or ("teacher" if self.head == "teacher" else "demos")

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise ConfigError(f"--head takes {' or '.join(HEADS)}, not {self.head!r}")
        if self.stats not in (None, *STATS):
            raise ConfigError(f"the normalisation statistics are one of {', '.join(STATS)}, not {self.stats!r}")
        if not 0 < self.encoder_lr_scale <= 10 or self.anchor_weight < 0:
            raise ConfigError("encoder_lr_scale must lie in (0, 10] and anchor_weight must be >= 0")


class FinetuneModule(nn.Module):
    """What the loop trains: the student's DP loss on a batch of windows (images, proprio, actions), plus the anchoring
    term on the batch's frames when teacher targets {"target": (B, T_obs, D)} come with it."""

    def __init__(self, student: DiffusionPolicy, cfg: FinetuneConfig, anchor_stats: tuple[Tensor, Tensor]) -> None:
        super().__init__()
        self.student = student
        self.augment = Augment(cfg.augment)
        self.anchor_weight = cfg.anchor_weight
        self.register_buffer("target_mean", anchor_stats[0].clone())
        self.register_buffer("target_std", anchor_stats[1].clone())

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """The batch's loss."""
        if "image" not in batch:  # a frozen encoder: the batch carries its cached features (B, T_obs, D)
            return self.student.compute_loss(batch)
        images = batch["image"]  # (B, T_obs, 3, H, W) uint8
        b, t = images.shape[:2]
        x = self.augment(images.flatten(0, 1).float() / 255.0).view(*images.shape)
        features = self.student.encode(x)  # with gradients: the encoder trains end to end
        loss = self.student.compute_loss({**batch, "feature": features})
        if self.anchor_weight and "target" in batch:
            target = batch["target"].reshape(b * t, -1)
            loss = loss + self.anchor_weight * feature_loss(
                features.reshape(b * t, -1), target, self.target_mean, self.target_std, 1.0, 1.0
            )
        return loss


def check_demos(student: DiffusionPolicy, data: EpisodeArrays, folders: list[str | Path]) -> None:
    """Refuse demonstrations the student cannot take, naming each mismatch (sizes, camera, frame size)."""
    c = student.config
    problems = []
    if data.actions.shape[1] != c.action_dim:
        problems.append(f"actions have {data.actions.shape[1]} entries, the student's {c.action_dim}")
    if data.proprio.shape[1] != c.proprio_dim:
        problems.append(f"proprio has {data.proprio.shape[1]} entries, the student's {c.proprio_dim}")
    cameras = sorted({m["camera"] for m in data.meta})
    if cameras != [c.camera]:
        problems.append(f"they were recorded with camera {cameras}, the student is built for {c.camera!r}")
    if c.frame_size is not None and data.frame_size != c.frame_size:
        problems.append(
            f"their frames are {data.frame_size or 'of several sizes'} (H, W), the student's were {c.frame_size}: "
            "record at the student's camera size"
        )
    if problems:
        raise DatasetError(f"the demos in {[str(f) for f in folders]} do not fit the student: " + "; ".join(problems))


def finetune_normalizers(
    student: DiffusionPolicy, data: EpisodeArrays, stats: str, student_path: str | Path
) -> dict[str, MinMaxNormalizer]:
    """{"action", "proprio"}: the normalisers to fine-tune in, as `stats` (one of STATS) says."""
    demos = {
        "action": MinMaxNormalizer.fit(data.actions, include_zero=delta_dims(student.config.action_dim)),
        "proprio": MinMaxNormalizer.fit(data.proprio),
    }
    if stats == "demos":
        return demos
    teacher = {"action": student.action_norm, "proprio": student.proprio_norm}
    if any(v is None for v in teacher.values()):
        raise CheckpointError(f"{student_path} holds no normalisation statistics to keep: fine-tune with stats='demos'")
    if stats == "teacher":
        return teacher
    return {
        k: MinMaxNormalizer(np.minimum(v.min, demos[k].min), np.maximum(v.max, demos[k].max))
        for k, v in teacher.items()
    }


def _set_frame(student: DiffusionPolicy, data: EpisodeArrays, stats: str, student_path: str | Path) -> float:
    """Set the student's normalisers as `stats` says; returns the fraction of demo frames beyond the action range."""
    norms = finetune_normalizers(student, data, stats, student_path)
    student.set_normalizers(norms["action"], norms["proprio"])
    outside = fraction_outside(norms["action"], data.actions)
    if outside:
        log.warning(
            "%.1f %% of the demos' frames have an action outside the %s normalisation range, which the policy cannot "
            "reproduce (FinetuneConfig.stats='union' widens it, at the cost of what the copied head's outputs mean)",
            100 * outside, stats,
        )  # fmt: skip
    return outside


def _teacher_targets(student: DiffusionPolicy, folders: list[str | Path], cfg: FinetuneConfig, device) -> Tensor:
    """The student's teacher's features of every demo frame (cached), for the anchoring term."""
    record = student.config.teacher
    if not record:
        raise CheckpointError("the student names no teacher (was it made by fame-distill distill?): use --anchor 0")
    path = Path(record["path"])
    weights = path / WEIGHTS_FILE
    if not weights.is_file() or file_sha256(weights) != record["weights_sha256"]:
        raise CheckpointError(
            f"the student's teacher {path} is missing or changed since distillation (its weights' sha256 differs): "
            "point the student at it again, or fine-tune without anchoring (--anchor 0)"
        )
    teacher = load_teacher(path).to(device)
    view = EpisodeArrays.load(folders, image_size=teacher.config.image_size, recover=cfg.recover)
    t = cfg.train
    return cached_features(
        TeacherFeatures(teacher), view, t.cache_dir, device, progress=t.progress, write=t.feature_cache
    )


def run_finetune(
    student_path: str | Path, folders: list[str | Path], out: str | Path, cfg: FinetuneConfig | None = None
) -> tuple[DiffusionPolicy, TrainResult]:
    """Fine-tune the student at `student_path` on the demos in `folders`; writes the result to `out`. Resumable."""
    cfg = cfg or FinetuneConfig()
    if Path(out).resolve() == Path(student_path).resolve():
        raise ConfigError(f"--out {out} is the student's own directory: write the fine-tuned one beside it")
    student = load_policy(student_path)
    if not student.config.train_encoder:
        raise CheckpointError(f"{student_path} is not a student (its encoder is frozen): distil one first")
    data = EpisodeArrays.load(folders, image_size=student.config.image_size, recover=cfg.recover)
    check_demos(student, data, folders)
    _dist.seed_everything(cfg.train.seed)  # a fresh head follows the seed
    if cfg.head == "fresh":
        student.reset_head()
    hold = delta_dims(student.config.action_dim)
    outside = _set_frame(student, data, cfg.normalization, student_path)
    if data.frame_size is not None:
        student.config.frame_size = data.frame_size
    student.requires_grad_(True)
    if cfg.freeze_encoder:
        for m in (student.encoder, student.projection):
            if m is not None:
                m.requires_grad_(False)
    anchor = 0.0 if cfg.freeze_encoder else cfg.anchor_weight
    dim = student.feature_dim
    stats = (torch.zeros(dim), torch.ones(dim))
    module = FinetuneModule(student, dataclasses.replace(cfg, anchor_weight=anchor), stats)
    ignored = FROZEN_IGNORES if cfg.freeze_encoder else ()
    identity = {
        "phase": "finetune",
        "student": file_sha256(Path(student_path) / WEIGHTS_FILE),
        "data_hash": data.content_hash(),
        "finetune": {k: v for k, v in asdict(cfg).items() if k not in ("train", "recover", *ignored)},
    }
    trainer = Trainer(module, cfg.train, out, lambda m, d: save_policy(m.student, d), identity, "finetune", seed=False)
    extras, features = {}, None
    if cfg.freeze_encoder:
        t = cfg.train
        features = cached_features(
            EncoderFeatures(student).eval(), data, t.cache_dir, trainer.device, progress=t.progress,
            write=t.feature_cache,
        )  # fmt: skip
    if anchor:
        targets = _teacher_targets(student, folders, cfg, trainer.device)
        std = targets.std(0)
        module.target_mean.copy_(targets.mean(0))
        module.target_std.copy_(std.clamp_min(max(0.1 * float(std.mean()), 1e-6)))
        extras["target"] = targets
    c = student.config
    dataset = SequenceDataset(
        data, c.obs_horizon, c.pred_horizon, c.action_horizon, student.action_norm, student.proprio_norm, features,
        hold_dims=hold, frame_extras=extras, images=features is None,
    )  # fmt: skip
    groups = student.param_groups(cfg.train.lr, cfg.encoder_lr_scale)
    trainable = [n for n, p in student.named_parameters() if p.requires_grad]

    def record(result: TrainResult) -> None:
        c.provenance.append(
            {
                "phase": "finetune",
                "student": str(student_path),
                "datasets": [str(f) for f in folders],
                "episodes": data.num_episodes,
                "frames": data.num_frames,
                "incomplete_episodes": data.num_incomplete,
                "head": cfg.head,
                "normalization": cfg.normalization,
                "actions_outside_normalization": outside,
                "encoder_lr_scale": None if cfg.freeze_encoder else cfg.encoder_lr_scale,
                "trainable": list(dict.fromkeys(param_group(n) for n in trainable)),
                "anchor_weight": anchor,
                "freeze_encoder": cfg.freeze_encoder,
                "augment": None if cfg.freeze_encoder else asdict(cfg.augment),
                "epochs": cfg.train.epochs,
                "seed": cfg.train.seed,
                "final_loss": result.epoch_losses[-1] if result.epoch_losses else None,
                "kit_version": fame.__version__,
                "finished": dt.datetime.now(dt.UTC).isoformat(),
                "train_config": dataclasses.asdict(cfg.train),
            }
        )

    result = trainer.fit(dataset, param_groups=groups, on_finish=record, log_extra={"phase": "finetune"})
    return student, result
