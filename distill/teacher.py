"""The teacher side of distillation: a trained policy checkpoint, frozen, and the per-frame feature f it teaches."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from torch import Tensor, nn

from fame.checkpoint import WEIGHTS_FILE, load_policy
from fame.errors import CheckpointError
from fame.models.policy import DiffusionPolicy
from fame.runtime import file_sha256


def load_teacher(path: str | Path, require_moe: bool = False) -> DiffusionPolicy:
    """The teacher policy, frozen and in eval mode; CheckpointError when it is not a checkpoint, or has no phase-3
    gate although `require_moe` asks for one."""
    path = Path(path)
    try:
        teacher = load_policy(path)
    except CheckpointError as e:
        raise CheckpointError(f"the teacher {path} is not a policy checkpoint: {e}") from None
    if require_moe and (teacher.config.mode != "moe" or teacher.moe.gate is None):
        raise CheckpointError(
            f"the teacher {path} has no phase-3 gate (its mode is {teacher.config.mode!r}): train phase 3 "
            "(`fame-train moe`) and distil that checkpoint, or leave out --require-moe"
        )
    return teacher.requires_grad_(False).eval()


def teacher_record(path: str | Path, teacher: DiffusionPolicy) -> dict[str, Any]:
    """What a student's config.json says about its teacher: where, which weights, and how the teacher was made."""
    path = Path(path).resolve()
    c = teacher.config
    return {
        "path": str(path),
        "weights_sha256": file_sha256(path / WEIGHTS_FILE),
        "mode": c.mode,
        "factors": list(c.factors),
        "encoder": c.encoder,
        "encoder_weights": c.encoder_weights_source,
        "image_size": list(c.image_size),
        "camera": c.camera,
        "provenance": c.provenance,
    }


class TeacherFeatures(nn.Module):
    """The teacher's feature f as its head consumes it, per frame: standardised encoder feature through the teacher's
    mode (the gate's mixture for an MoE teacher). Images (B, 3, H, W) float in [0, 1] -> f (B, D).

    Has the `name`, `spec` and `out_dim` the kit's feature cache keys on; the key also holds every teacher weight,
    so a different teacher never reuses another's targets.
    """

    def __init__(self, teacher: DiffusionPolicy) -> None:
        super().__init__()
        self.teacher = teacher
        self.name = f"teacher-f-{teacher.config.mode.replace(':', '-')}"
        self.spec = json.dumps({k: v for k, v in teacher.config.to_dict().items() if k != "provenance"}, sort_keys=True)
        self.out_dim = teacher.feature_dim

    def forward(self, images: Tensor) -> Tensor:
        """(B, 3, H, W) in [0, 1] -> (B, D)."""
        return self.teacher.frame_features(images)
