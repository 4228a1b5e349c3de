"""ObjectSize and ObjectColour: the size and the colour of the named bodies' own geoms."""

from __future__ import annotations

import colorsys
from collections.abc import Sequence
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
_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)  # MuJoCo's "geom rgba not set" marker
_TRAIN_HUE, _EVAL_HUE = Interval(0.0, 0.5, hi_open=True), Interval(0.5, 1.0, hi_open=True)  # red..cyan, the rest


def _rows(adr: np.ndarray, num: np.ndarray) -> np.ndarray:
    """The rows adr[i] .. adr[i] + num[i] - 1 of every i, concatenated."""
    return np.concatenate([np.arange(a, a + n) for a, n in zip(adr, num)] + [np.zeros(0, int)]).astype(int)


def _geom_label(model: mujoco.MjModel, g: int) -> str:
    """The geom's name, or its index and mesh when it has none."""
    if model.geom(g).name:
        return model.geom(g).name
    mesh = int(model.geom_dataid[g])
    return f"geom {g}" + (f" (mesh {model.mesh(mesh).name})" if model.geom_type[g] == _MESH and mesh >= 0 else "")


class ObjectSize(Factor):
    """Uniform scale, in place, of the geoms (and sites) attached directly to the named bodies, about each body's frame.

    Written together, so the parts of a compound object stay attached and collisions match a model compiled at that
    scale (tests/fame/test_factors.py compares both): the primitive geoms' `geom_size`; the vertices of the meshes
    that only these bodies use (`mesh_vert`: rendering and convex-hull collision both read it), those meshes' own
    BVH boxes (mesh frame; ray casts and SDF collisions read them) and `mesh_pos`/`mesh_scale`; every scaled geom's
    `geom_pos`, `geom_aabb` and `geom_rbound` (broad phase and pair bounds); and each body's BVH leaf boxes of
    those geoms (midphase; stored in the body's inertial frame and scaled about the body origin), inner nodes
    recomputed as unions of their children, so the midphase stays on. A uniform scale leaves the rest of the
    collision data as it is: the hull graph (`mesh_graph`) and polygon data (`mesh_poly*`) hold vertex indices and
    unit normals, and so do the mesh normals and faces. Each mesh keeps its nominal frame (a recompile may turn a
    nearly symmetric mesh's principal frame a little; the shape is the same).

    Left nominal: body mass and inertia, child bodies' attachment points, joint ranges, geoms of other types
    (plane, hfield, sdf), and meshes shared with geoms outside the bodies (the value lists them under
    `shared_meshes` and their geoms, with the other unscaled ones, under `unscaled_geoms`). A mesh with an SDF
    octree (MuJoCo >= 3.3.4 builds one for SDF collisions) is refused at bind. A renderer made before `apply`
    keeps the vertices it was made with: call `upload_meshes(renderer)`.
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

    def _bind(self, model: mujoco.MjModel, data: mujoco.MjData | None) -> None:
        geoms = _body_geoms(model, self.bodies, self.name)
        types = model.geom_type[geoms]
        mesh = geoms[types == _MESH]
        outside = np.ones(model.ngeom, bool)
        outside[geoms] = False
        shared = np.unique(model.geom_dataid[outside & (model.geom_type == _MESH)])
        own = ~np.isin(model.geom_dataid[mesh], shared)
        self._mesh = mesh[own]
        self._geoms = np.sort(np.concatenate([geoms[np.isin(types, list(_PRIMITIVES))], self._mesh]))
        self._meshes = np.unique(model.geom_dataid[self._mesh])
        octadr = getattr(model, "mesh_octadr", None)  # MuJoCo >= 3.3.4
        if octadr is not None and np.any(octadr[self._meshes] >= 0):
            names = [model.mesh(int(m)).name for m in self._meshes if octadr[m] >= 0]
            raise ConfigError(
                f"{self.name}: meshes {names} carry an SDF octree, which this factor does not rescale; "
                "compile the model at the wanted scale instead (MjSpec mesh scale)"
            )
        self._vert = _rows(model.mesh_vertadr[self._meshes], model.mesh_vertnum[self._meshes])
        self._mesh_bvh = _rows(model.mesh_bvhadr[self._meshes], model.mesh_bvhnum[self._meshes])
        body_ids = [_lookup(model, mujoco.mjtObj.mjOBJ_BODY, b, self.name) for b in self.bodies]
        self._site = np.flatnonzero(np.isin(model.site_bodyid, body_ids)) if self.sites else np.zeros(0, int)
        self._nominal = {
            "geom_size": model.geom_size[self._geoms].copy(),
            "geom_rbound": model.geom_rbound[self._geoms].copy(),
            "geom_aabb": model.geom_aabb[self._geoms].copy(),
            "geom_pos": model.geom_pos[self._geoms].copy(),
            "site_size": model.site_size[self._site].copy(),
            "site_pos": model.site_pos[self._site].copy(),
            "mesh_vert": model.mesh_vert[self._vert].copy(),
            "mesh_bvh": model.bvh_aabb[self._mesh_bvh].copy(),
            "mesh_pos": model.mesh_pos[self._meshes].copy(),
            "mesh_scale": model.mesh_scale[self._meshes].copy(),
        }
        self._info = {
            "mesh_geoms": [_geom_label(model, int(g)) for g in self._mesh],
            "shared_meshes": [model.mesh(int(m)).name or f"mesh {m}" for m in np.unique(model.geom_dataid[mesh[~own]])],
            "unscaled_geoms": [_geom_label(model, int(g)) for g in geoms if g not in self._geoms],
        }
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
        n = self._nominal
        model.geom_size[self._geoms] = n["geom_size"] * s  # a mesh geom's size (its box) is not read, but kept true
        model.geom_rbound[self._geoms] = n["geom_rbound"] * s
        model.geom_aabb[self._geoms] = n["geom_aabb"] * s  # centre and half-sizes, both in the geom frame
        model.geom_pos[self._geoms] = n["geom_pos"] * s
        model.site_size[self._site] = n["site_size"] * s
        model.site_pos[self._site] = n["site_pos"] * s
        model.mesh_vert[self._vert] = n["mesh_vert"] * s  # the mesh frame's origin is the scale's fixed point
        model.bvh_aabb[self._mesh_bvh] = n["mesh_bvh"] * s  # centre and half-sizes, in the mesh frame
        model.mesh_pos[self._meshes] = n["mesh_pos"] * s  # the asset-to-mesh offset, as a compile at s gives it
        model.mesh_scale[self._meshes] = n["mesh_scale"] * s
        scaled = set(self._geoms.tolist())
        for nodes, origin, nominal in self._bvh:
            boxes = nominal.copy()
            for j in range(len(nodes) - 1, -1, -1):  # children come after their parent
                left, right = model.bvh_child[nodes[j]]
                if left < 0 and right < 0:  # a leaf: one geom, scaled about the body origin when it is scaled
                    if model.bvh_nodeid[nodes[j]] in scaled:
                        boxes[j, :3] = origin + s * (nominal[j, :3] - origin)
                        boxes[j, 3:] = s * nominal[j, 3:]
                else:  # the union of its children
                    kids = boxes[[c for c in (left, right) if c >= 0]]
                    lo, hi = (kids[:, :3] - kids[:, 3:]).min(0), (kids[:, :3] + kids[:, 3:]).max(0)
                    boxes[j] = np.concatenate([(lo + hi) / 2, (hi - lo) / 2])
            model.bvh_aabb[nodes] = nominal if s == 1.0 else boxes

    def _apply(self, model: mujoco.MjModel, data: mujoco.MjData, v: dict[str, Any]) -> dict[str, Any]:
        self._write(model, v["scale"])
        return {k: list(names) for k, names in self._info.items()}

    def _restore(self, model: mujoco.MjModel) -> None:
        self._write(model, 1.0)

    def upload_meshes(self, renderer: Any) -> None:
        """Send the scaled meshes' current vertices to a renderer made earlier, which keeps the ones it was made with.

        `renderer` is a `mujoco.Renderer`, an MjrContext, or anything with a `con` context. Call it after `apply`
        and after `restore` alike; a no-op when the bodies have no mesh of their own.
        """
        if self._model is None:
            raise ConfigError(f"{self.name}: bind the factor to a model before upload_meshes")
        if self._meshes.size == 0:
            return
        ctx = getattr(renderer, "_mjr_context", None) or getattr(renderer, "con", None) or renderer
        if not isinstance(ctx, mujoco.MjrContext):
            raise ConfigError(
                f"{self.name}: upload_meshes needs a mujoco.Renderer or an MjrContext, not {type(renderer).__name__}"
            )
        gl = getattr(renderer, "_gl_context", None)
        if gl is not None:  # the upload goes to the current GL context
            gl.make_current()
        for m in self._meshes:
            mujoco.mjr_uploadMesh(self._model, ctx, int(m))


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
