"""Image augmentation for the student: random shifts and colour jitter, per sample, on a batch already on its device."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fame.errors import ConfigError

AUGMENTS = ("all", "shift", "colour", "none")


@dataclass(frozen=True)
class AugmentConfig:
    """What the student's inputs go through (targets always come from the clean frames)."""

    kind: str = "all"  # all | shift | colour | none
    shift: float = 0.06  # the largest shift, as a fraction of the image side (DrQ's 4 px at 84 px is 0.048)
    brightness: float = 0.2  # each factor drawn from 1 +- this
    contrast: float = 0.2
    saturation: float = 0.2

    def __post_init__(self) -> None:
        if self.kind not in AUGMENTS:
            raise ConfigError(f"--augment takes {', '.join(AUGMENTS)}, not {self.kind!r}")


class Augment(nn.Module):
    """Images (B, 3, H, W) float in [0, 1] -> augmented (B, 3, H, W), each sample with its own draw from torch's
    generator (so a resumed run replays it). The identity in eval mode or with kind "none"."""

    def __init__(self, cfg: AugmentConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg or AugmentConfig()

    def forward(self, x: Tensor) -> Tensor:
        """Shift then colour, as configured."""
        if not self.training or self.cfg.kind == "none":
            return x
        if self.cfg.kind in ("all", "shift"):
            x = self._shift(x)
        if self.cfg.kind in ("all", "colour"):
            x = self._colour(x)
        return x

    def _shift(self, x: Tensor) -> Tensor:
        """A random translation of up to cfg.shift of the side, edges repeated (DrQ-v2's shift, per sample)."""
        b = x.shape[0]
        offset = (torch.rand(b, 1, 2, device=x.device) * 2 - 1) * (2 * self.cfg.shift)  # grid units: side = 2
        theta = torch.eye(2, 3, device=x.device).repeat(b, 1, 1)
        theta[:, :, 2] = offset[:, 0]
        grid = F.affine_grid(theta, list(x.shape), align_corners=False)
        return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)

    def _colour(self, x: Tensor) -> Tensor:
        """Brightness, contrast and saturation scaled by per-sample factors."""
        b, c = x.shape[0], self.cfg

        def factor(spread: float) -> Tensor:
            return 1 + (torch.rand(b, 1, 1, 1, device=x.device) * 2 - 1) * spread

        x = x * factor(c.brightness)
        mean = x.mean(dim=(1, 2, 3), keepdim=True)
        x = (x - mean) * factor(c.contrast) + mean
        grey = (0.299 * x[:, :1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:]).expand_as(x)
        x = grey + (x - grey) * factor(c.saturation)
        return x.clamp(0.0, 1.0)
