"""Distillation: the student learns the teacher's feature f on held-out frames, its copied head acts like the
teacher's, targets are cached per teacher, and unfit teachers are refused."""

import json

import numpy as np
import pytest
import torch

from distill.augment import AugmentConfig
from distill.data import held_out_episodes
from distill.distill import DistillConfig, DistillModule, held_out_cosine, run_distill
from distill.student import StudentConfig, build_student
from distill.teacher import load_teacher, teacher_record
from fame.checkpoint import load_policy
from fame.data.dataset import EpisodeArrays, SequenceDataset
from fame.errors import CheckpointError, ConfigError
from tests.conftest import TINY_IMAGE, tiny_policy_config
from tests.distill.conftest import tiny_train, write_brightness_task

STUDENT = StudentConfig(weights="none", image_size=TINY_IMAGE, camera="top")


@pytest.fixture(scope="module")
def distilled(teachers, frames_to_distil, distill_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("student")
    cfg = DistillConfig(
        student=STUDENT, augment=AugmentConfig(kind="none"), train=tiny_train(out, epochs=20, use_ema=False)
    )
    folders = [frames_to_distil, distill_data["Dmulti"]]
    return run_distill(teachers["moe"], folders, out / "student", cfg), out


def test_the_trained_student_is_far_closer_to_the_teacher_than_an_untrained_one(distilled, teachers):
    result, out = distilled
    before, after = result.cosine_before["D0"], result.cosine_after["D0"]
    assert before < 0.15 < 0.3 < after and after > before + 0.25, (before, after)  # random: ~0; distilled: ~0.4
    assert all(f["held_out"] > 0 and f["train"] > 0 for f in result.frames.values())  # split by episode
    student = load_policy(result.checkpoint)
    record = student.config.teacher
    assert record["path"] == str(teachers["moe"].resolve()) and len(record["weights_sha256"]) == 64
    assert record["mode"] == "moe" and record["provenance"][-1]["phase"] == "moe"
    assert student.config.provenance[-1]["phase"] == "distill" and student.config.feature_dim == 512
    report = out / "student" / "report"
    for name in ("loss.png", "held_out_cosine.png", "tsne.png", "summary.md"):
        assert (report / name).is_file(), name
    saved = json.loads((report / "distill.json").read_text())
    assert saved["held_out_cosine"] == pytest.approx(result.cosine_after)


def test_the_copied_head_makes_the_students_actions_close_to_the_teachers(tmp_path):
    # On a task where the teacher's actions depend on what it sees (conftest.write_brightness_task), a distilled
    # student's actions, through the copied head, follow the teacher's far more closely than an untrained student's.
    from fame.pipeline import run_warmup

    torch.manual_seed(0)
    run_warmup(tiny_policy_config(), [write_brightness_task(tmp_path / "teach", 6, 0)], tmp_path / "teacher",
               tiny_train(tmp_path, epochs=100))  # fmt: skip
    frames = write_brightness_task(tmp_path / "frames", 12, 1)
    teacher = load_teacher(tmp_path / "teacher")
    cfg = DistillConfig(student=STUDENT, augment=AugmentConfig(kind="none"), held_out=0.25,
                        train=tiny_train(tmp_path, epochs=15, batch_size=16, use_ema=False))  # fmt: skip
    result = run_distill(tmp_path / "teacher", [frames], tmp_path / "student", cfg)
    # 15 epochs (the suite's time): held-out cosine -0.01 -> 0.92 measured (0.69 after 10 epochs), and the error
    # ratio 0.54 at 10 and at 15 epochs.
    assert result.cosine_after["frames"] > 0.7 > 0.1 > result.cosine_before["frames"]
    torch.manual_seed(0)
    untrained = build_student(teacher, STUDENT, teacher_record(tmp_path / "teacher", teacher)).eval()
    student = load_policy(result.checkpoint)
    data = EpisodeArrays.load(frames, image_size=TINY_IMAGE)
    c = teacher.config
    windows = SequenceDataset(data, c.obs_horizon, c.pred_horizon, c.action_horizon, teacher.action_norm,
                              teacher.proprio_norm)  # fmt: skip
    starts = [s.start for s in data.episode_slices()]
    held = held_out_episodes(data.num_episodes, cfg.held_out, 0)  # the split run_distill made (seed 0)
    picked = [i for i, (start, _, _) in enumerate(windows.windows) if held[starts.index(int(start))]]
    assert len(picked) >= 10
    errors = {"trained": [], "untrained": []}
    for i in picked:
        item = windows[i]
        obs = {"image": item["image"][None], "proprio": teacher.proprio_norm.unnormalize(item["proprio"])[None]}
        want = teacher.predict_action(obs, generator=torch.Generator().manual_seed(i))
        for name, p in (("trained", student), ("untrained", untrained)):
            got = p.predict_action(obs, generator=torch.Generator().manual_seed(i))
            errors[name].append(float((got - want)[..., :3].abs().mean()))
    assert np.mean(errors["trained"]) < 0.7 * np.mean(errors["untrained"]), {k: np.mean(v) for k, v in errors.items()}


def test_targets_are_computed_once_per_teacher(distilled, teachers, frames_to_distil, tmp_path, monkeypatch):
    _, out = distilled
    calls = {"n": 0}
    import fame.features

    real = fame.features.encode_all

    def counting(*a, **k):
        calls["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(fame.features, "encode_all", counting)
    cfg = DistillConfig(student=STUDENT, train=tiny_train(out, epochs=1))
    run_distill(teachers["moe"], [frames_to_distil], tmp_path / "again", cfg)
    assert calls["n"] == 0  # the same teacher and data: its targets come from the cache
    run_distill(teachers["warmup"], [frames_to_distil], tmp_path / "other", cfg)
    assert calls["n"] == 1  # another teacher never reuses them


def test_the_held_out_cosine_of_a_perfect_student_is_one(distilled, teachers, distill_data):
    _, out = distilled
    teacher = load_teacher(teachers["moe"])
    from distill.data import attach_targets, load_frame_sets
    from distill.teacher import TeacherFeatures

    sets = load_frame_sets([distill_data["D0"]], TINY_IMAGE, teacher.config.image_size, 0.4, 0)
    attach_targets(sets, TeacherFeatures(teacher), str(out / "cache"))
    module = DistillModule(teacher, DistillConfig(student=STUDENT))  # the teacher as its own student
    module.set_target_stats(sets[0].targets)
    assert held_out_cosine(module, sets)["D0"] == pytest.approx(1.0, abs=1e-5)


def test_teachers_that_cannot_teach_are_refused(teachers, distill_data, tmp_path):
    cfg = DistillConfig(student=STUDENT, require_moe=True, train=tiny_train(tmp_path, epochs=1))
    with pytest.raises(CheckpointError, match="no phase-3 gate"):
        run_distill(teachers["warmup"], [distill_data["D0"]], tmp_path / "s", cfg)
    with pytest.raises(CheckpointError, match="not a policy checkpoint"):
        run_distill(distill_data["D0"], [distill_data["D0"]], tmp_path / "s", cfg)
    (tmp_path / "teacher.pt").write_bytes(b"\x80\x04 a pickle")
    with pytest.raises(CheckpointError, match="never loaded"):
        run_distill(tmp_path / "teacher.pt", [distill_data["D0"]], tmp_path / "s", cfg)


def test_an_interrupted_distillation_resumes_exactly(teachers, distill_data, tmp_path, monkeypatch):
    cfg = DistillConfig(student=STUDENT, train=tiny_train(tmp_path, epochs=3, checkpoint_every=1, resume=True))
    folders = [distill_data["D0"], distill_data["D_colour"]]
    ref = run_distill(teachers["moe"], folders, tmp_path / "ref", cfg)
    real, calls = DistillModule.forward, {"n": 0}

    def crash(self, batch):
        calls["n"] += 1
        if calls["n"] == len(ref.train.step_losses) // 2 + 1:
            raise RuntimeError("simulated crash")
        return real(self, batch)

    monkeypatch.setattr(DistillModule, "forward", crash)
    with pytest.raises(RuntimeError, match="simulated"):
        run_distill(teachers["moe"], folders, tmp_path / "run", cfg)
    monkeypatch.undo()
    state = json.loads((tmp_path / "run" / "train_state" / "state.json").read_text())
    assert len(state["identity"]["data_hash"]) == 32  # a changed folder is refused, not silently resumed
    resumed = run_distill(teachers["moe"], folders, tmp_path / "run", cfg)
    assert resumed.train.step_losses == ref.train.step_losses
    assert resumed.cosine_before == ref.cosine_before  # measured before training, kept for the resumed run
    a, b = load_policy(ref.checkpoint).state_dict(), load_policy(resumed.checkpoint).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ConfigError, match="teacher's own directory"):
        run_distill(teachers["moe"], folders, teachers["moe"], cfg)
