"""benchmarks/table2.py on tiny settings: an interrupted run continues from its finished steps to Table II."""

import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import table2

from fame.errors import ConfigError

TINY = table2.Protocol(
    name="tiny",
    demos=(("standard", 2, ()), ("camera_pose", 1, ("camera_pose",))),
    frame_size=(64, 48),
    student_image=(28, 28),
    teacher_image=(28, 28),
    down_dims=(16, 32),
    inference_steps=2,
    batch_size=16,
    teacher_episodes=1,
    teacher_epochs=(1, 1, 1),
    baseline_epochs=1,
    distill_epochs=1,
    finetune_epochs=1,
    episodes_id=1,
    episodes_ood=1,
    max_seconds=1.0,
    weights="none",
    teacher_encoder="resnet18",
    methods=("FAME (twin teacher)",),
)


def test_an_interrupted_table2_run_continues_from_its_finished_steps(twin_chain, tmp_path, monkeypatch, capsys):
    out = tmp_path / "table2"
    # The fixture's twin run and demos stand in for those steps' first half (each step skips what is complete).
    shutil.copytree(twin_chain.run, out / "twin", ignore=shutil.ignore_patterns("eval", "report", "timings.json"))
    shutil.copytree(twin_chain.demos, out / "demos" / "standard", ignore=shutil.ignore_patterns(".partial"))
    cache = str(tmp_path / "cache")

    def ctrl_c(self, teacher):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(table2.Table2, "finetune", ctrl_c)
        with pytest.raises(KeyboardInterrupt):
            table2.Table2(out, TINY, "cpu", cache).run()
    done = json.loads((out / "timings.json").read_text())
    assert list(done) == ["demos", "twin teacher", "twin student"]
    student = out / "twin_student" / "model.safetensors"
    stamp = student.stat().st_mtime_ns

    capsys.readouterr()
    result = table2.Table2(out, TINY, "cpu", cache).run()
    printed = capsys.readouterr().out
    for step in done:
        assert f"[done] {step} (" in printed and f"[....] {step}\n" not in printed
    assert student.stat().st_mtime_ns == stamp  # not trained again
    assert list(json.loads((out / "timings.json").read_text()))[len(done) :] == [
        "twin student fine-tuned",
        "eval FAME (twin teacher)",
    ]
    assert set(result["methods"]) == {"FAME (twin teacher)"}
    for key, cell in result["methods"]["FAME (twin teacher)"]["cells"].items():  # per episode, with its draw
        kept = result["episodes"]["FAME (twin teacher)"][key]
        assert len(kept) == cell["episodes"] and sum(ok for _, ok in kept) == cell["successes"]
        assert all(isinstance(seed, int) for seed, _ in kept)
    text = (out / "table2.md").read_text()
    assert "| FAME (twin teacher) (mock) |" in text
    assert "| FAME (paper, real xArm6) | 87 | 60 | 80 | 40 | 67 | 40 | 70 |" in text
    assert "random weights" in text and "tiny protocol" in text
    assert len(text.splitlines()[0].split("|")) == 10  # name, six cells, average, and the outer bars

    with pytest.raises(ConfigError, match="other settings"):
        table2.Table2(out, table2.QUICK, "cpu")


def test_the_table_says_which_factors_each_context_varies():
    result = {"methods": {}, "paper": table2.PAPER, "encoder_weights": {"FAME": "resnet18: hub"}, "settings": "tiny",
              "machine": table2.machine()}  # fmt: skip
    text = table2.markdown(result)
    assert "| Camera Pos ID | Camera Pos OOD | Table Texture ID |" in text
    assert "Camera Pos: camera_pose; Table Texture: table_texture; Camera Pos & Table Texture: camera_pose + " in text


def test_the_quick_protocol_pretrains_its_encoder_first_and_evaluates_each_method_after_its_training(tmp_path):
    run = table2.Table2(tmp_path / "t2", table2.QUICK, "cpu")
    names = [name for name, _ in run.steps()]
    assert names == [
        "pretraining data",
        "pretrain encoder",
        "demos",
        "DINO-DP",
        "eval DINO-DP",
        "twin teacher",
        "eval FAME teacher (twin)",
        "report",
        "twin student",
        "twin student fine-tuned",
        "eval FAME (twin teacher)",
        "ResNet-DP",
        "eval ResNet-DP",
    ]
    # Every role starts from the run's own pretrained file; a given file replaces the pretraining.
    assert run.weights == str(tmp_path / "t2" / "encoder" / "encoder.safetensors")
    assert (
        run.policy("resnet18", (48, 64)).group_norm and run.policy("resnet18", (48, 64)).encoder_weights == run.weights
    )
    given = table2.Table2(tmp_path / "t3", table2.replace(table2.QUICK, weights="enc.safetensors"), "cpu")
    assert [n for n, _ in given.steps()][:2] == ["demos", "DINO-DP"] and given.weights == "enc.safetensors"
    # The teacher alone trains no student; the Meta-World row adds its own chain.
    alone = table2.Table2(
        tmp_path / "t4", table2.replace(table2.QUICK, weights="none", methods=("FAME teacher (twin)",))
    )
    assert [n for n, _ in alone.steps()] == ["demos", "twin teacher", "eval FAME teacher (twin)", "report"]
    assert "Meta-World teacher" in [n for n, _ in table2.Table2(tmp_path / "t5", table2.FULL).steps()]


