"""Control-loop timing on the MuJoCo mock in real time: IK and ruckig per cycle, and the servo period's jitter at
250 Hz, idle and with a concurrent CPU load (a ResNet-18 policy forward pass running back to back), side by side.

Usage: python benchmarks/control_loop.py [--seconds 10] [--rate 250] [--out benchmarks/results/control_loop.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import threading
import time
from pathlib import Path

import numpy as np
from machine_info import cpu_name

import deploy  # noqa: F401  (GL backend first)
from deploy.kinematics import Kinematics
from deploy.loop import ControlLoop, LoopConfig
from deploy.model import HOME
from deploy.robot import MockConfig, MockRobot


def ik_micro(n: int = 2000) -> dict[str, float]:
    """IK warm-started from the current joints towards a target 1 cm away (what each new command costs)."""
    kin = Kinematics()
    rng = np.random.default_rng(0)
    q0 = np.array(HOME)
    p0, r0 = kin.fk(q0)
    times, iters = [], []
    for _ in range(n):
        p = p0 + rng.normal(0, 0.01, 3)
        t = time.perf_counter()
        res = kin.ik(p, r0, q0)
        times.append(time.perf_counter() - t)
        iters.append(res.iterations)
    a = 1000 * np.array(times)
    return {
        "p50_ms": float(np.median(a)),
        "p99_ms": float(np.percentile(a, 99)),
        "iterations_p50": float(np.median(iters)),
    }


def policy_load(net, stop: threading.Event, counter: list[int], threads: int | None) -> None:
    """A policy forward pass (ResNet-18 at 96x96, batch 1) back to back, as a deployed student would run it."""
    import torch

    if threads:
        torch.set_num_threads(threads)
    x = torch.rand(1, 3, 96, 96)
    with torch.inference_mode():
        while not stop.is_set():
            net(x)
            counter[0] += 1


def run(seconds: float, rate: float, load: bool, threads: int | None = None) -> dict:
    """One measured run of the servo loop (optionally beside a policy load); its timing table."""
    robot = MockRobot(MockConfig(realtime=True))
    stop, forwards, worker = threading.Event(), [0], None
    if load:
        import torchvision

        net = torchvision.models.resnet18(weights=None).eval()  # built before the loop starts: only inference overlaps
        worker = threading.Thread(target=policy_load, args=(net, stop, forwards, threads), daemon=True)
    with robot, ControlLoop(robot, LoopConfig(rate_hz=rate)) as loop:
        if worker:
            worker.start()
        rng = np.random.default_rng(0)
        end = time.monotonic() + seconds
        step = 0
        while time.monotonic() < end:  # a 10 Hz command stream: small random moves around the start
            sign = 1.0 if (step // 20) % 2 == 0 else -1.0
            loop.command(np.array([sign * 0.004, rng.normal(0, 0.002), 0.0, -1.0]))
            loop.wait(0.1)
            step += 1
        stats = loop.stats()
    stop.set()
    if worker:
        worker.join()
    stats["policy_forwards_per_s"] = forwards[0] / seconds if load else 0.0
    return stats


def main() -> None:
    """Run the benchmark, print the table and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=250.0)
    ap.add_argument("--out", default="benchmarks/results/control_loop.json")
    a = ap.parse_args()
    ik = ik_micro()
    import torch

    cores = torch.get_num_threads()
    results = {
        "idle": run(a.seconds, a.rate, False),
        f"policy load ({cores} torch threads)": run(a.seconds, a.rate, True),
        "policy load (1 torch thread)": run(a.seconds, a.rate, True, threads=1),
    }
    machine = f"{cpu_name()}, {os.cpu_count()} cores, {platform.platform()}"
    print(f"\nControl loop on the MuJoCo mock, real time, {a.rate:.0f} Hz, {a.seconds:.0f} s per condition; {machine}")
    print(
        f"IK (warm start, 1 cm target): p50 {ik['p50_ms']:.3f} ms, p99 {ik['p99_ms']:.3f} ms, "
        f"{ik['iterations_p50']:.0f} iterations"
    )
    print(
        "| condition | ruckig p50/p99 ms | ik p50/p99 ms | servo p50 ms | period p50 / p99 / max ms | overruns "
        "| policy fwd/s |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, s in results.items():
        t = s["timings_ms"]
        print(
            f"| {name} | {t['ruckig']['p50']:.3f} / {t['ruckig']['p99']:.3f} | {t['ik']['p50']:.3f} / "
            f"{t['ik']['p99']:.3f} | {t['servo']['p50']:.3f} | {t['period']['p50']:.3f} / {t['period']['p99']:.3f} / "
            f"{t['period']['max']:.3f} | {s['overruns']} of {s['cycles']} | {s['policy_forwards_per_s']:.1f} |"
        )
    idle = results["idle"]["timings_ms"]["period"]
    for name, s in list(results.items())[1:]:
        busy = s["timings_ms"]["period"]
        print(f"{name}: period p99 {busy['p99'] / idle['p99']:.2f}x idle's, max {busy['max'] / idle['max']:.2f}x")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps({"machine": machine, "rate_hz": a.rate, "seconds": a.seconds, "ik": ik, **results}, indent=2)
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
