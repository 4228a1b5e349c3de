"""Few-step heads judged by task success: `fame-distill head` from a policy's 10-step head, paired against it.

For each step count and loss the policy's head is distilled (`distill.head`: the clean chunk predicted, regressed
onto the 10-step chunks from the same noise by mean squared or absolute error), then every form runs `fame-deploy
eval`'s protocol on the same seeded draws: the standard context, ID and OOD layouts, 4 actions a chunk, the measured
inference time charged (so a faster head's speed counts). `--own-heads` adds the policy's own head at the same step
counts (what the distilled heads replace).

The margin, fixed before running: 10 points, as `benchmarks/steps_success.py` (with 70 paired episodes near 90 %
the paired interval's half-width is 7-9 points when two forms disagree on a few episodes; a smaller margin could not
be shown with this episode count, a larger one would accept one more failure in ten). Non-inferior: the paired
interval's lower end above -10 points.

Beside success, checks at fixed observations (many noise draws, not one): for demo windows and 32 start noises
each, the executed part's endpoint (the sum of its TCP deltas, mm) and the gripper's switch (the first predicted slot
whose command differs in sign from the current one): their mean per window against the 10-step head's, and their
spread over the draws; the share of gripper commands between -0.5 and 0.5 (the demonstrations switch from -1 to 1
at once, and the kit opens the gripper linearly in the command); and the chunk's time, batch 1, one thread.

    python benchmarks/fewstep.py [--policy runs/success_mock/state_policy] [--data runs/success_mock/demos/standard]
                                 [--steps 1 2] [--losses mse l1] [--own-heads] [--epochs 10] [--lr LR]
                                 [--out runs/fewstep]

Resumable: OUT/timings.json holds the finished steps (a half-trained head continues from its state).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from machine_info import machine, machine_line
from resumable import ResumableRun

# This folder holds benchmarks/distill.py: off sys.path while `import distill` finds the kit's package, then back.
_saved = list(sys.path)
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
from deploy.evaluate import DeployEvalConfig, compare_results, evaluate_policy  # noqa: E402
from deploy.runner import RunnerConfig  # noqa: E402
from distill.head import HeadDistillConfig, head_lr, run_head_distill, window_conditions  # noqa: E402
from fame.checkpoint import load_policy, read_config  # noqa: E402
from fame.data.dataset import EpisodeArrays  # noqa: E402
from fame.errors import ConfigError  # noqa: E402
from fame.stats import format_difference, format_rate  # noqa: E402
from fame.training import TrainConfig  # noqa: E402
from fame.training.loop import TRAIN_LOG  # noqa: E402

sys.path = _saved

MARGIN = 0.10  # fixed before running: see the module's docstring
RESULTS = Path(__file__).resolve().parent / "results" / "fewstep.json"


@dataclass(frozen=True)
class Protocol:
    """The run's settings (a rerun in the same folder must share them)."""

    policy: str = "runs/success_mock/state_policy"
    data: str = "runs/success_mock/demos/standard"
    steps: tuple[int, ...] = (1, 2)
    losses: tuple[str, ...] = ("mse", "l1")  # distill.head's error per entry, a head for each
    # The policy's own head at the few steps too (steps_success.py measured it on an earlier training of this policy:
    # 3 of 70 at one step, 7 at two)
    own_heads: bool = False
    epochs: int = 10
    lr: float | None = None  # the heads' learning rate (None: distill.head.head_lr, by the head's width)
    draws: int = 8
    episodes_id: int = 50
    episodes_ood: int = 20
    seed: int = 0
    check_windows: int = 128
    check_draws: int = 32


def _eval_cfg(p: Protocol, out: Path, steps: int) -> DeployEvalConfig:
    runner = RunnerConfig(sim_latency="measured", action_horizon=4, steps=steps)
    return DeployEvalConfig(out=str(out), contexts=("standard",), episodes_id=p.episodes_id,
                            episodes_ood=p.episodes_ood, seed=p.seed, max_seconds=25.0, runner=runner)  # fmt: skip


def _forms(p: Protocol, out: Path) -> list[tuple[str, str, int]]:
    """(name, policy directory, steps) of every form, the policy's own (10-step) head first, then per step count
    the distilled heads (one per loss) and, with `own_heads`, the policy's own head at that count."""
    own = read_config(p.policy).num_inference_steps
    forms = [(f"{own} steps (the policy's head)", p.policy, own)]
    for n in p.steps:
        forms += [(f"{n}-step head ({loss})", str(_head_dir(out, n, loss)), n) for loss in p.losses]
        if p.own_heads:
            forms.append((f"{n} steps (the policy's head)", p.policy, n))
    return forms


def _head_dir(out: Path, steps: int, loss: str) -> Path:
    """Where the benchmark keeps the head of `steps` steps distilled with `loss`."""
    return out / f"head{steps}_{loss}"


