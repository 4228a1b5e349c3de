"""Where factor values come from: intervals, ranges and pools to draw from, and each factor's seed."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from fame.errors import ConfigError

# The canonical order of the factors: a FactorSet applies them in it, and a factor's seed is its index's child.
FACTOR_ORDER = ("object_size", "object_colour", "lighting", "friction", "camera_pose", "table_texture")

Split = Literal["train", "eval"]
SeedLike = int | np.random.SeedSequence | None
RangeLike = Any  # Range | Interval | (lo, hi) | a sequence of (lo, hi) / Interval


@dataclass(frozen=True)
class Interval:
    """A real interval; each end closed unless marked open."""

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)) or self.lo > self.hi:
            raise ConfigError(f"interval [{self.lo}, {self.hi}] is empty or not finite: give lo <= hi")
        if self.lo == self.hi and (self.lo_open or self.hi_open):
            raise ConfigError(f"interval at {self.lo} is open and has zero length, so it is empty")

    def contains(self, x: float) -> bool:
        """Whether `x` lies in the interval, open ends excluded."""
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return above and below

    def overlaps(self, other: Interval) -> bool:
        """Whether the two intervals share at least one point."""
        lo, hi = max(self.lo, other.lo), min(self.hi, other.hi)
        return lo < hi or (lo == hi and self.contains(lo) and other.contains(lo))

    def __str__(self) -> str:
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"


@dataclass(frozen=True)
class Range:
    """A union of intervals to draw floats from, uniformly by length."""

    intervals: tuple[Interval, ...]

    @classmethod
    def of(cls, spec: RangeLike) -> Range:
        """A Range from a Range, an Interval, a (lo, hi) pair (closed) or a sequence of those."""
        if isinstance(spec, Range):
            return spec
        if isinstance(spec, Interval):
            return cls((spec,))
        try:
            if len(spec) == 2 and all(isinstance(v, int | float) for v in spec):
                return cls((Interval(float(spec[0]), float(spec[1])),))
            return cls(tuple(i for part in spec for i in cls.of(part).intervals))
        except TypeError as e:
            raise ConfigError(f"cannot read {spec!r} as a range: give (lo, hi) or a list of (lo, hi) pairs") from e

    def __post_init__(self) -> None:
        if not self.intervals:
            raise ConfigError("a range needs at least one interval")

    def contains(self, x: float) -> bool:
        """Whether `x` lies in one of the intervals."""
        return any(i.contains(x) for i in self.intervals)

    def disjoint(self, other: Range) -> bool:
        """Whether no point lies in both ranges."""
        return not any(a.overlaps(b) for a in self.intervals for b in other.intervals)

    def excluding(self, other: Range) -> Range:
        """This range with every end that lies in `other` made open (so [0.7, 0.85] beside [0.85, 1.15] is disjoint)."""
        return Range(
            tuple(
                Interval(i.lo, i.hi, i.lo_open or other.contains(i.lo), i.hi_open or other.contains(i.hi))
                for i in self.intervals
            )
        )

    def shifted(self, d: float) -> Range:
        """This range moved by `d`."""
        return Range(tuple(Interval(i.lo + d, i.hi + d, i.lo_open, i.hi_open) for i in self.intervals))

    def sample(self, rng: np.random.Generator) -> float:
        """A float drawn uniformly by length (an interval by its length, then a point in it)."""
        lengths = np.array([i.hi - i.lo for i in self.intervals])
        p = lengths / lengths.sum() if lengths.sum() > 0 else None
        interval = self.intervals[int(rng.choice(len(self.intervals), p=p))]
        while True:  # open ends (and the rare rounding onto them) are rejected
            x = float(rng.uniform(interval.lo, interval.hi))
            if interval.contains(x):
                return x

    def __str__(self) -> str:
        return " ∪ ".join(str(i) for i in self.intervals)


@dataclass(frozen=True)
class Pool:
    """A finite set of names to draw from uniformly."""

    items: tuple[str, ...]

    def __post_init__(self) -> None:
        if not self.items:
            raise ConfigError("a pool needs at least one item")
        if len(set(self.items)) != len(self.items):
            raise ConfigError(f"pool {list(self.items)} lists an item twice")

    def contains(self, x: str) -> bool:
        """Whether `x` is one of the items."""
        return x in self.items

    def disjoint(self, other: Pool) -> bool:
        """Whether the two pools share no item."""
        return not set(self.items) & set(other.items)

    def sample(self, rng: np.random.Generator) -> str:
        """An item drawn uniformly."""
        return self.items[int(rng.integers(len(self.items)))]

    def __str__(self) -> str:
        return "{" + ", ".join(self.items) + "}"


Space = Range | Pool


def factor_seed(master: int | None, name: str) -> np.random.SeedSequence:
    """The seed of factor `name` under a master seed: the child spawned at the name's index in FACTOR_ORDER.

    So adding or removing other factors never changes its draws.
    """
    if name not in FACTOR_ORDER:
        raise ConfigError(f"unknown factor {name!r}: the factors are {', '.join(FACTOR_ORDER)}")
    return np.random.SeedSequence(master).spawn(len(FACTOR_ORDER))[FACTOR_ORDER.index(name)]
