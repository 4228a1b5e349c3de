"""FAME's environmental factors: seeded, reversible variations of any MuJoCo model, disjoint train/eval ranges."""

import fame.gl  # noqa: F401  (the GL backend, before the factor modules import mujoco)
from fame.factors.base import Factor
from fame.factors.camera import CameraPose
from fame.factors.friction import Friction
from fame.factors.lighting import Lighting
from fame.factors.object import ObjectColour, ObjectSize
from fame.factors.sets import FACTORS, FactorSet, make_factor
from fame.factors.spaces import FACTOR_ORDER, Interval, Pool, Range, RangeLike, SeedLike, Space, Split, factor_seed
from fame.factors.texture import TableTexture, add_texture_pool, procedural_textures, sync_render_context

__all__ = [
    "FACTORS",
    "FACTOR_ORDER",
    "CameraPose",
    "Factor",
    "FactorSet",
    "Friction",
    "Interval",
    "Lighting",
    "ObjectColour",
    "ObjectSize",
    "Pool",
    "Range",
    "RangeLike",
    "SeedLike",
    "Space",
    "Split",
    "TableTexture",
    "add_texture_pool",
    "factor_seed",
    "make_factor",
    "procedural_textures",
    "sync_render_context",
]
