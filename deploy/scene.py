"""The mock pick-and-place scene: scene.xml with table-texture pools built in, and the real-world factors."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import mujoco

from deploy.model import SCENE_XML
from fame.errors import ConfigError
from fame.factors import CameraPose, Factor, FactorSet, Lighting, TableTexture, add_texture_pool, procedural_textures

CAMERA = "realsense"
CAMERA_TARGET = (0.38, 0.05, 0.08)  # the scene's camera_target site: the camera looks at it
TABLE_GEOM = "table_top"
TABLE_MATERIAL = "table"
TEXTURES_PER_POOL = 8
# The factors the paper varies in its real-world experiment (lighting is extra: the mock can vary it safely).
SCENE_FACTORS = ("camera_pose", "table_texture", "lighting")


def texture_names(split: str) -> list[str]:
    """The names of the table-texture pool of `split` (train or eval)."""
    return [f"table_{split}_{i}" for i in range(TEXTURES_PER_POOL)]


def load_scene(path: str | Path = SCENE_XML, edit: Callable[[mujoco.MjSpec], None] | None = None) -> mujoco.MjModel:
    """scene.xml compiled with two disjoint pools of procedural table textures (train, eval) built in; `edit` may
    add to the scene before it is compiled (calib attaches a calibration board and a wrist camera this way)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"no scene file at {path}")
    spec = mujoco.MjSpec.from_file(str(path))
    for split, seed in (("train", 11), ("eval", 12)):
        add_texture_pool(spec, TABLE_MATERIAL, procedural_textures(TEXTURES_PER_POOL, seed=seed), f"table_{split}")
    if edit is not None:
        edit(spec)
    return spec.compile()


def scene_factor(name: str, split: str = "train", seed: int | None = None) -> Factor:
    """One of the scene's factors, aimed at the scene's camera, table and lights."""
    if name == "camera_pose":
        return CameraPose(CAMERA, target=CAMERA_TARGET, split=split, seed=seed)
    if name == "table_texture":
        return TableTexture(
            TABLE_GEOM, pool_train=texture_names("train"), pool_eval=texture_names("eval"), split=split, seed=seed
        )
    if name == "lighting":
        return Lighting(split=split, seed=seed)
    raise ConfigError(f"the mock scene has no factor {name!r}; it varies {', '.join(SCENE_FACTORS)}")


def scene_factors(names: Sequence[str], split: str = "train", seed: int | None = None) -> FactorSet:
    """The named scene factors as one FactorSet, reseeded reproducibly from `seed`."""
    return FactorSet([scene_factor(n, split) for n in names], seed=seed)