def distribution(p: Protocol, out: Path) -> dict[str, Any]:
    """Endpoint and gripper-switch statistics over many noise draws at fixed demo windows, per form."""
    reference = load_policy(p.policy).eval()
    c = reference.config
    data = EpisodeArrays.load([p.data], image_size=None)
    cond, _ = window_conditions(reference, data, TrainConfig(progress=False))
    windows = torch.randperm(len(cond), generator=torch.Generator().manual_seed(p.seed + 5))[: p.check_windows]
    cond = cond[windows].repeat_interleave(p.check_draws, 0)
    start, k = c.obs_horizon - 1, 4  # the executed part: 4 actions from the current step
    stats: dict[str, dict[str, np.ndarray]] = {}
    for name, directory, steps in _forms(p, out):
        policy = load_policy(directory).eval()
        chunk = policy.sample(cond, steps, generator=torch.Generator().manual_seed(p.seed + 6))
        real = policy.action_norm.unnormalize(chunk).view(len(windows), p.check_draws, c.pred_horizon, -1).numpy()
        end = 1000 * real[:, :, start : start + k, :3].sum(2)  # (W, D, 3) mm
        grip = np.sign(real[:, :, start:, 3])
        changed = grip != grip[:, :, :1]
        switch = np.where(changed.any(2), changed.argmax(2), grip.shape[2]).astype(float)  # (W, D) slots
        stats[name] = {"end": end, "switch": switch, "soft": np.abs(real[:, :, start:, 3]) < 0.5}
    ref = stats[_forms(p, out)[0][0]]
    rows = {}
    for name, s in stats.items():
        rows[name] = {
            "endpoint_mean_offset_mm": float(np.linalg.norm(s["end"].mean(1) - ref["end"].mean(1), axis=-1).mean()),
            "endpoint_spread_mm": float(np.linalg.norm(s["end"].std(1), axis=-1).mean()),
            "switch_mean_offset_slots": float(np.abs(s["switch"].mean(1) - ref["switch"].mean(1)).mean()),
            "switch_spread_slots": float(s["switch"].std(1).mean()),
            # gripper commands between -0.5 and 0.5: a ramp where the demonstrations switch from -1 to 1
            "gripper_soft_share": float(s["soft"].mean()),
        }
    return {"windows": len(windows), "draws": p.check_draws, "rows": rows}


def latency(p: Protocol, out: Path, repeats: int = 100) -> dict[str, Any]:
    """The chunk's time, batch 1, one thread, PyTorch (what `fame-deploy eval` ran), per form: p50 / p99 ms."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _latency(p, out, repeats)
    finally:
        torch.set_num_threads(threads)


def _latency(p: Protocol, out: Path, repeats: int) -> dict[str, Any]:
    """latency's measurement, on the threads set."""
    rows = {}
    for name, directory, steps in _forms(p, out):
        policy = load_policy(directory).eval()
        c = policy.config
        obs = {
            "proprio": torch.full((1, c.obs_horizon, c.proprio_dim), 0.3),
            "state": torch.zeros(1, c.obs_horizon, c.state_dim),
        }
        for _ in range(5):
            policy.predict_action(obs, steps)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            policy.predict_action(obs, steps)
            times.append(1000 * (time.perf_counter() - t0))
        rows[name] = {"p50_ms": float(np.percentile(times, 50)), "p99_ms": float(np.percentile(times, 99))}
    return rows


def run(p: Protocol, out: Path) -> dict[str, Any]:
    """Distil, evaluate, compare (each step once; a rerun continues): the 10-step head first, then per step count
    its distilled head and the policy's own head at that count."""
    c = read_config(p.policy)
    if c.uses_image:
        raise ConfigError(
            f"{p.policy} sees images: this benchmark's checks at fixed observations take a state policy's windows; "
            "distil with `fame-distill head` and compare with `fame-deploy eval --policy A B` on the same draws"
        )
    r = ResumableRun(out, p)
    forms = _forms(p, out)
    results: dict[str, Any] = {}

    def evaluate(name: str, directory: str, steps: int) -> None:
        slug = name.replace(" (the policy's head)", "").replace(" (", "_").replace(")", "").replace(" ", "_")
        sub = out / "eval" / slug
        r.step(f"eval {name}", lambda: evaluate_policy(directory, _eval_cfg(p, sub, steps)))
        # Read back: fame-deploy eval resumes cell by cell, so a finished evaluation runs no episode again.
        results[name] = evaluate_policy(directory, _eval_cfg(p, sub, steps))

    evaluate(*forms[0])
    for n in p.steps:
        for loss in p.losses:
            head = _head_dir(out, n, loss)
            train = TrainConfig(
                epochs=p.epochs,
                batch_size=256,
                lr=p.lr if p.lr is not None else head_lr(c),
                lr_warmup_steps=50,
                seed=p.seed,
            )
            cfg = HeadDistillConfig(steps=n, draws=p.draws, loss=loss, train=train)
            if not (head / TRAIN_LOG).is_file():  # a finished head is kept (the same command may have made it)
                r.step(f"head {n} {loss}", lambda h=head, cfg=cfg: run_head_distill(p.policy, [p.data], h, cfg))
        for form in forms:
            if form[2] == n:
                evaluate(*form)
    names = list(results)
    comparison = compare_results(names, [results[n] for n in names])
    heads = {_head_dir(out, n, loss).name: read_config(_head_dir(out, n, loss)).provenance[-1]
             for n in p.steps for loss in p.losses}  # fmt: skip
    record = {
        "machine": machine(),
        "protocol": asdict(p),
        "margin": MARGIN,
        "comparison": comparison,
        "heads": {
            k: {f: v[f] for f in ("chunk_error", "epochs", "final_loss", "pairs", "draws")} for k, v in heads.items()
        },
        "distribution": distribution(p, out),
        "latency": latency(p, out),
        "seconds": r.timed.steps,
    }
    (out / "fewstep.json").write_text(json.dumps(record, indent=2))
    return record


