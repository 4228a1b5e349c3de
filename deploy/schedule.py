"""Timestamped action chunks: which action is due now, which were dropped, when to start the next inference."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fame.errors import ConfigError

EPS = 1e-9  # s: slot arithmetic tolerance (simulated clocks step in exact multiples of the period)
ACT_ENSEMBLE_K = 0.01  # ACT's temporal-ensembling rate: w_i = exp(-k * i), i = 0 the oldest prediction


@dataclass
class Chunk:
    """One inference's actions (H, A): action i belongs to `start` + i policy periods; `stamp` is the capture time
    of the newest observation it saw (the default start), `ready` when it became available (s, the robot's clock).

    A chunk that continues another starts at its stamp: the slots that passed while it was computed were run by the
    chunk before (latency compensation). The first chunk of an episode (or after a pause) starts when it is taken:
    the arm held still meanwhile, so none of its motion has happened yet, and since actions are deltas, dropping
    its leading slots would lose that motion for good.
    """

    actions: np.ndarray
    stamp: float
    ready: float
    latency: float  # s the inference took (or was charged, on a simulated clock)
    index: int = 0
    gate_weights: np.ndarray | None = None  # (K,) of the newest frame, for MoE policies
    executed: list[int] = field(default_factory=list)  # slots commanded from this chunk
    start: float | None = None  # when slot 0 is due (None: the stamp)
    plan: Any = None  # the splice execution's deploy.reference.Plan built from it

    def __post_init__(self) -> None:
        if self.start is None:
            self.start = self.stamp

    def slot(self, t: float, period: float) -> int:
        """The slot whose time has come at t: floor((t - start) / period)."""
        return math.floor((t - self.start) / period + EPS)


@dataclass
class ScheduleStats:
    """What the schedule did: chunks received, actions executed and dropped, steps without an action."""

    chunks: int = 0
    executed: int = 0
    dropped: int = 0  # slots whose time passed before they could be commanded (the inference's latency, late ticks)
    superseded: int = 0  # slots of an older chunk never commanded because a newer chunk took over
    starved: int = 0  # ticks with no action due (the newest chunk ran out before the next arrived)


class ChunkSchedule:
    """The executor's view of the chunks: the newest chunk rules, each of its slots is commanded at most once, and a
    slot whose time passed while the chunk was computed is dropped (latency compensation) and counted.

    With `ensemble` (ACT's temporal ensembling, Zhao et al. 2023), the action for a slot is the weighted mean of every
    kept chunk's prediction for it, w = exp(-k * i), i = 0 for the oldest.
    """

    def __init__(self, period: float, ensemble: float | None = None, keep: int = 8) -> None:
        if period <= 0:
            raise ConfigError(f"the policy period must be positive, got {period}")
        if ensemble is not None and ensemble < 0:
            raise ConfigError(f"the ensembling rate must be >= 0, got {ensemble}")
        self.period = period
        self.ensemble = ensemble
        self.chunks: list[Chunk] = []
        self.keep = keep
        self.stats = ScheduleStats()

    @property
    def newest(self) -> Chunk | None:
        """The chunk that rules now (None before the first)."""
        return self.chunks[-1] if self.chunks else None

    def add(self, chunk: Chunk, now: float | None = None) -> None:
        """A chunk has arrived (taken at `now`); what the one before had left to command is superseded. The first
        chunk (nothing committed before it) starts at `now`, not at its stamp (see Chunk)."""
        if self.newest is None and now is not None:
            chunk.start = max(chunk.stamp, now)
        if self.newest is not None:
            self.stats.superseded += self._left(self.newest)
        self.chunks = [*self.chunks[-(self.keep - 1) :], chunk] if self.keep > 1 else [chunk]
        self.stats.chunks += 1

    def _left(self, chunk: Chunk) -> int:
        done = chunk.executed[-1] + 1 if chunk.executed else 0
        return max(0, len(chunk.actions) - done)

    def remaining(self, t: float) -> int:
        """Slots of the newest chunk still to command at t, this tick's slot included (0 without a chunk)."""
        c = self.newest
        if c is None:
            return 0
        first = max(c.slot(t, self.period), c.executed[-1] + 1 if c.executed else 0)
        return max(0, len(c.actions) - first)

    def due(self, t: float) -> tuple[np.ndarray, Chunk, int] | None:
        """The action to command at tick t, its chunk and slot; None when the newest chunk has nothing due (counted as
        starved). Each slot is commanded once: slots skipped since the last command are counted as dropped."""
        c = self.newest
        if c is None:
            self.stats.starved += 1
            return None
        slot = c.slot(t, self.period)
        last = c.executed[-1] if c.executed else -1
        if slot <= last:  # an early tick (wall-clock jitter): the next slot, not the same one again
            slot = last + 1
        if slot >= len(c.actions):
            self.stats.starved += 1
            return None
        self.stats.dropped += slot - last - 1
        c.executed.append(slot)
        self.stats.executed += 1
        return self._blend(c, slot), c, slot

    def _blend(self, c: Chunk, slot: int) -> np.ndarray:
        if self.ensemble is None:
            return c.actions[slot]
        t_slot = c.start + slot * self.period
        preds = []
        for other in self.chunks:  # oldest first
            i = round((t_slot - other.start) / self.period)
            if 0 <= i < len(other.actions) and abs(other.start + i * self.period - t_slot) < 0.5 * self.period:
                preds.append(other.actions[i])
        w = np.exp(-self.ensemble * np.arange(len(preds)))
        return (w[:, None] * np.stack(preds)).sum(0) / w.sum()


def lead_slots(latency: float, period: float, margin: int = 0) -> int:
    """How many slots before the newest chunk runs out the next inference must start for its chunk to arrive in
    time: ceil(latency / period), plus a margin (wall clocks jitter; simulated ones do not)."""
    return math.ceil(max(0.0, latency) / period - EPS) + margin
