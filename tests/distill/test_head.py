"""A few-step head: the sample-predicting DDIM step, `fame-distill head` on a tiny state policy, its export."""

import logging
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import distill.head
from distill.cli import main as distill_main
from distill.export import export_policy
from distill.head import PAIRS_FILE, WIDE_HEAD_LR, HeadDistillConfig, head_lr, run_head_distill
from fame.checkpoint import load_policy, read_config
from fame.cli import main as train_main
from fame.data.episode import EpisodeMeta, EpisodeWriter
from fame.errors import ConfigError
from fame.models.ddim import DDIMSampler, training_schedule
from fame.models.policy import PolicyConfig
from fame.runtime import load_runtime
from fame.training import TrainConfig

S = 3


def test_a_sample_head_and_a_noise_head_that_agree_give_the_same_ddim_trajectory():
    # A noise head and the sample head that outputs the clean estimate it implies must step identically (unclipped).
    sched = training_schedule(100, "squaredcos_cap_v2")
    eps_s = DDIMSampler(sched, 4, clip_sample=False)
    x0_s = DDIMSampler(sched, 4, clip_sample=False, prediction="sample")
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 8, 2, generator=g)
    for i in range(4):
        eps = torch.randn(3, 8, 2, generator=g) * 0.1 + x  # near the sample: a plausible noise prediction
        x0 = (x - eps_s._sqrt_one_minus_alpha[i] * eps) * eps_s._inv_sqrt_alpha[i]
        a, b = eps_s.step(eps, i, x), x0_s.step(x0, i, x)
        torch.testing.assert_close(a, b, atol=1e-4 * float(a.abs().max()), rtol=1e-4)
        x = a


def test_a_sample_head_lands_on_its_prediction_whatever_the_step_count():
    # The last step ends at alpha 1: the chunk is the head's final clean estimate, clipped; at one step that is the
    # head's output from pure noise, the step a noise head cannot take (its estimate divides by sqrt(a_99) ~ 1/2029).
    sched = training_schedule(100, "squaredcos_cap_v2")
    target = torch.linspace(-1.2, 0.9, 16).reshape(1, 8, 2)
    for steps in (1, 2, 3):
        s = DDIMSampler(sched, steps, prediction="sample")
        x = torch.randn(1, 8, 2)
        for i in range(steps):
            x = s.advance(target, i, x)
        torch.testing.assert_close(x, target.clamp(-1, 1))
    with pytest.raises(ConfigError, match="epsilon, sample"):
        DDIMSampler(sched, 2, prediction="v")


