"""Real-time chunk execution side by side: slots (each action a target at its policy tick), splice (a chunk's
actions as timed waypoints the servo loop follows from the cycle it arrives in), splice with the committed prefix,
ACT's temporal ensembling and sync, at injected latencies on the simulated clock, and on the wall-clock mock.

Per execution mode and latency (0, 100, 150, 200, 300 ms charged per chunk on the simulated clock):
- timing: arrival (the chunk computed) to the first servo cycle whose command depends on it, and capture (its newest
  frame) to that cycle;
- joins (the cycles where a new chunk takes over): the commanded TCP's position jump (its second difference: the
  step's departure from the constant-velocity one, um), velocity jump (m/s per cycle) and jerk, within one policy
  period after each join against the other moving cycles; the safety layer's interventions;
- task success and episode duration with the scripted expert, a trained state policy and, given one, a visual policy
  (the frozen pretrained encoder and its head: benchmarks/pretrain.py's), every mode on the same seeded draws, paired
  against slots at the same latency and against the same mode at 0 ms.

On the wall-clock mock (--parts wall): the ONNX student (10 DDIM steps, random weights: timing only) and, with
--wall-policy DIR, a trained policy in PyTorch beside it, with the threads `fame-deploy run` gives them (all cores but
one), slots against splice: arrival and capture to the first influenced cycle, the servo period.

    python benchmarks/realtime.py [--quick] [--out runs/realtime] [--state-policy DIR] [--visual-policy DIR]
        [--parts joins success wall] [--policies ...] [--modes ...] [--latencies ...] [--wall-policy DIR]

The state policy is benchmarks/success.py's (runs/success_mock/state_policy: 50 demos, 200 epochs; that benchmark
makes it). Resumable: evaluations resume cell by cell, finished steps are skipped. Writes OUT/realtime.{json,md},
OUT/realtime.png and copies the JSON to benchmarks/results/realtime.json (the default protocol in runs/realtime; from
another OUT to results/realtime_<OUT's name>.json).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from machine_info import machine, machine_line
from resumable import ResumableRun

from deploy.camera import MockCamera
from deploy.evaluate import DeployEvalConfig, compare_results, evaluate_policy
from deploy.factory import make_robot
from deploy.kinematics import Kinematics
from deploy.loop import ControlLoop, LoopConfig
from deploy.runner import PolicyRunner, RunnerConfig
from deploy.trajectory import TrajectoryLimits
from fame.errors import ConfigError
from fame.stats import format_rate

MODES: dict[str, RunnerConfig] = {
    "slots": RunnerConfig(),
    "splice": RunnerConfig(execution="splice"),
    "splice+prefix": RunnerConfig(execution="splice", prefix=True),
    "ensemble": RunnerConfig(ensemble=0.01),
    "sync": RunnerConfig(sync=True),
    # Only what the arm runs anyway kept: the soft mask's pull on the rest tested against (run when named)
    "splice+hard-prefix": RunnerConfig(execution="splice", prefix=True, prefix_mask="hard"),
}
DEFAULT_MODES = ("slots", "splice", "splice+prefix", "ensemble", "sync")
EXPERT = "expert:scripted"
STATE = "runs/success_mock/state_policy"
PARTS = ("joins", "success", "wall")


@dataclass(frozen=True)
class Protocol:
    """The benchmark's sizes."""

    name: str = "default"
    # 150: a latency that is no multiple of the policy period, where the slot scheme's wait for the next tick shows
    latencies_ms: tuple[int, ...] = (0, 100, 150, 200, 300)
    episodes: int = 20  # ID episodes per (policy, mode, latency), standard context: 1-4 min a cell here
    action_horizon: int = 4  # benchmarks/success.py's final evaluation: 47 of 50 ID for the state policy at 4
    max_seconds: float = 25.0
    join_seconds: float = 12.0  # simulated seconds of the traced run per (mode, latency)
    wall_seconds: float = 8.0
    seed: int = 0
    # The trajectory generator's joint jerk limit the runs ran under (rad/s^3): part of the protocol, so a folder of
    # cells run under another limit (the kit's default was 40 until 2026-12-25) is not resumed with new ones mixed in.
    max_jerk: float = TrajectoryLimits().max_jerk


