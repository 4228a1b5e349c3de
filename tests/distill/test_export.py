"""ONNX export: parity with PyTorch for a teacher and a student, and refusals of what cannot be trusted."""

import shutil

import pytest
import torch

from distill.distill import DistillConfig, run_distill
from distill.export import GRAPH_TOLERANCE, TOLERANCE, export_policy, parity
from distill.student import StudentConfig
from fame.checkpoint import load_policy, save_policy
from fame.errors import CheckpointError, ConfigError
from fame.runtime import DENOISER_GRAPH, ENCODER_GRAPH, OnnxPolicy, load_runtime
from tests.conftest import TINY_IMAGE
from tests.distill.conftest import tiny_train


@pytest.fixture(scope="module")
def exported(teachers, distill_data, tmp_path_factory):
    """{"teacher": dir, "student": dir}, each a copy with its ONNX export."""
    root = tmp_path_factory.mktemp("export")
    shutil.copytree(teachers["moe"], root / "teacher")
    cfg = DistillConfig(student=StudentConfig(weights="none", image_size=TINY_IMAGE, camera="top"),
                        train=tiny_train(root, epochs=1))  # fmt: skip
    run_distill(teachers["moe"], [distill_data["D0"]], root / "student", cfg)
    return {name: export_policy(root / name) for name in ("teacher", "student")}


@pytest.mark.parametrize("name", ["teacher", "student"])
def test_onnx_runtime_gives_pytorchs_actions(exported, name):
    result = exported[name]
    assert not result.parity.failures(TOLERANCE, GRAPH_TOLERANCE) and result.providers[0] == "CPUExecutionProvider"
    assert result.parity.noise <= GRAPH_TOLERANCE and result.max_difference == result.parity.chunk
    torch_policy = load_policy(result.directory)
    onnx_policy = load_runtime(result.directory, "onnx")
    assert isinstance(onnx_policy, OnnxPolicy)
    for steps in (1, 4, 10):  # the step count is free at run time: the DDIM loop is the kit's own
        assert not parity(torch_policy, onnx_policy, steps, n=3, seed=7).failures(TOLERANCE, GRAPH_TOLERANCE)
    c = torch_policy.config
    obs = {"image": torch.randint(0, 256, (2, c.obs_horizon, 3, *c.image_size), dtype=torch.uint8),
           "proprio": torch.rand(2, c.obs_horizon, 4)}  # fmt: skip
    onnx_policy.predict_action(obs)
    if c.mode == "moe":  # an MoE policy's gate weights come out of the encoder graph, per frame
        torch_policy.predict_action(obs)
        torch.testing.assert_close(onnx_policy.last_gate_weights, torch_policy.moe.last_weights, atol=1e-5, rtol=0)


def test_a_corrupt_or_stale_export_is_refused(exported, tmp_path):
    src = exported["student"].directory
    for case in ("corrupt", "stale", "missing"):
        d = tmp_path / case
        shutil.copytree(src, d)
        if case == "corrupt":
            (d / ENCODER_GRAPH).write_bytes((d / ENCODER_GRAPH).read_bytes()[:1000])
            match = "cannot be loaded"
        elif case == "stale":  # the weights changed after the export: a fine-tuned student, say
            policy = load_policy(d)
            with torch.no_grad():
                policy.projection.bias.add_(0.1)
            save_policy(policy, d)
            match = "older than its weights"
        else:
            (d / DENOISER_GRAPH).unlink()
            match = "no exported policy"
        with pytest.raises(CheckpointError, match=match):
            load_runtime(d, "onnx")
        load_runtime(d, "torch")  # the PyTorch policy is unaffected


