"""The factor library on a tiny MuJoCo scene: pixels and physics change, seeds repeat, splits are disjoint."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import mujoco
import numpy as np
import pytest

from fame.errors import ConfigError
from fame.factors import (
    FACTOR_ORDER,
    CameraPose,
    FactorSet,
    Friction,
    Interval,
    Lighting,
    ObjectColour,
    ObjectSize,
    Pool,
    Range,
    TableTexture,
    add_texture_pool,
    factor_seed,
    make_factor,
    procedural_textures,
    sync_render_context,
)
from fame.factors.camera import camera_pose_values

XML = """
<mujoco>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.1 0.1 0.1" rgb2="0.9 0.9 0.9" width="16" height="16"/>
    <texture name="plain" type="2d" builtin="flat" rgb1="0.2 0.6 0.2" width="16" height="16"/>
    <material name="table_mat" texture="grid" texrepeat="2 2"/>
    <material name="obj_mat" rgba="0.8 0.2 0.2 1"/>
    <mesh name="tet" vertex="0 0 0  0.05 0 0  0 0.03 0  0 0 0.02"/>
    <mesh name="wedge" vertex="0 0 0  0.03 0 0  0 0.02 0  0 0 0.015  0.03 0.02 0.005  0.01 0.005 0.02"/>
  </asset>
  <worldbody>
    <light name="key" pos="0 0 1.5" dir="0 0 -1" diffuse="0.7 0.7 0.7"/>
    <light name="fill" pos="0.5 0.5 1" dir="-0.5 -0.5 -1" diffuse="0.3 0.3 0.3"/>
    <body name="table">
      <geom name="table_top" type="box" size="0.4 0.4 0.02" material="table_mat"/>
      <geom name="deco" type="mesh" mesh="tet" pos="0.3 0.3 0.03" rgba="0.3 0.3 0.3 1"/>
    </body>
    <body name="obj" pos="0 0 0.06">
      <freejoint/>
      <geom name="obj_box" type="box" size="0.03 0.03 0.03" material="obj_mat"/>
      <geom name="obj_ball" type="sphere" size="0.02" pos="0 0 0.05" rgba="0.2 0.2 0.8 1" contype="0" conaffinity="0"/>
      <geom name="obj_tet" type="mesh" mesh="tet" pos="0.03 0 0" rgba="0.9 0.9 0.1 1"/>
      <geom name="obj_wedge" type="mesh" mesh="wedge" pos="-0.05 0 0" euler="10 0 20" rgba="0.1 0.9 0.9 1"/>
      <geom name="obj_col" type="box" size="0.035 0.035 0.035" group="3" rgba="1 1 1 0.3"/>
      <site name="handle" pos="0 0.04 0" size="0.005"/>
    </body>
    <camera name="front" pos="0 -0.6 0.4" xyaxes="1 0 0 0 0.55 0.83"/>
    <body name="mount" pos="0.6 0.1 0.35" euler="0.3 -0.2 1.4">
      <camera name="side" pos="0.02 0 0.01" xyaxes="0 1 0 -0.4 0 0.9"/>
    </body>
  </worldbody>
</mujoco>
"""
POOL = [f"pool_{i}" for i in range(4)]
ARRAYS = (
    "geom_size geom_rbound geom_aabb geom_pos geom_rgba geom_matid geom_friction site_pos site_size light_diffuse "
    "light_ambient light_specular light_dir cam_pos cam_quat cam_mode mat_texid mat_rgba bvh_aabb mesh_vert mesh_pos "
    "mesh_scale"
).split()


def build_spec() -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_string(XML)
    add_texture_pool(spec, "table_mat", procedural_textures(4, size=16, seed=0), prefix="pool")
    return spec


def make_scene() -> tuple[mujoco.MjModel, mujoco.MjData]:
    model = build_spec().compile()
    model.vis.quality.shadowsize = 0
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def make(name: str, **kw):
    """Every factor with this scene's targets."""
    targets = {
        "object_size": ("obj",),
        "object_colour": ("obj",),
        "lighting": (),
        "friction": (["obj", "table"],),
        "camera_pose": ("front",),
        "table_texture": ("table",),
    }[name]
    if name == "table_texture":
        kw = {"pool_train": POOL[:2], "pool_eval": POOL[2:], **kw}
    return make_factor(name, *targets, **kw)


