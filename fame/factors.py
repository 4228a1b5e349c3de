"""FAME's environmental factors: seeded, reversible variations of any MuJoCo model, disjoint train/eval ranges."""

from __future__ import annotations

import colorsys
import copy
import math
import tempfile
import weakref
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal, Self

import mujoco
import numpy as np

from fame.errors import ConfigError

FACTOR_ORDER = ("object_size", "object_colour", "lighting", "friction", "camera_pose", "table_texture")

Split = Literal["train", "eval"]
SeedLike = int | np.random.SeedSequence | None
RangeLike = Any  # Range | Interval | (lo, hi) | a sequence of (lo, hi) / Interval
MeshSource = Any  # mujoco.MjSpec | str | Path | mujoco.MjModel

_PRIMITIVES = {
    int(mujoco.mjtGeom.mjGEOM_SPHERE),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER),
    int(mujoco.mjtGeom.mjGEOM_BOX),
}
_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)
_RGB_ROLE = int(mujoco.mjtTextureRole.mjTEXROLE_RGB)
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo's "geom rgba not set" marker


# ----------------------------------------------------------------------------------------------- sampling spaces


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
        above = x > self.lo if self.lo_open else x >= self.lo
        below = x < self.hi if self.hi_open else x <= self.hi
        return above and below

    def overlaps(self, other: Interval) -> bool:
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
        return any(i.contains(x) for i in self.intervals)

    def disjoint(self, other: Range) -> bool:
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
        return Range(tuple(Interval(i.lo + d, i.hi + d, i.lo_open, i.hi_open) for i in self.intervals))

    def sample(self, rng: np.random.Generator) -> float:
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
        return x in self.items

    def disjoint(self, other: Pool) -> bool:
        return not set(self.items) & set(other.items)

    def sample(self, rng: np.random.Generator) -> str:
        return self.items[int(rng.integers(len(self.items)))]

    def __str__(self) -> str:
        return "{" + ", ".join(self.items) + "}"


Space = Range | Pool


def factor_seed(master: int | None, name: str) -> np.random.SeedSequence:
    """The seed of factor `name` under a master seed: a child spawned at the name's canonical index, so adding or
    removing other factors never changes its draws."""
    if name not in FACTOR_ORDER:
        raise ConfigError(f"unknown factor {name!r}: the factors are {', '.join(FACTOR_ORDER)}")
    return np.random.SeedSequence(master).spawn(len(FACTOR_ORDER))[FACTOR_ORDER.index(name)]


