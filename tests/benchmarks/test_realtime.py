"""benchmarks/realtime.py's join analysis on traces made here: a kink at a join shows at the join, not elsewhere."""

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import realtime


def _trace(kink_at=None, dt=0.004, n=300):
    """Joints moving at constant velocity; at `kink_at` s the velocity of joint 0 turns sharply."""
    q0 = np.array([0.0, -0.4, -0.8, 0.0, 1.2, 0.0])
    out = []
    for k in range(n):
        t = k * dt
        q = q0.copy()
        q[1] += 0.1 * t
        if kink_at is not None and t > kink_at:
            q[0] += 0.3 * (t - kink_at)
        out.append((t, q, None))
    return out


def test_a_kink_at_a_join_shows_in_the_join_cycles_and_a_smooth_join_does_not():
    dt, window = 0.004, 0.1
    kinked = realtime.join_metrics(_trace(kink_at=0.6), [0.6], dt, window)
    smooth = realtime.join_metrics(_trace(), [0.6], dt, window)
    for name in ("position_jump_um", "velocity_jump"):
        assert kinked[name]["joins_p99"] > 20 * max(kinked[name]["ordinary_p99"], 1e-12)
        assert smooth[name]["joins_p99"] < 2 * smooth[name]["ordinary_p99"] + 1e-9


def test_the_report_names_the_machine_and_leaves_unmeasured_cells_blank():
    success = {"successes": 3, "episodes": 4, "seconds_successful_mean": 9.5, "duration_vs_sync": None}
    row = {"policy": "expert", "mode": "splice", "latency_ms": 0, "success": success}
    text = realtime.markdown({"rows": [row], "machine": {"cpu": "AMD EPYC", "cores": 2, "torch_threads": 1,
                                                       "torch": "2.14.1"}, "wall": None})  # fmt: skip
    assert "| expert | splice | 0 | 75 (3/4, " in text and "| 9.50 | - |" in text and "AMD EPYC" in text


def test_an_episode_count_below_one_is_refused_before_anything_runs(tmp_path, capsys):
    assert realtime.main(["--episodes", "0", "--out", str(tmp_path / "rt"), "--no-state-policy"]) == 2
    assert "--episodes must be at least 1" in capsys.readouterr().err and not (tmp_path / "rt").exists()


def test_a_missing_visual_policy_or_an_unknown_policy_to_run_is_refused_with_what_to_give(tmp_path, capsys):
    out = str(tmp_path / "rt")
    assert realtime.main(["--visual-policy", str(tmp_path / "none"), "--out", out, "--no-state-policy"]) == 2
    assert "no visual policy at" in capsys.readouterr().err
    assert realtime.main(["--policies", "state", "--out", out, "--no-state-policy"]) == 2
    assert "--policies state: this run has expert" in capsys.readouterr().err
    # A state policy that is not there is no obstacle to running the visual one, which names what is missing.
    missing = ["--state-policy", str(tmp_path / "no_state"), "--out", out, "--policies", "visual"]
    assert realtime.main(missing) == 2
    assert "--policies visual: this run has expert (give --visual-policy DIR)" in capsys.readouterr().err


def test_the_report_puts_a_trained_policys_wall_clock_rows_beside_the_students():
    pct = {"p50": 2.0, "p99": 5.0}
    row = {k: pct for k in ("arrival_to_cycle_ms", "capture_to_cycle_ms", "capture_to_ready_ms", "build_ms",
                            "queued_to_cycle_ms", "servo_period_ms")}  # fmt: skip
    student = {"threads": 1, "policy": None, "runtime": "onnx", "modes": {"splice": row}}
    trained = {"threads": 1, "policy": "runs/p/policy", "runtime": "torch", "modes": {"splice": row}}
    machine = {"cpu": "AMD EPYC", "cores": 2, "torch_threads": 1, "torch": "2.14.1"}
    text = realtime.markdown({"rows": [], "machine": machine, "wall": student, "wall_trained": trained})
    assert "Wall-clock mock, ONNX student (random weights, 10 DDIM steps), 1 thread(s):" in text
    assert "Wall-clock mock, runs/p/policy (PyTorch), 1 thread(s):" in text
    assert text.count("| splice | 2.0 / 5.0 |") == 2