def test_without_onnxruntime_the_reason_is_given(exported, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails
    with pytest.raises(CheckpointError, match="needs ONNX Runtime"):
        load_runtime(exported["teacher"].directory, "onnx")


def test_an_export_that_would_not_match_writes_nothing(teachers, tmp_path):
    shutil.copytree(teachers["warmup"], tmp_path / "p")
    with pytest.raises(CheckpointError, match="Nothing was written"):
        export_policy(tmp_path / "p", tolerance=-1.0)  # no difference can pass
    assert not (tmp_path / "p" / ENCODER_GRAPH).exists() and not list((tmp_path / "p").glob(".onnx-*"))


def test_the_chunk_limit_catches_a_sampler_one_percent_off(exported):
    """The chunk limit is looser than the graphs' (the sampler amplifies rounding), yet a 1 % error in one DDIM
    coefficient, which the noise check cannot see, exceeds it."""
    d = exported["student"].directory
    torch_policy, onnx_policy = load_policy(d), load_runtime(d, "onnx")
    steps = torch_policy.config.num_inference_steps
    assert parity(torch_policy, onnx_policy, steps).chunk <= TOLERANCE
    sampler = torch_policy.sampler(steps)
    sampler._sqrt_alpha_prev = sampler._sqrt_alpha_prev * torch.tensor([1.0] * (steps - 1) + [1.01])
    off = parity(torch_policy, onnx_policy, steps)
    assert off.chunk > TOLERANCE and off.noise <= GRAPH_TOLERANCE


def test_float_frames_are_taken_as_a_camera_gives_them(exported):
    d = exported["student"].directory
    torch_policy, onnx_policy = load_policy(d), load_runtime(d, "onnx")
    c = torch_policy.config
    frames = torch.randint(0, 256, (3, 3, *c.image_size), dtype=torch.uint8)
    as_float = frames.float() / 255.0
    torch.testing.assert_close(onnx_policy.frame_features(as_float), onnx_policy.frame_features(frames))
    torch.testing.assert_close(onnx_policy.frame_features(as_float), torch_policy.frame_features(frames),
                               atol=1e-4, rtol=1e-4)  # fmt: skip


@pytest.mark.parametrize(
    "record, match",
    [
        ("[1]", r"onnx\.json holds a list of 1 items, not an object"),
        ("{}", r"onnx\.json has no weights_sha256"),
        ('{"weights_sha256": "0", "sampler_steps": "10"}', r'onnx\.json: sampler_steps is "10" \(a string\), not the'),
    ],
)
def test_an_export_record_of_another_shape_is_refused_naming_it(tmp_path, record, match):
    import json

    from fame.checkpoint import FORMAT
    from fame.models.policy import PolicyConfig
    from fame.runtime import EXPORT_RECORD, policy_graphs

    config = PolicyConfig()
    (tmp_path / "config.json").write_text(json.dumps({"format": FORMAT, "policy": config.to_dict()}))
    for graph in policy_graphs(config):
        (tmp_path / graph).write_bytes(b"")
    (tmp_path / EXPORT_RECORD).write_text(record)
    with pytest.raises(CheckpointError, match=match + ".*fame-distill export"):
        OnnxPolicy(tmp_path)


def test_a_committed_prefix_is_kept_exactly_by_both_runtimes(exported):
    """The splice execution's prefix (deploy.runner RunnerConfig.prefix): the chunk's first d actions come out equal
    to the committed ones, a softly weighted one lands between free sampling and them, and ONNX Runtime's loop
    agrees with PyTorch's."""
    d = exported["student"].directory
    torch_policy, onnx_policy = load_policy(d), load_runtime(d, "onnx")
    c = torch_policy.config
    g = torch.Generator().manual_seed(3)
    features = torch.randn(1, c.obs_horizon, torch_policy.feature_dim, generator=g)
    proprio = torch.rand(1, c.obs_horizon, 4, generator=g)
    noise = torch_policy.initial_noise(1, torch.Generator().manual_seed(5))
    lo, hi = (
        torch.as_tensor(v, dtype=torch.float32) for v in (torch_policy.action_norm.min, torch_policy.action_norm.max)
    )
    committed = lo + (hi - lo) * torch.rand(1, 3, c.action_dim, generator=g)  # inside the demonstrations' range
    weights = torch.tensor([1.0, 1.0, 0.5])
    chunks = {}
    for name, policy in (("torch", torch_policy), ("onnx", onnx_policy)):
        free = policy.chunk_from_features(features, proprio, noise=noise)
        kept = policy.chunk_from_features(features, proprio, noise=noise, prefix=committed, prefix_weights=weights)
        torch.testing.assert_close(kept[:, :2], committed[:, :2], atol=1e-5, rtol=0)
        between = (kept[0, 2] - free[0, 2]).abs() + (kept[0, 2] - committed[0, 2]).abs()
        torch.testing.assert_close(between, (free[0, 2] - committed[0, 2]).abs(), atol=1e-3, rtol=1e-3)
        assert (kept[0, 2] - committed[0, 2]).abs().max() > 1e-4 and (kept - free).abs().max() > 1e-3
        chunks[name] = kept
    torch.testing.assert_close(chunks["onnx"], chunks["torch"], atol=1e-4, rtol=0)


def test_both_runtimes_give_a_longer_chunk_when_asked_and_refuse_more_than_the_sample_holds(exported):
    """The splice asks for every action the policy predicts from the current step on (deploy.runner plan_length):
    the first action_horizon of them are the usual chunk, in both runtimes; more than the sample holds is refused."""
    d = exported["student"].directory
    torch_policy = load_policy(d)
    c = torch_policy.config
    most = c.pred_horizon - c.obs_horizon + 1
    assert most > c.action_horizon  # the tiny policy leaves room to extend
    g = torch.Generator().manual_seed(4)
    features = torch.randn(1, c.obs_horizon, torch_policy.feature_dim, generator=g)
    proprio = torch.rand(1, c.obs_horizon, 4, generator=g)
    noise = torch_policy.initial_noise(1, torch.Generator().manual_seed(5))
    for policy in (torch_policy, load_runtime(d, "onnx")):
        usual = policy.chunk_from_features(features, proprio, noise=noise)
        longer = policy.chunk_from_features(features, proprio, noise=noise, horizon=most)
        assert usual.shape[1] == c.action_horizon and longer.shape[1] == most
        torch.testing.assert_close(longer[:, : c.action_horizon], usual, atol=1e-6, rtol=0)
        with pytest.raises(ConfigError, match=f"predicts 1..{most}"):
            policy.chunk_from_features(features, proprio, noise=noise, horizon=most + 1)