def _episode(path, seed, steps=30):
    """Actions a function of the state: dx follows state[0], the gripper closes halfway (a timing to learn)."""
    rng = np.random.default_rng(seed)
    meta = EpisodeMeta(task="t", robot="synthetic", camera="top", extra={"state": {"source": "test", "size": S}})
    target = rng.uniform(-1, 1, S)
    with EpisodeWriter(path, meta) as w:
        for t in range(steps):
            s = target.astype(np.float32)
            action = np.array([s[0] / 10, s[1] / 10, 0.0, 1.0 if t > steps // 2 else -1.0], np.float32)
            w.add_step(t * 100_000_000, np.zeros((8, 8, 3), np.uint8), np.full(4, 0.03 * t, np.float32), action,
                       state=s)  # fmt: skip
    return path


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    root = tmp_path_factory.mktemp("head")
    for i in range(4):
        _episode(root / "demos" / f"episode_{i:04d}.mcap", seed=i)
    out = str(root / "policy")
    code = train_main(["baseline", "--obs", "state", "--data", str(root / "demos"), "--out", out, "--epochs", "150",
                       "--batch-size", "32", "--lr", "3e-3", "--down-dims", "16", "32", "--inference-steps", "8",
                       "--seed", "0"])  # fmt: skip
    assert code == 0
    return root


def _quick(steps=1, epochs=60, **kw):
    return HeadDistillConfig(steps=steps, draws=4, check_windows=64,
                             train=TrainConfig(epochs=epochs, batch_size=64, lr=1e-3, lr_warmup_steps=5,
                                               progress=False, checkpoint_every=5), **kw)  # fmt: skip


@pytest.fixture(scope="module")
def head1(teacher, tmp_path_factory):
    out = tmp_path_factory.mktemp("heads") / "head1_mse"  # where benchmarks/fewstep.py keeps a 1-step mse head
    return out, run_head_distill(teacher / "policy", [teacher / "demos"], out, _quick())


def test_a_distilled_one_step_head_is_nearer_the_teachers_chunks_than_the_teachers_own_one_step(head1, tmp_path):
    h1, r = head1
    shutil.copytree(h1, tmp_path / "h1")  # the export writes beside the weights: on a copy
    e = r.chunk_error
    # The policy's own head at one step is far off (the first-step clip); the distilled head closes about half of it
    # here (measured 0.25 against 0.57 with the default l1, 0.27 with mse; this teacher's chunks depend on the start
    # noise, 0.60 between two draws).
    assert e["head"] < 0.6 * e["teacher_at_steps"], e
    c = read_config(tmp_path / "h1")
    assert (c.prediction, c.num_inference_steps) == ("sample", 1)
    record = c.provenance[-1]
    assert record["phase"] == "head" and record["teacher_steps"] == 8
    assert record["chunk_error"]["head"] == pytest.approx(e["head"])
    # Every kit loader takes it: PyTorch and, after export, ONNX Runtime, which agree.
    policy = load_policy(tmp_path / "h1")
    obs = {"proprio": torch.full((1, 2, 4), 0.3), "state": torch.rand(1, 2, S)}
    a = policy.predict_action(obs, generator=torch.Generator().manual_seed(1))
    assert a.shape == (1, policy.config.action_horizon, 4) and torch.isfinite(a).all()
    exported = export_policy(tmp_path / "h1")
    assert exported.parity.chunk < 1e-4
    b = load_runtime(tmp_path / "h1", "onnx").predict_action(obs, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a, b, atol=1e-4, rtol=0)


def test_the_head_distillation_resumes_on_its_pairs_and_refuses_what_cannot_work(teacher, tmp_path, capsys):
    out = tmp_path / "h2"
    args = ["head", "--policy", str(teacher / "policy"), "--data", str(teacher / "demos"), "--out", str(out),
            "--steps", "2", "--draws", "2", "--epochs", "2", "--batch-size", "64"]  # fmt: skip
    assert distill_main(args) == 0
    assert "2-step head: chunks" in capsys.readouterr().out
    assert read_config(out).provenance[-1]["train_config"]["lr"] == 1e-3  # no --lr: a 16/32 head's rate
    pairs, weights = out / PAIRS_FILE, out / "model.safetensors"
    stamps = pairs.stat().st_mtime_ns, weights.stat().st_mtime_ns
    assert distill_main(args) == 0  # finished with these settings: kept, not trained again
    assert (pairs.stat().st_mtime_ns, weights.stat().st_mtime_ns) == stamps
    assert distill_main([*args, "--no-resume"]) == 0  # trained again, on the same pairs
    assert pairs.stat().st_mtime_ns == stamps[0] and weights.stat().st_mtime_ns != stamps[1]
    # Other settings in a folder holding an interrupted run are refused before any pair is computed.
    (out / "train_state").mkdir()
    (out / "train_state" / "state.json").write_text('{"identity": {"phase": "head", "pairs": "another"}}')
    with pytest.raises(ConfigError, match="interrupted run of something else"):
        run_head_distill(teacher / "policy", [teacher / "demos"], out, _quick(steps=2, epochs=2))
    assert pairs.stat().st_mtime_ns == stamps[0]
    with pytest.raises(ConfigError, match="needs fewer"):
        run_head_distill(teacher / "policy", [teacher / "demos"], tmp_path / "h3", _quick(steps=8))
    with pytest.raises(ConfigError, match="own directory"):
        run_head_distill(teacher / "policy", [teacher / "demos"], teacher / "policy", _quick())


def test_the_benchmarks_checks_at_fixed_observations_see_what_the_head_changed(teacher, head1):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    import fewstep

    h1, _ = head1
    p = fewstep.Protocol(policy=str(teacher / "policy"), data=str(teacher / "demos"), steps=(1,), losses=("mse",),
                         own_heads=True, check_windows=16, check_draws=8)  # fmt: skip
    rows = fewstep.distribution(p, h1.parent)["rows"]
    ref, head, own = (rows[name] for name, _, _ in fewstep._forms(p, h1.parent))
    assert ref["endpoint_mean_offset_mm"] == 0 and ref["switch_mean_offset_slots"] == 0  # itself, the same draws
    # The distilled head lands nearer the 8-step head's mean endpoint than the policy's own head at one step.
    assert head["endpoint_mean_offset_mm"] < own["endpoint_mean_offset_mm"], rows
    times = fewstep.latency(p, h1.parent, repeats=3)
    assert all(0 < t["p50_ms"] <= t["p99_ms"] for t in times.values())


def test_an_image_policys_windows_are_conditioned_as_its_runtime_conditions_them(teachers, distill_data, tmp_path):
    # The head trains on conditions built from cached encoder outputs (before the MoE's mixture); the runtime builds
    # them from frames through frame_features. The two must agree, or the head learns for inputs it never gets.
    from distill.head import window_conditions
    from fame.data.dataset import EpisodeArrays, SequenceDataset

    policy = load_policy(teachers["moe"]).eval()
    c = policy.config
    data = EpisodeArrays.load([distill_data["Dmulti"]], image_size=c.image_size)
    cond, actions = window_conditions(policy, data, TrainConfig(progress=False, cache_dir=str(tmp_path / "cache")))
    windows = SequenceDataset(data, c.obs_horizon, c.pred_horizon, c.action_horizon, policy.action_norm,
                              policy.proprio_norm)  # fmt: skip
    assert cond.shape[0] == len(windows) == actions.shape[0]
    for i in (0, len(windows) // 2, len(windows) - 1):
        w = windows[i]
        with torch.no_grad():
            f = policy.frame_features(torch.as_tensor(w["image"])).view(1, c.obs_horizon, -1)
        proprio = policy.proprio_norm.unnormalize(torch.as_tensor(w["proprio"]))[None]
        # Frames encoded in batches of 64 against 2: float rounding, which the standardisation amplifies in the
        # random encoder's near-constant dimensions (measured: 0.02 at most, 6e-4 relative). A wrong order or
        # normalisation would be off by units.
        torch.testing.assert_close(cond[i : i + 1], policy.global_condition(f, proprio), atol=0.05, rtol=1e-3)
        torch.testing.assert_close(actions[i], torch.as_tensor(w["action"]))
    r = run_head_distill(teachers["moe"], [distill_data["Dmulti"]], tmp_path / "h", _quick(epochs=1))
    assert read_config(tmp_path / "h").mode == "moe" and r.checkpoint is not None


def test_the_heads_learning_rate_follows_its_width_and_the_command_line_can_set_it(
    teacher, tmp_path, monkeypatch, caplog
):
    # 1e-3 kept the 128/256/512 head from learning on the mock (0 of 70), 1e-4 did not (distill.head.NARROW_HEAD).
    assert head_lr(PolicyConfig(down_dims=(32, 64, 128))) == 1e-3
    assert head_lr(PolicyConfig(down_dims=(128, 256, 512))) == WIDE_HEAD_LR == 1e-4
    # The tiny teacher's 16/32 head counts as wide once the bound is below it: the command line's default follows.
    monkeypatch.setattr(distill.head, "NARROW_HEAD", 8)

    def run(out, *extra):
        args = ["head", "--policy", str(teacher / "policy"), "--data", str(teacher / "demos"), "--out", str(out),
                "--draws", "1", "--epochs", "1", "--batch-size", "64", *extra]  # fmt: skip
        assert distill_main(args) == 0
        return read_config(out).provenance[-1]["train_config"]["lr"]

    with caplog.at_level(logging.WARNING, logger="distill.head"):
        assert run(tmp_path / "auto") == WIDE_HEAD_LR
        assert "did not learn" not in caplog.text
        assert run(tmp_path / "given", "--lr", "1e-3") == 1e-3  # given: kept, with a warning for a wide head
        assert "16/32 wide at lr 0.001" in caplog.text
