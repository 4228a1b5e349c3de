"""Calibration accuracy on the mock against the scene's truth: intrinsics and hand-eye by number of views, every
hand-eye method side by side, with and without sensor noise on the renders.

Usage: python benchmarks/calibration.py [--seeds 3] [--out benchmarks/results/calibration.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from machine_info import machine_line

import deploy  # noqa: F401  (GL backend first)
from calib.board import BoardDetector, BoardSpec
from calib.handeye import difference, inv, transform
from calib.intrinsics import IntrinsicsConfig, calibrate, capture_views
from calib.mock import WRIST_CAMERA, BoardWaver, calibration_robot, true_camera_to_base
from calib.poses import PoseSetConfig
from calib.procedures import HandEyeConfig, camera_intrinsics, handeye, mock_start
from deploy.camera import Frame, MockCamera


class NoisyCamera(MockCamera):
    """The mock camera with Gaussian sensor noise (grey levels) on every frame, as a real sensor has."""

    def __init__(self, *args, sigma: float = 0.0, seed: int = 0, **kw) -> None:
        super().__init__(*args, **kw)
        self.sigma = sigma
        self.rng = np.random.default_rng(seed)

    def read(self, timeout: float | None = None) -> Frame:
        """A rendered frame with noise added."""
        f = super().read(timeout)
        if self.sigma:
            noisy = f.image.astype(float) + self.rng.normal(0, self.sigma, f.image.shape)
            f.image = np.clip(noisy, 0, 255).astype(np.uint8)
        return f


def intrinsics_runs(views: int, seeds: int, sigma: float) -> dict[str, float]:
    """Errors of intrinsics against the renderer's pinhole over seeds: fx %, |cx|, |cy| px (mean and worst)."""
    board = BoardSpec()
    errs, secs = [], []
    for seed in range(seeds):
        robot = calibration_robot(board, "free")
        robot.connect()
        cam = NoisyCamera(robot, "realsense", 640, 480, sigma=sigma, seed=seed)
        cam.open()
        truth = cam.intrinsics()
        waver = BoardWaver(robot, "realsense", seed)
        cfg = IntrinsicsConfig(views=views, min_views=min(8, views))
        t0 = time.perf_counter()

        def read(waver=waver, cam=cam):
            waver()
            return cam.read().image

        kept, size = capture_views(read, BoardDetector(board), cfg, max_frames=views * 8)
        intr = calibrate(kept, size, cfg)
        secs.append(time.perf_counter() - t0)
        errs.append([100 * abs(intr.fx / truth["fx"] - 1), abs(intr.cx - truth["cx"]), abs(intr.cy - truth["cy"])])
        robot.disconnect()
    e = np.array(errs)
    return {"fx_percent_mean": e[:, 0].mean(), "fx_percent_max": e[:, 0].max(), "cx_px_max": e[:, 1].max(),
            "cy_px_max": e[:, 2].max(), "seconds": float(np.mean(secs))}  # fmt: skip


