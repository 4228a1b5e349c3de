"""The mock pick-and-place task: randomised resets (in or out of distribution), a success check, privileged state."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from deploy.robot import MockRobot
from fame.errors import ConfigError

WORKPIECES = ("workpiece0", "workpiece1")
TARGET = "workpiece0"  # the workpiece the task asks for; the others are distractors
# The privileged state a state policy observes (`PickPlaceTask.state_vector`): each workpiece's position (m, base
# frame) and yaw as (sin 4y, cos 4y) (a square block looks the same every quarter turn), then the drawer's inside,
# then the target's and the drawer's position relative to the TCP. The relative vectors repeat what the absolute ones
# and the proprio imply, as robosuite's object observations do (`<object>_to_<eef>_pos`): a head then reads "how far
# to go" directly instead of learning a subtraction of two normalised inputs, which 50 demonstrations and minutes of
# CPU training did not teach it precisely enough (v1, without them: 4 of 10 after 14 min, the grasps 1-5 cm off).
STATE_SOURCE = "mock-privileged-v2"
STATE_NAMES = tuple(
    [f"{w}_{k}" for w in WORKPIECES for k in ("x", "y", "z", "sin4yaw", "cos4yaw")]
    + ["drawer_x", "drawer_y", "drawer_z"]
    + [f"{o}_from_tcp_{k}" for o in ("target", "drawer") for k in ("x", "y", "z")]
)


@dataclass(frozen=True)
class TaskConfig:
    """Where things start. OOD resets put workpieces outside the training region and shift the drawer (paper, V-B)."""

    train_x: tuple[float, float] = (0.30, 0.46)  # m, base frame
    train_y: tuple[float, float] = (-0.20, 0.02)
    ood_margin: tuple[float, float] = (0.03, 0.07)  # OOD positions lie this far outside the training region
    drawer_nominal: tuple[float, float] = (0.42, 0.26)
    drawer_ood_shift: tuple[float, float] = (0.02, 0.04)  # m, in a random direction
    min_separation: float = 0.07  # between workpieces, so the gripper fits between them
    yaw_range: float = np.pi / 4  # workpieces' random yaw, +- rad
    open_threshold: float = 0.05  # m: the gripper counts as open (the workpiece released) above this
    settle_time: float = 0.3  # s of physics after a reset, so workpieces rest on the table

    def __post_init__(self) -> None:
        if self.train_x[0] >= self.train_x[1] or self.train_y[0] >= self.train_y[1]:
            raise ConfigError("the training region's ranges must be increasing")


class PickPlaceTask:
    """Pick workpiece0 from the table and place it in the open drawer, with the gripper open at the end."""

    def __init__(self, robot: MockRobot, cfg: TaskConfig | None = None) -> None:
        self.robot = robot
        self.cfg = cfg or TaskConfig()
        m = robot.model
        self._joint = {w: m.joint(w).qposadr[0] for w in WORKPIECES}
        self._dof = {w: m.joint(w).dofadr[0] for w in WORKPIECES}
        self._body = {w: m.body(w).id for w in WORKPIECES}
        self._half = {w: float(m.geom_size[m.geom(w).id][-1]) for w in WORKPIECES}  # half-height: rests at z = half
        self._drawer = m.body("drawer").id
        self._inside = m.site("drawer_inside").id
        self.ood = False
        self.layout: dict[str, Any] = {}

    # ------------------------------------------------------------------ resets
    def _sample_xy(self, rng: np.random.Generator, ood: bool) -> np.ndarray:
        c = self.cfg
        if not ood:
            return np.array([rng.uniform(*c.train_x), rng.uniform(*c.train_y)])
        # Outside the training box by a margin, on a random side, still on the table and in reach.
        side = rng.integers(4)
        d = rng.uniform(*c.ood_margin)
        x, y = rng.uniform(*c.train_x), rng.uniform(*c.train_y)
        if side == 0:
            x = c.train_x[0] - d
        elif side == 1:
            x = c.train_x[1] + d
        elif side == 2:
            y = c.train_y[0] - d
        else:
            y = c.train_y[1] + d
        return np.array([x, y])

    def reset(self, seed: int | np.random.Generator | None = None, ood: bool = False) -> dict[str, Any]:
        """Robot home, workpieces at fresh positions, drawer nominal (or shifted when ood); returns the layout."""
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        r, m = self.robot, self.robot.model
        r.reset()
        with r.lock:
            drawer = np.array(self.cfg.drawer_nominal)
            if ood:
                a = rng.uniform(0, 2 * np.pi)
                drawer = drawer + rng.uniform(*self.cfg.drawer_ood_shift) * np.array([np.cos(a), np.sin(a)])
            m.body_pos[self._drawer][:2] = drawer
            placed: list[np.ndarray] = []
            layout: dict[str, Any] = {"ood": ood, "drawer": drawer.tolist()}
            for w in WORKPIECES:
                for _ in range(1000):  # rejection sampling for separation
                    xy = self._sample_xy(rng, ood and w == TARGET)
                    if all(np.linalg.norm(xy - p) >= self.cfg.min_separation for p in placed):
                        break
                else:
                    raise ConfigError("could not place the workpieces apart: widen the region or lower min_separation")
                placed.append(xy)
                yaw = rng.uniform(-self.cfg.yaw_range, self.cfg.yaw_range)
                qa, da = self._joint[w], self._dof[w]
                r.data.qpos[qa : qa + 3] = [xy[0], xy[1], self._half[w] + 1e-4]
                r.data.qpos[qa + 3 : qa + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
                r.data.qvel[da : da + 6] = 0.0
                layout[w] = {"xy": xy.tolist(), "yaw": float(yaw)}
            mujoco.mj_forward(m, r.data)
            # Settle on the physics' own time, then restart the clock so episodes begin at t = 0.
            for _ in range(int(self.cfg.settle_time / m.opt.timestep)):
                mujoco.mj_step(m, r.data)
            r.data.time = 0.0
            r.restart_clock()
        self.ood = ood
        self.layout = layout
        return layout

    # ------------------------------------------------------------------ state
    def workpiece_pose(self, name: str = TARGET) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and quaternion (4,) of a workpiece."""
        d = self.robot.data
        return d.xpos[self._body[name]].copy(), d.xquat[self._body[name]].copy()

    def drawer_box(self) -> tuple[np.ndarray, np.ndarray]:
        """The drawer's inner space as centre (3,) and half-extents (3,), in the world (= base) frame."""
        m, d = self.robot.model, self.robot.data
        return d.site_xpos[self._inside].copy(), m.site_size[self._inside].copy()

    def in_drawer(self, name: str = TARGET) -> bool:
        """Whether workpiece `name` lies inside the drawer."""
        p, _ = self.workpiece_pose(name)
        c, h = self.drawer_box()
        return bool(np.all(np.abs(p - c) <= h))

    def success(self) -> bool:
        """The target workpiece lies inside the drawer and the gripper has let go of it."""
        with self.robot.lock:
            opening = float(self.robot.data.ten_length[self.robot.model.tendon("gripper_opening").id])
            return self.in_drawer(TARGET) and opening >= self.cfg.open_threshold

    def state_vector(self) -> np.ndarray:
        """The privileged state (S,) float32 in STATE_NAMES' order: what a state policy sees instead of pixels."""
        priv = self.privileged()
        parts = []
        for w in WORKPIECES:
            qw, qx, qy, qz = priv[w]["quat"]
            yaw = np.arctan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
            parts += [*priv[w]["position"], np.sin(4 * yaw), np.cos(4 * yaw)]
        parts += list(priv["drawer"]["centre"])
        tcp = self.robot.read_state().tcp_position
        parts += [*(priv[TARGET]["position"] - tcp), *(priv["drawer"]["centre"] - tcp)]
        return np.asarray(parts, np.float32)

    def privileged(self) -> dict[str, Any]:
        """What a scripted expert may know and a policy may not: exact poses of the workpieces and the drawer."""
        with self.robot.lock:
            out: dict[str, Any] = {}
            for w in WORKPIECES:
                p, q = self.workpiece_pose(w)
                out[w] = {"position": p, "quat": q, "half_height": self._half[w]}
            c, h = self.drawer_box()
            out["drawer"] = {"centre": c, "half_extent": h}
            out["target"] = TARGET
            return out
