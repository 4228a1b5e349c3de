"""The cell's twin as a factor environment, and the whole road on it: record -> teacher -> distill -> finetune ->
export -> run -> eval -> report, each hand-off checked."""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from deploy.camera import MockCamera
from deploy.evaluate import DeployEvalConfig
from deploy.robot import MockConfig, MockRobot
from deploy.scene import SCENE_FACTORS, load_scene
from deploy.session import Session, SessionConfig
from fame.checkpoint import read_config
from fame.data.episode import read_episode
from fame.errors import ConfigError
from fame.report import make_report
from teleop.twin import DATASETS, collect_twin, dataset_vary, evaluate_twin


def test_the_twin_datasets_are_d0_one_per_scene_factor_and_dmulti():
    assert DATASETS == ("D0", "D1", "D2", "D3", "Dmulti")
    assert dataset_vary("D0") == ((), ())
    assert [dataset_vary(f"D{k}")[0] for k in (1, 2, 3)] == [(f,) for f in SCENE_FACTORS]
    assert dataset_vary("Dmulti") == (SCENE_FACTORS, (2, 3))
    with pytest.raises(ConfigError, match="D1 \\(camera_pose\\)"):
        dataset_vary("D4")


def test_dmulti_episodes_vary_random_subsets_of_the_given_sizes(tmp_path):
    robot = MockRobot(MockConfig(realtime=False), model=load_scene())
    cfg = SessionConfig(out=str(tmp_path), vary=SCENE_FACTORS, vary_sizes=(2, 3), seed=0)
    with robot, MockCamera(robot, width=32, height=24) as camera:
        session = Session(robot, camera, cfg)
        draws = [session.episode_factors(seed) for seed in range(40)]
        assert {len(d) for d in draws} == {2, 3}
        assert len(set(draws)) == 4  # all three pairs and the triple turn up
        assert draws == [session.episode_factors(seed) for seed in range(40)]  # reproducible from the seed
        extra = session.reset_scene()
        assert set(extra["factor_values"]) == set(session.episode_factors(extra["reset_seed"]))
        session.close()
    with pytest.raises(ConfigError, match="between 1 and the 3 factors"):
        SessionConfig(out=str(tmp_path), vary=SCENE_FACTORS, vary_sizes=(4,))


def test_collecting_a_twin_dataset_resumes_and_records_its_factor(tmp_path):
    out = tmp_path / "D2"
    assert len(collect_twin("D2", 1, out, size=(48, 36)).kept) == 1
    first = out / "episode_0000.mcap"
    stamp = first.stat().st_mtime_ns
    assert collect_twin("D2", 1, out, size=(48, 36)) is None  # complete: nothing recorded
    assert len(collect_twin("D2", 2, out, size=(48, 36)).kept) == 1  # one more, the first kept as it was
    assert first.stat().st_mtime_ns == stamp
    metas = [read_episode(p, decode_images=False).meta for p in sorted(out.glob("*.mcap"))]
    assert all(set(m.factors) == {"table_texture"} and m.success for m in metas)
    assert metas[0].factors != metas[1].factors  # a fresh draw for the resumed episode


