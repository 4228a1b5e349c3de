"""Policy checkpoints: safetensors + JSON round trip, refusal of pickles and of mismatching configurations."""

import json

import pytest
import torch

from fame.checkpoint import load_policy, read_config, save_policy
from fame.errors import CheckpointError
from fame.models.policy import DiffusionPolicy
from fame.train import TrainConfig, train_phase
from tests.conftest import TINY_IMAGE, tiny_policy_config


@pytest.fixture(scope="module")
def moe_checkpoint(arrays, tmp_path_factory):
    """A tiny policy through all three phases, saved; returns (policy, directory)."""
    root = tmp_path_factory.mktemp("ckpt")
    cfg = TrainConfig(
        epochs=1, batch_size=16, lr_warmup_steps=1, cache_dir=str(root / "cache"), progress=False, resume=False
    )
    torch.manual_seed(0)
    policy = DiffusionPolicy(tiny_policy_config())
    train_phase(policy, arrays["D0"], "warmup", cfg, root / "w")
    for f in ("lighting", "colour"):
        train_phase(policy, arrays[f"D_{f}"], "adapter", cfg, root / f, factor=f)
    result = train_phase(policy, arrays["Dmulti"], "moe", cfg, root / "moe")
    return policy.eval(), result.checkpoint


def _obs():
    g = torch.Generator().manual_seed(0)
    return {
        "image": torch.randint(0, 255, (3, 2, 3, *TINY_IMAGE), generator=g, dtype=torch.uint8),
        "proprio": torch.rand(3, 2, 4, generator=g) * 0.1,
    }


def test_round_trip_gives_identical_actions(moe_checkpoint):
    policy, directory = moe_checkpoint
    loaded = load_policy(directory, expect={"action_dim": 4, "image_size": TINY_IMAGE, "camera": "top"})
    assert loaded.config.factors == ["lighting", "colour"] and loaded.config.mode == "moe"
    assert [p["phase"] for p in loaded.config.provenance] == ["warmup", "adapter", "adapter", "moe"]
    assert loaded.config.encoder_weights_source == "random"
    obs = _obs()
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(7))
    b = loaded.predict_action(obs, generator=torch.Generator().manual_seed(7))
    assert torch.equal(a, b)
    assert torch.equal(policy.moe.last_weights, loaded.moe.last_weights)
    files = sorted(p.name for p in directory.iterdir() if p.is_file())
    assert files == ["config.json", "model.safetensors", "train_log.json"]


def test_a_mismatching_expectation_is_named(moe_checkpoint):
    _, directory = moe_checkpoint
    with pytest.raises(CheckpointError, match=r"action_dim: checkpoint has 4, needed 5.*image_size"):
        load_policy(directory, expect={"action_dim": 5, "image_size": (96, 96)})


def test_a_config_that_does_not_fit_the_weights_is_refused(moe_checkpoint, tmp_path):
    policy, _ = moe_checkpoint
    save_policy(policy, tmp_path / "c")
    raw = json.loads((tmp_path / "c" / "config.json").read_text())
    raw["policy"]["down_dims"] = [16, 48]
    (tmp_path / "c" / "config.json").write_text(json.dumps(raw))
    with pytest.raises(CheckpointError, match="shape mismatch"):
        load_policy(tmp_path / "c")
    raw["policy"]["factors"] = ["lighting"]
    raw["policy"]["down_dims"] = [16, 32]
    (tmp_path / "c" / "config.json").write_text(json.dumps(raw))
    with pytest.raises(CheckpointError, match="unexpected"):
        load_policy(tmp_path / "c")
    raw["policy"]["no_such_field"] = 1
    (tmp_path / "c" / "config.json").write_text(json.dumps(raw))
    with pytest.raises(CheckpointError, match="no_such_field"):
        read_config(tmp_path / "c")


def test_pickles_are_refused(moe_checkpoint, tmp_path):
    policy, _ = moe_checkpoint
    directory = save_policy(policy, tmp_path / "p")
    torch.save(policy.state_dict(), directory / "model.safetensors")  # a pickle under the right name
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_policy(directory)
    (directory / "model.safetensors").unlink()
    torch.save(policy.state_dict(), directory / "model.pt")
    with pytest.raises(CheckpointError, match="never unpickles"):
        load_policy(directory)
    with pytest.raises(CheckpointError, match="pickle is never loaded"):
        load_policy(directory / "model.pt")


def test_a_config_that_cannot_be_read_is_refused_naming_it(tmp_path):
    (tmp_path / "config.json").write_bytes(b"\xff\xfe binary")  # e.g. weights saved under the wrong name
    with pytest.raises(CheckpointError, match=r"config\.json: cannot read it"):
        read_config(tmp_path)
    (tmp_path / "config.json").unlink()
    (tmp_path / "config.json").mkdir()
    with pytest.raises(CheckpointError, match=r"config\.json: cannot read it"):
        read_config(tmp_path)


def test_not_a_checkpoint(tmp_path):
    with pytest.raises(CheckpointError, match=r"config\.json is missing"):
        load_policy(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_policy(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"format": "other/9"}))
    with pytest.raises(CheckpointError, match="format"):
        load_policy(tmp_path)


@pytest.mark.parametrize(
    "config, match",
    [
        ([1, 2], r"config\.json holds a list of 2 items, not a fame-kit checkpoint's config"),
        ({"model_type": "dinov2", "hidden_size": 384}, "no format key: .* is not a fame-kit checkpoint .*--weights"),
        ({"format": "fame-policy/1", "policy": 7}, r"policy is 7 \(a number\), not an object"),
    ],
)
def test_a_config_json_of_another_shape_is_refused_naming_it(tmp_path, config, match):
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match=match):
        load_policy(tmp_path)


def test_checkpoint_files_are_readable_by_others(moe_checkpoint, tmp_path):
    import os
    import stat

    policy, _ = moe_checkpoint
    umask = os.umask(0o022)
    try:
        directory = save_policy(policy, tmp_path / "perm")
    finally:
        os.umask(umask)
    for name in ("config.json", "model.safetensors"):
        assert stat.S_IMODE((directory / name).stat().st_mode) == 0o644  # not mkstemp's 0600
