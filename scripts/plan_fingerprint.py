"""Fingerprint the splice plans a checkout's PlanBuilder makes from a fixed set of chunks, to check a refactor of the
builder changes nothing: knots, sampled splines, grippers, reach, truncation reasons and the safety interventions.

The chunks (80, seeded) include steps the cap shortens, targets the workspace box clamps, non-finite actions and
waypoints IK cannot reach. Run it on both checkouts (PYTHONPATH=<other worktree> for the other), then compare:

    python scripts/plan_fingerprint.py /tmp/new.npz
    PYTHONPATH=/tmp/old python scripts/plan_fingerprint.py /tmp/old.npz
    python scripts/plan_fingerprint.py --compare /tmp/old.npz /tmp/new.npz
"""

from __future__ import annotations

import argparse
import sys
import zlib

import numpy as np


def fingerprint(path: str) -> None:
    """Build the plans and write their arrays to `path` (.npz, no pickles)."""
    from deploy.factory import make_robot
    from deploy.loop import ControlLoop
    from deploy.reference import PlanBuilder

    rng = np.random.default_rng(7)
    rec: dict[str, np.ndarray] = {}
    arm = make_robot("mock", realtime=False)
    with arm, ControlLoop(arm) as loop:
        builder = PlanBuilder(loop.safety, loop.target_rotation, loop.cfg.ik, loop.kin)
        q0 = loop.commanded_q
        for k in range(80):
            n = int(rng.integers(0, 17))
            scale = 0.01 if k % 4 else 0.04  # every fourth: steps beyond the 5 cm cap
            a = np.concatenate([rng.normal(0, scale, (n, 3)), rng.uniform(-1, 1, (n, 1))], axis=1)
            if k % 9 == 3 and n > 2:
                a[n // 2, 1] = np.nan
            if k % 7 == 2:
                a[:, 2] -= 0.05  # into the table: clamped by the box
            if k % 11 == 5:
                a[:, 0] += 0.06  # away from the base: out of reach
            plan = builder.build(a, 1.0, 0.1, q0 + rng.normal(0, 0.05, 6), rng.normal(0, 0.05, 6), None, 1.2, 1.0)
            ts = np.linspace(0.9, 3.0, 57)
            why = zlib.crc32(plan.truncated.encode()) if plan.truncated else -1
            rec[f"{k}_q"], rec[f"{k}_tcp"], rec[f"{k}_gripper"] = plan.q_knots, plan.tcp_knots, plan.gripper
            rec[f"{k}_meta"] = np.array([plan.reachable, plan.slots, plan.end, why], float)
            rec[f"{k}_joints"] = np.array([np.concatenate(plan.at(t)) for t in ts])
            rec[f"{k}_tcp_at"] = np.array([plan.tcp(t) for t in ts])
        rec["interventions"] = np.array([f"{k}={v}" for k, v in sorted(loop.safety.interventions.items())])
    np.savez(path, **rec)
    print(f"{path}: 80 plans, interventions {dict(loop.safety.interventions)}")


def compare(a: str, b: str) -> int:
    """0 when every array is bitwise equal (dtype, shape and bytes: -0.0 is not 0.0, NaN is NaN), else 1."""
    x, y = np.load(a, allow_pickle=False), np.load(b, allow_pickle=False)
    keys = sorted(set(x.files) | set(y.files))

    def same(k: str) -> bool:
        u, v = x[k], y[k]
        return u.dtype == v.dtype and u.shape == v.shape and u.tobytes() == v.tobytes()

    bad = [k for k in keys if k not in x.files or k not in y.files or not same(k)]
    print(f"{len(keys)} arrays, {len(bad)} differ" + (f": {bad[:12]}" if bad else " (bitwise equal)"))
    return 1 if bad else 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", nargs="?", help="the .npz to write")
    p.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two fingerprints instead")
    args = p.parse_args()
    if args.compare:
        return compare(*args.compare)
    if not args.out:
        p.error("give the .npz to write, or --compare A B")
    fingerprint(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
