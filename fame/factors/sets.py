"""The factor registry, `make_factor`, and FactorSet: factors applied and reseeded together."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any, Self

import mujoco
import numpy as np

from fame.errors import ConfigError
from fame.factors.base import Factor
from fame.factors.camera import CameraPose
from fame.factors.friction import Friction
from fame.factors.lighting import Lighting
from fame.factors.object import ObjectColour, ObjectSize
from fame.factors.spaces import FACTOR_ORDER
from fame.factors.texture import TableTexture

FACTORS: dict[str, type[Factor]] = {
    f.name: f for f in (ObjectSize, ObjectColour, Lighting, Friction, CameraPose, TableTexture)
}


def make_factor(name: str, *args: Any, **kw: Any) -> Factor:
    """The factor registered as `name`, built with the given targets and keyword arguments."""
    if name not in FACTORS:
        raise ConfigError(f"unknown factor {name!r}: the factors are {', '.join(FACTOR_ORDER)}")
    return FACTORS[name](*args, **kw)


class FactorSet:
    """Factors applied together in FACTOR_ORDER, each reseeded with `factor_seed(seed, name)` when `seed` is given.

    So the set draws exactly what the factors would draw one by one, and adding a factor leaves the others' draws.
    """

    def __init__(self, factors: Iterable[Factor], *, seed: int | None = None) -> None:
        factors = list(factors)
        names = [f.name for f in factors]
        unknown = [n for n in names if n not in FACTOR_ORDER]
        if unknown:
            raise ConfigError(f"FactorSet: unknown factors {unknown}; the factors are {', '.join(FACTOR_ORDER)}")
        if len(set(names)) != len(names):
            raise ConfigError(f"FactorSet: each factor may appear once, got {names}")
        self.factors = sorted(factors, key=lambda f: FACTOR_ORDER.index(f.name))
        self.seed = seed
        if seed is not None:
            children = np.random.SeedSequence(seed).spawn(len(FACTOR_ORDER))
            for f in self.factors:
                f.reseed(children[FACTOR_ORDER.index(f.name)])

    @property
    def names(self) -> list[str]:
        """The factors' names, in FACTOR_ORDER."""
        return [f.name for f in self.factors]

    def __getitem__(self, name: str) -> Factor:
        for f in self.factors:
            if f.name == name:
                return f
        raise ConfigError(f"FactorSet: no factor {name!r}; it holds {self.names}")

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData | None = None) -> Self:
        """Bind every factor to `model`, recording its current values as nominal."""
        for f in self.factors:
            f.bind(model, data)
        return self

    def sample(self) -> dict[str, dict[str, Any]]:
        """A value of every factor, {name: value} (advances their RNGs)."""
        return {f.name: f.sample() for f in self.factors}

    def apply(
        self, model: mujoco.MjModel, data: mujoco.MjData, values: Mapping[str, Mapping[str, Any]] | None = None
    ) -> dict[str, dict[str, Any]]:
        """Apply every factor (each samples unless `values` gives its value) in canonical order; {name: value}."""
        values = values or {}
        extra = [n for n in values if n not in self.names]
        if extra:
            raise ConfigError(f"FactorSet: values given for {extra}, which the set does not hold ({self.names})")
        return {f.name: f.apply(model, data, values.get(f.name)) for f in self.factors}

    def restore(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Put every factor's nominal values back, in reverse order."""
        for f in reversed(self.factors):
            f.restore(model, data)

    def values(self) -> dict[str, dict[str, Any]]:
        """The last applied value of every factor, {name: value}."""
        return {f.name: f.value() for f in self.factors}
