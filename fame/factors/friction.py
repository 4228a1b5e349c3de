"""Friction: a scale of the friction coefficients of the named bodies' collision geoms."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mujoco

from fame.errors import ConfigError
from fame.factors.base import Factor, _as_names, _body_geoms
from fame.factors.spaces import RangeLike, SeedLike, Split


class Friction(Factor):
    """Scale of the friction of the named bodies' collision geoms: typically the object's and the table's.

    Collision geoms have contype or conaffinity set. The sliding coefficient is scaled, and with
    `torsional_rolling` the other two as well.
    """

    name = "friction"

    def __init__(
        self,
        bodies: str | Sequence[str],
        *,
        split: Split = "train",
        seed: SeedLike = None,
        train_scale: RangeLike = (0.5, 1.5),
        eval_scale: RangeLike = ((0.2, 0.5), (1.5, 2.5)),
        torsional_rolling: bool = False,
    ) -> None:
        super().__init__(split=split, seed=seed, train={"scale": train_scale}, eval={"scale": eval_scale})
        self.bodies = _as_names(bodies, self.name, "body")
        self.columns = slice(0, 3) if torsional_rolling else slice(0, 1)

    def _bind(self, model: mujoco.MjModel, data: mujoco.MjData | None) -> None:
        geoms = _body_geoms(model, self.bodies, self.name)
        self._geoms = geoms[(model.geom_contype[geoms] != 0) | (model.geom_conaffinity[geoms] != 0)]
        if self._geoms.size == 0:
            raise ConfigError(f"{self.name}: bodies {list(self.bodies)} have no collision geoms (contype/conaffinity)")
        self._nominal = model.geom_friction[self._geoms].copy()

    def _apply(self, model: mujoco.MjModel, data: mujoco.MjData, v: dict[str, Any]) -> dict[str, Any]:
        friction = self._nominal.copy()
        friction[:, self.columns] *= v["scale"]
        model.geom_friction[self._geoms] = friction
        return {}

    def _restore(self, model: mujoco.MjModel) -> None:
        model.geom_friction[self._geoms] = self._nominal
