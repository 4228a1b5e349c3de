"""The control loop's safety layer: workspace box, step caps, joint-limit margins, a NaN guard; every intervention
counted and logged."""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter
from dataclasses import dataclass

import numpy as np

from deploy.kinematics import Kinematics
from fame.errors import ConfigError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SafetyConfig:
    """On by default; the numbers suit the mock's table-top scene and a first session on a real arm."""

    workspace_min: tuple[float, float, float] = (0.15, -0.45, 0.005)  # m, TCP box in the base frame
    workspace_max: tuple[float, float, float] = (0.70, 0.45, 0.55)
    max_action_step: float = 0.05  # m of TCP target change per command (a policy step)
    max_lead: float = 0.05  # m the TCP target may run ahead of the commanded TCP (no wind-up when the arm lags)
    max_tcp_step: float = 0.005  # m of commanded TCP motion per servo cycle (the xArm's own advice: <= 10 mm)
    joint_margin: float = 0.05  # rad kept clear of every joint limit
    max_joint_jump: float = 0.8  # rad: an IK answer farther than this from the current target is refused
    watchdog_timeout: float = 0.5  # s without a command before the arm decelerates and holds
    log_every: int = 100  # after the first, log every n-th intervention of a kind

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_min), np.asarray(self.workspace_max)
        if lo.shape != (3,) or hi.shape != (3,) or np.any(lo >= hi):
            raise ConfigError(
                f"workspace box needs min < max on x, y and z; got {self.workspace_min}, {self.workspace_max}"
            )
        for name in ("max_action_step", "max_lead", "max_tcp_step", "max_joint_jump", "watchdog_timeout"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"safety {name} must be positive, got {getattr(self, name)}")
        if self.max_tcp_step > 0.010:
            raise ConfigError(f"max_tcp_step={self.max_tcp_step} m exceeds the 10 mm per servo step xArm allows")


class Safety:
    """Checks and clamps on the way from an action to a servo command. Each method says whether it intervened."""

    def __init__(self, cfg: SafetyConfig, kin: Kinematics) -> None:
        self.cfg = cfg
        self.kin = kin
        self.lo = np.asarray(cfg.workspace_min, float)
        self.hi = np.asarray(cfg.workspace_max, float)
        self.q_lower = kin.model.lowerPositionLimit + cfg.joint_margin
        self.q_upper = kin.model.upperPositionLimit - cfg.joint_margin
        self.interventions: Counter[str] = Counter()
        self._lock = threading.Lock()  # plans are checked in the inference thread while the servo thread counts too

    def note(self, kind: str, detail: str = "") -> None:
        """Count an intervention and log the first one of its kind, then every `log_every`-th."""
        with self._lock:
            self.interventions[kind] += 1
            n = self.interventions[kind]
        if n == 1 or n % self.cfg.log_every == 0:
            log.warning("safety: %s (%d so far)%s", kind, n, f": {detail}" if detail else "")

    def finite(self, values: np.ndarray, what: str) -> bool:
        """Whether every value is finite; a rejection is counted when not."""
        if np.isfinite(values).all():
            return True
        self.note("non_finite_rejected", f"{what} {values}")
        return False

    def cap_norm(self, delta: np.ndarray, limit: float, kind: str) -> np.ndarray:
        """`delta` shortened to norm `limit` when longer (counted as `kind`)."""
        delta, why = self.capped(delta, limit)
        if why is not None:
            self.note(kind, why)
        return delta

    def clamp_workspace(self, p: np.ndarray) -> np.ndarray:
        """`p` (3,) clamped into the workspace box (counted when it moved)."""
        p, why = self.clamped(p)
        if why is not None:
            self.note("workspace_clamp", why)
        return p

    @staticmethod
    def capped(delta: np.ndarray, limit: float) -> tuple[np.ndarray, str | None]:
        """`cap_norm` without counting: the shortened delta and what to count (None: it was short enough), for a
        caller that counts only once it knows the delta is used (a plan's waypoints beyond an IK failure are not)."""
        delta = np.asarray(delta, float)
        n = math.sqrt(delta.dot(delta))  # np.linalg.norm's own sum, without its per-call cost (plans check many)
        if n <= limit:
            return delta, None
        return delta * (limit / n), f"{1000 * n:.1f} mm capped to {1000 * limit:.1f} mm"

    def clamped(self, p: np.ndarray) -> tuple[np.ndarray, str | None]:
        """`clamp_workspace` without counting (see `capped`)."""
        clamped = np.minimum(np.maximum(p, self.lo), self.hi)
        if (clamped == p).all():
            return clamped, None
        return clamped, f"target {np.round(p, 3)} -> {np.round(clamped, 3)}"

    def check_joints(self, q: np.ndarray, q_ref: np.ndarray, count: bool = True) -> bool:
        """An IK answer is acceptable: inside the margins and not a jump (another winding, another elbow). `count`
        False: only ask (a candidate the caller may still replace), no refusal counted."""
        if (q < self.q_lower).any() or (q > self.q_upper).any():
            if count:
                self.note("joint_margin_refused", f"q={np.round(q, 3)}")
            return False
        jump = float(np.abs(q - q_ref).max())
        if jump > self.cfg.max_joint_jump:
            if count:
                self.note("joint_jump_refused", f"{jump:.2f} rad from the current target")
            return False
        return True

    def cap_cycle(self, q_new: np.ndarray, q_prev: np.ndarray) -> tuple[np.ndarray, bool]:
        """Limit one servo step: joints within the margins, TCP motion <= max_tcp_step. Returns (q, capped)."""
        capped = False
        q = np.clip(q_new, self.q_lower, self.q_upper)
        if not np.array_equal(q, q_new):
            self.note("joint_margin_clip")
            capped = True
        p0, _ = self.kin.fk(q_prev)
        p1, _ = self.kin.fk(q)
        step = float(np.linalg.norm(p1 - p0))
        if step > self.cfg.max_tcp_step:
            q = q_prev + (q - q_prev) * (self.cfg.max_tcp_step / step)  # near-linear over a few mm
            self.note("tcp_step_cap", f"{1000 * step:.1f} mm in one cycle")
            capped = True
        return q, capped