# ----------------------------------------------------------------------------------------------- helpers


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


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix about a unit axis (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# ----------------------------------------------------------------------------------------------- the base class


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


# ----------------------------------------------------------------------------------------------- the factors


class ObjectSize(Factor):
    """Uniform scale of the geoms (and sites) attached directly to the named bodies, about each body's frame.

    Primitive geoms are scaled in place: `geom_size`, `geom_rbound`, `geom_aabb` and `geom_pos` together, so the
    parts of a compound object stay attached and collision bounds stay valid. Body mass and inertia stay nominal.
    Mesh geoms ignore `geom_size`, so `apply` leaves them alone and its value lists them under `mesh_geoms` with
    `needs_scaled_model: true`. To resize them compile `scaled_model(source, scale)` (MjSpec: the meshes' `scale`
    and the mesh geoms' `pos`; ~0.3 s on Meta-World, cached per scale rounded to 3 decimals), then `bind` and
    `apply` the same scale on that model: its primitives are scaled in place as before, and the value then says
    `needs_scaled_model: false`.
    """

    name = "object_size"

    def __init__(
        self,
        bodies: str | Sequence[str],
        *,
        split: Split = "train",
        seed: SeedLike = None,
        train_scale: RangeLike = (0.85, 1.15),
        eval_scale: RangeLike = ((0.7, 0.85), (1.15, 1.3)),
        sites: bool = True,
    ) -> None:
        super().__init__(split=split, seed=seed, train={"scale": train_scale}, eval={"scale": eval_scale})
        self.bodies = _as_names(bodies, self.name, "body")
        self.sites = sites
        self.compiles = 0  # recompiles done by scaled_model (the cache's misses)
        self._specs: dict[Any, tuple[Any, mujoco.MjSpec]] = {}
        self._compiled: dict[tuple[Any, float], mujoco.MjModel] = {}
        self._issued: weakref.WeakKeyDictionary[mujoco.MjModel, float] = weakref.WeakKeyDictionary()

    def _bind(self, model: mujoco.MjModel, data: mujoco.MjData | None) -> None:
        geoms = _body_geoms(model, self.bodies, self.name)
        types = model.geom_type[geoms]
        self._prim = geoms[np.isin(types, list(_PRIMITIVES))]
        self._mesh = geoms[types == _MESH]
        body_ids = [_lookup(model, mujoco.mjtObj.mjOBJ_BODY, b, self.name) for b in self.bodies]
        self._site = np.flatnonzero(np.isin(model.site_bodyid, body_ids)) if self.sites else np.zeros(0, int)
        self._nominal = {
            "geom_size": model.geom_size[self._prim].copy(),
            "geom_rbound": model.geom_rbound[self._prim].copy(),
            "geom_aabb": model.geom_aabb[self._prim].copy(),
            "geom_pos": model.geom_pos[self._prim].copy(),
            "site_size": model.site_size[self._site].copy(),
            "site_pos": model.site_pos[self._site].copy(),
        }
        self._mesh_names = [
            model.geom(int(g)).name or f"geom {int(g)} (mesh {model.mesh(int(model.geom_dataid[g])).name})"
            for g in self._mesh
        ]
        # the collision midphase culls with each body's BVH of geom boxes, stored in the body's inertial frame
        self._bvh = []
        for b in body_ids:
            adr, num = int(model.body_bvhadr[b]), int(model.body_bvhnum[b])
            if num > 0:
                rot = np.zeros(9)
                mujoco.mju_quat2Mat(rot, model.body_iquat[b])
                origin = -rot.reshape(3, 3).T @ model.body_ipos[b]  # the body origin, in the inertial frame
                nodes = np.arange(adr, adr + num)
                self._bvh.append((nodes, origin, model.bvh_aabb[nodes].copy()))

    def _write(self, model: mujoco.MjModel, s: float) -> None:
        model.geom_size[self._prim] = self._nominal["geom_size"] * s
        model.geom_rbound[self._prim] = self._nominal["geom_rbound"] * s
        model.geom_aabb[self._prim] = self._nominal["geom_aabb"] * s  # centre and half-sizes, both in the geom frame
        model.geom_pos[self._prim] = self._nominal["geom_pos"] * s
        model.site_size[self._site] = self._nominal["site_size"] * s
        model.site_pos[self._site] = self._nominal["site_pos"] * s
        prim = set(self._prim.tolist())
        for nodes, origin, nominal in self._bvh:
            boxes = nominal.copy()
            for j in range(len(nodes) - 1, -1, -1):  # children come after their parent
                left, right = model.bvh_child[nodes[j]]
                if left < 0 and right < 0:  # a leaf: one geom, scaled about the body origin when it is scaled
                    if model.bvh_nodeid[nodes[j]] in prim:
                        boxes[j, :3] = origin + s * (nominal[j, :3] - origin)
                        boxes[j, 3:] = s * nominal[j, 3:]
                else:  # the union of its children
                    kids = boxes[[c for c in (left, right) if c >= 0]]
                    lo, hi = (kids[:, :3] - kids[:, 3:]).min(0), (kids[:, :3] + kids[:, 3:]).max(0)
                    boxes[j] = np.concatenate([(lo + hi) / 2, (hi - lo) / 2])
            model.bvh_aabb[nodes] = nominal if s == 1.0 else boxes

    def _apply(self, model: mujoco.MjModel, data: mujoco.MjData, v: dict[str, Any]) -> dict[str, Any]:
        self._write(model, v["scale"])
        mesh_scale = self._issued.get(model)
        needs = bool(self._mesh_names) and (mesh_scale is None or mesh_scale != round(v["scale"], 3))
        return {"mesh_geoms": list(self._mesh_names), "mesh_scale": mesh_scale, "needs_scaled_model": needs}

    def _restore(self, model: mujoco.MjModel) -> None:
        self._write(model, 1.0)

    def scaled_model(self, source: MeshSource, scale: float | None = None) -> mujoco.MjModel:
        """A fresh model compiled from `source` (an MjSpec, an XML path, or an MjModel loaded last from XML) with the
        meshes of the target bodies' geoms scaled by `scale` (default: the last applied one) and those geoms' `pos`
        scaled alike; primitives stay nominal (`apply` scales them). A mesh shared with geoms outside the targets is
        duplicated first, so they keep their size. Compiles are cached per (source, round(scale, 3)); each call
        returns its own copy, free to mutate. `bind` factors to it (and make a new MjData and renderer).
        """
        if scale is None:
            if "scale" not in self._value:
                raise ConfigError(f"{self.name}: no scale applied yet; pass scale= to scaled_model")
            scale = self._value["scale"]
        s = round(float(scale), 3)
        key = self._source_key(source)
        if (key, s) not in self._compiled:
            self._compiled[(key, s)] = self._compile(self._specs[key][1], s)
            self.compiles += 1
        model = copy.copy(self._compiled[(key, s)])
        self._issued[model] = s
        return model

    def _source_key(self, source: MeshSource) -> Any:
        if isinstance(source, mujoco.MjSpec):
            key: Any = ("spec", id(source))
            if key not in self._specs:
                self._specs[key] = (source, source)  # the first item keeps the object alive, so its id stays unique
            return key
        if isinstance(source, str | Path):
            path = Path(source).resolve()
            key = ("path", str(path))
            if key not in self._specs:
                if not path.is_file():
                    raise ConfigError(f"{self.name}: no model file at {path}")
                self._specs[key] = (path, mujoco.MjSpec.from_file(str(path)))
            return key
        if isinstance(source, mujoco.MjModel):
            key = ("model", id(source))
            if key not in self._specs:
                try:  # MuJoCo keeps the XML of the last model it parsed; nothing else turns an MjModel into a spec
                    self._specs[key] = (source, mujoco.MjSpec.from_string(_last_xml(source)))
                except Exception as e:
                    raise ConfigError(
                        f"{self.name}: cannot recover an MjSpec from this MjModel ({e}); pass the MjSpec or the XML "
                        "path it was compiled from (relative mesh files resolve only from the path)"
                    ) from e
            return key
        raise ConfigError(f"{self.name}: scaled_model takes an MjSpec, an XML path or an MjModel, not {type(source)}")

    def _compile(self, base: mujoco.MjSpec, s: float) -> mujoco.MjModel:
        spec = base.copy()  # the caller's spec stays nominal
        targets = []
        for name in self.bodies:
            body = spec.body(name)
            if body is None:
                known = [b.name for b in spec.bodies if b.name]
                raise ConfigError(f"{self.name}: the spec has no body named {name!r}; bodies include {known[:8]}")
            targets += [g for g in body.geoms if g.type == mujoco.mjtGeom.mjGEOM_MESH]
        target_ids = {id(g) for g in targets}
        users: dict[str, int] = {}
        for g in spec.geoms:
            if g.type == mujoco.mjtGeom.mjGEOM_MESH and id(g) not in target_ids:
                users[g.meshname] = users.get(g.meshname, 0) + 1
        scaled: dict[str, str] = {}  # original mesh name -> the (possibly duplicated) mesh scaled once
        for g in targets:
            if g.meshname not in scaled:
                mesh = spec.mesh(g.meshname)
                if users.get(g.meshname):
                    mesh = _duplicate_mesh(spec, mesh, f"{g.meshname}_fame_x{s:g}")
                mesh.scale = np.asarray(mesh.scale) * s
                scaled[g.meshname] = mesh.name
            g.meshname = scaled[g.meshname]
            g.pos = np.asarray(g.pos) * s
        try:
            return spec.compile()
        except Exception as e:
            raise ConfigError(f"{self.name}: the scaled spec does not compile ({e})") from e


def _last_xml(model: mujoco.MjModel) -> str:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "last.xml"
        mujoco.mj_saveLastXML(str(path), model)
        return path.read_text()


def _duplicate_mesh(spec: mujoco.MjSpec, mesh: Any, name: str) -> Any:
    new = spec.add_mesh()
    for attr in ("file", "content_type", "inertia", "maxhullvert", "refpos", "refquat", "scale", "smoothnormal"):
        setattr(new, attr, getattr(mesh, attr))
    for attr in ("uservert", "usernormal", "usertexcoord", "userface", "userfacetexcoord"):
        setattr(new, attr, list(getattr(mesh, attr)))
    new.name = name
    return new


class ObjectColour(Factor):
    """One RGB colour (from HSV ranges) for the visual geoms of the named bodies; each geom keeps its alpha.

    Visual geoms: in `groups` (MuJoCo renders 0-2 by default) and not fully transparent. Only `geom_rgba` is
    written: MuJoCo's renderer takes a geom's rgba over its material's whenever it differs from the default grey
    (engine_vis_visualize.c, setMaterial), so materials, possibly shared with other bodies, stay untouched and a
    textured object keeps its texture, tinted. Hue is circular: hue 1.0 is 0.0, and disjointness counts that.
    """

    name = "object_colour"

    def __init__(
        self,
        bodies: str | Sequence[str],
        *,
        split: Split = "train",
        seed: SeedLike = None,
        train_hue: RangeLike = Interval(0.0, 0.5, hi_open=True),
        eval_hue: RangeLike = Interval(0.5, 1.0, hi_open=True),
        saturation: RangeLike = (0.6, 1.0),
        hsv_value: RangeLike = (0.6, 1.0),
        groups: Sequence[int] = (0, 1, 2),
    ) -> None:
        tr = Range.of(train_hue)
        ev = Range.of(eval_hue).excluding(tr.shifted(1.0)).excluding(tr.shifted(-1.0))
        super().__init__(
            split=split,
            seed=seed,
            train={"hue": tr},
            eval={"hue": ev},
            shared={"saturation": saturation, "hsv_value": hsv_value},
        )
        self.bodies = _as_names(bodies, self.name, "body")
        self.groups = tuple(groups)

    def _bind(self, model: mujoco.MjModel, data: mujoco.MjData | None) -> None:
        geoms = _body_geoms(model, self.bodies, self.name)
        rgba = model.geom_rgba[geoms].copy()
        mat = model.geom_matid[geoms]
        # the colour actually shown: the material's when the geom's rgba is the default grey
        shown = np.where(
            ((mat >= 0) & np.all(rgba == _DEFAULT_RGBA, axis=1))[:, None], model.mat_rgba[np.maximum(mat, 0)], rgba
        )
        visual = np.isin(model.geom_group[geoms], self.groups) & (shown[:, 3] > 0)
        if not visual.any():
            raise ConfigError(
                f"{self.name}: bodies {list(self.bodies)} have no visible geoms (groups {list(self.groups)}, alpha > 0)"
            )
        self._geoms = geoms[visual]
        self._alpha = shown[visual, 3].copy()
        self._nominal = model.geom_rgba[self._geoms].copy()

    def _apply(self, model: mujoco.MjModel, data: mujoco.MjData, v: dict[str, Any]) -> dict[str, Any]:
        rgb = [float(c) for c in colorsys.hsv_to_rgb(v["hue"] % 1.0, v["saturation"], v["hsv_value"])]
        rgba = np.column_stack([np.tile(np.float32(rgb), (len(self._geoms), 1)), self._alpha]).astype(np.float32)
        rgba[np.all(rgba == _DEFAULT_RGBA, axis=1), 0] += 1e-3  # the default grey would hand control to the material
        model.geom_rgba[self._geoms] = rgba
        return {"rgb": rgb}

    def _restore(self, model: mujoco.MjModel) -> None:
        model.geom_rgba[self._geoms] = self._nominal


class Lighting(Factor):
    """Brightness scale of the scene lights (diffuse, ambient, specular) and the headlight, and a tilt of each light's
    direction by `dir_angle_deg` about an axis at `dir_phase_deg` around it (in the light's own frame)."""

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
            model.light_dir[j] = _rotation(axis, angle) @ d * np.linalg.norm(d0)
        if self.headlight:
            for k, nominal in self._head.items():
                getattr(model.vis.headlight, k)[:] = nominal * brightness

    def _apply(self, model: mujoco.MjModel, data: mujoco.MjData, v: dict[str, Any]) -> dict[str, Any]:
        self._write(model, v["brightness"], math.radians(v["dir_angle_deg"]), math.radians(v["dir_phase_deg"]))
        return {}

    def _restore(self, model: mujoco.MjModel) -> None:
        self._write(model, 1.0, 0.0, 0.0)
        model.light_dir[self._ids] = self._nominal["light_dir"]  # exact, not through a zero rotation


class Friction(Factor):
    """Scale of the sliding friction (and, with `torsional_rolling`, the other two coefficients) of the collision
    geoms (contype or conaffinity set) of the named bodies: typically the object's and the table's."""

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


class CameraPose(Factor):
    """A spherical perturbation of a camera about a look-at point, after which the camera looks exactly at it.

    The point is `target` (world frame) or, by default, the point `distance` along the camera's -z axis (a number
    in metres, or a body name: the distance to that body). Azimuth turns about the world z axis through the point,
    elevation tilts towards it (kept within +-89 deg), and the radius changes by `radius_frac`. The camera's roll is
    carried along (its up axis rotates with the perturbation), so an upside-down camera stays upside down. The
    nominal pose is read at `bind` and the new world pose is converted to the parent body's frame at `apply` from
    `data.xpos`/`xquat`, with `cam_mode` set to fixed: for cameras whose parent does not move during an episode.
    """

    name = "camera_pose"

    def __init__(
        self,
        camera: str,
        *,
        target: Sequence[float] | None = None,
        distance: float | str = 1.0,
        split: Split = "train",
        seed: SeedLike = None,
        train_azimuth_deg: RangeLike = (-10.0, 10.0),
        eval_azimuth_deg: RangeLike = ((-20.0, -10.0), (10.0, 20.0)),
        train_elevation_deg: RangeLike = (-10.0, 10.0),
        eval_elevation_deg: RangeLike = ((-20.0, -10.0), (10.0, 20.0)),
        train_radius_frac: RangeLike = (-0.05, 0.05),
        eval_radius_frac: RangeLike = ((-0.1, -0.05), (0.05, 0.1)),
    ) -> None:
        super().__init__(
            split=split,
            seed=seed,
            train={
                "azimuth_deg": train_azimuth_deg,
                "elevation_deg": train_elevation_deg,
                "radius_frac": train_radius_frac,
            },
            eval={
                "azimuth_deg": eval_azimuth_deg,
                "elevation_deg": eval_elevation_deg,
                "radius_frac": eval_radius_frac,
            },
        )
        self.camera = camera
        self.target = None if target is None else np.asarray(target, float).reshape(3)
        self.distance = distance

    def _bind(self, model: mujoco.MjModel, data: mujoco.MjData | None) -> None:
        self._cam = _lookup(model, mujoco.mjtObj.mjOBJ_CAMERA, self.camera, self.name)
        d = data if data is not None else mujoco.MjData(model)
        mujoco.mj_forward(model, d)
        self._p0 = d.cam_xpos[self._cam].copy()
        self._r0 = d.cam_xmat[self._cam].reshape(3, 3).copy()
        if self.target is not None:
            self._target = self.target.copy()
        else:
            if isinstance(self.distance, str):
                body = _lookup(model, mujoco.mjtObj.mjOBJ_BODY, self.distance, self.name)
                dist = float(np.linalg.norm(d.xpos[body] - self._p0))
            else:
                dist = float(self.distance)
            if dist <= 0:
                raise ConfigError(f"{self.name}: look-at distance must be positive, got {dist}")
            self._target = self._p0 - dist * self._r0[:, 2]
        if np.linalg.norm(self._p0 - self._target) < 1e-9:
            raise ConfigError(f"{self.name}: camera {self.camera!r} sits on its look-at target; give another target")
        self._nominal = (model.cam_pos[self._cam].copy(), model.cam_quat[self._cam].copy(), model.cam_mode[self._cam])

    def world_pose(self, v: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """The camera's world position (3,) and rotation (3, 3) (columns: x right, y up, z back) for value `v`."""
        v0 = self._p0 - self._target
        horizontal = math.hypot(v0[0], v0[1])
        elevation = math.radians(v["elevation_deg"])
        if horizontal > 1e-9 * np.linalg.norm(v0):
            el0 = math.atan2(v0[2], horizontal)
            lim = math.radians(89.0)
            elevation = min(max(el0 + elevation, -lim), lim) - el0
            tilt_axis = _unit(np.cross(v0, [0.0, 0.0, 1.0]))  # rotating v0 about it raises it
        else:  # looking straight up or down: tilt about the camera's own x axis
            tilt_axis = self._r0[:, 0]
        rot = _rotation(np.array([0.0, 0.0, 1.0]), math.radians(v["azimuth_deg"])) @ _rotation(tilt_axis, elevation)
        offset = (1.0 + v["radius_frac"]) * (rot @ v0)
        z = _unit(offset)
        x = np.cross(rot @ self._r0[:, 1], z)
        x = _unit(x if np.linalg.norm(x) > 1e-9 else rot @ self._r0[:, 0])
        return self._target + offset, np.column_stack([x, np.cross(z, x), z])

    def _apply(self, model: mujoco.MjModel, data: mujoco.MjData, v: dict[str, Any]) -> dict[str, Any]:
        pos, rot = self.world_pose(v)
        mujoco.mj_kinematics(model, data)  # the parent's current pose
        body = model.cam_bodyid[self._cam]
        parent = np.zeros(9)
        mujoco.mju_quat2Mat(parent, data.xquat[body])
        parent = parent.reshape(3, 3)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, (parent.T @ rot).ravel())
        model.cam_pos[self._cam] = parent.T @ (pos - data.xpos[body])
        model.cam_quat[self._cam] = quat
        model.cam_mode[self._cam] = mujoco.mjtCamLight.mjCAMLIGHT_FIXED
        return {"target": [float(c) for c in self._target]}

    def _restore(self, model: mujoco.MjModel) -> None:
        pos, quat, mode = self._nominal
        model.cam_pos[self._cam], model.cam_quat[self._cam], model.cam_mode[self._cam] = pos, quat, mode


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
    """Copy the model's material texture table into a render context made earlier (an MjrContext, a
    `mujoco.Renderer`, or anything with a `con` context), which otherwise keeps the textures it was made with."""
    ctx = getattr(context, "_mjr_context", None) or getattr(context, "con", None) or context
    for key in ("mat_texid", "mat_texuniform", "mat_texrepeat"):
        buffer = getattr(ctx, key, None)
        if buffer is not None:  # contexts before MuJoCo 3.2 read the model directly
            values = getattr(model, key).ravel()
            buffer[: values.size] = values


def procedural_textures(n: int, size: int = 64, seed: int = 0) -> list[np.ndarray]:
    """`n` distinct RGB uint8 images (size, size, 3): checkers, stripes, smooth noise, gradients and dots, in turn,
    each with its own random colours, scale and orientation."""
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
    """Add `images` (each (H, W, 3) uint8) to `spec` as 2-D textures named `{prefix}_{i}`, for `TableTexture` to
    swap onto material `material_name`; if that material has no RGB texture yet it gets the first one. Returns the
    names, in order."""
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


# ----------------------------------------------------------------------------------------------- composition

FACTORS: dict[str, type[Factor]] = {
    f.name: f for f in (ObjectSize, ObjectColour, Lighting, Friction, CameraPose, TableTexture)
}


def make_factor(name: str, *args: Any, **kw: Any) -> Factor:
    """The factor registered as `name`, built with the given targets and keyword arguments."""
    if name not in FACTORS:
        raise ConfigError(f"unknown factor {name!r}: the factors are {', '.join(FACTOR_ORDER)}")
    return FACTORS[name](*args, **kw)


class FactorSet:
    """Factors applied together in FACTOR_ORDER; with `seed`, each factor is reseeded with `factor_seed(seed, name)`,
    so the set draws exactly what the factors would draw one by one, and adding a factor leaves the others' draws."""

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
        return [f.name for f in self.factors]

    def __getitem__(self, name: str) -> Factor:
        for f in self.factors:
            if f.name == name:
                return f
        raise ConfigError(f"FactorSet: no factor {name!r}; it holds {self.names}")

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData | None = None) -> Self:
        for f in self.factors:
            f.bind(model, data)
        return self

    def sample(self) -> dict[str, dict[str, Any]]:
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
        for f in reversed(self.factors):
            f.restore(model, data)

    def values(self) -> dict[str, dict[str, Any]]:
        return {f.name: f.value() for f in self.factors}