def test_the_whole_road_record_teacher_distill_finetune_export_run_eval_report(twin_chain, tmp_path):
    from deploy.cli import main as deploy_main
    from distill.distill import DistillConfig, run_distill
    from distill.export import export_policy
    from distill.finetune import FinetuneConfig, run_finetune
    from distill.student import StudentConfig

    # Record -> teacher: the twin datasets carry the factor metadata, the teacher has one expert per scene factor.
    data = twin_chain.run / "data"
    assert sorted(p.name for p in data.iterdir()) == sorted(DATASETS)
    d1 = read_episode(next((data / "D1").glob("*.mcap")), decode_images=False).meta
    assert set(d1.factors) == {"camera_pose"} and d1.camera == "realsense"
    teacher = read_config(twin_chain.moe)
    assert teacher.mode == "moe" and teacher.factors == list(SCENE_FACTORS)
    assert [p["phase"] for p in teacher.provenance] == ["warmup", "adapter", "adapter", "adapter", "moe"]

    # Teacher -> student: the student's config names its teacher (path and weights).
    train = replace(twin_chain.train, epochs=1)
    student = tmp_path / "student"
    cfg = DistillConfig(student=StudentConfig(weights="none", image_size=(28, 28)), train=train)
    run_distill(twin_chain.moe, [data / "D0", data / "Dmulti", twin_chain.demos], student, cfg)
    s = read_config(student)
    assert s.teacher["path"] == str(Path(twin_chain.moe).resolve()) and s.teacher["mode"] == "moe"
    assert s.teacher["weights_sha256"] and s.teacher["factors"] == list(SCENE_FACTORS)

    # Student -> fine-tuned on the demos -> ONNX, whose actions equal PyTorch's.
    tuned = tmp_path / "tuned"
    run_finetune(student, [twin_chain.demos], tuned, FinetuneConfig(train=train))
    assert read_config(tuned).teacher["path"] == s.teacher["path"]
    exported = export_policy(tuned)
    assert exported.parity.noise < 1e-4 and exported.parity.chunk < 5e-3

    # The ONNX student drives the mock: its log is a valid, complete episode of the run.
    log = tmp_path / "run"
    code = deploy_main(["run", "--robot", "mock", "--clock", "sim", "--policy", str(tuned), "--runtime", "onnx",
                        "--max-seconds", "2", "--record", str(log), "--keys", "none"])  # fmt: skip
    assert code == 0
    ep = read_episode(next(log.glob("*.mcap")))
    assert ep.complete and len(ep) >= 15 and ep.meta.extra["policy"]["runtime"] == "onnx"
    assert ep.meta.extra["policy"]["teacher"]["path"] == s.teacher["path"]
    assert ep.images.shape[1:3] == (48, 64)  # the camera opened at the demos' frame size

    # Eval (where `fame-teleop twin` puts it): the Table II layout; the MoE teacher's episodes log its gate weights,
    # the cells hold their means.
    ev = DeployEvalConfig(out=str(twin_chain.run / "eval"), episodes_id=1, episodes_ood=1, max_seconds=1.5)
    result = evaluate_twin(twin_chain.moe, ev)
    table = (twin_chain.run / "eval" / "eval.md").read_text()
    assert "| Camera Pos ID | Camera Pos OOD | Table Texture ID" in table and "| Average |" in table
    assert len(result["cells"]) == 6 and result["factors"] == list(SCENE_FACTORS)
    gates = [c["gate_weights"] for c in result["cells"].values()]
    assert all(len(g) == 3 and abs(sum(g) - 1) < 1e-5 for g in gates)
    logged = read_episode(next((twin_chain.run / "eval" / "camera_pose-id").glob("*.mcap")))
    assert logged.gate_weights is not None and logged.gate_weights.shape[1] == 3
    np.testing.assert_allclose(logged.gate_weights.sum(axis=1), 1, atol=1e-5)
    assert evaluate_twin(twin_chain.moe, ev) == json.loads((twin_chain.run / "eval" / "eval.json").read_text())

    # The report: gate heatmaps per Table II cell and per dataset, and the t-SNE of two trajectories.
    summary = make_report(twin_chain.run).read_text()
    for png in ("gate_heatmap_eval.png", "gate_heatmap_datasets.png", "tsne.png"):
        assert (twin_chain.run / "report" / png).is_file(), png
    assert "Camera Pos ID" in summary and "random initialisation" in summary


def test_the_twin_evaluation_gives_an_episode_twice_the_experts_time(tmp_path):
    from teleop.twin import EVAL_MAX_SECONDS, TwinConfig

    assert TwinConfig().evaluation.max_seconds == EVAL_MAX_SECONDS
    collect_twin("D0", 2, tmp_path, size=(32, 24))
    seconds = [np.ptp(read_episode(p, decode_images=False).timestamps) / 1e9 for p in sorted(tmp_path.glob("*.mcap"))]
    assert len(seconds) == 2 and 2 * max(seconds) <= EVAL_MAX_SECONDS, seconds  # the whole episode, retreat included
