"""Lighting: brightness of the scene lights and the headlight, and a tilt of each light's direction."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from fame.errors import ConfigError
from fame.factors.base import Factor, _as_names, _lookup, _unit
from fame.factors.spaces import Interval, RangeLike, SeedLike, Split
from fame.geometry import axis_angle_matrix


class Lighting(Factor):
    """Brightness of the scene lights and the headlight, and a tilt of each light's direction.

    Brightness scales the diffuse, ambient and specular colours; the tilt turns each light's direction by
    `dir_angle_deg` about an axis at `dir_phase_deg` around it (in the light's own frame).
    """

    name = "lighting"

    def __init__(
        self,
        lights: str | Sequence[str] | None = None,
        *,
        split: Split = "train",
        seed: SeedLike = None,
        headlight: bool = True,
        train_brightness: RangeLike = (0.6, 1.4),
        eval_brightness: RangeLike = ((0.25, 0.6), (1.4, 1.8)),
        train_angle_deg: RangeLike = (0.0, 20.0),
        eval_angle_deg: RangeLike = (20.0, 40.0),
    ) -> None:
        super().__init__(
            split=split,
            seed=seed,
            train={"brightness": train_brightness, "dir_angle_deg": train_angle_deg},
            eval={"brightness": eval_brightness, "dir_angle_deg": eval_angle_deg},
            shared={"dir_phase_deg": Interval(0.0, 360.0, hi_open=True)},
        )
        self.lights = None if lights is None else _as_names(lights, self.name, "light")
        self.headlight = headlight

    def _bind(self, model: mujoco.MjModel, data: mujoco.MjData | None) -> None:
        if self.lights is None:
            self._ids = np.arange(model.nlight)
        else:
            self._ids = np.array([_lookup(model, mujoco.mjtObj.mjOBJ_LIGHT, n, self.name) for n in self.lights], int)
        if self._ids.size == 0 and not self.headlight:
            raise ConfigError(f"{self.name}: the model has no lights and the headlight is excluded: nothing to vary")
        keys = ("light_diffuse", "light_ambient", "light_specular", "light_dir")
        self._nominal = {k: getattr(model, k)[self._ids].copy() for k in keys}
        hl = model.vis.headlight
        self._head = {k: np.array(getattr(hl, k), np.float32) for k in ("diffuse", "ambient", "specular")}

    def _write(self, model: mujoco.MjModel, brightness: float, angle: float, phase: float) -> None:
        for k in ("light_diffuse", "light_ambient", "light_specular"):
            getattr(model, k)[self._ids] = self._nominal[k] * brightness
        for j, d0 in zip(self._ids, self._nominal["light_dir"]):
            d = _unit(d0)
            u = _unit(np.cross(d, np.eye(3)[int(np.argmin(np.abs(d)))]))  # any axis perpendicular to d
            axis = math.cos(phase) * u + math.sin(phase) * np.cross(d, u)
            model.light_dir[j] = axis_angle_matrix(axis, angle) @ d * np.linalg.norm(d0)
        if self.headlight:
            for k, nominal in self._head.items():
                getattr(model.vis.headlight, k)[:] = nominal * brightness

    def _apply(self, model: mujoco.MjModel, data: mujoco.MjData, v: dict[str, Any]) -> dict[str, Any]:
        self._write(model, v["brightness"], math.radians(v["dir_angle_deg"]), math.radians(v["dir_phase_deg"]))
        return {}

    def _restore(self, model: mujoco.MjModel) -> None:
        self._write(model, 1.0, 0.0, 0.0)
        model.light_dir[self._ids] = self._nominal["light_dir"]  # exact, not through a zero rotation