def handeye_runs(mount: str, views: int, seeds: int, sigma: float) -> dict:
    """Hand-eye errors against the scene's true camera pose over seeds, for the kept method and for every method."""
    board = BoardSpec()
    kept, per_method, secs = [], {}, []
    for seed in range(seeds):
        robot = calibration_robot(board, "gripper" if mount == "eye-to-hand" else "table")
        robot.connect()
        name = "realsense" if mount == "eye-to-hand" else WRIST_CAMERA
        cam = NoisyCamera(robot, name, 640, 480, sigma=sigma, seed=seed)
        cam.open()
        cfg = HandEyeConfig(mount=mount, poses=PoseSetConfig(views=views, min_views=6, seed=seed))
        t0 = time.perf_counter()
        cal = handeye(robot, cam, camera_intrinsics(cam, None), board, cfg, start=mock_start(robot, name, mount))
        secs.append(time.perf_counter() - t0)
        if mount == "eye-to-hand":
            truth = true_camera_to_base(robot, name)
        else:
            state = robot.read_state()
            truth = inv(transform(state.tcp_rotation, state.tcp_position)) @ true_camera_to_base(robot, name)
        kept.append(difference(truth, cal.camera_pose))
        for m in cal.methods:
            name_m = m["method"].split(" (")[0]  # "refined (tsai)" and "refined (park)" are one method: refined
            per_method.setdefault(name_m, []).append(difference(truth, np.asarray(m["camera_pose"])))
        robot.disconnect()
    k = np.array(kept)
    return {
        "mm_max": k[:, 0].max(),
        "deg_max": k[:, 1].max(),
        "mm_mean": k[:, 0].mean(),
        "seconds": float(np.mean(secs)),
        "methods": {
            m: {"mm_mean": float(np.mean([v[0] for v in vs])), "deg_mean": float(np.mean([v[1] for v in vs]))}
            for m, vs in per_method.items()
        },
    }


def main() -> None:
    """Run the grid, print the tables, write JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--noise", type=float, default=2.0, help="grey levels of sensor noise in the noisy runs")
    ap.add_argument("--out", default="benchmarks/results/calibration.json")
    a = ap.parse_args()
    out: dict = {"machine": machine_line(), "seeds": a.seeds, "noise_sigma": a.noise, "intrinsics": {}, "handeye": {}}
    print(f"machine: {machine_line()}; mock renders 640x480, {a.seeds} seeds per row; sensor noise sigma {a.noise}")
    print(f"\nintrinsics vs MuJoCo's pinhole\n{'views':>5} {'noise':>5} {'|fx| % mean':>11} {'max':>6} "
          f"{'|cx| px max':>11} {'|cy| px max':>11} {'s/run':>6}")  # fmt: skip
    for views in (10, 20, 40):
        for sigma in (0.0, a.noise):
            r = intrinsics_runs(views, a.seeds, sigma)
            out["intrinsics"][f"{views}/{sigma:g}"] = r
            print(f"{views:>5} {sigma:>5g} {r['fx_percent_mean']:>11.3f} {r['fx_percent_max']:>6.3f} "
                  f"{r['cx_px_max']:>11.2f} {r['cy_px_max']:>11.2f} {r['seconds']:>6.2f}")  # fmt: skip
    print(f"\nhand-eye vs the scene's camera pose (the kept method)\n{'mount':<12} {'views':>5} {'noise':>5} "
          f"{'mm max':>7} {'deg max':>8} {'mm mean':>8} {'s/run':>6}")  # fmt: skip
    for mount in ("eye-to-hand", "eye-in-hand"):
        for views in (8, 15, 25):
            for sigma in (0.0, a.noise):
                r = handeye_runs(mount, views, a.seeds, sigma)
                out["handeye"][f"{mount}/{views}/{sigma:g}"] = r
                print(f"{mount:<12} {views:>5} {sigma:>5g} {r['mm_max']:>7.2f} {r['deg_max']:>8.3f} "
                      f"{r['mm_mean']:>8.2f} {r['seconds']:>6.2f}")  # fmt: skip
    for mount in ("eye-to-hand", "eye-in-hand"):
        methods = out["handeye"][f"{mount}/15/{a.noise:g}"]["methods"]
        base = methods["refined"]["mm_mean"]
        print(f"\n{mount}, 15 views, noise {a.noise:g}: every method against the truth (mean over seeds)")
        print(f"{'method':<18} {'mm':>7} {'deg':>7} {'mm / refined':>13}")
        for m, v in sorted(methods.items(), key=lambda kv: kv[1]["mm_mean"]):
            print(f"{m:<18} {v['mm_mean']:>7.2f} {v['deg_mean']:>7.3f} {v['mm_mean'] / base:>13.2f}")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2, default=float))
    print(f"\nwritten to {a.out}")


if __name__ == "__main__":
    main()
