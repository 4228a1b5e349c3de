"""ObjectSize and ObjectColour: the size and the colour of the named bodies' own geoms."""

from __future__ import annotations

import colorsys
import copy
import tempfile
import weakref
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from fame.errors import ConfigError
from fame.factors.base import Factor, _as_names, _body_geoms, _lookup
from fame.factors.spaces import Interval, Range, RangeLike, SeedLike, Split

_PRIMITIVES = {
    int(mujoco.mjtGeom.mjGEOM_SPHERE),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER),
    int(mujoco.mjtGeom.mjGEOM_BOX),
}
_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)
MeshSource = Any  # mujoco.MjSpec | str | Path | mujoco.MjModel
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo's "geom rgba not set" marker
_TRAIN_HUE, _EVAL_HUE = Interval(0.0, 0.5, hi_open=True), Interval(0.5, 1.0, hi_open=True)  # red..cyan, the rest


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
        train_hue: RangeLike = _TRAIN_HUE,
        eval_hue: RangeLike = _EVAL_HUE,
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