def snapshot(model: mujoco.MjModel) -> dict[str, np.ndarray]:
    out = {k: getattr(model, k).copy() for k in ARRAYS}
    for k in ("diffuse", "ambient", "specular"):
        out[f"headlight_{k}"] = np.array(getattr(model.vis.headlight, k))
    return out


def assert_same(a: dict, b: dict) -> None:
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def render(renderer: mujoco.Renderer, data: mujoco.MjData, camera: str = "front") -> np.ndarray:
    renderer.update_scene(data, camera)
    return renderer.render().astype(int)


def test_each_visual_factor_changes_the_pixels_and_restore_brings_them_back():
    model, data = make_scene()
    renderer = mujoco.Renderer(model, 32, 32)
    base = render(renderer, data)
    values = {
        "object_colour": {"hue": 0.6, "saturation": 1.0, "hsv_value": 1.0},
        "lighting": {"brightness": 0.3, "dir_angle_deg": 30.0, "dir_phase_deg": 0.0},
        "camera_pose": {"azimuth_deg": 15.0, "elevation_deg": 15.0, "radius_frac": 0.08},
        "table_texture": {"texture": POOL[2]},
    }
    for name, value in values.items():
        factor = make(name).bind(model, data)
        factor.apply(model, data, value)
        sync_render_context(renderer, model)  # the texture table is copied into the context when it is made
        assert np.abs(render(renderer, data) - base).mean() > 1.0, name
        factor.restore(model, data)
        sync_render_context(renderer, model)
        np.testing.assert_array_equal(render(renderer, data), base, err_msg=name)
    renderer.close()


def test_size_and_friction_change_the_physics_parameters():
    model, data = make_scene()
    nominal = snapshot(model)
    assert data.ncon == 0
    size = ObjectSize("obj").bind(model, data)
    value = size.apply(model, data, {"scale": 1.2})
    box, ball, tet, col, wedge = (model.geom(n).id for n in ("obj_box", "obj_ball", "obj_tet", "obj_col", "obj_wedge"))
    for g in (box, ball, col, wedge):
        np.testing.assert_allclose(model.geom_size[g], nominal["geom_size"][g] * 1.2)
        np.testing.assert_allclose(model.geom_rbound[g], nominal["geom_rbound"][g] * 1.2)  # rbound follows size
        np.testing.assert_allclose(model.geom_aabb[g], nominal["geom_aabb"][g] * 1.2)
        np.testing.assert_allclose(model.geom_pos[g], nominal["geom_pos"][g] * 1.2)  # parts stay attached
    np.testing.assert_allclose(model.site_pos[model.site("handle").id], [0, 0.048, 0])
    for k in ("geom_size", "geom_pos", "geom_rbound", "geom_aabb"):  # its mesh is the table's too: left nominal
        np.testing.assert_array_equal(getattr(model, k)[tet], nominal[k][tet])
    assert value == {
        "scale": 1.2,
        "mesh_geoms": ["obj_wedge"],
        "shared_meshes": ["tet"],
        "unscaled_geoms": ["obj_tet"],
    }
    table = model.geom("table_top").id
    np.testing.assert_array_equal(model.geom_size[table], nominal["geom_size"][table])
    # the collision midphase's boxes (in the body's inertial frame) grow too: the bigger box now touches the table
    assert data.ncon > 0
    b = model.body("obj").id
    leaf = next(
        j
        for j in range(model.body_bvhadr[b], model.body_bvhadr[b] + model.body_bvhnum[b])
        if model.bvh_nodeid[j] == col
    )
    corners = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T * model.geom_size[col]
    world = data.geom_xpos[col] + corners @ data.geom_xmat[col].reshape(3, 3).T
    local = (world - data.xipos[b]) @ data.ximat[b].reshape(3, 3)
    centre, half = model.bvh_aabb[leaf, :3], model.bvh_aabb[leaf, 3:]
    assert np.all(np.abs(local - centre) <= half + 1e-9)
    np.testing.assert_allclose(np.abs(local - centre).max(0), half, atol=1e-9)  # and tightly

    friction = Friction(["obj", "table"]).bind(model, data)
    friction.apply(model, data, {"scale": 2.0})
    collide = [model.geom(n).id for n in ("table_top", "deco", "obj_box", "obj_tet", "obj_col")]
    np.testing.assert_allclose(model.geom_friction[collide, 0], nominal["geom_friction"][collide, 0] * 2)
    np.testing.assert_array_equal(model.geom_friction[collide, 1:], nominal["geom_friction"][collide, 1:])
    np.testing.assert_array_equal(model.geom_friction[ball], nominal["geom_friction"][ball])  # not a collision geom
    friction.restore(model, data)
    all_three = Friction("obj", torsional_rolling=True).bind(model, data)
    all_three.apply(model, data, {"scale": 0.5})
    np.testing.assert_allclose(model.geom_friction[box], nominal["geom_friction"][box] * 0.5)


