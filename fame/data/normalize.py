"""Min/max normalisation of actions and proprioception to [-1, 1]; the statistics travel in each checkpoint."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from fame.errors import DatasetError

# A dimension whose range is below this is treated as constant: it is centred, not stretched, so noise in a
# dimension that never moves (a gripper never used) is not blown up to the full [-1, 1] range.
_MIN_RANGE = 1e-4


@dataclass
class MinMaxNormalizer:
    """Maps each dimension linearly from [min, max] to [-1, 1]; arrays or tensors of shape (..., D)."""

    min: np.ndarray
    max: np.ndarray

    @classmethod
    def fit(cls, data: np.ndarray) -> MinMaxNormalizer:
        """Statistics of `data` (N, D)."""
        data = np.asarray(data, dtype=np.float64)
        if data.ndim != 2 or len(data) == 0:
            raise DatasetError(f"cannot fit normalisation statistics to an array of shape {data.shape}; need (N, D)")
        if not np.isfinite(data).all():
            raise DatasetError("the data holds NaN or Inf values: clean the episodes before training")
        return cls(data.min(axis=0).astype(np.float32), data.max(axis=0).astype(np.float32))

    @property
    def dim(self) -> int:
        return int(self.min.shape[0])

    def _scale_offset(self) -> tuple[np.ndarray, np.ndarray]:
        span = self.max.astype(np.float64) - self.min
        constant = span < _MIN_RANGE
        scale = np.where(constant, 1.0, 2.0 / np.where(constant, 1.0, span))
        offset = np.where(constant, -(self.max + self.min) / 2.0, -1.0 - self.min * scale)
        return scale.astype(np.float32), offset.astype(np.float32)

    def normalize(self, x: Any) -> Any:
        scale, offset = self._scale_offset()
        if isinstance(x, torch.Tensor):
            return x * torch.as_tensor(scale, device=x.device, dtype=x.dtype) + torch.as_tensor(
                offset, device=x.device, dtype=x.dtype
            )
        return (np.asarray(x, dtype=np.float32) * scale + offset).astype(np.float32)

    def unnormalize(self, y: Any) -> Any:
        scale, offset = self._scale_offset()
        if isinstance(y, torch.Tensor):
            s = torch.as_tensor(scale, device=y.device, dtype=y.dtype)
            return (y - torch.as_tensor(offset, device=y.device, dtype=y.dtype)) / s
        return ((np.asarray(y, dtype=np.float32) - offset) / scale).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {"min": [float(v) for v in self.min], "max": [float(v) for v in self.max]}

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> MinMaxNormalizer:
        return cls(np.asarray(d["min"], dtype=np.float32), np.asarray(d["max"], dtype=np.float32))
