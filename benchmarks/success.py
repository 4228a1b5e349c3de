"""Policies that succeed, without pretrained weights: the kit's head, normalisation, action contract, runner and
evaluation, measured by task success on this machine.

- The scripted expert through the runner (`expert:scripted`) on the mock at injected latencies (0, 100, 200, 300 ms
  charged per chunk on the simulated clock): the runner's ceiling; what it loses is the runner's cost.
- A state policy (the DP head on the mock task's privileged state and proprio) trained on 50 scripted
  demonstrations (the paper's count for the standard environment), with its learning curve (success against
  training minutes, one point per checkpoint) and a final evaluation with the measured latency charged.
- State policies in Meta-World on three tasks, 50 scripted demonstrations each, evaluated in the standard scene.

Every evaluation runs in the standard context with ID and OOD layouts (mock) and reports successes, episodes and a
95 % Wilson interval; the expert's latencies and the state policy meet the same seeded draws. It prints a table and
writes OUT/success.{json,md} and OUT/success.png, and copies the JSON to benchmarks/results/success.json.

    python benchmarks/success.py [--out runs/success] [--quick] [--skip-metaworld]

Resumable: finished steps are in OUT/timings.json (a half-trained policy continues from its last checkpoint, a
half-run evaluation from its last finished cell); the same command continues after an interruption.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from machine_info import machine, machine_line
from resumable import ResumableRun

from deploy.evaluate import DeployEvalConfig, evaluate_policy
from deploy.runner import RunnerConfig
from fame.errors import ConfigError
from fame.models.policy import PolicyConfig
from fame.pipeline import run_baseline
from fame.stats import format_rate, wilson_interval
from fame.train import TrainConfig

log = logging.getLogger("success")
PARTS = ("expert", "mock", "metaworld")  # the expert through the runner, the mock state policy, Meta-World


@dataclass(frozen=True)
class Protocol:
    """The benchmark's sizes (defaults: the goals' episode counts, sized for a 2-core machine)."""

    name: str = "default"
    latencies_ms: tuple[int, ...] = (0, 100, 200, 300)
    expert_id: int = 50
    expert_ood: int = 10
    demos: int = 50
    frame_size: tuple[int, int] = (64, 48)  # recorded (W, H): a state policy reads no pixels; the log keeps them
    down_dims: tuple[int, ...] = (32, 64, 128)
    batch_size: int = 256  # per sample about 1.7x cheaper than 64 on 2 cores (U-Net 32/64/128: 171 vs 73 ms a step)
    lr: float = 1e-3
    epochs: int = 200
    checkpoint_every: int = 50  # a learning-curve point each
    curve_id: int = 10  # ID episodes per learning-curve point
    final_id: int = 50
    final_ood: int = 20
    # Actions the final evaluation executes per chunk (the curve runs the policy's 8): replanning every 0.4 s instead
    # of 0.8 s took the same weights from 41 to 47 of 50 ID on the same draws (results/success_action_horizon.json).
    final_action_horizon: int | None = 4
    # What the final evaluation charges per chunk on the simulated clock: the measured inference time (the benchmark's
    # point: speed counts), or fixed seconds where the run must not depend on the machine's load (the suite's run).
    final_latency: str | float = "measured"
    max_seconds: float = 25.0  # the expert's slowest measured success ~11 s: a learned policy gets twice that
    metaworld_tasks: tuple[str, ...] = ("handle-pull-v3", "drawer-close-v3", "button-press-topdown-v3")
    metaworld_demos: int = 50
    metaworld_epochs: int = 200
    metaworld_episodes: int = 50
    seed: int = 0


QUICK = Protocol(
    name="quick",
    latencies_ms=(0, 300),
    expert_id=4,
    expert_ood=2,
    demos=6,
    epochs=4,
    checkpoint_every=2,
    curve_id=2,
    final_id=4,
    final_ood=2,
    metaworld_tasks=("handle-pull-v3",),
    metaworld_demos=3,
    metaworld_epochs=2,
    metaworld_episodes=3,
)


class Success(ResumableRun):
    """The benchmark's steps, each skipped when OUT/timings.json says it finished."""

    def __init__(self, out: str | Path, protocol: Protocol, parts: tuple[str, ...] = PARTS) -> None:
        super().__init__(out, protocol)
        unknown = set(parts) - set(PARTS)
        if unknown:
            raise ConfigError(f"unknown parts {sorted(unknown)}: choose from {', '.join(PARTS)}")
        self.parts = parts
        self.metaworld = "metaworld" in parts

    def eval_cfg(
        self, out: Path, n_id: int, n_ood: int, latency: str | float, action_horizon: int | None = None
    ) -> DeployEvalConfig:
        """The standard context, ID and OOD layouts, one seed for every policy (paired draws)."""
        return DeployEvalConfig(
            out=str(out),
            contexts=("standard",),
            episodes_id=n_id,
            episodes_ood=n_ood,
            seed=self.p.seed,
            max_seconds=self.p.max_seconds,
            runner=RunnerConfig(sim_latency=latency, action_horizon=action_horizon),
        )

    # ------------------------------------------------------------------ the mock
    def expert(self, ms: int) -> None:
        """The scripted expert through the runner with `ms` charged per chunk."""
        cfg = self.eval_cfg(self.out / "expert" / f"{ms}ms", self.p.expert_id, self.p.expert_ood, ms / 1000)
        evaluate_policy("expert:scripted", cfg)

    def demos(self) -> None:
        """Scripted demonstrations of the standard scene, through the recording path (they carry the state)."""
        from teleop.twin import record_scripted

        record_scripted(self.out / "demos" / "standard", self.p.demos, seed=2000, size=self.p.frame_size)

    def train_cfg(self, epochs: int) -> TrainConfig:
        """The state policies' training."""
        every = min(self.p.checkpoint_every, epochs)
        return TrainConfig(epochs=epochs, batch_size=self.p.batch_size, lr=self.p.lr, checkpoint_every=every)

    def policy_cfg(self, camera: str = "realsense") -> PolicyConfig:
        """A state policy of the protocol's size (the camera only names what the episodes render: Meta-World's)."""
        return PolicyConfig(obs="state", down_dims=self.p.down_dims, camera=camera)

    def state_policy(self) -> None:
        """The state policy on the demos; each checkpoint evaluated on the same ID draws (the learning curve)."""
        spent = {"eval": 0.0}
        t0 = time.perf_counter()

        def curve(epochs: int, checkpoint: Path) -> dict[str, Any]:
            t = time.perf_counter()
            minutes = (t - t0 - spent["eval"]) / 60  # training time only (this process's; a resume restarts it)
            cfg = self.eval_cfg(self.out / "curve" / f"epoch_{epochs:04d}", self.p.curve_id, 0, "pause")
            cell = evaluate_policy(str(checkpoint), cfg)["cells"]["standard/id"]
            spent["eval"] += time.perf_counter() - t
            return {"epochs": epochs, "train_minutes": round(minutes, 2), **_rate(cell)}

        train = self.train_cfg(self.p.epochs)
        run_baseline(self.policy_cfg(), [self.out / "demos" / "standard"], self.out / "state_policy", train,
                     hook=curve)  # fmt: skip

    def state_eval(self) -> None:
        """The trained state policy, ID and OOD, final_latency charged (the measured inference time by default)."""
        cfg = self.eval_cfg(self.out / "state_eval", self.p.final_id, self.p.final_ood, self.p.final_latency,
                            self.p.final_action_horizon)  # fmt: skip
        evaluate_policy(str(self.out / "state_policy"), cfg)

    # ------------------------------------------------------------------ Meta-World
    def mw_collect(self, task: str) -> None:
        """Meta-World's scripted policy, 50 successful episodes of the standard scene (they carry the state)."""
        from fame.sim.collect import collect

        collect(task, "D0", self.p.metaworld_demos, self.out / "metaworld" / task / "D0", workers=2, seed=0,
                image_size=(64, 64), camera="corner")  # fmt: skip

    def mw_train(self, task: str) -> None:
        """A state policy on the task's demonstrations."""
        run = self.out / "metaworld" / task
        run_baseline(self.policy_cfg("corner"), [run / "D0"], run / "policy", self.train_cfg(self.p.metaworld_epochs))

    def mw_eval(self, task: str) -> None:
        """The policy in the standard scene (test environment 0), Meta-World's own success."""
        from fame.evaluate import EvalConfig, evaluate, write_results

        run = self.out / "metaworld" / task
        r = evaluate(run / "policy", EvalConfig(task=task, episodes=self.p.metaworld_episodes, envs=(0,), workers=2))
        write_results(r, run / "eval")

    def steps(self) -> list[tuple[str, Callable[[], Any]]]:
        """Every step in order."""
        todo: list[tuple[str, Callable[[], Any]]] = []
        if "expert" in self.parts:
            todo += [(f"expert {ms} ms", lambda ms=ms: self.expert(ms)) for ms in self.p.latencies_ms]
        if "mock" in self.parts:
            todo += [("demos", self.demos), ("state policy", self.state_policy), ("state eval", self.state_eval)]
        if self.metaworld:
            for task in self.p.metaworld_tasks:
                todo += [
                    (f"{task} demos", lambda t=task: self.mw_collect(t)),
                    (f"{task} state policy", lambda t=task: self.mw_train(t)),
                    (f"{task} eval", lambda t=task: self.mw_eval(t)),
                ]
        return todo

    def run(self) -> dict[str, Any]:
        """Every step (those done before are skipped), then the table."""
        for name, fn in self.steps():
            self.step(name, fn)
        return self.table()

    # ------------------------------------------------------------------ the table
    def table(self) -> dict[str, Any]:
        """The results as rows (JSON, markdown, a plot)."""
        rows: list[dict[str, Any]] = []
        for ms in self.p.latencies_ms if "expert" in self.parts else ():
            r = json.loads((self.out / "expert" / f"{ms}ms" / "eval.json").read_text())
            rows += _mock_rows(f"expert:scripted, {ms} ms charged", r, None, "expert")
        curve: list[dict[str, Any]] = []
        if "mock" in self.parts:
            curve = json.loads((self.out / "state_policy" / "train_log.json").read_text()).get("curve", [])
            # Training alone: the last curve point's (the step's time also holds the curve's evaluations).
            minutes = curve[-1]["train_minutes"] if curve else self.timed.steps["state policy"] / 60
            r = json.loads((self.out / "state_eval" / "eval.json").read_text())
            every = self.p.final_action_horizon or "the policy's"
            charged = "measured latency" if self.p.final_latency == "measured" else f"{self.p.final_latency} s charged"
            name = f"state policy, {self.p.demos} demos, {charged}, {every} actions per chunk"
            rows += _mock_rows(name, r, minutes, "mock")
        for task in self.p.metaworld_tasks if self.metaworld else ():
            r = json.loads((self.out / "metaworld" / task / "eval" / "eval.json").read_text())
            env = r["per_env"]["0"]
            spent = self.timed.steps[f"{task} state policy"] / 60
            rows.append({"policy": f"state policy, {self.p.metaworld_demos} demos", "where": f"Meta-World {task}",
                         "layout": "standard", **_rate(env), "train_minutes": round(spent, 1),
                         "part": "metaworld"})  # fmt: skip
        run = {"machine": machine(), "commit": _commit(), "date": time.strftime("%Y-%m-%d")}
        for row in rows:
            row["run"] = run
        result = {
            "protocol": asdict(self.p),
            "machine": run["machine"],
            "parts": list(self.parts),
            "rows": rows,
            "curve": curve,
            "timings_s": self.timed.steps,
        }
        (self.out / "success.json").write_text(json.dumps(result, indent=2))
        (self.out / "success.md").write_text(markdown(result))
        plot(result, self.out / "success.png")
        return result