def test_colour_leaves_hidden_geoms_and_materials_alone():
    model, data = make_scene()
    nominal = snapshot(model)
    ObjectColour("obj").apply(model, data, {"hue": 0.1, "saturation": 0.8, "hsv_value": 0.9})
    col = model.geom("obj_col").id
    np.testing.assert_array_equal(model.geom_rgba[col], nominal["geom_rgba"][col])  # group 3: not rendered
    np.testing.assert_array_equal(model.mat_rgba, nominal["mat_rgba"])
    np.testing.assert_array_equal(model.geom_matid, nominal["geom_matid"])
    assert not np.array_equal(model.geom_rgba[model.geom("obj_box").id], nominal["geom_rgba"][0])


@pytest.mark.parametrize("name", FACTOR_ORDER)
def test_the_same_seed_repeats_values_and_arrays_another_differs(name):
    runs = []
    for seed in (3, 3, 4):
        model, data = make_scene()
        factor = make(name, seed=seed, split="eval").bind(model, data)
        values = [factor.apply(model, data) for _ in range(3)]
        runs.append((values, snapshot(model)))
    assert runs[0][0] == runs[1][0]
    assert_same(runs[0][1], runs[1][1])
    assert runs[0][0] != runs[2][0]


@pytest.mark.parametrize("name", FACTOR_ORDER)
def test_evaluation_spaces_are_disjoint_from_training(name):
    train, evaluation = make(name, seed=0), make(name, seed=1, split="eval")
    assert set(train.train_space) == set(evaluation.eval_space)
    for key, space in train.train_space.items():
        assert space.disjoint(evaluation.eval_space[key]), key
    for _ in range(300):
        a, b = train.sample(), evaluation.sample()
        for key, space in train.train_space.items():
            assert space.contains(a[key]) and not space.contains(b[key]), (key, a[key], b[key])
            assert evaluation.eval_space[key].contains(b[key])
        for key, space in train.shared_space.items():
            assert space.contains(a[key]) and space.contains(b[key])


def test_declared_intervals_and_overlap_errors():
    size = ObjectSize("obj")
    assert str(size.train_space["scale"]) == "[0.85, 1.15]"
    assert str(size.eval_space["scale"]) == "[0.7, 0.85) ∪ (1.15, 1.3]"  # touching ends are opened
    assert str(Lighting().eval_space["brightness"]) == "[0.25, 0.6) ∪ (1.4, 1.8]"
    assert str(CameraPose("front").eval_space["azimuth_deg"]) == "[-20, -10) ∪ (10, 20]"
    assert Range.of((0.0, 1.0)).disjoint(Range.of([Interval(1.0, 2.0, lo_open=True)]))
    assert not Range.of((0.0, 1.0)).disjoint(Range.of((1.0, 2.0)))
    # hue wraps: an eval range ending at 1.0 must not include red when train starts at 0.0
    colour = ObjectColour("obj", train_hue=(0.0, 0.5), eval_hue=(0.5, 1.0))
    assert not colour.eval_space["hue"].contains(1.0) and not colour.eval_space["hue"].contains(0.5)
    with pytest.raises(ConfigError, match="overlaps"):
        ObjectSize("obj", eval_scale=(1.1, 1.3))
    with pytest.raises(ConfigError, match="overlaps"):
        TableTexture("table", pool_train=POOL[:2], pool_eval=POOL[1:])
    with pytest.raises(ConfigError, match="split"):
        Friction("obj", split="test")
    assert Pool(("a", "b")).disjoint(Pool(("c",)))