QUICK = Protocol(name="quick", latencies_ms=(0, 200), episodes=3, join_seconds=4.0, wall_seconds=3.0)


def _modes(policy: str) -> list[str]:
    """The modes a policy runs: an oracle plans without a sampler, so the prefix changes nothing for it."""
    return [m for m in MODES if not (policy == EXPERT and MODES[m].prefix)]


def runner_cfg(mode: str, ms: int, p: Protocol) -> RunnerConfig:
    """The mode's runner at `ms` charged per chunk."""
    return replace(MODES[mode], sim_latency=ms / 1000, action_horizon=p.action_horizon)


# ---------------------------------------------------------------------------------------------- joins and timing
def join_cycles(runner: PolicyRunner, loop: ControlLoop) -> list[tuple[float, float, float]]:
    """(ready, stamp, first influenced cycle's time) per chunk that steered: the splice's take-over cycle, or in the
    slot scheme the cycle that sent the chunk's first command (tagged with its stamp)."""
    if runner.splice:
        return [(p.ready, p.stamp, p.spliced) for p in runner.plans if p.spliced is not None]
    ready = {c.stamp: c.ready for c in runner.ready_chunks}
    return [(ready[tag], tag, t) for tag, t in loop.served if tag in ready]


def join_metrics(
    trace: list[tuple[float, np.ndarray]], joins: list[float], dt: float, window: float, raw: bool = False
) -> dict:
    """Commanded TCP motion from a trace of (time, joints (6,)) per cycle: position jump (the second difference, um),
    velocity jump (m/s per cycle) and jerk (m/s^3), p99 / RMS within `window` s after each join against the other
    cycles that moved (> 1 mm/s); `raw`: the (joins, ordinary) values themselves."""
    kin = Kinematics()
    t = np.array([x[0] for x in trace])
    p = np.stack([kin.fk(x[1])[0] for x in trace])
    v = np.diff(p, axis=0) / dt  # (N-1, 3), v[k] ends at cycle k+1
    d2 = np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=1)  # at cycle k+2
    jerk = np.linalg.norm(np.diff(p, n=3, axis=0), axis=1) / dt**3  # at cycle k+3
    near = np.zeros(t.size, bool)
    for j in joins:
        near |= (t >= j - 1e-9) & (t < j + window)
    moving = np.zeros(t.size, bool)
    moving[1:] = np.linalg.norm(v, axis=1) > 1e-3
    out: dict[str, Any] = {"joins": len(joins)}
    for name, values, offset in (("position_jump_um", 1e6 * d2, 2), ("velocity_jump", d2 / dt, 2), ("jerk", jerk, 3)):
        at = np.arange(values.size) + offset
        j, o = values[near[at]], values[~near[at] & moving[at]]
        out[name] = (j, o) if raw else _summary(j, o)
    return out


def _summary(j: np.ndarray, o: np.ndarray) -> dict[str, float | None]:
    """p99 and RMS of the join cycles' values and of the ordinary ones."""
    return {
        "joins_p99": float(np.percentile(j, 99)) if j.size else None,
        "ordinary_p99": float(np.percentile(o, 99)) if o.size else None,
        "joins_rms": float(np.sqrt(np.mean(j**2))) if j.size else None,
        "ordinary_rms": float(np.sqrt(np.mean(o**2))) if o.size else None,
    }


