"""The evaluation protocol on the real Meta-World wrapper, with a tiny untrained policy and short episodes."""

import dataclasses

import cv2
import numpy as np
import pytest
import torch

from fame.checkpoint import save_policy
from fame.data.normalize import MinMaxNormalizer
from fame.errors import ConfigError
from fame.evaluate import EvalConfig, evaluate, factors_of_env, write_results
from fame.models.policy import DiffusionPolicy
from fame.sim.metaworld import FACTOR_NAMES
from fame.stats import format_rate, wilson_interval
from tests.conftest import tiny_policy_config


@pytest.fixture(scope="module")
def moe_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    policy = DiffusionPolicy(tiny_policy_config(image_size=(32, 32), camera="corner", num_inference_steps=2))
    ones = np.ones(4, np.float32)
    policy.set_normalizers(MinMaxNormalizer(-0.5 * ones, 0.5 * ones), MinMaxNormalizer(-ones, ones))
    for f in FACTOR_NAMES:
        policy.add_factor(f)
    policy.config.mode = "moe"
    policy.moe.reset_gate()
    return save_policy(policy, tmp_path_factory.mktemp("eval") / "moe")


def test_test_environments_vary_one_to_five_factors():
    assert [len(factors_of_env(i)) for i in range(1, 6)] == [1, 2, 3, 4, 5]
    assert factors_of_env(5) == FACTOR_NAMES
    with pytest.raises(ConfigError, match="numbered"):
        EvalConfig(envs=(0, 6))


def test_evaluation_reports_per_environment_and_is_reproducible(moe_checkpoint, tmp_path):
    cfg = EvalConfig(task="handle-pull-v3", episodes=1, envs=(1, 3), max_steps=12, progress=False)
    # One worker runs in this process, two in spawned processes: the same episodes either way.
    a, b = evaluate(moe_checkpoint, cfg), evaluate(moe_checkpoint, dataclasses.replace(cfg, workers=2))
    assert set(a["per_env"]) == {"1", "3"}
    for env in a["per_env"].values():
        assert env["success_rate"] in (0.0, 1.0) and env["mean_steps"] <= 12
        assert env["episodes"] == 1 and env["successes"] == env["success_rate"]
        assert env["ci95"] == list(wilson_interval(env["successes"], 1))  # 0/1: (0, 0.79), 1/1: (0.21, 1)
        assert abs(sum(env["gate_weights"]) - 1) < 1e-5
    assert a["episodes_total"] == 2 and a["average_ci95"] == list(wilson_interval(a["successes"], 2))
    first = next(e for e in a["episodes"] if e["env"] == "3")
    assert set(first["factors"]) == {"object_size", "object_colour", "lighting"}  # eval ranges of the first 3
    assert a["episodes"] == b["episodes"]  # a fixed evaluation seed: the same test episodes every time
    assert evaluate(moe_checkpoint, cfg)["episodes"] == a["episodes"]
    json_path, md_path = write_results(a, tmp_path)
    assert json_path.is_file() and "env 3 (3 f.)" in md_path.read_text()
    env3 = a["per_env"]["3"]
    assert f"| {format_rate(env3['successes'], 1)} |" in md_path.read_text()  # e.g. "0 (0/1, 0-79)"
    assert "without pretrained weights" in md_path.read_text()


def test_a_named_factor_subset_and_the_training_ranges(moe_checkpoint):
    cfg = EvalConfig(episodes=1, factors=("camera_pose", "lighting"), split="train", max_steps=8, progress=False)
    r = evaluate(moe_checkpoint, cfg)
    assert list(r["per_env"]) == ["lighting+camera_pose"]  # canonical order
    values = r["episodes"][0]["factors"]
    assert set(values) == {"lighting", "camera_pose"}
    from fame.factors import Lighting

    assert Lighting(split="train").space["brightness"].contains(values["lighting"]["brightness"])
    assert r["split"] == "train"
    assert "lighting+camera_pose" in write_results(r, moe_checkpoint, "ablation")[1].read_text()
    with pytest.raises(ConfigError, match="--factors"):
        EvalConfig(factors=("texture",))
    with pytest.raises(ConfigError, match="split"):
        EvalConfig(split="test")


def test_cached_features_of_a_recorded_episode_equal_what_evaluation_computes(tmp_path):
    # One Meta-World episode through the real collection path (32x32 frames, JPEG in the file), a policy that sees
    # 28x28: the features training caches for each recorded frame must equal those evaluation computes from the same
    # state rendered live (the frame rendered at the training frames' size, then the one preprocessing).
    from fame.data.dataset import EpisodeArrays
    from fame.data.frames import ObservationWindow
    from fame.features import cached_features
    from fame.sim.collect import collect
    from fame.sim.metaworld import MetaWorldConfig, MetaWorldEnvFactor

    collect("handle-pull-v3", "D0", 1, tmp_path / "D0", image_size=(32, 32), progress=False)
    torch.manual_seed(0)
    policy = DiffusionPolicy(tiny_policy_config(image_size=(28, 28), camera="corner")).eval()
    data = EpisodeArrays.load(tmp_path / "D0", image_size=(28, 28))
    assert data.frame_size == (32, 32)
    cached = cached_features(policy.encoder, data, tmp_path / "cache", progress=False)

    env = MetaWorldEnvFactor(MetaWorldConfig(task="handle-pull-v3", image_size=data.frame_size))
    obs, _ = env.reset(seed=data.meta[0]["extra"]["attempt_seed"], options={"factors": ()})
    live, raw = [], []
    for action in data.actions:
        window = ObservationWindow(policy.config.image_size, policy.config.obs_horizon)
        window.add(obs["image"], obs["proprio"])
        live.append(window.batch()["image"][0, -1])
        raw.append(torch.from_numpy(cv2.resize(obs["image"], (28, 28), interpolation=cv2.INTER_AREA)).permute(2, 0, 1))
        obs, *_ = env.step(action)
    env.close()
    with torch.no_grad():
        evaluated = policy.encode(torch.stack(live)[:, None])[:, 0]
        unprocessed = policy.encode(torch.stack(raw)[:, None])[:, 0]
    np.testing.assert_array_equal(torch.stack(live).permute(0, 2, 3, 1).numpy(), data.images)  # the same pixels
    torch.testing.assert_close(evaluated, cached, rtol=0, atol=1e-5)
    assert (unprocessed - cached).abs().max() > 1e-3  # a raw render (no JPEG round trip) is not what training saw