def report(record: dict[str, Any]) -> str:
    """The markdown table: success, paired difference and verdict, the distribution checks and the chunk's time."""
    pooled = record["comparison"]["average"]
    dist, lat = record["distribution"]["rows"], record["latency"]
    lines = [
        f"{record['protocol']['policy']}: standard context, ID + OOD pooled, measured latency charged, 4 actions per "
        f"chunk; non-inferiority margin {100 * record['margin']:.0f} points; {machine_line(record['machine'])}",
        "",
        "| form | success (k/n, 95 % CI) | paired vs 10 steps (95 % CI) | non-inferior | endpoint offset / spread (mm) "
        "| gripper switch offset / spread (slots) | gripper commands in (-0.5, 0.5) | chunk p50 / p99 (ms, 1 thread) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i, entry in enumerate(pooled["policies"]):
        name = entry["name"]
        rate = format_rate(entry["successes"], entry["episodes"])
        if i == 0:
            diff, verdict = "reference", "-"
        else:
            d = pooled["differences"][i - 1]
            diff = format_difference(d["difference"], *d["ci95"])
            verdict = "yes" if d["ci95"][0] > -record["margin"] else "not shown"
        s, t = dist[name], lat[name]
        lines.append(
            f"| {name} | {rate} | {diff} | {verdict} | {s['endpoint_mean_offset_mm']:.2f} / "
            f"{s['endpoint_spread_mm']:.2f} | {s['switch_mean_offset_slots']:.2f} / {s['switch_spread_slots']:.2f} | "
            f"{100 * s['gripper_soft_share']:.1f} % | {t['p50_ms']:.1f} / {t['p99_ms']:.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run (or continue) the benchmark, print the table, write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    d = Protocol()
    ap.add_argument("--policy", default=d.policy)
    ap.add_argument("--data", default=d.data, help="the policy's demonstrations (the head trains on them)")
    ap.add_argument("--steps", type=int, nargs="+", default=list(d.steps))
    ap.add_argument("--losses", nargs="+", default=list(d.losses), choices=["mse", "l1"])
    ap.add_argument("--own-heads", action="store_true", help="also the policy's own head at the few steps")
    ap.add_argument("--epochs", type=int, default=d.epochs)
    ap.add_argument("--lr", type=float, default=d.lr, help="the heads' learning rate (default: by the head's width)")
    ap.add_argument("--episodes", type=int, default=d.episodes_id)
    ap.add_argument("--episodes-ood", type=int, default=d.episodes_ood)
    ap.add_argument("--out", type=Path, default=Path("runs/fewstep"))
    a = ap.parse_args(argv)
    p = replace(d, policy=a.policy, data=a.data, steps=tuple(a.steps), losses=tuple(a.losses), own_heads=a.own_heads,
                epochs=a.epochs, lr=a.lr, episodes_id=a.episodes, episodes_ood=a.episodes_ood)  # fmt: skip
    record = run(p, a.out)
    # The default folder's run is results/fewstep.json; another folder's (another policy) is named after it, so it
    # never replaces the committed one.
    name = a.out.name if a.out.name.startswith("fewstep") else f"fewstep_{a.out.name}"
    results = RESULTS if a.out.resolve() == Path("runs/fewstep").resolve() else RESULTS.with_name(f"{name}.json")
    results.parent.mkdir(parents=True, exist_ok=True)
    results.write_text(json.dumps(record, indent=2))
    print(report(record))
    print(f"written: {a.out}/fewstep.json, {results}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
