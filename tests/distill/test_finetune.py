"""Fine-tuning a student on demonstrations: it can overfit a tiny set, resumes exactly, and refuses unfit demos."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from distill.distill import DistillConfig, run_distill
from distill.finetune import FinetuneConfig, FinetuneModule, run_finetune
from distill.student import StudentConfig
from fame.checkpoint import load_policy
from fame.data.dataset import EpisodeArrays, SequenceDataset
from fame.data.episode import EpisodeMeta
from fame.data.folder import EpisodeFolder
from fame.errors import CheckpointError, DatasetError
from tests.conftest import TINY_IMAGE, tiny_policy_config
from tests.distill.conftest import tiny_train

STUDENT = StudentConfig(weights="none", image_size=TINY_IMAGE, camera="top")


@pytest.fixture(scope="module")
def student(teachers, distill_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("ft_student")
    cfg = DistillConfig(student=STUDENT, train=tiny_train(out, epochs=1))
    return run_distill(teachers["moe"], [distill_data["D0"]], out / "student", cfg).checkpoint


@pytest.fixture(scope="module")
def one_demo(distill_data, tmp_path_factory):
    """The first 12 steps of one synthetic episode as the demonstration set (5 training windows)."""
    folder = tmp_path_factory.mktemp("one_demo")
    src = EpisodeArrays.load(distill_data["D0"])
    first = src.episode_slices()[0]
    with EpisodeFolder(folder) as f:
        writer, final = f.open(EpisodeMeta(task="t", robot="synthetic", camera="top"))
        with writer:
            for i in range(first.start, first.start + 12):
                writer.add_step((i - first.start) * 100_000_000, src.images[i], src.proprio[i], src.actions[i])
            f.finish(writer, final, success=True)
    return folder


def _eval_loss(policy, folder):
    c = policy.config
    data = EpisodeArrays.load(folder, image_size=c.image_size)
    ds = SequenceDataset(data, c.obs_horizon, c.pred_horizon, c.action_horizon, policy.action_norm, policy.proprio_norm)
    batch = {k: torch.stack([ds[i][k] for i in range(len(ds))]) for k in ("image", "proprio", "action")}
    policy.eval()
    with torch.no_grad():
        return float(np.mean([policy.compute_loss(batch, torch.Generator().manual_seed(s)) for s in range(4)]))


def test_fine_tuning_overfits_a_tiny_demo_set_threefold(distill_data, one_demo, tmp_path):
    # As the phase tests of tests/fame/test_train.py: a head of widths (32, 64), and a 16x16 student, since its steps
    # are the suite's cost (0.28 s each on one thread of the 2-core VM). Measured in 300 steps with training seeds
    # 0-3 (the U-Net with one stacked FiLM layer, 25fa29a): 3.26x, 6.60x, 6.78x, 6.25x; seed 0 (this test's) 4.35x
    # in 450 steps, 4.4-4.7x at lr 1.5e-3-2e-3. An earlier head's init gave 7.6x with seed 0. A student whose
    # fine-tuning does not reach its weights stays near 1x: the threefold bar keeps that claim, not a fold count
    # that one init meets and the next misses.
    from fame.pipeline import run_warmup

    run_warmup(tiny_policy_config(down_dims=(32, 64)), [distill_data["D0"]], tmp_path / "teacher", tiny_train(tmp_path))
    small = dataclasses.replace(STUDENT, image_size=(16, 16))
    distilled = DistillConfig(student=small, train=tiny_train(tmp_path, epochs=1))
    student = run_distill(tmp_path / "teacher", [distill_data["D0"]], tmp_path / "student", distilled).checkpoint
    no_augment = dataclasses.replace(FinetuneConfig().augment, kind="none")
    train = tiny_train(tmp_path, epochs=300, batch_size=8, lr=3e-3, use_ema=False, checkpoint_every=1000)
    cfg = FinetuneConfig(anchor_weight=0.0, encoder_lr_scale=1.0, augment=no_augment, train=train)
    start = load_policy(student)  # in the teacher's normalisation, which fine-tuning keeps
    before = _eval_loss(start, one_demo)
    tuned, result = run_finetune(student, [one_demo], tmp_path / "ft", cfg)
    after = _eval_loss(load_policy(result.checkpoint), one_demo)
    assert after < before / 3, (before, after)  # measured: 1.075 -> 0.329 (250 steps at lr 6e-3, 1e-2: 3.1x, 2.9x)
    prov = tuned.config.provenance[-1]
    assert prov["phase"] == "finetune" and prov["head"] == "teacher" and tuned.config.teacher is not None


def test_resume_after_a_crash_equals_an_uninterrupted_run(student, one_demo, tmp_path, monkeypatch):
    cfg = FinetuneConfig(anchor_weight=0.5, train=tiny_train(tmp_path, epochs=4, batch_size=8, checkpoint_every=1,
                                                              resume=True))  # fmt: skip
    _, ref = run_finetune(student, [one_demo], tmp_path / "ref", cfg)
    calls = {"n": 0}
    real = FinetuneModule.forward

    def crash(self, batch):
        calls["n"] += 1
        if calls["n"] == len(ref.step_losses) // 2 + 1:
            raise RuntimeError("simulated crash")
        return real(self, batch)

    monkeypatch.setattr(FinetuneModule, "forward", crash)
    with pytest.raises(RuntimeError, match="simulated"):
        run_finetune(student, [one_demo], tmp_path / "run", cfg)
    monkeypatch.undo()
    torch.manual_seed(123)  # the resumed run restores every random state itself
    _, resumed = run_finetune(student, [one_demo], tmp_path / "run", cfg)
    assert resumed.step_losses == ref.step_losses
    a, b = load_policy(ref.checkpoint).state_dict(), load_policy(resumed.checkpoint).state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def _demo(folder, camera="top", action_dim=4, size=TINY_IMAGE):
    with EpisodeFolder(folder) as f:
        writer, final = f.open(EpisodeMeta(task="t", robot="mock-xarm6", camera=camera))
        with writer:
            for t in range(6):
                writer.add_step(t * 100_000_000, np.zeros((*size, 3), np.uint8), [0.3, 0, 0.2, 0.8],
                                [0.001] * (action_dim - 1) + [-1.0])  # fmt: skip
            f.finish(writer, final, success=True)
    return folder


def test_demos_that_do_not_fit_are_refused_naming_the_mismatch(student, tmp_path):
    cfg = FinetuneConfig(anchor_weight=0.0, train=tiny_train(tmp_path, epochs=1))
    for demo, match in (
        (_demo(tmp_path / "camera", camera="realsense"), "camera"),
        (_demo(tmp_path / "yaw", action_dim=5), "actions have 5 entries"),
    ):
        with pytest.raises(DatasetError, match=match):
            run_finetune(student, [demo], tmp_path / "out", cfg)
    tuned = load_policy(student)
    tuned.config.frame_size = (48, 48)  # distilled on frames of another size
    from fame.checkpoint import save_policy

    save_policy(tuned, tmp_path / "sized")
    with pytest.raises(DatasetError, match="frames are"):
        run_finetune(tmp_path / "sized", [_demo(tmp_path / "small")], tmp_path / "out2", cfg)
    with pytest.raises(CheckpointError, match="not a student"):
        run_finetune(tuned.config.teacher["path"], [_demo(tmp_path / "t2")], tmp_path / "out3", cfg)


def _wide_demo(folder, reach=0.05):
    """One demo whose position deltas sweep +-`reach` m per step, beyond any synthetic teacher's range."""
    with EpisodeFolder(folder) as f:
        writer, final = f.open(EpisodeMeta(task="t", robot="mock-xarm6", camera="top"))
        with writer:
            for t, d in enumerate(np.linspace(-reach, reach, 6)):
                writer.add_step(t * 100_000_000, np.zeros((*TINY_IMAGE, 3), np.uint8), [0.3, 0, 0.2 + d, 0.8],
                                [d, -d, d, 1.0])  # fmt: skip
            f.finish(writer, final, success=True)
    return folder


