"""TableTexture, and the texture pools it swaps among: procedural images compiled into an MjSpec."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import mujoco
import numpy as np

from fame.errors import ConfigError
from fame.factors.base import Factor, _body_geoms, _named
from fame.factors.spaces import Pool, SeedLike, Split

_RGB_ROLE = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)


class TableTexture(Factor):
    """Swaps the RGB texture of the table's material(s) among textures compiled into the model.

    `table` names a geom, or a body whose geoms' materials are all swapped. A material shared with other geoms
    changes on them too. `pool_train` and `pool_eval` are texture names (disjoint); build them in with
    `add_texture_pool`. A renderer made before the swap keeps its own copy of `mat_texid`: call
    `sync_render_context` on it (or render with a new one).
    """

    name = "table_texture"

    def __init__(
        self,
        table: str,
        *,
        pool_train: Sequence[str],
        pool_eval: Sequence[str],
        split: Split = "train",
        seed: SeedLike = None,
    ) -> None:
        super().__init__(
            split=split,
            seed=seed,
            train={"texture": Pool(tuple(pool_train))},
            eval={"texture": Pool(tuple(pool_eval))},
        )
        self.table = table

    def _bind(self, model: mujoco.MjModel, data: mujoco.MjData | None) -> None:
        geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, self.table)
        if geom >= 0:
            geoms = np.array([geom])
        elif mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, self.table) >= 0:
            geoms = _body_geoms(model, [self.table], self.name)
        else:
            names = _named(model, mujoco.mjtObj.mjOBJ_GEOM, model.ngeom)
            bodies = _named(model, mujoco.mjtObj.mjOBJ_BODY, model.nbody)
            raise ConfigError(
                f"{self.name}: the model has no geom or body named {self.table!r}; "
                f"geoms include {names[:6]}, bodies include {bodies[:6]}"
            )
        self._mats = np.unique(model.geom_matid[geoms][model.geom_matid[geoms] >= 0])
        if self._mats.size == 0:
            raise ConfigError(f"{self.name}: {self.table!r} has no material; give it one with a 2-D texture")
        textures = _named(model, mujoco.mjtObj.mjOBJ_TEXTURE, model.ntex)
        for pool in (self.train_space["texture"], self.eval_space["texture"]):
            missing = [t for t in pool.items if t not in textures]  # type: ignore[union-attr]
            if missing:
                raise ConfigError(
                    f"{self.name}: textures {missing} are not compiled into the model (it has {textures[:8]}); "
                    "add them to the MjSpec with add_texture_pool"
                )
        self._ids = {t: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, t) for t in textures}
        self._nominal = model.mat_texid[self._mats].copy()

    def _apply(self, model: mujoco.MjModel, data: mujoco.MjData, v: dict[str, Any]) -> dict[str, Any]:
        if v["texture"] not in self._ids:
            raise ConfigError(f"{self.name}: no texture {v['texture']!r} in the model; it has {list(self._ids)[:8]}")
        tex = self._ids[v["texture"]]
        if model.mat_texid.ndim == 2:  # MuJoCo >= 3.2: one column per texture role
            model.mat_texid[self._mats, _RGB_ROLE] = tex
        else:
            model.mat_texid[self._mats] = tex
        return {}

    def _restore(self, model: mujoco.MjModel) -> None:
        model.mat_texid[self._mats] = self._nominal


def sync_render_context(context: Any, model: mujoco.MjModel) -> None:
    """Copy the model's material texture table into a render context made earlier, which keeps the one it was made with.

    `context` is an MjrContext, a `mujoco.Renderer`, or anything with a `con` context.
    """
    ctx = getattr(context, "_mjr_context", None) or getattr(context, "con", None) or context
    for key in ("mat_texid", "mat_texuniform", "mat_texrepeat"):
        buffer = getattr(ctx, key, None)
        if buffer is not None:  # contexts before MuJoCo 3.2 read the model directly
            values = getattr(model, key).ravel()
            buffer[: values.size] = values


def procedural_textures(n: int, size: int = 64, seed: int = 0) -> list[np.ndarray]:
    """`n` distinct RGB uint8 images (size, size, 3): checkers, stripes, smooth noise, gradients and dots, in turn.

    Each has its own random colours, scale and orientation.
    """
    if n < 1 or size < 4:
        raise ConfigError(f"procedural_textures needs n >= 1 and size >= 4, got n={n}, size={size}")
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / size
    images = []
    for i in range(n):
        c1, c2 = rng.uniform(0, 255, size=(2, 3))
        kind = i % 5
        if kind == 0:  # checker
            cells = int(rng.integers(2, 9))
            t = ((np.floor(x * cells) + np.floor(y * cells)) % 2).astype(float)
        elif kind == 1:  # stripes at a random angle
            a, period = rng.uniform(0, math.pi), rng.uniform(0.08, 0.3)
            t = (np.floor((x * math.cos(a) + y * math.sin(a)) / period) % 2).astype(float)
        elif kind == 2:  # bilinear value noise
            g = int(rng.integers(3, 9))
            grid = rng.random((g + 1, g + 1))
            gx, gy = x * g, y * g
            ix, iy = np.floor(gx).astype(int), np.floor(gy).astype(int)
            fx, fy = gx - ix, gy - iy
            top = grid[iy, ix] * (1 - fx) + grid[iy, ix + 1] * fx
            bottom = grid[iy + 1, ix] * (1 - fx) + grid[iy + 1, ix + 1] * fx
            t = top * (1 - fy) + bottom * fy
        elif kind == 3:  # linear gradient
            a = rng.uniform(0, 2 * math.pi)
            t = x * math.cos(a) + y * math.sin(a)
            t = (t - t.min()) / (t.max() - t.min())
        else:  # dots on a grid
            cells, radius = int(rng.integers(3, 8)), rng.uniform(0.2, 0.45)
            dx, dy = (x * cells) % 1 - 0.5, (y * cells) % 1 - 0.5
            t = (np.hypot(dx, dy) < radius).astype(float)
        images.append(np.clip(c1 * (1 - t[..., None]) + c2 * t[..., None], 0, 255).astype(np.uint8))
    return images


def add_texture_pool(
    spec: mujoco.MjSpec, material_name: str, images: Sequence[np.ndarray], prefix: str = "fame_tex"
) -> list[str]:
    """Add `images` (each (H, W, 3) uint8) to `spec` as 2-D textures named `{prefix}_{i}`; their names, in order.

    `TableTexture` swaps them onto material `material_name`; if that material has no RGB texture yet it gets the
    first one.
    """
    material = spec.material(material_name)
    if material is None:
        known = [m.name for m in spec.materials if m.name]
        raise ConfigError(f"add_texture_pool: the spec has no material named {material_name!r}; it has {known[:8]}")
    names = []
    for i, image in enumerate(images):
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ConfigError(f"add_texture_pool: image {i} is {image.dtype} {image.shape}; give (H, W, 3) uint8")
        name = f"{prefix}_{i}"
        if spec.texture(name) is not None:
            raise ConfigError(f"add_texture_pool: the spec already has a texture named {name!r}; pick another prefix")
        texture = spec.add_texture(
            name=name, type=mujoco.mjtTexture.mjTEXTURE_2D, width=image.shape[1], height=image.shape[0], nchannel=3
        )
        texture.data = np.ascontiguousarray(image).tobytes()
        names.append(name)
    roles = list(material.textures)
    if names and not roles[_RGB_ROLE]:
        roles[_RGB_ROLE] = names[0]
        material.textures = roles
    return names
