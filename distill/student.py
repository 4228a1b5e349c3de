"""The student: a ResNet-18 with a linear projection to the teacher's feature size, under the teacher's DP head."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from fame.errors import ConfigError
from fame.models.policy import DiffusionPolicy

STUDENT_ENCODERS = ("resnet18",)


@dataclass(frozen=True)
class StudentConfig:
    """The student's own encoder and input: a torchvision ResNet-18, GroupNorm by default (robot fine-tuning uses
    small batches, where BatchNorm's statistics are poor), at its own image size and for the robot's camera."""

    encoder: str = "resnet18"
    weights: str = "auto"  # as the kit's encoders take them: auto | hub | none | PATH (ImageNet weights)
    group_norm: bool = True
    image_size: tuple[int, int] = (96, 96)  # (H, W); see benchmarks/distill.py for what 96 vs 128 costs
    camera: str = "realsense"  # the camera it is built for (the robot's; Meta-World's is "corner")

    def __post_init__(self) -> None:
        if self.encoder not in STUDENT_ENCODERS:
            raise ConfigError(f"the student encoder is one of {STUDENT_ENCODERS}, not {self.encoder!r}")
        if len(self.image_size) != 2 or min(self.image_size) < 16:
            raise ConfigError(f"the student's image size must be (H, W) of at least 16 px, got {self.image_size}")


def build_student(teacher: DiffusionPolicy, cfg: StudentConfig, record: dict[str, Any]) -> DiffusionPolicy:
    """A student of `teacher`: its encoder and projection are new and train; its head, horizons and normalisation
    are the teacher's, frozen, so the student's f replaces the teacher's and the head applies unchanged.

    The student is a normal policy in mode dp with an identity standardisation: what its encoder outputs is f.
    """
    tc = teacher.config
    config = dataclasses.replace(
        tc,
        encoder=cfg.encoder,
        encoder_weights=cfg.weights,
        encoder_weights_source="",
        group_norm=cfg.group_norm,
        train_encoder=True,
        feature_dim=teacher.feature_dim,
        image_size=tuple(cfg.image_size),
        frame_size=None,
        camera=cfg.camera,
        factors=[],
        mode="dp",
        provenance=[dict(p) for p in tc.provenance],
        teacher=record,
    )
    student = DiffusionPolicy(config)
    student.head.load_state_dict(teacher.head.state_dict())
    student.set_normalizers(teacher.action_norm, teacher.proprio_norm)
    return student


def distillation_parameters(student: DiffusionPolicy) -> list[torch.nn.Parameter]:
    """Freeze everything but the student's encoder and projection; returns those (what distillation trains)."""
    student.requires_grad_(False)
    student.encoder.requires_grad_(True)
    student.projection.requires_grad_(True)
    return [p for p in student.parameters() if p.requires_grad]
