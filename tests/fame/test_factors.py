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

XML = """
<mujoco>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.1 0.1 0.1" rgb2="0.9 0.9 0.9" width="16" height="16"/>
    <texture name="plain" type="2d" builtin="flat" rgb1="0.2 0.6 0.2" width="16" height="16"/>
    <material name="table_mat" texture="grid" texrepeat="2 2"/>
    <material name="obj_mat" rgba="0.8 0.2 0.2 1"/>
    <mesh name="tet" vertex="0 0 0  0.05 0 0  0 0.03 0  0 0 0.02"/>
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
    "light_ambient light_specular light_dir cam_pos cam_quat cam_mode mat_texid mat_rgba bvh_aabb"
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
    box, ball, tet, col = (model.geom(n).id for n in ("obj_box", "obj_ball", "obj_tet", "obj_col"))
    for g in (box, ball, col):
        np.testing.assert_allclose(model.geom_size[g], nominal["geom_size"][g] * 1.2)
        np.testing.assert_allclose(model.geom_rbound[g], nominal["geom_rbound"][g] * 1.2)  # rbound follows size
        np.testing.assert_allclose(model.geom_aabb[g], nominal["geom_aabb"][g] * 1.2)
        np.testing.assert_allclose(model.geom_pos[g], nominal["geom_pos"][g] * 1.2)  # parts stay attached
    np.testing.assert_allclose(model.site_pos[model.site("handle").id], [0, 0.048, 0])
    for k in ("geom_size", "geom_pos", "geom_rbound"):  # a mesh ignores geom_size: left for scaled_model
        np.testing.assert_array_equal(getattr(model, k)[tet], nominal[k][tet])
    assert value["mesh_geoms"] == ["obj_tet"] and value["needs_scaled_model"] is True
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


def mesh_extents(model: mujoco.MjModel, mesh: int) -> np.ndarray:
    adr, num = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
    return np.ptp(model.mesh_vert[adr : adr + num], axis=0)


def obj_tet_mesh(model: mujoco.MjModel) -> int:
    return int(model.geom_dataid[model.geom("obj_tet").id])


def test_scaled_model_scales_the_meshes_and_caches_per_scale(tmp_path):
    spec = build_spec()
    nominal = spec.compile()
    size = ObjectSize("obj")
    big = size.scaled_model(spec, 1.2)
    tet, deco = big.geom("obj_tet").id, big.geom("deco").id
    np.testing.assert_allclose(mesh_extents(big, big.geom_dataid[tet]), mesh_extents(nominal, 0) * 1.2, rtol=1e-5)
    np.testing.assert_allclose(big.geom_pos[tet], nominal.geom_pos[tet] * 1.2, rtol=1e-5)
    np.testing.assert_allclose(mesh_extents(big, big.geom_dataid[deco]), mesh_extents(nominal, 0), rtol=1e-6)
    np.testing.assert_array_equal(big.geom_size[big.geom("obj_box").id], nominal.geom_size[nominal.geom("obj_box").id])
    assert big.nmesh == nominal.nmesh + 1  # the table's copy of the shared mesh keeps its size
    assert list(spec.mesh("tet").scale) == [1.0, 1.0, 1.0]  # the caller's spec stays nominal
    assert size.compiles == 1

    again = size.scaled_model(spec, 1.2004)  # same scale to 3 decimals: from the cache, as a fresh copy
    assert size.compiles == 1 and again is not big
    np.testing.assert_array_equal(again.mesh_vert, big.mesh_vert)
    size.scaled_model(spec, 0.9)
    assert size.compiles == 2

    data = mujoco.MjData(big)
    value = size.bind(big, data).apply(big, data, {"scale": 1.2})
    assert value["needs_scaled_model"] is False and value["mesh_scale"] == 1.2

    path = tmp_path / "scene.xml"
    path.write_text(XML)
    from_file = size.scaled_model(path, 0.8)
    np.testing.assert_allclose(
        mesh_extents(from_file, obj_tet_mesh(from_file)), mesh_extents(nominal, 0) * 0.8, rtol=1e-5
    )
    last = mujoco.MjModel.from_xml_string(XML)  # an MjModel works when it is the last one parsed from XML
    scaled = size.scaled_model(last, 1.1)
    np.testing.assert_allclose(mesh_extents(scaled, obj_tet_mesh(scaled)), mesh_extents(nominal, 0) * 1.1, rtol=1e-5)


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
    with pytest.raises(ConfigError, match="'vase'"):
        ObjectSize("vase").scaled_model(build_spec(), 1.1)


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
