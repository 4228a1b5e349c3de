"""Arrival to the first servo cycle on the wall clock, spliced chunks: Python's switch interval against the loop's,
back to back in one run, with the plan builder's solve alone beside it.

    python benchmarks/splice_wall.py [--policy DIR] [--seconds 20] [--rounds 2] [--out runs/splice_wall]
    PYTHONPATH=OTHER_CHECKOUT python benchmarks/splice_wall.py --build-only NAME   # another commit's builder alone

A chunk's plan is solved in the inference thread when it arrives and taken by the next servo cycle. Both threads run
Python, and a thread that wants the interpreter waits for the one holding it up to the switch interval (5 ms by
default, longer than the mock's 4 ms servo period): `LoopConfig.switch_interval` lowers it while the loop runs. The
rounds alternate the two settings (A B A B ...) so drift in the machine's load falls on both. The policy is a
trained one in PyTorch (`--policy`), else the ONNX student with random weights (timing only). Writes OUT/result.json
and OUT/result.md, and copies the JSON to benchmarks/results/splice_wall.json.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from machine_info import machine, machine_line

from deploy.factory import make_robot
from deploy.loop import ControlLoop
from deploy.reference import PlanBuilder
from deploy.runner import RunStopped

RESULTS = Path(__file__).resolve().parent / "results"
VARIANTS = ("python default (5 ms)", "loop's (0.5 ms)")  # LoopConfig(switch_interval=None), LoopConfig()
KEYS = ("arrival_to_cycle_ms", "build_ms", "solve_ms", "solve_cpu_ms", "queued_to_cycle_ms", "servo_period_ms")


def build_times(chunks: int = 300, horizon: int = 12, seed: int = 0) -> dict[str, float]:
    """The plan builder alone (one thread, nothing beside it): smooth random chunks of `horizon` 4-8 mm steps from
    the mock's start, ms p50 / p99 a chunk (the first 10 left out: they warm the caches)."""
    rng = np.random.default_rng(seed)
    arm = make_robot("mock", realtime=False)
    with arm, ControlLoop(arm) as loop:
        builder = PlanBuilder(loop.safety, loop.target_rotation, loop.cfg.ik, loop.kin)
        times = []
        for k in range(chunks):
            turn = np.array([[np.cos(0.3 * i + k), np.sin(0.3 * i + k), -0.3] for i in range(horizon)])
            steps = turn * rng.uniform(0.004, 0.008) + rng.normal(0, 0.001, (horizon, 3))
            actions = np.concatenate([steps, -np.ones((horizon, 1))], axis=1)
            t = time.perf_counter()
            builder.build(actions, 0.0, 0.1, loop.commanded_q, np.zeros(6), None, 0.0, 0.0)
            times.append(time.perf_counter() - t)
    a = 1000 * np.asarray(times[10:])
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}


def load_policy(trained: str | None, threads: int, tmp: Path) -> Any:
    """The trained policy (PyTorch) or the random ONNX student, at `threads`."""
    if trained:
        import torch

        from deploy.evaluate import load_eval_policy

        torch.set_num_threads(threads)
        return load_eval_policy(trained)
    from bench_policies import save_and_export, student_policy, teacher_policy

    from fame.runtime import load_runtime

    return load_runtime(save_and_export(student_policy(teacher_policy(126), 96), tmp / "student", 10), "onnx", threads)


def pooled(runs: list[dict]) -> dict[str, Any]:
    """Over the rounds: each round's p50 and p99 averaged, weighted by its count (the rounds' own are in the JSON)."""
    out = {}
    for key in KEYS:
        n = np.array([r[key]["n"] for r in runs], float)
        out[key] = {q: float(np.average([r[key][q] for r in runs], weights=n)) for q in ("p50", "p99")}
        out[key]["n"] = int(n.sum())
    return out


def markdown(result: dict[str, Any]) -> str:
    """The table: each setting's percentiles and the ratio of the loop's to Python's."""
    base, new = (result["variants"][v]["pooled"] for v in VARIANTS)
    lines = [
        "| ms, the rounds' p50 / p99 averaged | " + " | ".join(VARIANTS) + " | ratio p50 / p99 |",
        "|---|---|---|---|",
    ]
    for key in KEYS:
        a, b = base[key], new[key]
        cells = [f"{x['p50']:.2f} / {x['p99']:.2f} (n {x['n']})" for x in (a, b)]
        ratio = " / ".join(f"{b[q] / a[q]:.2f}" if a[q] else "-" for q in ("p50", "p99"))
        lines.append(f"| {key} | {cells[0]} | {cells[1]} | {ratio} |")
    lines += [
        "",
        build_line(result["build_alone_ms"]),
        f"Policy: {result['policy'] or 'the ONNX student, random weights'}; {result['seconds']} s a round, "
        f"{result['rounds']} rounds a setting, alternating; {machine_line(result['machine'])}.",
    ]
    if result.get("stopped_rounds"):
        lines.append(f"Rounds the runner stopped, left out: {'; '.join(result['stopped_rounds'])}.")
    return "\n".join(lines)