def test_a_missing_wall_clock_policy_is_refused(tmp_path, capsys):
    args = ["--wall-policy", str(tmp_path / "none"), "--out", str(tmp_path / "rt"), "--no-state-policy"]
    assert realtime.main(args) == 2
    assert "no policy at" in capsys.readouterr().err


def test_the_plot_has_a_panel_only_for_policies_with_success_cells(tmp_path):
    success = {"successes": 3, "episodes": 4, "seconds_successful_mean": 9.5, "duration_vs_sync": None}
    rows = [{"policy": "visual", "mode": "splice", "latency_ms": 0, "success": success},
            {"policy": "expert", "mode": "splice", "latency_ms": 0}]  # fmt: skip
    result = {"policies": {"expert": "expert:scripted", "visual": "v"}, "rows": rows}
    realtime.plot(result, tmp_path / "one.png")
    import matplotlib.image

    assert matplotlib.image.imread(tmp_path / "one.png").shape[1] == 5 * 120  # one 5-inch panel at 120 dpi
    realtime.plot({"policies": {"expert": "expert:scripted"}, "rows": rows[1:]}, tmp_path / "none.png")
    assert not (tmp_path / "none.png").exists()


def _run(tmp, name, outcomes, seeds):
    """A realtime.py run folder with one cell (state, splice, 200 ms) of the given outcomes and reset seeds."""
    detail = [
        {"success": s, "seconds": 10.0 + i, "reset_seed": r, "layout": {"ood": False}, "factors": {}}
        for i, (s, r) in enumerate(zip(outcomes, seeds))
    ]
    cell = {"context": "standard", "layout": "id", "episodes": len(detail), "episodes_detail": detail}
    result = {"policy": {"path": name}, "protocol": {"out": name}, "cells": {"standard/id": cell}}
    d = tmp / name / "eval" / "state" / "splice" / "200ms"
    d.mkdir(parents=True)
    (d / "eval.json").write_text(json.dumps(result))
    return tmp / name


def test_paired_runs_pairs_the_common_episodes_and_refuses_other_draws(tmp_path, monkeypatch):
    import paired_runs

    monkeypatch.setattr(paired_runs, "RESULTS", tmp_path / "results")
    base = _run(tmp_path, "base", [True, False, False, True], [1, 2, 3, 4])
    new = _run(tmp_path, "new", [True, True, False, True, False, True], [1, 2, 3, 4, 5, 6])  # longer: cut to 4
    assert paired_runs.main([str(base), str(new), "--name", "x"]) == 0
    row = json.loads((tmp_path / "results" / "x.json").read_text())["rows"][0]
    assert row["episodes"] == 4 and row["base"]["successes"] == 2 and row["new"]["successes"] == 3
    assert row["difference"] == 0.25 and row["ci95"][0] < 0.25 < row["ci95"][1]
    assert row["new"]["seconds_successful_mean"] == (10 + 11 + 13) / 3
    other = _run(tmp_path, "other", [True] * 4, [1, 2, 9, 4])  # episode 2 met another draw
    assert paired_runs.main([str(base), str(other), "--name", "y"]) == 1
    assert not (tmp_path / "results" / "y.json").exists()


def test_another_jerk_limit_is_another_protocol_and_only_for_the_traced_runs(tmp_path, capsys):
    """--max-jerk is part of the protocol (a folder of cells run under another limit is not resumed with new ones
    mixed in), and the evaluations, which run the kit's default loop, refuse it."""
    out = tmp_path / "run"
    assert realtime.main(["--max-jerk", "40", "--parts", "success", "--no-state-policy", "--out", str(out)]) == 2
    assert "--max-jerk 40 applies to the traced and wall-clock runs" in capsys.readouterr().err
    assert not (out / "protocol.json").exists()  # refused before the folder took a protocol
    out.mkdir(parents=True, exist_ok=True)
    old = {k: v for k, v in realtime.Protocol().__dict__.items() if k != "max_jerk"}  # a folder from before the field
    (out / "protocol.json").write_text(json.dumps(old))
    assert realtime.main(["--parts", "success", "--no-state-policy", "--out", str(out), "--latencies", "0"]) == 2
    assert "differ in max_jerk" in capsys.readouterr().err