def traced_run(
    policy: Any,
    cfg: RunnerConfig,
    seconds: float,
    realtime: bool = False,
    max_episode: float = 25.0,
    loop_cfg: LoopConfig | None = None,
) -> dict:
    """Episodes of the mock task (seeds 0, 1, ...) with the loop's trace on, until `seconds` have run: timing per
    chunk, the join metrics pooled over the episodes, the execution's counts and the servo period."""
    from deploy.task import PickPlaceTask

    waits, captures, readies, counts, metrics, interventions, lags = [], [], [], [], [], {}, []
    builds, queued = [], []  # splice: arrival to the hand-over (the plan built), then waiting for the servo cycle
    solves, solve_cpu = [], []  # the builder's wall time (TCP side and IK), and its thread's CPU time
    bridged = []  # plans a servo cycle took before their IK was installed (evaluated through the bridge)
    handovers, ik_after = [], []  # the hand-over's work in the cycle that took the plan; its IK installed after
    passed_by = []  # per plan: servo cycles that began after its arrival and did not take it (0: the very next did)
    sent = []  # arrival to the servo command of the cycle that took it (its hand-over work included)
    periods: list[float] = []
    ran, seed = 0.0, 0
    arm = make_robot("mock", realtime=realtime)
    with arm, MockCamera(arm, width=64, height=48) as cam:
        task = PickPlaceTask(arm)
        while ran < seconds:
            arm.recover()
            task.reset(seed)
            with ControlLoop(arm, loop_cfg) as loop:
                loop.trace = []
                source = task.state_vector if policy.config.uses_state else None
                runner = PolicyRunner(policy, arm, cam, loop, replace(cfg, seed=seed), state_source=source)
                try:
                    runner.warm_up()
                    start = next_t = arm.clock.now()
                    while arm.clock.now() - start < min(max_episode, seconds - ran) and not task.success():
                        runner.tick()
                        next_t += runner.period
                        loop.wait(max(0.0, next_t - arm.clock.now()))
                    runner.stop_arm()
                finally:
                    runner.close()
                ran += arm.clock.now() - start
                joins = join_cycles(runner, loop)
                steered = [j for j in joins if j[2] > joins[0][2]] if joins else []  # the first starts from rest
                metrics.append((loop.trace, [j[2] for j in steered], loop.dt, runner.period))
                fk = loop.kin.fk  # how far the commanded TCP trails the reference it follows (splice)
                lags += [float(np.linalg.norm(fk(q)[0] - fk(r)[0])) for _, q, r in loop.trace if r is not None]
                waits += [max(0.0, c - r) for r, _, c in joins]
                captures += [c - s for _, s, c in joins]
                readies += [r - s for r, s, _ in joins]
                if runner.splice:
                    took = [p for p in runner.plans if p.spliced is not None]
                    builds += [p.queued - p.ready for p in took]
                    solves += [p.solve_s for p in took]
                    solve_cpu += [p.solve_cpu_s for p in took]
                    bridged += [p.bridged for p in took]
                    handovers += [p.handover_s for p in took]
                    sent += [p.sent - p.ready for p in took if p.sent is not None]
                    cycles = np.array([c[0] for c in loop.trace])
                    passed_by += [int(np.sum((cycles > p.ready) & (cycles < p.spliced))) for p in took]
                    ik_after += [max(0.0, p.solved - p.spliced) for p in took if p.solved is not None]
                    queued += [p.spliced - p.queued for p in took]
                counts.append(runner.execution_stats())
                for k, v in loop.interventions.items():
                    interventions[k] = interventions.get(k, 0) + v
                periods += list(loop.timings.data["period"])
                dt = loop.dt
            seed += 1
    trace = [x for m in metrics for x in m[0]]
    joins_all = [j for m in metrics for j in m[1]]
    pooled = join_metrics_pooled(metrics)
    return {
        "episodes": seed,
        "seconds": ran,
        "arrival_to_cycle_ms": _pct(waits),
        "capture_to_cycle_ms": _pct(captures),
        "capture_to_ready_ms": _pct(readies),
        "build_ms": _pct(builds),
        "solve_ms": _pct(solves),
        "solve_cpu_ms": _pct(solve_cpu),
        "queued_to_cycle_ms": _pct(queued),
        "bridged_share": float(np.mean(bridged)) if bridged else None,
        "handover_ms": _pct(handovers),
        "arrival_to_sent_ms": _pct(sent),
        "ik_after_takeover_ms": _pct(ik_after),
        "cycles_passed_by": {
            "max": max(passed_by, default=0),
            "plans_passed_by": int(np.count_nonzero(passed_by)),
            "plans": len(passed_by),
        }
        if passed_by
        else None,
        **pooled,
        "interventions": interventions,
        "execution": counts,
        "servo_period_ms": _pct(periods),
        "lag_mm": _pct(lags),  # (the helper's x1000 turns m into mm)
        "servo_dt_ms": 1000 * dt,
        "cycles": len(trace),
        "join_count": len(joins_all),
    }