@pytest.mark.parametrize("stats", [None, "union"])
def test_the_copied_head_keeps_the_teachers_frame_or_a_union_that_covers_it(student, tmp_path, stats):
    teacher = load_policy(student).config
    cfg = FinetuneConfig(stats=stats, anchor_weight=0.0, train=tiny_train(tmp_path, epochs=1))
    _, result = run_finetune(student, [_wide_demo(tmp_path / "demo")], tmp_path / "ft", cfg)
    saved = load_policy(result.checkpoint).config
    prov = saved.provenance[-1]
    if stats is None:  # the default: exactly the teacher's statistics, the demos beyond them counted
        assert (saved.action_stats, saved.proprio_stats) == (teacher.action_stats, teacher.proprio_stats)
        assert prov["normalization"] == "teacher" and prov["actions_outside_normalization"] > 0
    else:  # wide enough for both: every teacher bound and every demo action inside
        for mine, theirs in ((saved.action_stats, teacher.action_stats), (saved.proprio_stats, teacher.proprio_stats)):
            assert np.all(np.array(mine["min"]) <= theirs["min"]) and np.all(np.array(mine["max"]) >= theirs["max"])
        assert np.array(saved.action_stats["min"][:3]) == pytest.approx(-0.05) and prov["normalization"] == "union"
        assert prov["actions_outside_normalization"] == 0