def test_the_paired_table_puts_every_method_against_fames_student():
    def cell(successes):
        detail = [{"success": s, "reset_seed": i, "layout": "id", "factors": {}} for i, s in enumerate(successes)]
        return {"context": "camera_pose", "layout": "id", "episodes": len(successes), "episodes_detail": detail}

    evals = {
        "DINO-DP": {"cells": {"camera_pose/id": cell([1, 0, 0, 0])}, "policy": {}, "protocol": {}},
        "FAME (twin teacher)": {"cells": {"camera_pose/id": cell([1, 1, 1, 0])}, "policy": {}, "protocol": {}},
    }
    comparison = table2.paired(evals)
    assert [p["name"] for p in comparison["policies"]] == ["FAME (twin teacher)", "DINO-DP"]
    assert comparison["average"]["differences"][0]["difference"] == -0.5  # DINO-DP - FAME: 1/4 - 3/4
    assert table2.paired({"DINO-DP": evals["DINO-DP"]}) is None


def test_the_caption_names_a_shared_encoder_once_and_different_ones_per_method():
    kit = "resnet18: file:enc.safetensors#sha256=00ee (kit-pretrained: state)"
    shared = table2.caption_weights({"DINO-DP": kit, "FAME (twin teacher)": f"{kit}; teacher {kit}"})
    assert shared == f"every method's encoder (frozen, or the end-to-end start), {kit}"
    mixed = table2.caption_weights({"ResNet-DP": "resnet18: random", "DINO-DP": "dinov2_vits14: random"})
    assert mixed == "ResNet-DP: resnet18: random; DINO-DP: dinov2_vits14: random"


def test_the_runs_own_pretraining_follows_benchmarks_pretrain_recipe(tmp_path, monkeypatch):
    import pretrain as recipe

    import fame.pretrain
    import teleop.twin

    calls = {}
    monkeypatch.setattr(teleop.twin, "record_scripted", lambda out, n, **kw: calls.update(record=(out, n, kw)))
    monkeypatch.setattr(fame.pretrain, "pretrain_encoder", lambda data, out, cfg: calls.update(train=(data, out, cfg)))
    run = table2.Table2(tmp_path / "t2", table2.QUICK, "cpu")
    run.pretraining_data()
    run.pretrain()
    out, n, kw = calls["record"]
    assert n == table2.QUICK.pretrain_episodes and kw["seed"] == recipe.PRETRAIN_SEED
    data, enc, cfg = calls["train"]
    assert data == out and Path(run.weights).parent == enc
    assert cfg.objective == "state" and cfg.image_size == table2.QUICK.student_image
    assert (cfg.train.batch_size, cfg.train.lr) == (recipe.Protocol().pretrain_batch, recipe.Protocol().pretrain_lr)


def test_resnet_dp_trains_end_to_end_by_benchmarks_pretrain_e2e_recipe(tmp_path, monkeypatch):
    import pretrain as recipe

    e2e, calls = recipe.Protocol(), {}
    q = table2.QUICK
    assert (q.baseline_crop, q.baseline_lr, q.baseline_encoder_lr_scale) == (
        e2e.e2e_crop, e2e.e2e_lr, e2e.e2e_encoder_lr_scale)  # fmt: skip
    monkeypatch.setattr(table2, "run_baseline", lambda cfg, data, out, train, **kw: calls.update(a=(cfg, train, kw)))
    table2.Table2(tmp_path / "t2", q, "cpu").resnet_dp()
    cfg, train, kw = calls["a"]
    assert cfg.train_encoder and cfg.group_norm and cfg.crop == q.baseline_crop
    assert (train.epochs, train.lr, train.batch_size) == (q.baseline_epochs, q.baseline_lr, q.batch_size)
    assert kw["encoder_lr_scale"] == q.baseline_encoder_lr_scale
    assert "crop 0.875, lr 0.001, encoder x0.1" in q.settings()


def test_the_command_line_sets_the_heads_widths_in_every_role(tmp_path, monkeypatch):
    seen = {}

    def run(self):
        seen["p"] = self.p
        raise KeyboardInterrupt  # the protocol is all this test needs

    monkeypatch.setattr(table2.Table2, "run", run)
    with pytest.raises(KeyboardInterrupt):
        table2.main(["--down-dims", "128", "256", "512", "--methods", "DINO-DP", "--out", str(tmp_path / "t2")])
    p = seen["p"]
    assert p.down_dims == (128, 256, 512) and p.methods == ("DINO-DP",)
    assert table2.Table2(tmp_path / "t3", p, "cpu").policy("resnet18", p.teacher_image).down_dims == (128, 256, 512)
    assert "U-Net [128, 256, 512]" in p.settings()


def test_a_run_of_other_head_widths_writes_its_own_results_file():
    assert table2.results_name(table2.QUICK, full=False) == "table2.json"
    assert table2.results_name(table2.FULL, full=True) == "table2_full.json"
    wide = replace(table2.QUICK, down_dims=(128, 256, 512))
    assert table2.results_name(wide, full=False) == "table2_d128-256-512.json"
    narrow_full = replace(table2.FULL, down_dims=(32, 64, 128))
    assert table2.results_name(narrow_full, full=True) == "table2_full_d32-64-128.json"