def test_composing_equals_applying_one_by_one_twice_equals_once_and_restore_is_nominal():
    model, data = make_scene()
    nominal = snapshot(model)
    fs = FactorSet([make(n) for n in reversed(FACTOR_ORDER)], seed=11).bind(model, data)
    assert fs.names == list(FACTOR_ORDER)
    values = fs.apply(model, data)
    composed = snapshot(model)
    assert values == fs.values() and set(values) == set(FACTOR_ORDER)

    other, other_data = make_scene()
    one_by_one = {}
    for name in FACTOR_ORDER:
        one_by_one[name] = make(name, seed=factor_seed(11, name)).apply(other, other_data)
    assert one_by_one == values
    assert_same(composed, snapshot(other))

    # a set with fewer factors draws the same values for those it keeps
    subset = FactorSet([make("lighting"), make("camera_pose")], seed=11).bind(*make_scene())
    assert subset.sample() == {n: {k: values[n][k] for k in make(n).space} for n in ("lighting", "camera_pose")}

    fs.apply(model, data, values)  # applying a value again is relative to nominal, not compounding
    assert_same(composed, snapshot(model))
    fs.restore(model, data)
    assert_same(nominal, snapshot(model))
    assert all(v == {} for v in fs.values().values())


def test_camera_pose_values_invert_the_factor_for_a_measured_camera():
    """A camera moved by the factor, measured from its position alone, gives the factor's values back."""
    model, data = make_scene()
    cam = CameraPose("front", target=[0.0, 0.0, 0.07], split="eval", seed=4).bind(model, data)
    idx = model.camera("front").id
    p0 = data.cam_xpos[idx].copy()
    for _ in range(5):
        value = cam.apply(model, data)
        got = camera_pose_values(p0, data.cam_xpos[idx], value["target"])
        for key in ("azimuth_deg", "elevation_deg", "radius_frac"):
            assert got[key] == pytest.approx(value[key], abs=1e-9), key
    cam.restore(model, data)


def test_camera_pose_keeps_the_target_on_the_optical_axis():
    model, data = make_scene()
    cases = [
        CameraPose("front", target=[0.0, 0.0, 0.07], split="eval", seed=0),
        CameraPose("front", distance="obj", seed=1),
        CameraPose("side", seed=2),  # parent is a rotated body, not the world; default 1 m look-at point
    ]
    assert model.cam_bodyid[model.camera("side").id] > 0
    for cam in cases:
        cam.bind(model, data)
        idx = model.camera(cam.camera).id
        p0, r0 = data.cam_xpos[idx].copy(), data.cam_xmat[idx].reshape(3, 3).copy()
        for _ in range(5):
            value = cam.apply(model, data)
            target = np.array(value["target"])
            rel = data.cam_xmat[idx].reshape(3, 3).T @ (target - data.cam_xpos[idx])
            assert np.abs(rel[:2]).max() < 1e-6 and rel[2] < 0, rel
            r = np.linalg.norm(p0 - target) * (1 + value["radius_frac"])
            np.testing.assert_allclose(np.linalg.norm(target - data.cam_xpos[idx]), r, rtol=1e-9)
        if cam.target is None:  # no perturbation gives the nominal pose back, roll included
            cam.apply(model, data, {"azimuth_deg": 0.0, "elevation_deg": 0.0, "radius_frac": 0.0})
            np.testing.assert_allclose(data.cam_xpos[idx], p0, atol=1e-9)
            np.testing.assert_allclose(data.cam_xmat[idx].reshape(3, 3), r0, atol=1e-9)
        cam.restore(model, data)


def mesh_rows(model: mujoco.MjModel, name: str) -> tuple[slice, slice]:
    """The rows of mesh `name` in mesh_vert and in bvh_aabb."""
    m = model.mesh(name).id
    return (
        slice(model.mesh_vertadr[m], model.mesh_vertadr[m] + model.mesh_vertnum[m]),
        slice(model.mesh_bvhadr[m], model.mesh_bvhadr[m] + model.mesh_bvhnum[m]),
    )


