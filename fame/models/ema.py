"""Exponential moving average of the trainable weights, with diffusion policy's warm-up schedule."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn


class EMA:
    """Shadow copies of the parameters that train, with diffusion policy's schedule: after the n-th update the decay
    is 1 - (1 + (n - 1) / inv_gamma) ** -power (0 for the first update, so the shadow starts as a copy), capped.

    Only trainable parameters are tracked: the frozen encoder would cost memory and never changes.
    """

    def __init__(
        self, model: nn.Module, power: float = 0.75, inv_gamma: float = 1.0, max_decay: float = 0.9999
    ) -> None:
        self.power, self.inv_gamma, self.max_decay = power, inv_gamma, max_decay
        self.step_count = 0
        self.shadow = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}

    def decay(self) -> float:
        """The decay of the next update (warm-up schedule, capped)."""
        step = self.step_count - 1
        if step <= 0:
            return 0.0
        return min(self.max_decay, max(0.0, 1.0 - (1.0 + step / self.inv_gamma) ** -self.power))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Move the shadow weights towards the model's."""
        self.step_count += 1
        d = self.decay()
        for n, p in model.named_parameters():
            if n in self.shadow:
                self.shadow[n].mul_(d).add_(p.detach(), alpha=1.0 - d)

    @contextlib.contextmanager
    @torch.no_grad()
    def applied(self, model: nn.Module) -> Iterator[None]:
        """Temporarily put the averaged weights into `model` (for evaluation and saving)."""
        params = dict(model.named_parameters())
        backup = {n: params[n].detach().clone() for n in self.shadow}
        for n, v in self.shadow.items():
            params[n].copy_(v)
        try:
            yield
        finally:
            for n, v in backup.items():
                params[n].copy_(v)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The shadow weights, keyed ema.<name>."""
        return {f"ema.{n}": v for n, v in self.shadow.items()}

    def load_state_dict(self, state: dict[str, torch.Tensor], step_count: int) -> None:
        """Restore shadow weights and the update count from state_dict()'s output."""
        for n in self.shadow:
            self.shadow[n].copy_(state[f"ema.{n}"])
        self.step_count = step_count
