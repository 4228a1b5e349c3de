"""State observations: the privileged-state channel, its refusals, a state policy's training, checkpoint and ONNX."""

import numpy as np
import pytest
import torch

from distill.export import export_policy
from fame.checkpoint import load_policy, read_config
from fame.cli import main as train_main
from fame.data.dataset import EpisodeArrays
from fame.data.episode import EpisodeMeta, EpisodeWriter, read_episode
from fame.errors import ConfigError, DatasetError
from fame.models.policy import DiffusionPolicy, PolicyConfig
from fame.runtime import ENCODER_GRAPH, load_runtime

S = 5  # the state's size in these episodes


def _episode(path, steps=24, state=True, seed=0):
    """An episode whose action is a function of its state (a target, fixed per episode): dx = state[0] / 10."""
    rng = np.random.default_rng(seed)
    meta = EpisodeMeta(task="t", robot="synthetic", camera="top", extra={"state": {"source": "test", "size": S}})
    target = np.zeros(S)
    target[0] = rng.uniform(-1, 1)  # the rest of the state stays put: the query points below lie in the data
    with EpisodeWriter(path, meta) as w:
        for t in range(steps):
            s = target.astype(np.float32)
            s[0] += rng.normal(0, 0.01)
            action = np.array([s[0] / 10, 0.0, 0.0, -1.0], np.float32)
            w.add_step(t * 100_000_000, np.zeros((8, 8, 3), np.uint8), np.full(4, 0.1 * t, np.float32), action,
                       state=s if state else None)  # fmt: skip
    return path


def test_the_state_channel_round_trips_and_aligns_with_the_frames(tmp_path):
    ep = read_episode(_episode(tmp_path / "a.mcap"))
    assert ep.state is not None and ep.state.shape == (24, S)
    np.testing.assert_allclose(ep.actions[:, 0], ep.state[:, 0] / 10, atol=1e-7)  # the state of each step, in order
    assert read_episode(_episode(tmp_path / "b.mcap", state=False)).state is None


def test_episodes_without_state_are_refused_for_a_state_policy_not_zero_filled(tmp_path):
    _episode(tmp_path / "d" / "episode_0000.mcap")
    _episode(tmp_path / "d" / "episode_0001.mcap", state=False)
    data = EpisodeArrays.load(tmp_path / "d")
    assert data.states is None
    with pytest.raises(DatasetError, match="1 of 2 episodes recorded no simulator state"):
        data.require_state()


def test_the_phases_refuse_a_state_only_policy_before_training(tmp_path):
    from fame.pipeline import PhaseConfig, StepTimings, run_phases
    from fame.train import TrainConfig

    with pytest.raises(ConfigError, match="image\\+state"):
        run_phases(
            PolicyConfig(obs="state"), tmp_path, ["lighting"], TrainConfig(), PhaseConfig(), StepTimings(tmp_path)
        )
    assert not (tmp_path / "warmup").exists()


def test_a_state_policy_has_no_encoder_and_refuses_a_missing_state():
    with pytest.raises(ConfigError, match="state_dim"):
        DiffusionPolicy(PolicyConfig(obs="state", down_dims=(16, 32)))
    with pytest.raises(ConfigError, match="adapters"):
        PolicyConfig(obs="state", state_dim=S, mode="moe", factors=["lighting"])
    policy = DiffusionPolicy(PolicyConfig(obs="state", state_dim=S, down_dims=(16, 32)))
    assert policy.encoder is None and policy.feature_dim == 0
    with pytest.raises(ConfigError, match="lack \\['state'\\]"):
        policy.predict_action({"proprio": torch.zeros(1, 2, 4)})


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("state")
    for i in range(3):
        _episode(root / "demos" / f"episode_{i:04d}.mcap", seed=i)
    out = str(root / "policy")
    code = train_main(["baseline", "--obs", "state", "--data", str(root / "demos"), "--out", out, "--epochs", "2",
                       "--batch-size", "16", "--down-dims", "16", "32", "--inference-steps", "4"])  # fmt: skip
    assert code == 0
    return root / "policy"


def test_fame_train_baseline_obs_state_records_the_state_and_info_shows_it(trained, capsys):
    c = read_config(trained)
    assert (c.obs, c.state_dim, c.state_source) == ("state", S, "test") and c.state_stats is not None
    assert c.encoder_weights_source.startswith("none")
    assert train_main(["info", str(trained)]) == 0
    assert '"obs": "state"' in capsys.readouterr().out


def test_the_runtime_conditions_the_head_as_training_did(trained, monkeypatch):
    # A train/inference mismatch (order, normalisation, which frames) would be invisible in the loss: compare the
    # condition the sampler receives with the one compute_loss builds from the same (normalised) observation.
    policy = load_policy(trained)
    state, proprio = torch.rand(1, 2, S), torch.rand(1, 2, 4)
    seen = {}

    def sample(cond, *args):
        seen["cond"] = cond
        return torch.zeros(1, policy.config.pred_horizon, policy.config.action_dim)

    monkeypatch.setattr(policy, "sample_normalised", sample)
    policy.predict_action({"proprio": proprio, "state": state})
    trained_cond = policy.condition(None, policy.proprio_norm.normalize(proprio), policy.state_norm.normalize(state))
    torch.testing.assert_close(seen["cond"], trained_cond)
    # The state is in it: two states give two conditions (the head sees where things are).
    other = policy.condition(None, policy.proprio_norm.normalize(proprio), policy.state_norm.normalize(state + 1))
    assert not torch.allclose(trained_cond, other)


def test_a_state_policy_exports_without_an_encoder_and_matches_pytorch(trained, tmp_path):
    import shutil

    shutil.copytree(trained, tmp_path / "p")
    result = export_policy(tmp_path / "p")
    assert result.parity.noise < 1e-4 and result.parity.chunk < 5e-3 and not (tmp_path / "p" / ENCODER_GRAPH).exists()
    onnx = load_runtime(tmp_path / "p", "onnx")
    obs = {"proprio": torch.full((1, 2, 4), 0.5), "state": torch.rand(1, 2, S)}
    a = onnx.predict_action(obs, generator=torch.Generator().manual_seed(1))
    b = load_policy(trained).predict_action(obs, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, atol=1e-4, rtol=0)
