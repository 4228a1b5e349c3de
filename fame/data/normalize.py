"""Min/max normalisation of actions and proprioception to [-1, 1]; the statistics travel in each checkpoint."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from fame.errors import DatasetError

# A dimension whose range is below this is constant in the data: it normalises to 0 and unnormalises to its
# value whatever the model outputs, so a policy never commands motion along an axis its demonstrations never used
# (stretching it instead would turn the model's small errors into metres).
_MIN_RANGE = 1e-4


@dataclass
class MinMaxNormalizer:
    """Maps each dimension linearly from [min, max] to [-1, 1]; arrays or tensors of shape (..., D)."""

    min: np.ndarray
    max: np.ndarray

    @classmethod
    def fit(cls, data: np.ndarray, include_zero: Sequence[int] = ()) -> MinMaxNormalizer:
        """Statistics of `data` (N, D); the ranges of the dimensions in `include_zero` are widened to contain 0."""
        data = np.asarray(data, dtype=np.float64)
        if data.ndim != 2 or len(data) == 0:
            raise DatasetError(f"cannot fit normalisation statistics to an array of shape {data.shape}; need (N, D)")
        if not np.isfinite(data).all():
            raise DatasetError("the data holds NaN or Inf values: clean the episodes before training")
        lo, hi = data.min(axis=0), data.max(axis=0)
        idx = list(include_zero)
        lo[idx], hi[idx] = np.minimum(lo[idx], 0.0), np.maximum(hi[idx], 0.0)
        return cls(lo.astype(np.float32), hi.astype(np.float32))

    @property
    def dim(self) -> int:
        """The number of dimensions D."""
        return int(self.min.shape[0])

    def _scale_offset(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-dimension scale and offset of x -> x * scale + offset, and the mask of constant dimensions."""
        span = self.max.astype(np.float64) - self.min
        constant = span < _MIN_RANGE
        scale = np.where(constant, 0.0, 2.0 / np.where(constant, 1.0, span))
        offset = np.where(constant, 0.0, -1.0 - self.min * scale)
        return scale.astype(np.float32), offset.astype(np.float32), constant

    def normalize(self, x: Any) -> Any:
        """Real units (..., D) -> [-1, 1] (array or tensor alike)."""
        scale, offset, _ = self._scale_offset()
        if isinstance(x, torch.Tensor):
            return x * _like(scale, x) + _like(offset, x)
        return (np.asarray(x, dtype=np.float32) * scale + offset).astype(np.float32)

    def unnormalize(self, y: Any) -> Any:
        """[-1, 1] (..., D) -> real units (array or tensor alike)."""
        scale, offset, constant = self._scale_offset()
        centre = ((self.max.astype(np.float64) + self.min) / 2).astype(np.float32)
        inv = np.where(constant, 0.0, 1.0 / np.where(constant, 1.0, scale)).astype(np.float32)
        base = np.where(constant, centre, -offset * inv).astype(np.float32)
        if isinstance(y, torch.Tensor):
            return y * _like(inv, y) + _like(base, y)
        return (np.asarray(y, dtype=np.float32) * inv + base).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        """The statistics as JSON-able lists."""
        return {"min": [float(v) for v in self.min], "max": [float(v) for v in self.max]}

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> MinMaxNormalizer:
        """The normaliser of statistics written by to_dict."""
        return cls(np.asarray(d["min"], dtype=np.float32), np.asarray(d["max"], dtype=np.float32))


def _like(a: np.ndarray, t: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(a, device=t.device, dtype=t.dtype)