def test_object_size_scales_its_own_meshes_in_place_and_restores_them_exactly():
    model, data = make_scene()
    nominal = snapshot(model)
    size = ObjectSize("obj", split="eval").bind(model, data)
    wedge, tet, deco = (model.geom(n).id for n in ("obj_wedge", "obj_tet", "deco"))
    (verts, bvh), (tet_verts, tet_bvh) = mesh_rows(model, "wedge"), mesh_rows(model, "tet")
    for s in (0.75, 1.3):
        size.apply(model, data, {"scale": s})
        np.testing.assert_allclose(model.mesh_vert[verts], nominal["mesh_vert"][verts] * s, rtol=1e-6)
        np.testing.assert_allclose(model.bvh_aabb[bvh], nominal["bvh_aabb"][bvh] * s, rtol=1e-12)
        for k in ("geom_pos", "geom_size", "geom_aabb", "geom_rbound"):
            np.testing.assert_allclose(getattr(model, k)[wedge], nominal[k][wedge] * s, rtol=1e-12, err_msg=k)
        m = model.mesh("wedge").id
        np.testing.assert_allclose(model.mesh_pos[m], nominal["mesh_pos"][m] * s, rtol=1e-12)
        # the shared mesh and the table's geom that also uses it keep their size
        np.testing.assert_array_equal(model.mesh_vert[tet_verts], nominal["mesh_vert"][tet_verts])
        np.testing.assert_array_equal(model.bvh_aabb[tet_bvh], nominal["bvh_aabb"][tet_bvh])
        for k in ("geom_pos", "geom_aabb", "geom_rbound"):
            np.testing.assert_array_equal(getattr(model, k)[[tet, deco]], nominal[k][[tet, deco]], err_msg=k)
    assert model.opt.disableflags == 0  # the midphase stays on
    size.restore(model, data)
    assert_same(nominal, snapshot(model))  # bit for bit
    with pytest.raises(ConfigError, match="bind"):
        ObjectSize("obj").upload_meshes(None)
    with pytest.raises(ConfigError, match="Renderer"):
        size.upload_meshes(object())


def test_upload_meshes_gives_an_earlier_renderer_the_scaled_vertices():
    model, data = make_scene()
    model.vis.global_.offwidth = model.vis.global_.offheight = 96
    size = ObjectSize("obj").bind(model, data)
    early = mujoco.Renderer(model, 96, 96)
    base = render(early, data)  # made and used at the nominal size
    size.apply(model, data, {"scale": 1.3})
    stale = render(early, data)
    fresh_renderer = mujoco.Renderer(model, 96, 96)
    fresh = render(fresh_renderer, data)
    assert np.abs(stale - fresh).sum() > 0  # the early renderer still draws the nominal wedge
    size.upload_meshes(early)
    np.testing.assert_array_equal(render(early, data), fresh)
    size.restore(model, data)
    size.upload_meshes(early)
    np.testing.assert_array_equal(render(early, data), base)
    early.close()
    fresh_renderer.close()


# An object on a support, for the ground truth: a convex mesh and a box, both off the body origin and turned.
WEDGE = "0 0 0  0.06 0 0  0 0.04 0  0 0 0.03  0.06 0.04 0.01  0.02 0.01 0.045"
REST_XML = """
<mujoco>
  <asset><mesh name="wedge" vertex="{wedge}"/></asset>
  <worldbody>
    {support}
    <body name="obj" pos="0.02 -0.01 {z}" euler="20 -35 50">
      <freejoint/>
      <geom name="obj_box" type="box" size="0.015 0.02 0.01" pos="0.03 0.01 0.02" euler="0 10 30"/>
      <geom name="obj_wedge" type="mesh" mesh="wedge" pos="-0.01 0.02 -0.03" euler="15 5 -20"/>
    </body>
  </worldbody>
</mujoco>
"""
SUPPORTS = {
    "plane": ('<geom name="support" type="plane" size="1 1 0.1"/>', 0.0),
    "box": ('<body name="table" pos="0 0 0.1"><geom name="support" type="box" size="0.3 0.3 0.02"/></body>', 0.12),
}


