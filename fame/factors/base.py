"""The Factor base class, and the name look-ups and small helpers the factors share."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar, Self

import mujoco
import numpy as np

from fame.errors import ConfigError
from fame.factors.spaces import Pool, Range, RangeLike, SeedLike, Space, Split


def _named(model: mujoco.MjModel, objtype: mujoco.mjtObj, count: int) -> list[str]:
    return [n for n in (mujoco.mj_id2name(model, objtype, i) for i in range(count)) if n]


def _lookup(model: mujoco.MjModel, objtype: mujoco.mjtObj, name: str, factor: str) -> int:
    i = mujoco.mj_name2id(model, objtype, name)
    if i < 0:
        what = objtype.name.removeprefix("mjOBJ_").lower()
        count = {"body": model.nbody, "geom": model.ngeom, "camera": model.ncam, "light": model.nlight}.get(what, 0)
        known = _named(model, objtype, count)
        raise ConfigError(
            f"{factor}: the model has no {what} named {name!r}; its {len(known)} named {what}s include "
            f"{', '.join(known[:8]) or 'none'}{' ...' if len(known) > 8 else ''}"
        )
    return i


def _as_names(names: str | Sequence[str], factor: str, what: str) -> tuple[str, ...]:
    out = (names,) if isinstance(names, str) else tuple(names)
    if not out:
        raise ConfigError(f"{factor}: give at least one {what} name")
    return out


def _body_geoms(model: mujoco.MjModel, bodies: Sequence[str], factor: str) -> np.ndarray:
    ids = [_lookup(model, mujoco.mjtObj.mjOBJ_BODY, b, factor) for b in bodies]
    geoms = np.flatnonzero(np.isin(model.geom_bodyid, ids))
    if geoms.size == 0:
        raise ConfigError(f"{factor}: bodies {list(bodies)} have no geoms of their own (child bodies do not count)")
    return geoms


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


class Factor:
    """One environmental factor: a seeded sampler over a train or eval space, applied relative to nominal values.

    `bind(model)` resolves targets by name and records the nominal values; `apply` always writes nominal-relative
    values (applying v twice equals once) and calls `mj_forward`; `restore` writes the nominal values back.
    Keys of `train_space`/`eval_space` are disjoint range by range; keys of `shared_space` are drawn alike in both.
    """

    name: ClassVar[str]

    def __init__(
        self,
        *,
        split: Split,
        seed: SeedLike,
        train: Mapping[str, RangeLike | Pool],
        eval: Mapping[str, RangeLike | Pool],
        shared: Mapping[str, RangeLike] | None = None,
    ) -> None:
        if split not in ("train", "eval"):
            raise ConfigError(f"{self.name}: split must be 'train' or 'eval', not {split!r}")
        self.split: Split = split
        self.train_space: dict[str, Space] = {k: v if isinstance(v, Pool) else Range.of(v) for k, v in train.items()}
        self.eval_space: dict[str, Space] = {}
        for key, spec in eval.items():
            tr = self.train_space[key]
            ev = spec if isinstance(spec, Pool) else Range.of(spec)
            if isinstance(ev, Range) and isinstance(tr, Range):
                ev = ev.excluding(tr)
            if not ev.disjoint(tr):  # type: ignore[arg-type]
                raise ConfigError(f"{self.name}: eval {key} {ev} overlaps train {key} {tr}; they must be disjoint")
            self.eval_space[key] = ev
        self.shared_space: dict[str, Range] = {k: Range.of(v) for k, v in (shared or {}).items()}
        self.rng = np.random.default_rng(seed)
        self._model: mujoco.MjModel | None = None
        self._value: dict[str, Any] = {}

    @property
    def space(self) -> dict[str, Space]:
        """The space `sample` draws from: the split's ranges plus the shared ones."""
        return {**(self.train_space if self.split == "train" else self.eval_space), **self.shared_space}

    def reseed(self, seed: SeedLike) -> None:
        """Restart the factor's RNG from `seed`."""
        self.rng = np.random.default_rng(seed)

    def describe(self) -> dict[str, Any]:
        """The factor's split and spaces as strings, for metadata."""
        return {
            "name": self.name,
            "split": self.split,
            "train": {k: str(v) for k, v in {**self.train_space, **self.shared_space}.items()},
            "eval": {k: str(v) for k, v in {**self.eval_space, **self.shared_space}.items()},
        }

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData | None = None) -> Self:
        """Resolve targets on `model` and record its current values as nominal (call again for a new model)."""
        self._bind(model, data)
        self._model = model
        self._value = {}
        return self

    def sample(self) -> dict[str, Any]:
        """A value drawn from this split's space (advances the RNG)."""
        return {k: s.sample(self.rng) for k, s in self.space.items()}

    def apply(self, model: mujoco.MjModel, data: mujoco.MjData, value: Mapping[str, Any] | None = None) -> dict:
        """Write `value` (sampled when None; extra keys such as a previous `value()`'s are ignored) into the model."""
        self._ensure_bound(model, data)
        if value is None:
            v = self.sample()
        else:
            missing = [k for k in self.space if k not in value]
            if missing:
                raise ConfigError(f"{self.name}: value {dict(value)} lacks {missing}; expected keys {list(self.space)}")
            v = {k: value[k] if isinstance(self.space[k], Pool) else float(value[k]) for k in self.space}
        extra = self._apply(model, data, v)
        mujoco.mj_forward(model, data)
        self._value = {**v, **extra}
        return dict(self._value)

    def restore(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Put the nominal values back."""
        self._ensure_bound(model, data)
        self._restore(model)
        mujoco.mj_forward(model, data)
        self._value = {}

    def value(self) -> dict[str, Any]:
        """The last applied value (JSON-able); {} before any apply and after restore."""
        return dict(self._value)

    def _ensure_bound(self, model: mujoco.MjModel, data: mujoco.MjData | None) -> None:
        if self._model is None:
            self.bind(model, data)
        elif self._model is not model:
            raise ConfigError(f"{self.name}: bound to another MjModel; call bind(model) on this one first")

    def _bind(self, model: mujoco.MjModel, data: mujoco.MjData | None) -> None:
        raise NotImplementedError

    def _apply(self, model: mujoco.MjModel, data: mujoco.MjData, v: dict[str, Any]) -> dict[str, Any]:
        raise NotImplementedError

    def _restore(self, model: mujoco.MjModel) -> None:
        raise NotImplementedError
