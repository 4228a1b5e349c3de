"""The xArm link's floor: what the unmodified xarm-python-sdk's calls cost against the kit's controller simulator
(deploy/xarm/sim.py), over the SDK's Unix socket and over loopback TCP, side by side, and the servo loop's period on
the simulated arm. A real controller adds the network and its own processing: this is what the kit and the SDK cost.

Usage: python benchmarks/xarm_link.py [--calls 500] [--seconds 3] [--out benchmarks/results/xarm_link.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from machine_info import machine_line

import deploy  # noqa: F401  (GL backend first)
from deploy.loop import ControlLoop
from deploy.model import HOME
from deploy.xarm import XArmConfig, XArmRobot
from deploy.xarm.sim import XArmSim, XArmSimConfig, sdk_control_port


def _ms(samples: list[float]) -> dict[str, float]:
    a = 1000 * np.asarray(samples)
    return {"p50_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def measure(cfg: XArmSimConfig, calls: int, seconds: float) -> dict[str, dict[str, float]]:
    """Per-call times of the driver's hot calls, then the control loop's period on the simulated arm."""
    port = cfg.control_port if cfg.transport == "tcp" else None
    with XArmSim(cfg) as sim, sdk_control_port(port or 502):
        robot = XArmRobot(XArmConfig(ip=sim.address))
        with robot:
            api = robot._api
            out: dict[str, dict[str, float]] = {}
            targets = [[*(np.array(HOME) + 1e-5 * k), 0.0] for k in (0, 1)]
            for name, call in (
                ("set_servo_angle_j", lambda i: api.set_servo_angle_j(targets[i % 2], is_radian=True)),
                ("get_joint_states", lambda i: api.get_joint_states(is_radian=True)),
                ("get_position", lambda i: api.get_position(is_radian=True)),
                ("get_gripper_position", lambda i: api.get_gripper_position()),
                ("read_state (driver)", lambda i: robot.read_state()),
            ):
                times = []
                for i in range(calls):
                    t = time.perf_counter()
                    call(i)
                    times.append(time.perf_counter() - t)
                out[name] = _ms(times)
            with ControlLoop(robot) as loop:
                loop.wait(seconds)
                stats = loop.stats()
            out["loop period"] = {k: stats["timings_ms"]["period"][k] for k in ("p50", "p99", "max")}
            out["loop period"] = {f"{k}_ms": v for k, v in out["loop period"].items()}
            out["loop servo section"] = {f"{k}_ms": stats["timings_ms"]["servo"][k] for k in ("p50", "p99", "max")}
    return out


def main() -> None:
    """Both transports side by side: a table (ratios tcp/uds) and JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=500)
    ap.add_argument("--seconds", type=float, default=3.0, help="servo loop run per transport")
    ap.add_argument("--out", default="benchmarks/results/xarm_link.json")
    a = ap.parse_args()
    transports = {
        "uds": XArmSimConfig(transport="uds"),
        "tcp": XArmSimConfig(transport="tcp", host="127.0.0.2", control_port=15020),
    }
    results = {name: measure(cfg, a.calls, a.seconds) for name, cfg in transports.items()}
    print(f"machine: {machine_line()}")
    print(f"{'call':<22} {'uds p50':>8} {'uds p99':>8} {'tcp p50':>8} {'tcp p99':>8} {'tcp/uds':>8}  (ms)")
    for call in results["uds"]:
        u, t = results["uds"][call], results["tcp"][call]
        ratio = t["p50_ms"] / u["p50_ms"] if u["p50_ms"] else float("nan")
        print(f"{call:<22} {u['p50_ms']:8.3f} {u['p99_ms']:8.3f} {t['p50_ms']:8.3f} {t['p99_ms']:8.3f} {ratio:8.2f}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps({"machine": machine_line(), "calls": a.calls, "results": results}, indent=2))
    print(f"written to {a.out}")


if __name__ == "__main__":
    main()