def rest_spec(support: str, z: float, scale: float = 1.0, inertial: tuple | None = None) -> mujoco.MjSpec:
    """The resting scene as a fresh MjSpec; with `scale`, the object compiled at that size (mesh scale, geom pos and
    box size) with `inertial` (mass, ipos, iquat, inertia) made explicit, so its inertial frame stays nominal."""
    spec = mujoco.MjSpec.from_string(REST_XML.format(wedge=WEDGE, support=SUPPORTS[support][0], z=z))
    body = spec.body("obj")
    if inertial is not None:
        body.explicitinertial = True
        body.mass, body.ipos, body.iquat, body.inertia = inertial
    if scale != 1.0:
        spec.mesh("wedge").scale = np.asarray(spec.mesh("wedge").scale) * scale
        for g in body.geoms:
            g.pos = np.asarray(g.pos) * scale
            if g.type == mujoco.mjtGeom.mjGEOM_BOX:
                g.size = np.asarray(g.size) * scale
    return spec


def wedge_bottom(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    g = model.geom("obj_wedge").id
    verts, _ = mesh_rows(model, "wedge")
    return float((data.geom_xpos[g] + model.mesh_vert[verts] @ data.geom_xmat[g].reshape(3, 3).T)[:, 2].min())


def contacts(data: mujoco.MjData) -> list[tuple]:
    found = [(tuple(c.geom), c.dist, c.pos.copy(), c.frame.copy()) for c in data.contact[: data.ncon]]
    return sorted(found, key=lambda c: (c[0], tuple(np.round(c[2], 6))))  # by pair and position, not solver order


def assert_same_contacts(model, data, truth, truth_data, heights) -> int:
    """Drop the object's free joint to each height in both models; the same contacts at each. Poses with contacts."""
    touching = 0
    for z in heights:
        for m, d in ((model, data), (truth, truth_data)):
            d.qpos[:] = m.qpos0
            d.qpos[2] = z
            mujoco.mj_forward(m, d)
        got, want = contacts(data), contacts(truth_data)
        assert [c[0] for c in got] == [c[0] for c in want], z
        for (_, dist, pos, frame), (_, dist_t, pos_t, frame_t) in zip(got, want):
            assert abs(dist - dist_t) < 1e-8, z
            np.testing.assert_allclose(pos, pos_t, atol=1e-8, err_msg=str(z))
            np.testing.assert_allclose(frame, frame_t, atol=1e-6, err_msg=str(z))
        touching += bool(want)
    return touching


@pytest.mark.parametrize("support", list(SUPPORTS))
@pytest.mark.parametrize("scale", [0.8, 1.25])
def test_scaled_in_place_collides_like_a_model_compiled_at_that_scale(support, scale):
    # The ground truth is a fresh MjSpec compiled with the mesh scaled: compiling a spec that was compiled before
    # keeps its nominal mesh BVH and, when shrinking, its nominal geom aabb (MuJoCo 3.3.0).
    probe = rest_spec(support, 0.3).compile()
    probe_data = mujoco.MjData(probe)
    mujoco.mj_forward(probe, probe_data)
    z = 0.3 + SUPPORTS[support][1] - wedge_bottom(probe, probe_data)  # the wedge's lowest corner on the support
    model = rest_spec(support, z).compile()
    data = mujoco.MjData(model)
    b = model.body("obj").id
    inertial = (model.body_mass[b], model.body_ipos[b].copy(), model.body_iquat[b].copy(), model.body_inertia[b].copy())
    truth = rest_spec(support, z, scale, inertial).compile()

    ObjectSize("obj").bind(model, data).apply(model, data, {"scale": scale})
    for k in ("geom_pos", "geom_size", "geom_aabb", "geom_rbound", "mesh_pos", "mesh_vert"):
        np.testing.assert_allclose(getattr(model, k), getattr(truth, k), rtol=0, atol=1e-8, err_msg=k)
    # every BVH box: the body's (midphase, in the inertial frame) and the mesh's (in the mesh frame)
    for k in ("bvh_child", "bvh_nodeid", "body_bvhadr", "mesh_bvhadr"):
        np.testing.assert_array_equal(getattr(model, k), getattr(truth, k), err_msg=k)
    np.testing.assert_allclose(model.bvh_aabb, truth.bvh_aabb, rtol=0, atol=1e-8)

    # the same contacts from 2 cm in the support to 2 cm above, through the midphase (the body has two geoms)
    heights = z + np.linspace(-0.02, 0.02, 21)
    touching = assert_same_contacts(model, data, truth, mujoco.MjData(truth), heights)
    assert 0 < touching < len(heights)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MIDPHASE)  # and without it
    assert assert_same_contacts(model, data, truth, mujoco.MjData(truth), heights) == touching