def build_line(times: dict[str, dict[str, float]]) -> str:
    """The builder-alone figures in a sentence."""
    parts = [f"{h} waypoints {t['p50']:.2f} / {t['p99']:.2f} ms" for h, t in times.items()]
    n = next(iter(times.values()))["n"]
    return f"The plan builder alone, p50 / p99 a chunk ({n} chunks each): {', '.join(parts)}."


def all_build_times() -> dict[str, dict[str, float]]:
    """build_times for 4 waypoints (a plan at up to 200 ms of delay) and 12."""
    return {str(h): build_times(horizon=h) for h in (4, 12)}


def main(argv: list[str] | None = None) -> int:
    """Run both settings, print the table, write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", help="a trained policy directory (PyTorch); default: the random ONNX student")
    ap.add_argument("--seconds", type=float, default=20.0, help="wall seconds a round (default 20)")
    ap.add_argument("--rounds", type=int, default=2, help="rounds per setting, alternating (default 2)")
    ap.add_argument("--out", default="runs/splice_wall")
    ap.add_argument("--build-only", metavar="NAME",
                    help="only the builder alone, appended to benchmarks/results/NAME.json's runs (with PYTHONPATH "
                    "set to another checkout: that code's builder; alternate the two to compare)")  # fmt: skip
    a = ap.parse_args(argv)
    if a.build_only:
        import deploy

        run = {"deploy": str(Path(deploy.__file__).parent), "at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
               "build_alone_ms": all_build_times()}  # fmt: skip
        print(build_line(run["build_alone_ms"]), f"(deploy from {run['deploy']})")
        path = RESULTS / f"{a.build_only}.json"
        record = json.loads(path.read_text()) if path.is_file() else {"machine": machine(), "runs": []}
        record["runs"].append(run)
        RESULTS.mkdir(exist_ok=True)
        path.write_text(json.dumps(record, indent=2))
        return 0
    if a.policy and not (Path(a.policy) / "config.json").is_file():
        ap.error(f"--policy {a.policy} has no config.json: give a trained policy's directory")
    if a.seconds <= 0 or a.rounds < 1:
        ap.error("--seconds must be positive and --rounds at least 1")
    threads = max(1, (os.cpu_count() or 2) - 1)  # fame-deploy run leaves a core to the servo loop
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    # Imported here: --build-only also runs on an older checkout's deploy package, which these may not match.
    from realtime import MODES, Protocol, traced_run

    from deploy.loop import LoopConfig

    settings = dict(zip(VARIANTS, (LoopConfig(switch_interval=None), LoopConfig())))
    cfg = replace(MODES["splice"], action_horizon=Protocol().action_horizon)
    runs: dict[str, list[dict]] = {v: [] for v in VARIANTS}
    stopped: list[str] = []  # rounds the runner stopped (a stalled machine: chunks older than the limit)
    with tempfile.TemporaryDirectory() as tmp:
        policy = load_policy(a.policy, threads, Path(tmp))
        for r in range(a.rounds):
            for name, loop_cfg in settings.items():
                print(f"round {r + 1}/{a.rounds}: switch interval {name}", flush=True)
                try:
                    runs[name].append(traced_run(policy, cfg, a.seconds, realtime=True, loop_cfg=loop_cfg))
                except RunStopped as e:
                    print(f"  round stopped, left out: {e}", flush=True)
                    stopped.append(f"round {r + 1}, {name}: {e}")
    if any(not rs for rs in runs.values()):
        print("splice_wall: a setting has no finished round (the runner stopped every one)", file=sys.stderr)
        return 1
    result = {
        "policy": a.policy,
        "seconds": a.seconds,
        "rounds": a.rounds,
        "threads": threads,
        "machine": machine(),
        "build_alone_ms": all_build_times(),
        "stopped_rounds": stopped,
        "variants": {
            v: {"pooled": pooled(rs), "rounds": [{k: x[k] for k in KEYS} for x in rs]} for v, rs in runs.items()
        },
    }
    text = markdown(result)
    print(text)
    (out / "result.json").write_text(json.dumps(result, indent=2))
    (out / "result.md").write_text(text + "\n")
    RESULTS.mkdir(exist_ok=True)
    shutil.copy(out / "result.json", RESULTS / "splice_wall.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