def _rate(cell: dict[str, Any]) -> dict[str, Any]:
    """Successes, episodes, rate and the 95 % Wilson interval of a cell (mock) or a test environment (Meta-World)."""
    k, n = int(cell["successes"]), int(cell["episodes"])
    lo, hi = wilson_interval(k, n)
    return {"successes": k, "episodes": n, "success_rate": k / n if n else 0.0, "ci95": [lo, hi]}


def _mock_rows(policy: str, r: dict[str, Any], minutes: float | None, part: str) -> list[dict[str, Any]]:
    rows = []
    for layout in ("id", "ood"):
        cell = r["cells"].get(f"standard/{layout}")
        if cell is not None:
            row = {"policy": policy, "where": "mock, standard context", "layout": layout.upper(), **_rate(cell),
                   "part": part}  # fmt: skip
            if cell.get("stopped"):  # a safety stop ends the cell: the episodes not run count as failures
                row["stopped"] = f"stopped after {cell['episodes_run']} episodes: {cell['stopped']}"
            row["train_minutes"] = None if minutes is None else round(minutes, 1)
            rows.append(row)
    return rows


def _commit() -> str:
    """The kit's commit the run measured (with "+changes" when the tree had uncommitted ones), or "unknown"."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                             check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return sha + ("+changes" if dirty else "")


def merge(previous: dict[str, Any] | None, result: dict[str, Any]) -> dict[str, Any]:
    """`result` with the rows (and curve) of the parts it did not run taken from `previous` (the committed results):
    each row keeps the run (machine, commit, date) that measured it."""
    if not previous:
        return result
    kept = []
    for row in previous.get("rows", []):
        row = {"part": _part_of(row), "run": {"machine": previous.get("machine"), "commit": "unknown"}, **row}
        if row["part"] not in result["parts"]:
            kept.append(row)
    out = {**result, "rows": kept + result["rows"]}
    if "mock" not in result["parts"]:
        out["curve"] = previous.get("curve", [])
    return out


def _part_of(row: dict[str, Any]) -> str:
    """The part a row of an older results file (without "part") belongs to."""
    if row["policy"].startswith("expert"):
        return "expert"
    return "metaworld" if row["where"].startswith("Meta-World") else "mock"


def markdown(result: dict[str, Any]) -> str:
    """The table: success with episodes and interval, and training minutes on this machine."""
    lines = ["| policy | where | layout | success (k/n, 95 % CI) | training (min) | measured at |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for row in result["rows"]:
        minutes = "-" if row["train_minutes"] is None else f"{row['train_minutes']:.1f}"
        rate = format_rate(row["successes"], row["episodes"])
        stop = f" ({row['stopped']})" if row.get("stopped") else ""
        run = row.get("run") or {}
        at = f"{run.get('commit', 'unknown')} {run.get('date', '')}".strip()
        lines.append(f"| {row['policy']} | {row['where']} | {row['layout']} | {rate}{stop} | {minutes} | {at} |")
    if result["curve"]:
        lines += ["", "Learning curve of the mock state policy (ID, sampler pause):", "",
                  "| epochs | training (min) | success (k/n, 95 % CI) |", "|---|---|---|"]  # fmt: skip
        for point in result["curve"]:
            rate = format_rate(point["successes"], point["episodes"])
            lines.append(f"| {point['epochs']} | {point['train_minutes']:.1f} | {rate} |")
    lines.append(f"\nSimulated clock; no encoder (state observations). Machine: {machine_line(result['machine'])}.\n")
    return "\n".join(lines)


def plot(result: dict[str, Any], path: Path) -> None:
    """Success with its interval: the expert against latency, the state policy against training minutes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    expert = [r for r in result["rows"] if r["policy"].startswith("expert") and r["layout"] == "ID"]
    if expert:
        ms = [int(r["policy"].split(", ")[1].split()[0]) for r in expert]
        _errorbars(a, ms, expert, "o-")
    a.set(xlabel="latency charged per chunk (ms)", ylabel="success (ID, 95 % CI)", ylim=(0, 1.05),
          title="scripted expert through the runner")  # fmt: skip
    if result["curve"]:
        _errorbars(b, [p["train_minutes"] for p in result["curve"]], result["curve"], "s-")
    b.set(xlabel="training minutes on this machine", ylabel="success (ID, 95 % CI)", ylim=(0, 1.05),
          title="state policy on the mock")  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _errorbars(ax: Any, x: list[float], rows: list[dict[str, Any]], style: str) -> None:
    y = [r["success_rate"] for r in rows]
    err = [[v - r["ci95"][0] for v, r in zip(y, rows)], [r["ci95"][1] - v for v, r in zip(y, rows)]]
    ax.errorbar(x, y, yerr=err, fmt=style, capsize=3)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark (or continue it) and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="run directory (default runs/success, runs/success_quick)")
    ap.add_argument("--quick", action="store_true", help="a few episodes of everything (checks the road, not a result)")
    ap.add_argument("--skip-metaworld", action="store_true", help="the mock's rows only")
    ap.add_argument("--only", nargs="+", choices=PARTS, default=None,
                    help="run these parts; the others' rows stay as the committed results have them")  # fmt: skip
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    protocol = QUICK if a.quick else Protocol()
    out = Path(a.out or ("runs/success_quick" if a.quick else "runs/success"))
    parts = tuple(a.only or [p for p in PARTS if not (a.skip_metaworld and p == "metaworld")])
    result = Success(out, protocol, parts).run()
    if not a.quick:
        results = Path(__file__).resolve().parent / "results"
        results.mkdir(exist_ok=True)
        saved = results / "success.json"
        result = merge(json.loads(saved.read_text()) if saved.is_file() else None, result)
        (out / "success.json").write_text(json.dumps(result, indent=2))
        (out / "success.md").write_text(markdown(result))
        plot(result, out / "success.png")
        shutil.copyfile(out / "success.json", saved)
    print(markdown(result))
    if not a.quick:
        print(f"written: {out}/success.md, success.json, success.png, {results / 'success.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