CUBOID = " ".join(f"{x} {y} {z}" for x in (-0.02, 0.02) for y in (-0.015, 0.015) for z in (-0.01, 0.01))
ALIGNED_XML = """
<mujoco>
  <asset><mesh name="cuboid" vertex="{cuboid}" scale="{s} {s} {s}"/></asset>
  <worldbody>
    <geom name="floor" type="plane" size="1 1 0.1"/>
    <body name="obj" pos="0 0 0.2">
      <freejoint/>
      <inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 2e-4 3e-4"/>
      <geom name="obj_box" type="box" size="{box} {box} {box}" pos="{box_x} 0 {box_z}"/>
      <geom name="obj_cuboid" type="mesh" mesh="cuboid" pos="{mesh_x} 0 {mesh_z}"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_the_midphase_finds_the_contacts_only_the_scaled_mesh_makes():
    # Box-aligned parts, so the body's BVH boxes are tight: a mesh leaf left at its nominal size would let the
    # midphase cull every contact while the body is 4-5 cm above the floor, where only the scaled cuboid reaches.
    def aligned(s: float) -> mujoco.MjModel:
        sizes = {"box": 0.01, "box_x": 0.03, "box_z": 0.02, "mesh_x": -0.02, "mesh_z": -0.03}
        return mujoco.MjModel.from_xml_string(
            ALIGNED_XML.format(cuboid=CUBOID, s=s, **{k: v * s for k, v in sizes.items()})
        )

    model, truth = aligned(1.0), aligned(1.25)
    data = mujoco.MjData(model)
    ObjectSize("obj").bind(model, data).apply(model, data, {"scale": 1.25})
    np.testing.assert_allclose(model.bvh_aabb, truth.bvh_aabb, rtol=0, atol=1e-8)
    heights = np.linspace(0.035, 0.055, 21)  # mm steps; the cuboid's bottom is 5 cm below the body (4 nominally)
    assert assert_same_contacts(model, data, truth, mujoco.MjData(truth), heights) == 15  # 10 of them in 4-5 cm


def test_unknown_targets_raise_config_errors_that_name_them():
    model, data = make_scene()
    cases = [
        (ObjectSize("vase"), "'vase'", "obj"),
        (Friction(["obj", "counter"]), "'counter'", "table"),
        (CameraPose("overhead"), "'overhead'", "front"),
        (Lighting(["sun"]), "'sun'", "key"),
        (TableTexture("desk", pool_train=POOL[:1], pool_eval=POOL[1:]), "'desk'", "table_top"),
        (TableTexture("table", pool_train=["marble"], pool_eval=POOL[1:]), "marble", "pool_0"),
    ]
    for factor, missing, known in cases:
        with pytest.raises(ConfigError) as err:
            factor.bind(model, data)
        assert missing in str(err.value) and known in str(err.value), str(err.value)
    with pytest.raises(ConfigError, match="weather"):
        make_factor("weather")
    with pytest.raises(ConfigError, match="once"):
        FactorSet([make("lighting"), make("lighting")])
    with pytest.raises(ConfigError, match="another MjModel"):
        make("friction").bind(model, data).apply(*make_scene())


def test_procedural_textures_and_the_texture_pool():
    images = procedural_textures(6, size=16, seed=5)
    assert len(images) == 6 and all(im.shape == (16, 16, 3) and im.dtype == np.uint8 for im in images)
    assert all(np.array_equal(a, b) for a, b in zip(images, procedural_textures(6, size=16, seed=5)))
    assert len({im.tobytes() for im in images}) == 6
    model, _ = make_scene()
    tex = model.texture("pool_1").id
    adr = model.tex_adr[tex]
    stored = model.tex_data[adr : adr + 16 * 16 * 3].reshape(16, 16, 3)
    np.testing.assert_array_equal(stored, procedural_textures(4, size=16, seed=0)[1])
    with pytest.raises(ConfigError, match="no material"):
        add_texture_pool(build_spec(), "marble_mat", images)
    with pytest.raises(ConfigError, match="already has"):
        add_texture_pool(build_spec(), "table_mat", images, prefix="pool")