def join_metrics_pooled(runs: list[tuple[list, list[float], float, float]]) -> dict:
    """join_metrics over several episodes' traces (each analysed alone, the values pooled)."""
    parts = [join_metrics(trace, joins, dt, window, raw=True) for trace, joins, dt, window in runs if len(trace) > 4]
    out: dict[str, Any] = {}
    for name in ("position_jump_um", "velocity_jump", "jerk"):
        j = np.concatenate([p[name][0] for p in parts]) if parts else np.zeros(0)
        o = np.concatenate([p[name][1] for p in parts]) if parts else np.zeros(0)
        out[name] = _summary(j, o)
    return out


def _pct(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None, "n": 0}
    a = 1000 * np.asarray(values, float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}


# ---------------------------------------------------------------------------------------------- the benchmark
class Realtime(ResumableRun):
    """The steps: traced runs (joins), evaluations (success), the wall-clock runs."""

    def __init__(
        self,
        out: str | Path,
        protocol: Protocol,
        state_policy: str | None,
        parts: tuple[str, ...],
        modes: tuple[str, ...] = DEFAULT_MODES,
        latencies: tuple[int, ...] | None = None,
        visual_policy: str | None = None,
        run_policies: tuple[str, ...] | None = None,
        wall_policy: str | None = None,
    ) -> None:
        """`modes`, `latencies` and `run_policies` choose which of the protocol's cells run now (the rest can run
        later); a visual policy (benchmarks/pretrain.py's frozen-encoder one) is evaluated beside the state policy."""
        if "success" in parts and protocol.max_jerk != TrajectoryLimits().max_jerk:
            raise ConfigError(
                f"--max-jerk {protocol.max_jerk:g} applies to the traced and wall-clock runs (--parts joins wall); the "
                f"evaluations run the kit's default loop ({TrajectoryLimits().max_jerk:g} rad/s^3)"
            )
        super().__init__(out, protocol)
        self.modes, self.latencies = modes, latencies or protocol.latencies_ms
        self.policies = {"expert": EXPERT}
        for who, folder, how in (
            ("state", state_policy, "`python benchmarks/success.py --only mock --out runs/success_mock` trains it "
             "(runs/success_mock/state_policy), or give --state-policy DIR, or --no-state-policy"),
            ("visual", visual_policy, "`python benchmarks/pretrain.py --policy-only state` trains one "
             "(runs/pretrain_state/policy)"),
        ):  # fmt: skip
            if not folder:
                continue
            if not (Path(folder) / "config.json").is_file():
                if run_policies and who not in run_policies:  # not asked for now: its cells are left out
                    continue
                raise ConfigError(f"no {who} policy at {folder}: {how}")
            self.policies[who] = folder
        unknown = sorted(set(run_policies or ()) - set(self.policies))
        if unknown:
            hint = " (give --visual-policy DIR)" if "visual" in unknown else ""
            raise ConfigError(f"--policies {' '.join(unknown)}: this run has {', '.join(self.policies)}{hint}")
        self.run_policies = tuple(run_policies or self.policies)
        if wall_policy and not (Path(wall_policy) / "config.json").is_file():
            raise ConfigError(f"no policy at {wall_policy} for the wall-clock part (--wall-policy)")
        self.wall_policy = wall_policy
        self.parts = parts

    def results_file(self, name: str) -> Path:
        """Where a step keeps its JSON."""
        return self.out / "steps" / f"{name}.json"

    def _save(self, name: str, result: Any) -> None:
        f = self.results_file(name)
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps(result, indent=2))

    def eval_dir(self, who: str, mode: str, ms: int) -> Path:
        """A (policy, mode, latency) evaluation's folder."""
        return self.out / "eval" / who / mode / f"{ms}ms"

    def evaluate(self, who: str, mode: str, ms: int) -> None:
        """The standard context's ID episodes on the seeded draws every mode shares."""
        cfg = DeployEvalConfig(
            out=str(self.eval_dir(who, mode, ms)),
            contexts=("standard",),
            episodes_id=self.p.episodes,
            episodes_ood=0,
            seed=self.p.seed,
            max_seconds=self.p.max_seconds,
            runner=runner_cfg(mode, ms, self.p),
        )
        evaluate_policy(self.policies[who], cfg)

    def joins(self, who: str, mode: str, ms: int) -> None:
        """A traced run on the simulated clock."""
        from deploy.evaluate import load_eval_policy

        policy = load_eval_policy(self.policies[who])
        run = traced_run(policy, runner_cfg(mode, ms, self.p), self.p.join_seconds, loop_cfg=self.loop_cfg())
        self._save(f"joins-{who}-{mode}-{ms}", run)

    def loop_cfg(self) -> LoopConfig:
        """The servo loop of the traced and wall-clock runs: the kit's, at the protocol's jerk limit."""
        return LoopConfig(limits=replace(TrajectoryLimits(), max_jerk=self.p.max_jerk))

    def wall(self, trained: str | None = None) -> None:
        """The wall-clock mock, slots against splice: the ONNX student (timing only: random weights), or a `trained`
        policy in PyTorch (its chunks are the ones a policy that does the task sends, smooth where random ones zigzag
        and take more IK iterations to solve)."""
        import os

        import torch
        from bench_policies import save_and_export, student_policy, teacher_policy

        from deploy.evaluate import load_eval_policy
        from fame.runtime import load_runtime

        threads = max(1, (os.cpu_count() or 2) - 1)  # fame-deploy run leaves a core to the servo loop
        out = {}
        with tempfile.TemporaryDirectory() as tmp:
            if trained:
                before = torch.get_num_threads()
                torch.set_num_threads(threads)
                policy = load_eval_policy(trained)
            else:
                d = save_and_export(student_policy(teacher_policy(126), 96), Path(tmp) / "student", 10)
                policy = load_runtime(d, "onnx", threads=threads)
            try:
                for mode in ("slots", "splice", "splice+prefix"):
                    cfg = replace(MODES[mode], action_horizon=self.p.action_horizon)
                    print("  wall clock:", mode, flush=True)
                    out[mode] = traced_run(policy, cfg, self.p.wall_seconds, realtime=True, loop_cfg=self.loop_cfg())
            finally:
                if trained:
                    torch.set_num_threads(before)
        what = {"policy": trained, "runtime": "torch"} if trained else {"policy": None, "runtime": "onnx"}
        self._save("wall-trained" if trained else "wall", {"threads": threads, **what, "modes": out})

    def run(self) -> dict[str, Any]:
        """Every step (those done before are skipped), then the report."""
        for who in [w for w in self.policies if w in self.run_policies]:
            for mode in [m for m in _modes(self.policies[who]) if m in self.modes]:
                for ms in [x for x in self.p.latencies_ms if x in self.latencies]:
                    if "joins" in self.parts:
                        self.step(f"joins {who} {mode} {ms} ms", lambda w=who, m=mode, x=ms: self.joins(w, m, x))
                    if "success" in self.parts:
                        self.step(f"eval {who} {mode} {ms} ms", lambda w=who, m=mode, x=ms: self.evaluate(w, m, x))
        if "wall" in self.parts:
            self.step("wall clock", self.wall)
            if self.wall_policy:
                # Named after the policy: another --wall-policy in the same folder runs again instead of reporting
                # the one before.
                self.step(f"wall clock, {self.wall_policy}", lambda: self.wall(self.wall_policy))
        return self.collect()

    def collect(self) -> dict[str, Any]:
        """The results of every finished step, the paired comparisons, the table."""
        rows = []
        for who in self.policies:
            for mode in _modes(self.policies[who]):
                for ms in self.p.latencies_ms:
                    row: dict[str, Any] = {"policy": who, "mode": mode, "latency_ms": ms}
                    f = self.results_file(f"joins-{who}-{mode}-{ms}")
                    if f.is_file():
                        row["joins"] = json.loads(f.read_text())
                    e = self.eval_dir(who, mode, ms) / "eval.json"
                    if e.is_file():
                        r = json.loads(e.read_text())
                        cell = r["cells"]["standard/id"]
                        row["success"] = {"successes": cell["successes"], "episodes": cell["episodes"]}
                        done = [x["seconds"] for x in cell["episodes_detail"] if x["success"]]
                        row["success"]["seconds_successful_mean"] = float(np.mean(done)) if done else None
                        row["_eval"] = r
                    if len(row) > 3:  # a cell that ran (the protocol's others stay out of the tables)
                        rows.append(row)
        for row in rows:  # paired: against slots at the same latency, and against the same mode at 0 ms
            if "_eval" not in row:
                continue
            for key, other in (("vs_slots", ("slots", row["latency_ms"])), ("vs_0ms", (row["mode"], 0))):
                base = next((r for r in rows if r["policy"] == row["policy"] and (r["mode"], r["latency_ms"]) ==
                             other and "_eval" in r), None)  # fmt: skip
                if base is not None and base is not row:
                    d = compare_results(["base", "this"], [base["_eval"], row["_eval"]])["average"]["differences"][0]
                    row["success"][key] = {"difference": d["difference"], "ci95": d["ci95"]}
            sync = next((r for r in rows if r["policy"] == row["policy"] and r["mode"] == "sync" and
                         r["latency_ms"] == row["latency_ms"] and "_eval" in r), None)  # fmt: skip
            a, b = row["success"]["seconds_successful_mean"], sync and sync["success"]["seconds_successful_mean"]
            row["success"]["duration_vs_sync"] = a / b if a and b else None
        for row in rows:
            row.pop("_eval", None)
        wall, trained = self.results_file("wall"), self.results_file("wall-trained")
        return {
            "protocol": self.p.__dict__,
            "machine": machine(),
            "policies": self.policies,
            "rows": rows,
            "wall": json.loads(wall.read_text()) if wall.is_file() else None,
            "wall_trained": json.loads(trained.read_text()) if trained.is_file() else None,
        }


