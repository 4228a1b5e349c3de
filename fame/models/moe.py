"""Factor adapters, the gate over them, and their dense softmax mixture (FAME's expert layer)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from fame.errors import ConfigError


class Adapter(nn.Module):
    """Residual bottleneck MLP on a feature vector: f' (B, D) -> f' + up(act(down(norm(f')))) (B, D).

    The up projection starts at zero, so a fresh adapter is exactly the identity and phase 2 starts from the
    phase-1 policy's behaviour instead of from noise.
    """

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.down = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.up = nn.Linear(hidden, dim)
        nn.init.zeros_(self.up.weight)
        nn.init.zeros_(self.up.bias)

    def forward(self, feature: Tensor) -> Tensor:
        """f' (B, D) -> adapted feature (B, D)."""
        return feature + self.up(self.act(self.down(self.norm(feature))))


class Gate(nn.Module):
    """Router MLP: encoder feature f' (B, D) -> one logit per expert (B, K)."""

    def __init__(self, dim: int, num_experts: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, num_experts))

    def forward(self, feature: Tensor) -> Tensor:
        """f' (B, D) -> logits (B, K)."""
        return self.net(feature)


class FactorMoE(nn.Module):
    """Dense mixture of factor adapters: f = sum_k softmax(gate(f'))_k * adapter_k(f').

    Experts are added one per factor (phase 2); the gate is built over all of them for phase 3 (`reset_gate`).
    `last_weights` holds the most recent gate weights (B, K) so a control loop can log them.
    """

    def __init__(
        self, dim: int, adapter_hidden: int, gate_hidden: int, factors: list[str] | None = None, gate: bool = True
    ) -> None:
        super().__init__()
        self.dim = dim
        self.adapter_hidden = adapter_hidden
        self.gate_hidden = gate_hidden
        self.factors: list[str] = []
        self.adapters = nn.ModuleList()
        self.gate: Gate | None = None
        self.last_weights: Tensor | None = None
        for name in factors or []:
            self.add_adapter(name)
        if self.factors and gate:
            self.reset_gate()

    def add_adapter(self, factor: str) -> int:
        """Append a fresh (identity) adapter for `factor`; returns its index. Invalidates the gate."""
        if factor in self.factors:
            raise ConfigError(f"an adapter for factor {factor!r} exists already (factors: {self.factors})")
        self.factors.append(factor)
        self.adapters.append(Adapter(self.dim, self.adapter_hidden))
        self.gate = None
        return len(self.factors) - 1

    def reset_gate(self) -> None:
        """Build a fresh gate over the current experts."""
        self.gate = Gate(self.dim, len(self.factors), self.gate_hidden)

    def weights(self, feature: Tensor) -> Tensor:
        """Gate weights (B, K), non-negative and summing to one."""
        if self.gate is None:
            raise ConfigError("the policy has no gate yet: phase 3 (moe) builds it over the adapters of phase 2")
        return torch.softmax(self.gate(feature), dim=-1)

    def forward(self, feature: Tensor) -> Tensor:
        """f' (B, D) -> mixed feature (B, D)."""
        w = self.weights(feature)
        self.last_weights = w.detach()
        experts = torch.stack([adapter(feature) for adapter in self.adapters], dim=1)  # (B, K, D)
        return (w.unsqueeze(-1) * experts).sum(dim=1)
