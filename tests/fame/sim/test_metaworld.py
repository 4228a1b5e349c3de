"""MetaWorldEnvFactor: upright images, observations, seeding, factors and the scripted expert."""

import json

import mujoco
import numpy as np
import pytest

from fame.errors import ConfigError
from fame.sim.metaworld import FACTOR_NAMES, MetaWorldConfig, MetaWorldEnvFactor, object_roots

HW = (32, 32)


def make(**kw):
    return MetaWorldEnvFactor(MetaWorldConfig(**{"image_size": HW, **kw}))


@pytest.fixture(scope="module")
def standard():
    env = make()
    yield env
    env.close()


def test_config_errors_name_the_fix():
    with pytest.raises(ConfigError, match="handle-pull-v3"):
        MetaWorldEnvFactor(MetaWorldConfig(task="handle-pul-v3"))
    with pytest.raises(ConfigError, match="object_size"):
        MetaWorldConfig(factors=("colour",))
    with pytest.raises(ConfigError, match="500"):
        MetaWorldConfig(max_steps=501)
    with pytest.raises(ConfigError, match="corner"):
        make(camera="front")


def _marker_centroid(env, world_pos):
    """Row, column of a bright green sphere drawn at `world_pos` (the mocap body's invisible geom, recoloured)."""
    m, d = env.model, env.data
    g = int(np.flatnonzero(m.geom_bodyid == m.body("mocap").id)[0])
    m.geom_rgba[g] = (0.0, 1.0, 0.0, 1.0)
    m.geom_size[g, 0] = 0.03
    d.mocap_pos[0] = world_pos
    mujoco.mj_forward(m, d)
    img = env.render().astype(int)
    green = (img[..., 1] > img[..., 0] + 60) & (img[..., 1] > img[..., 2] + 60)
    assert green.sum() >= 3, "the marker is not in view"
    rows, cols = np.nonzero(green)
    return rows.mean(), cols.mean()


def test_images_are_upright_not_rotated_or_mirrored():
    # A 180-degree turn is the right fix for the corner camera (its up axis points below the horizon): in the image,
    # world-up must go up and the camera's right (forward x world-up) must go right. No flip fails the first check,
    # a vertical-only flip the second.
    env = make(image_size=(48, 48))
    try:
        env.reset(seed=0)
        m, d = env.model, env.data
        cam = m.camera("corner").id
        rot = d.cam_xmat[cam].reshape(3, 3)
        forward = -rot[:, 2]
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        p0 = d.cam_xpos[cam] + 0.9 * forward  # in mid-air in front of the scene: nothing occludes it
        r0, c0 = _marker_centroid(env, p0)
        r_up, c_up = _marker_centroid(env, p0 + 0.12 * np.array([0.0, 0.0, 1.0]))
        r_right, c_right = _marker_centroid(env, p0 + 0.12 * right)
        assert r_up < r0 - 4, (r0, r_up)
        assert c_right > c0 + 4, (c0, c_right)
        assert abs(c_up - c0) < 3 and abs(r_right - r0) < 3
    finally:
        env.close()