# ---------------------------------------------------------------------------------------------- the report
def _f(x: Any, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _diff(d: dict[str, Any] | None) -> str:
    """A paired difference in points with its interval."""
    if d is None:
        return "-"
    return f"{100 * d['difference']:+.0f} ({100 * d['ci95'][0]:+.0f} to {100 * d['ci95'][1]:+.0f})"


def _header(*cols: str) -> list[str]:
    """A markdown table's first two lines."""
    return ["| " + " | ".join(cols) + " |", "|---" * len(cols) + "|"]


def _ratio(a: Any, b: Any) -> str:
    return "-" if a is None or not b else f"{a / b:.2f}"


def markdown(result: dict[str, Any]) -> str:
    """The tables: timing and joins per mode and latency, success paired, the wall-clock rows."""
    lines = _header(
        "policy", "mode", "latency ms", "arrival → cycle p99 ms", "capture → cycle p99 ms", "capture → ready p99 ms",
        "position jump p99 um (joins / ordinary)", "velocity jump p99 ratio", "jerk RMS ratio", "lag p99 mm",
        "interventions",
    )  # fmt: skip
    for r in result["rows"]:
        j = r.get("joins")
        if not j:
            continue
        pj, vj, jk = j["position_jump_um"], j["velocity_jump"], j["jerk"]
        lines.append(
            f"| {r['policy']} | {r['mode']} | {r['latency_ms']} | {_f(j['arrival_to_cycle_ms']['p99'])} | "
            f"{_f(j['capture_to_cycle_ms']['p99'])} | {_f(j['capture_to_ready_ms']['p99'])} | "
            f"{_f(pj['joins_p99'], 2)} / {_f(pj['ordinary_p99'], 2)} | {_ratio(vj['joins_p99'], vj['ordinary_p99'])} | "
            f"{_ratio(jk['joins_rms'], jk['ordinary_rms'])} | {_f((j.get('lag_mm') or {}).get('p99'))} | "
            f"{sum(j['interventions'].values())} |"
        )
    lines += ["", *_header("policy", "mode", "latency ms", "success (k/n, 95 % CI)",
                           "− slots, same latency (pts, 95 % CI)", "− same mode at 0 ms", "mean successful episode s",
                           "duration / sync")]  # fmt: skip
    for r in result["rows"]:
        s = r.get("success")
        if not s:
            continue
        lines.append(
            f"| {r['policy']} | {r['mode']} | {r['latency_ms']} | {format_rate(s['successes'], s['episodes'])} | "
            f"{_diff(s.get('vs_slots'))} | {_diff(s.get('vs_0ms'))} | {_f(s['seconds_successful_mean'], 2)} | "
            f"{_f(s['duration_vs_sync'], 2)} |"
        )
    for w in (result.get("wall"), result.get("wall_trained")):
        if not w:
            continue
        who = (
            f"{w['policy']} (PyTorch)" if w.get("policy") else "ONNX student (random weights, 10 DDIM steps)"
        )  # fmt: skip
        lines += ["", f"Wall-clock mock, {who}, {w['threads']} thread(s):", ""]
        lines += _header("mode", "arrival → cycle p50 / p99 ms", "→ its command sent p50 / p99 ms",
                         "hand-over work in it p50 / p99 ms",
                         "IK installed after p50 / p99 ms", "taken before its IK", "plans a cycle passed by",
                         "capture → ready p50 / p99 ms",
                         "capture → cycle p50 / p99 ms", "servo period p99 ms")  # fmt: skip
        none = {"p50": None, "p99": None}
        for mode, x in w["modes"].items():
            a, c, rd = x["arrival_to_cycle_ms"], x["capture_to_cycle_ms"], x["capture_to_ready_ms"]
            b, q = x.get("handover_ms", none), x.get("ik_after_takeover_ms", none)  # (runs before the bridge)
            sn = x.get("arrival_to_sent_ms", none)
            lines.append(
                f"| {mode} | {_f(a['p50'])} / {_f(a['p99'])} | {_f(sn['p50'])} / {_f(sn['p99'])} | "
                f"{_f(b['p50'])} / {_f(b['p99'])} | "
                f"{_f(q['p50'])} / {_f(q['p99'])} | {_share(x.get('bridged_share'))} | {_passed(x)} | "
                f"{_f(rd['p50'])} / {_f(rd['p99'])} | "
                f"{_f(c['p50'])} / {_f(c['p99'])} | {_f(x['servo_period_ms']['p99'], 2)} |"
            )
    lines.append(f"\nMachine: {machine_line(result['machine'])}.")
    return "\n".join(lines) + "\n"


def _passed(x: dict) -> str:
    """How many plans a servo cycle after their arrival passed by, of how many taken ('-' before it was recorded)."""
    c = x.get("cycles_passed_by")
    return "-" if c is None else f"{c['plans_passed_by']} of {c['plans']}"


def _share(x: float | None) -> str:
    """A share as a percentage ('-' where not recorded: runs before the bridge)."""
    return "-" if x is None else f"{100 * x:.0f} %"


def plot(result: dict[str, Any], path: Path) -> None:
    """Success against injected latency per mode, one panel per policy, with the 95 % intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fame.stats import wilson_interval

    # A panel per policy with success cells (a run of some policies leaves the others' panels out)
    who = [p for p in result["policies"] if any(r["policy"] == p and r.get("success") for r in result["rows"])]
    if not who:
        return
    fig, axes = plt.subplots(1, len(who), figsize=(5 * len(who), 3.6), squeeze=False)
    for ax, name in zip(axes[0], who):
        for mode in MODES:
            rows = [r for r in result["rows"] if r["policy"] == name and r["mode"] == mode and r.get("success")]
            if not rows:
                continue
            k_mode = list(MODES).index(mode)  # one colour per mode in both panels, offset so equal lines show
            x = [r["latency_ms"] + 4 * (k_mode - 2) for r in rows]
            k = [r["success"]["successes"] for r in rows]
            n = [r["success"]["episodes"] for r in rows]
            y = [100 * a / b for a, b in zip(k, n)]
            lo, hi = zip(*[wilson_interval(a, b) for a, b in zip(k, n)])
            ax.errorbar(x, y, yerr=[np.subtract(y, 100 * np.array(lo)), 100 * np.array(hi) - y], marker="o",
                        capsize=3, label=mode, color=f"C{k_mode}")  # fmt: skip
        ax.set_title(name)
        ax.set_xlabel("latency charged per chunk (ms)")
        ax.set_ylabel("success (%)")
        ax.set_ylim(-5, 105)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Run (or continue) the benchmark and print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few episodes and seconds (a smoke run)")
    ap.add_argument("--out", default=None, help="run directory (default runs/realtime or runs/realtime_quick)")
    ap.add_argument("--state-policy", default=STATE, help=f"a trained state policy (default {STATE})")
    ap.add_argument("--no-state-policy", action="store_true", help="the expert only")
    ap.add_argument("--visual-policy", help="a visual policy too (pretrain.py --policy-only state makes one)")
    ap.add_argument("--policies", nargs="+", choices=("expert", "state", "visual"), help="the policies to run now")
    ap.add_argument("--wall-policy", help="also a trained policy (PyTorch) on the wall-clock mock, beside the student")
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    ap.add_argument("--modes", nargs="+", default=list(DEFAULT_MODES), choices=list(MODES),
                    help=f"the modes to run now (default {' '.join(DEFAULT_MODES)})")  # fmt: skip
    ap.add_argument("--latencies", nargs="+", type=int, help="the protocol's latencies (ms) to run now")
    ap.add_argument("--threads", type=int, help="torch threads for the simulated-clock parts (default: all)")
    ap.add_argument("--episodes", type=int, help="ID episodes per success cell (default 20; another count is "
                    "another protocol, in runs/realtime_<N>ep unless --out)")  # fmt: skip
    ap.add_argument("--action-horizon", type=int, help="actions executed per chunk (default 4; another count is "
                    "another protocol, in runs/realtime_<N>a unless --out)")  # fmt: skip
    ap.add_argument("--join-seconds", type=float, help="simulated seconds of each traced run of the joins part "
                    "(default 12, 4 with --quick; another length is another protocol, in runs/realtime_<N>s unless "
                    "--out: run it with --parts joins)")  # fmt: skip
    ap.add_argument("--wall-seconds", type=float, help="seconds per mode of the wall part (default 8, 3 with --quick; "
                    "another length is another protocol, in runs/realtime_<N>w unless --out)")  # fmt: skip
    ap.add_argument("--max-jerk", type=float, help="the joint jerk limit (rad/s^3) of the joins and wall parts "
                    f"(default the kit's, {TrajectoryLimits().max_jerk:g}; another is another protocol, in "
                    "runs/realtime_<N>j unless --out)")  # fmt: skip
    a = ap.parse_args(argv)
    if a.threads:  # beside another torch process, oversubscribed cores make every chunk many times slower
        import torch

        torch.set_num_threads(a.threads)
    logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    p = QUICK if a.quick else Protocol()
    base = p.name
    fields = (("episodes", "ep"), ("action_horizon", "a"), ("join_seconds", "s"), ("wall_seconds", "w"))
    fields += (("max_jerk", "j"),)
    for field, tag in fields:
        value = getattr(a, field)
        if value is None:
            continue
        if value < 1:
            print(f"realtime.py: --{field.replace('_', '-')} must be at least 1, got {value}", file=sys.stderr)
            return 2
        if value != getattr(p, field):  # another protocol, named after what differs
            p = replace(p, name=f"{p.name}-{value:g}{tag}", **{field: value})
    default = Path("runs/realtime")
    out = Path(a.out) if a.out else Path(f"runs/realtime{'_quick' if a.quick else ''}")
    if p.name != base and not a.out:
        out = Path(f"runs/realtime_{p.name[len(base) + 1 :]}")  # another protocol: never the default's folder
    t0 = time.perf_counter()
    state = None if a.no_state_policy else a.state_policy
    try:
        result = Realtime(out, p, state, tuple(a.parts), tuple(a.modes), tuple(a.latencies or ()), a.visual_policy,
                          tuple(a.policies or ()), a.wall_policy).run()  # fmt: skip
    except ConfigError as e:  # what to give instead, without a traceback
        print(f"realtime.py: {e}", file=sys.stderr)
        return 2
    text = markdown(result)
    print(text)
    (out / "realtime.json").write_text(json.dumps(result, indent=2))
    (out / "realtime.md").write_text(text)
    plot(result, out / "realtime.png")
    if not a.quick:
        results = Path(__file__).resolve().parent / "results"
        # Only the default protocol run in the default folder is results/realtime.json; a run elsewhere (other cells,
        # policies or episodes) gets a file named after its folder.
        same = p.name == "default" and out.resolve() == default.resolve()
        stem = "realtime" if same else out.name if out.name.startswith("realtime_") else f"realtime_{out.name}"
        shutil.copyfile(out / "realtime.json", results / f"{stem}.json")
        if same and (out / "realtime.png").is_file():  # the README's figure
            shutil.copyfile(out / "realtime.png", results / "realtime.png")
    figure = ", realtime.png" if (out / "realtime.png").is_file() else ""
    print(f"written: {out}/realtime.json, realtime.md{figure} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
