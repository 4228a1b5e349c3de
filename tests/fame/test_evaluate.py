"""The evaluation protocol on the real Meta-World wrapper, with a tiny untrained policy and short episodes."""

import numpy as np
import pytest
import torch

from fame.checkpoint import save_policy
from fame.data.normalize import MinMaxNormalizer
from fame.errors import ConfigError
from fame.evaluate import EvalConfig, evaluate, factors_of_env, write_results
from fame.models.policy import DiffusionPolicy
from fame.sim.metaworld import FACTOR_NAMES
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
    a, b = evaluate(moe_checkpoint, cfg), evaluate(moe_checkpoint, cfg)
    assert set(a["per_env"]) == {"1", "3"}
    for env in a["per_env"].values():
        assert env["success_rate"] in (0.0, 1.0) and env["mean_steps"] <= 12
        assert abs(sum(env["gate_weights"]) - 1) < 1e-5
    first = next(e for e in a["episodes"] if e["env"] == 3)
    assert set(first["factors"]) == {"object_size", "object_colour", "lighting"}  # eval ranges of the first 3
    assert a["episodes"] == b["episodes"]  # a fixed evaluation seed: the same test episodes every time
    json_path, md_path = write_results(a, tmp_path)
    assert json_path.is_file() and "env 3 (3 f.)" in md_path.read_text()
    assert "without pretrained weights" in md_path.read_text()