def test_observation_layout_and_seeding(standard):
    obs, info = standard.reset(seed=11)
    assert obs["image"].shape == (*HW, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (39,) and obs["state"].dtype == np.float64
    assert obs["proprio"].shape == (4,) and obs["proprio"].dtype == np.float32
    np.testing.assert_array_equal(obs["proprio"], obs["state"][:4].astype(np.float32))
    assert info["factors"] == {}
    assert standard.observation_space.contains(obs)

    other = make()
    try:
        again, _ = other.reset(seed=11)
        np.testing.assert_array_equal(again["state"], obs["state"])
        np.testing.assert_array_equal(again["image"], obs["image"])
        different, _ = other.reset(seed=12)
        assert not np.allclose(different["state"][4:7], obs["state"][4:7])  # the object moved
    finally:
        other.close()
    # without a seed: episodes follow cfg.seed, so two envs with the same seed agree and their episodes differ
    a, b = make(seed=3), make(seed=3)
    try:
        first_a, first_b = a.reset()[0], b.reset()[0]
        np.testing.assert_array_equal(first_a["state"], first_b["state"])
        np.testing.assert_array_equal(first_a["image"], first_b["image"])
        assert not np.array_equal(a.reset()[0]["state"], first_a["state"])
    finally:
        a.close()
        b.close()


def test_friction_varies_physics_and_restores(standard):
    nominal = standard.model.geom_friction.copy()
    env = make(factors=("friction",))
    try:
        _, info = env.reset(seed=5)
        scale = info["factors"]["friction"]["scale"]
        assert 0.5 <= scale <= 1.5 and list(info["factors"]) == ["friction"]
        changed = np.flatnonzero(~np.all(env.model.geom_friction == nominal, axis=1))
        bodies = {env.model.body(env.model.geom_bodyid[g]).name for g in changed}
        assert bodies == {"hdlprs", "handle_link", "tablelink"}
        np.testing.assert_allclose(env.model.geom_friction[changed, 0], nominal[changed, 0] * scale)
        _, info = env.reset(seed=6)
        assert info["factors"]["friction"]["scale"] != scale  # re-sampled at every reset
        _, info = env.reset(seed=5, options={"factors": ()})
        assert info["factors"] == {}
        np.testing.assert_array_equal(env.model.geom_friction, nominal)
    finally:
        env.close()


def test_camera_pose_moves_the_view_not_the_scene(standard):
    ref, _ = standard.reset(seed=4)
    env = make(factors=("camera_pose",))
    try:
        obs, info = env.reset(seed=4)
        assert set(info["factors"]["camera_pose"]) >= {"azimuth_deg", "elevation_deg", "radius_frac"}
        np.testing.assert_array_equal(obs["state"], ref["state"])
        assert np.abs(obs["image"].astype(int) - ref["image"]).mean() > 5
    finally:
        env.close()


def test_object_size_scales_meshes_in_place_and_restores():
    env = make(factors=("object_size",), split="eval")
    try:
        m = env.model
        mesh = m.mesh("handle_press_base").id
        verts = slice(m.mesh_vertadr[mesh], m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh])
        nominal = m.mesh_vert[verts].copy()
        ref = env.reset(seed=1, options={"factors": ()})[0]["image"]
        obs, info = env.reset(seed=1)
        s = info["factors"]["object_size"]["scale"]
        assert not 0.85 <= s <= 1.15  # eval range
        np.testing.assert_allclose(m.mesh_vert[verts], nominal * s, rtol=1e-6)
        value = info["factors"]["object_size"]
        assert "(mesh handle_press_base)" in " ".join(value["mesh_geoms"]) and value["shared_meshes"] == []
        assert value == json.loads(json.dumps(value))  # JSON-able, for the episode metadata
        assert not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_MIDPHASE  # the body BVHs are scaled instead
        assert not np.array_equal(obs["image"], ref)  # the renderer got the new vertices
        env.reset(seed=1, options={"factors": ()})
        np.testing.assert_array_equal(m.mesh_vert[verts], nominal)
    finally:
        env.close()


def test_all_factors_apply_then_restore_to_the_standard_model(standard):
    env = make(factors=tuple(reversed(FACTOR_NAMES)))
    try:
        assert env.cfg.factors == FACTOR_NAMES  # canonical order
        _, info = env.reset(seed=2)
        assert list(info["factors"]) == list(FACTOR_NAMES)
        env.reset(seed=2, options={"factors": ()})
        fields = ("geom_friction", "geom_rgba", "geom_size", "geom_pos", "site_pos", "mesh_vert", "light_diffuse")
        for name in (*fields, "geom_aabb", "geom_rbound", "bvh_aabb", "mesh_pos", "light_dir", "cam_pos", "cam_quat"):
            np.testing.assert_array_equal(getattr(env.model, name), getattr(standard.model, name), err_msg=name)
        assert env.model.opt.disableflags == standard.model.opt.disableflags
    finally:
        env.close()


def test_object_rule_per_task(standard):
    assert object_roots(standard.model, "handle-pull-v3") == ["box"]
    assert standard.object_bodies == ["hdlprs", "handle_link"]
    with pytest.raises(ConfigError, match="top-level"):
        object_roots(standard.model, "handle-pull-v3", override=("handle_link",))


def test_scripted_expert_succeeds(standard):
    standard.reset(seed=0)
    for t in range(standard.cfg.max_steps):  # noqa: B007 (t is reported on failure)
        action = standard.expert_action()
        assert action.shape == (4,) and np.all(np.abs(action) <= 1)
        _, _, terminated, truncated, info = standard.step(action)
        assert not terminated
        if info["success"] or truncated:
            break
    assert info["success"], f"no success in {t + 1} steps"