def test_a_fresh_head_fits_its_own_frame_on_the_demos(student, tmp_path):
    cfg = FinetuneConfig(head="fresh", anchor_weight=0.0, train=tiny_train(tmp_path, epochs=1))
    _, result = run_finetune(student, [_wide_demo(tmp_path / "demo")], tmp_path / "ft", cfg)
    saved = load_policy(result.checkpoint).config
    assert saved.action_stats["max"] == pytest.approx([0.05, 0.05, 0.05, 1.0])
    assert saved.provenance[-1]["normalization"] == "demos"


def test_fame_distill_finetune_takes_the_statistics_from_the_command_line(student, tmp_path):
    from distill.cli import main

    out = tmp_path / "ft"
    code = main(["finetune", "--student", str(student), "--data", str(_wide_demo(tmp_path / "demo")), "--out", str(out),
                 "--stats", "union", "--anchor", "0", "--epochs", "1", "--batch-size", "4",
                 "--cache-dir", str(tmp_path / "cache")])  # fmt: skip
    assert code == 0
    assert load_policy(out).config.provenance[-1]["normalization"] == "union"
    with pytest.raises(SystemExit):  # argparse names the choices
        main(["finetune", "--student", str(student), "--data", "d", "--out", "o", "--stats", "widest"])


def test_a_frozen_encoder_keeps_its_weights_while_the_head_learns_the_demos_from_cached_features(
    student, one_demo, tmp_path, monkeypatch
):
    import distill.finetune as ft
    from fame.models.policy import DiffusionPolicy

    train = tiny_train(tmp_path, epochs=150, batch_size=8, lr=3e-3, use_ema=True, checkpoint_every=1000)
    cfg = FinetuneConfig(freeze_encoder=True, train=train)  # the default anchoring is dropped: features cannot move
    start = load_policy(student)
    before = _eval_loss(start, one_demo)

    def no_anchor(*_):
        raise AssertionError("a frozen encoder has no anchoring targets to compute")

    encode, passes = DiffusionPolicy.encode, {"n": 0}

    def counted(self, images):
        passes["n"] += 1
        return encode(self, images)

    monkeypatch.setattr(ft, "_teacher_targets", no_anchor)
    monkeypatch.setattr(DiffusionPolicy, "encode", counted)
    tuned, result = run_finetune(student, [one_demo], tmp_path / "ft", cfg)
    monkeypatch.undo()
    # The frames are encoded once, for the cache (one pass per batch of 64 frames), not at each of the 150 steps.
    assert 1 <= passes["n"] <= 2 and list(Path(train.cache_dir).glob("policy-encoder-*.safetensors"))
    out = load_policy(result.checkpoint)
    after = _eval_loss(out, one_demo)
    a, b = start.state_dict(), out.state_dict()
    enc = [k for k in a if k.startswith(("encoder.", "projection."))]
    assert enc and all(torch.equal(a[k], b[k]) for k in enc)
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("head."))
    assert after < before / 1.5, (before, after)  # measured 0.898 -> 0.503 (1.8x) on one thread of the 2-core VM
    prov = tuned.config.provenance[-1]
    assert prov["freeze_encoder"] is True and prov["anchor_weight"] == 0.0 and prov["augment"] is None
    assert "head" in prov["trainable"] and "encoder" not in prov["trainable"]
