"""A time-indexed reference for the servo loop: a chunk's actions as timed waypoints, a C2 spline through them,
spliced into what the arm is already doing the moment the chunk arrives.

The runner's slot scheme turns each action into a target the trajectory generator reaches at rest, one per policy
period, and the first action of a chunk waits for the next policy tick. Here a chunk becomes a plan: its actions are
TCP waypoints at start + (i + 1) P anchored on the reference at the chunk's start, IK solves them all when the chunk
arrives (outside the servo thread, each warm-started from the one before), and every servo cycle evaluates a cubic
spline through them in joint space (position, velocity and acceleration continuous: C2). A new plan takes over at
the first servo cycle after it arrives, faded in over about one policy period with a quintic smoothstep, so the
commanded motion stays continuous in position, velocity and acceleration whatever the two plans disagree on.

On a wall clock a plan is handed to the loop before its IK: the TCP waypoints and their spline are ready at once,
and until the joints are solved a servo cycle evaluates the plan as a first-order correction of the reference it
was anchored on (`Bridge`: one FK, one Jacobian), so a chunk steers the next servo cycle after its arrival instead
of the first one after its IK.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from deploy.kinematics import Kinematics
from deploy.safety import Safety
from fame.contracts import GRIPPER_INDEX
from fame.errors import ConfigError

Sample = tuple[np.ndarray, np.ndarray, np.ndarray]  # position, velocity, acceleration, each (d,)


class Spline:
    """A cubic spline through knots t (n+1,) and values y (n+1, d): the first derivative given at the first knot
    (the motion it joins), zero curvature at the last (no planned stop there). After the last knot it comes to rest
    within `stop` s, C2 (v = v_n (1 - 3s^2 + 2s^3), s = tau / stop: it runs on v_n stop / 2 past the last value), so a
    plan that nothing follows ends without a jump; before the first knot it continues at the first velocity."""

    def __init__(self, t: np.ndarray, y: np.ndarray, v0: np.ndarray, stop: float = 0.1) -> None:
        t = np.asarray(t, float)
        y = np.asarray(y, float)
        if t.ndim != 1 or y.shape[0] != t.size or t.size < 2 or np.any(np.diff(t) <= 0):
            raise ConfigError(f"a spline needs >= 2 increasing knots with a value each, got t {t.shape}, y {y.shape}")
        self.t, self.y = t, y
        h = np.diff(t)
        n = t.size - 1
        # Second derivatives M (n+1, d): the clamped-start, natural-end tridiagonal system (small: n <= 16).
        a = np.zeros((n + 1, n + 1))
        rhs = np.zeros((n + 1, y.shape[1]))
        slope = np.diff(y, axis=0) / h[:, None]
        a[0, 0], a[0, 1] = 2 * h[0], h[0]
        rhs[0] = 6 * (slope[0] - np.asarray(v0, float))
        inner = np.arange(1, n)
        a[inner, inner - 1], a[inner, inner], a[inner, inner + 1] = h[:-1], 2 * (h[:-1] + h[1:]), h[1:]
        rhs[1:n] = 6 * (slope[1:] - slope[:-1])
        a[n, n] = 1.0  # natural end: M_n = 0
        self.m = np.linalg.solve(a, rhs)
        self.h = h
        self.v0 = np.asarray(v0, float)
        self.stop = stop
        self.v_end = self._inside(float(t[-1]), n - 1)[1]

    @property
    def end(self) -> float:
        """The last knot's time (s)."""
        return float(self.t[-1])

    def at(self, t: float) -> Sample:
        """Position, velocity and acceleration at t (the stop after the last knot, see the class)."""
        if t >= self.t[-1]:
            x = min(1.0, (t - self.t[-1]) / self.stop)
            vn, tau = self.v_end, self.stop
            p = self.y[-1] + vn * tau * (x - x**3 + x**4 / 2)
            return p, vn * (1 - 3 * x**2 + 2 * x**3), vn * (-6 * x + 6 * x**2) / tau
        if t < self.t[0]:
            return self.y[0] + self.v0 * (t - self.t[0]), self.v0.copy(), np.zeros_like(self.v0)
        return self._inside(t, min(int(np.searchsorted(self.t, t, side="right")) - 1, len(self.h) - 1))

    def _inside(self, t: float, i: int) -> Sample:
        h, m0, m1, y0, y1 = self.h[i], self.m[i], self.m[i + 1], self.y[i], self.y[i + 1]
        s, u = t - self.t[i], self.t[i + 1] - t
        p = m0 * u**3 / (6 * h) + m1 * s**3 / (6 * h) + (y0 / h - m0 * h / 6) * u + (y1 / h - m1 * h / 6) * s
        v = -m0 * u**2 / (2 * h) + m1 * s**2 / (2 * h) + (y1 - y0) / h - (m1 - m0) * h / 6
        acc = m0 * u / h + m1 * s / h
        return p, v, acc


def _norm(v: np.ndarray) -> float:
    """The Euclidean norm of a vector: np.linalg.norm's own sum of squares, without its per-call cost."""
    return math.sqrt(v.dot(v))


def smoothstep(x: float) -> tuple[float, float, float]:
    """The quintic smoothstep w(x) = 10x^3 - 15x^4 + 6x^5 on [0, 1] and its first two derivatives (zero at both
    ends, so a fade joins both sides up to acceleration)."""
    x = min(1.0, max(0.0, x))
    return 10 * x**3 - 15 * x**4 + 6 * x**5, 30 * x**2 - 60 * x**3 + 30 * x**4, 60 * x - 180 * x**2 + 120 * x**3


class Track(Protocol):
    """What a servo cycle evaluates: joints (6,) and the TCP (3,) at a time on the robot's clock."""

    def at(self, t: float) -> Sample:
        """Joints, joint velocities and accelerations (6,) at t."""
        ...

    def tcp(self, t: float) -> np.ndarray:
        """The reference TCP (3,) at t."""
        ...

    @property
    def end(self) -> float:
        """When its last waypoint is reached (s)."""
        ...


@dataclass
class PlanCount:
    """How a plan's slots were spent, each counted once: frozen (their period began before the plan took over and the
    plan before it covered them), late (began before it took over, nothing covered them), executed, superseded (a
    newer plan took over before they began), or refused (unreachable: the plan stops before them)."""

    frozen: int = 0
    late: int = 0
    executed: int = 0
    superseded: int = 0
    refused: int = 0  # no waypoint: IK failed or the safety layer refused the joints from there on


@dataclass
class Plan:
    """One chunk's waypoints: slot i's TCP waypoint (3,) and joints (6,) reached at start + (i + 1) P, its gripper
    command in force from start + i P; the spline through the anchor (at start) and the waypoints."""

    start: float
    period: float
    actions: np.ndarray  # (n, A): the chunk's actions
    tcp_knots: np.ndarray  # (n + 1, 3): the anchor, then the waypoints
    q_knots: np.ndarray  # (n + 1, 6)
    gripper: np.ndarray  # (n,) the actions' gripper entries
    joints: Spline | None  # None until the waypoints' IK is installed (PlanBuilder.solve): bridged meanwhile
    tcp_spline: Spline
    ready: float  # s: when the chunk's actions were computed (the robot's clock)
    stamp: float  # the newest observation's capture time
    slots: int  # the chunk's actions (n)
    reachable: int  # of them with a waypoint (fewer than slots when one was unreachable)
    truncated: str | None = None  # why the plan stops before its last action (an IK failure, a refused jump)
    queued: float | None = None  # s: handed to the loop (>= ready): ControlLoop.splice, or the cycle that built it
    spliced: float | None = None  # the servo cycle that first carried it (its start)
    sent: float | None = None  # when that cycle handed its servo command to the robot (after its hand-over work)
    mismatch: float | None = None  # m: TCP distance between the plan before and this one at that cycle
    fade: float | None = None  # s the take-over was faded over (longer than a policy period for a large mismatch)
    count: PlanCount = field(default_factory=PlanCount)
    superseded_at: float | None = None
    predicted_delay: int = 0  # slots of lead the runner expected the chunk to need
    arm_tcp: np.ndarray | None = None  # the commanded TCP (3,) when the plan was built (its anchor's distance to it)
    solve_s: float = 0.0  # wall seconds the builder took (TCP waypoints, their IK and the splines: begin + solve)
    solve_cpu_s: float = 0.0  # of them, this thread's CPU time (the rest: waiting for the interpreter or the CPU)
    handover_s: float = 0.0  # of them, the TCP side (PlanBuilder.begin; with the anchor where a servo cycle built it)
    bridge: Bridge | None = None  # what the servo cycles evaluate until the joints are installed (ControlLoop.splice)
    solved: float | None = None  # when the joints were installed (the robot's clock)
    bridged: bool = False  # taken over before its joints were installed
    took: tuple[float, float] | None = None  # (cycle, covered until) of the take-over: to count again (recount)
    pending: object = field(default=None, repr=False)  # the builder's notes for solve()

    @property
    def end(self) -> float:
        """When the last waypoint is reached."""
        joints = self.joints
        return joints.end if joints is not None else self.tcp_spline.end

    def at(self, t: float) -> Sample:
        """Joints, joint velocities and accelerations (6,) at t (bridged until the waypoints' IK is installed)."""
        bridge = self.bridge  # read before the joints: install() sets the joints first, then clears the bridge
        joints = self.joints
        if joints is not None:
            return joints.at(t)
        if bridge is None:
            raise ConfigError("a plan's joints were asked for before its IK and before it was handed to a loop")
        return bridge.at(t, self.tcp_spline.at(t))

    def tcp(self, t: float) -> np.ndarray:
        """The reference TCP (3,) at t."""
        return self.tcp_spline.at(t)[0]

    def slot(self, t: float) -> int:
        """The slot whose period holds t (may be < 0 or >= slots)."""
        return math.floor((t - self.start) / self.period + 1e-9)

    def gripper_at(self, t: float) -> float:
        """The gripper action in force at t: the slot's, the last one's after the end."""
        i = min(max(self.slot(t), 0), len(self.gripper) - 1)
        return float(self.gripper[i])

    def slot_start(self, i: int) -> float:
        """When slot i's period begins."""
        return self.start + i * self.period


class Blend:
    """The plan before faded into a new one over [t0, t0 + duration]: ref = (1 - w) old + w new, w the quintic
    smoothstep, so position, velocity and acceleration match the old reference at t0 and the new at the end."""

    def __init__(self, old: Track, new: Plan, t0: float, duration: float) -> None:
        self.old, self.new, self.t0, self.duration = old, new, t0, duration

    @property
    def end(self) -> float:
        """The new plan's end."""
        return self.new.end

    def settled(self, t: float) -> Track:
        """What this is at t and after: the new plan alone once the fade is over."""
        return self.new if t >= self.t0 + self.duration else self

    def at(self, t: float) -> Sample:
        """The faded joints, velocities and accelerations at t."""
        if t <= self.t0:
            return self.old.at(t)
        if t >= self.t0 + self.duration:
            return self.new.at(t)
        w, dw, ddw = smoothstep((t - self.t0) / self.duration)
        dw, ddw = dw / self.duration, ddw / self.duration**2
        (po, vo, ao), (pn, vn, an) = self.old.at(t), self.new.at(t)
        p = po + w * (pn - po)
        v = vo + w * (vn - vo) + dw * (pn - po)
        a = ao + w * (an - ao) + 2 * dw * (vn - vo) + ddw * (pn - po)
        return p, v, a

    def tcp(self, t: float) -> np.ndarray:
        """The faded reference TCP at t."""
        if t <= self.t0:
            return self.old.tcp(t)
        if t >= self.t0 + self.duration:
            return self.new.tcp(t)
        w = smoothstep((t - self.t0) / self.duration)[0]
        return self.old.tcp(t) + w * (self.new.tcp(t) - self.old.tcp(t))


class Bridge:
    """An unsolved plan's joints, from the reference it was anchored on: at t the base track's joints q_o (6,),
    corrected to first order towards the plan's TCP sample (damped least squares on the TCP Jacobian J (6, 6), the
    orientation held as the base holds it): q = q_o + J^+ [p - fk(q_o); 0], and likewise its velocity and
    acceleration from the base's. New plans are anchored on that base, so the correction is the join's mismatch
    (mm): its error is second order in it, and it lasts the cycles until IK is done (the first of a fade, where the
    new plan's weight is below 1e-2). Evaluated under the loop's lock, with kinematics of its own."""

    def __init__(self, base: Track, kin: Kinematics, damping: float = 1e-4) -> None:
        self.base, self.kin, self.damping = base, kin, damping

    def at(self, t: float, tcp: Sample) -> Sample:
        """Joints, velocities and accelerations (6,) at t for the plan's TCP position, velocity, acceleration (3,)."""
        qo, vo, ao = self.base.at(t)
        po = self.kin.fk(qo)[0]
        j = self.kin.jacobian(qo)
        jp = j[:3]
        rhs = np.zeros((6, 3))
        rhs[:3, 0] = tcp[0] - po
        rhs[:3, 1] = tcp[1] - jp @ vo
        rhs[:3, 2] = tcp[2] - jp @ ao  # the J-dot terms of base and plan cancel to first order
        d = j.T @ np.linalg.solve(j @ j.T + self.damping * np.eye(6), rhs)
        q = np.minimum(np.maximum(qo + d[:, 0], self.kin.lower), self.kin.upper)
        return q, vo + d[:, 1], ao + d[:, 2]


@dataclass
class _Pending:
    """What PlanBuilder.begin leaves for solve: per TCP waypoint the interventions to count once IK reaches it,
    why the TCP side stopped (a non-finite action, counted when reached), the anchor's velocity."""

    notes: list[list[tuple[str, str]]]
    stop: tuple[str, str] | None
    anchor_v: np.ndarray


@dataclass
class Solution:
    """A plan's IK, to install at once (ControlLoop.install: under the loop's lock)."""

    q_knots: np.ndarray
    tcp_knots: np.ndarray
    joints: Spline
    tcp_spline: Spline
    gripper: np.ndarray
    reachable: int
    truncated: str | None
    seconds: float
    cpu_seconds: float


class PlanBuilder:
    """Turns a chunk into a Plan: TCP waypoints from the actions (each step capped, the box applied), IK for all of
    them warm-started one from the next, under the loop's safety checks. Owns its kinematics (pinocchio's data is per
    thread): `begin` (in the servo cycle on a wall clock) uses `tcp_kin`, `solve` (the inference thread) `kin`."""

    def __init__(self, safety: Safety, rotation: np.ndarray, ik: object, kin: Kinematics) -> None:
        """`kin`: the loop's kinematics; the builder works on a copy with data of its own."""
        self.safety = safety
        self.kin = kin.fresh()
        self.tcp_kin = kin.fresh()
        self.rotation = np.asarray(rotation, float)
        self.ik = ik

    def build(
        self,
        actions: np.ndarray,
        start: float,
        period: float,
        anchor_q: np.ndarray,
        anchor_v: np.ndarray,
        anchor_tcp: np.ndarray | None,
        ready: float,
        stamp: float,
    ) -> Plan:
        """Actions (n, A) of TCP deltas and gripper from the anchor (joints (6,), joint velocity (6,), TCP (3,) or
        None for the joints' FK) at `start` -> the plan, solved (begin, then solve, installed)."""
        plan = self.begin(actions, start, period, anchor_q, anchor_v, anchor_tcp, ready, stamp)
        if plan.joints is None:
            install(plan, self.solve(plan))
        return plan

    def begin(
        self,
        actions: np.ndarray,
        start: float,
        period: float,
        anchor_q: np.ndarray,
        anchor_v: np.ndarray,
        anchor_tcp: np.ndarray | None,
        ready: float,
        stamp: float,
    ) -> Plan:
        """The plan's TCP side without IK (`build`'s arguments): its waypoints (each step capped, the box applied;
        counted by `solve` as IK reaches them) and their spline; `joints` None until `solve`'s result is installed."""
        t0, c0 = time.perf_counter(), time.thread_time()
        actions = np.asarray(actions, float)
        s = self.safety
        p = np.asarray(anchor_tcp, float) if anchor_tcp is not None else self.tcp_kin.fk(anchor_q)[0]
        q0 = np.asarray(anchor_q, float)
        tcp, notes, stop = [p], [], None
        for a in actions:
            if not np.isfinite(a[:3]).all():
                stop = ("non_finite_rejected", f"action {a[:3]}")
                break
            step, capped = s.capped(a[:3], s.cfg.max_action_step)
            p, clamped = s.clamped(p + step)
            notes.append([n for n in (("action_step_cap", capped), ("workspace_clamp", clamped)) if n[1] is not None])
            tcp.append(p)
        n = len(tcp) - 1
        pending = _Pending(notes, stop, np.asarray(anchor_v, float))
        plan = Plan(
            start=start,
            period=period,
            actions=actions,
            tcp_knots=np.stack(tcp),
            q_knots=q0[None],
            gripper=self._gripper(actions, n),
            joints=None,
            tcp_spline=self._tcp_spline(tcp, start, period, q0, pending.anchor_v, self.tcp_kin),
            ready=ready,
            stamp=stamp,
            slots=len(actions),
            reachable=n,
            truncated=None if stop is None else "a non-finite action",
            pending=pending,
        )
        if n == 0:  # nothing to solve: the anchor held for one period (solve asks no IK, its spline on tcp_kin)
            install(plan, self.solve(plan, self.tcp_kin))
        plan.handover_s, plan.solve_s, plan.solve_cpu_s = (time.perf_counter() - t0,) * 2 + (time.thread_time() - c0,)
        return plan

    def solve(self, plan: Plan, kin: Kinematics | None = None) -> Solution:
        """IK for the plan's TCP waypoints, each warm-started from the one before, under the loop's safety checks;
        the plan stops before a waypoint IK cannot reach or whose joints are refused. Counts the waypoints'
        interventions as IK reaches them. Leaves the plan as it is: install() the result. `kin`: the builder's
        own unless given (its thread's)."""
        t0, c0 = time.perf_counter(), time.thread_time()
        s, pend, kin = self.safety, plan.pending, kin or self.kin
        if not isinstance(pend, _Pending):
            raise ConfigError("PlanBuilder.solve needs a plan from PlanBuilder.begin, solved once")
        q = plan.q_knots[0]
        tcp, qs, why = [plan.tcp_knots[0]], [q], plan.truncated
        for i, p in enumerate(plan.tcp_knots[1:]):
            for kind, detail in pend.notes[i]:
                s.note(kind, detail)
            # Warm-started where the joints are heading (the last step's joint motion again, scaled to this step's
            # length): the waypoints are close and smooth, so the guess is second-order close and IK takes one
            # iteration less than from the waypoint before.
            guess = q
            if len(qs) >= 2:
                last = _norm(tcp[-1] - tcp[-2])
                if last > 1e-9:
                    guess = q + (q - qs[-2]) * min(2.0, _norm(p - tcp[-1]) / last)
            r = kin.ik(p, self.rotation, guess, self.ik)
            fine = r.success and s.check_joints(r.q, q, count=False)
            if guess is not q and not fine:  # misled: from the last
                retry = kin.ik(p, self.rotation, q, self.ik)
                r = retry if retry.success or not r.success else r  # a refusal stays counted as one
                fine = False  # asked again below, counted
            if not r.success:
                s.note("ik_failed", r.message)
                why = f"IK failed at waypoint {len(qs)}: {r.message}"
                break
            if not (fine or s.check_joints(r.q, q)):
                why = f"waypoint {len(qs)}'s joints were refused (margin or jump)"
                break
            q = r.q
            tcp.append(p)
            qs.append(q)
        else:
            if pend.stop is not None:  # reached the action the TCP side stopped at
                s.note(*pend.stop)
        n = len(qs) - 1
        knots = plan.start + plan.period * np.arange(n + 1)
        if n == 0:  # nothing reachable: hold the anchor for one period
            knots, tcp, qs = np.array([plan.start, plan.start + plan.period]), [tcp[0]] * 2, [qs[0]] * 2
        q_knots = np.stack(qs)
        tcp_spline = plan.tcp_spline  # the TCP side's spline stands unless IK stopped short of its waypoints
        if n != plan.reachable or n == 0:
            tcp_spline = self._tcp_spline(tcp, plan.start, plan.period, q_knots[0], pend.anchor_v, kin)
        return Solution(
            q_knots=q_knots,
            tcp_knots=np.stack(tcp),
            joints=Spline(knots, q_knots, pend.anchor_v, stop=plan.period),
            tcp_spline=tcp_spline,
            gripper=self._gripper(plan.actions, n),
            reachable=n,
            truncated=why,
            seconds=time.perf_counter() - t0,
            cpu_seconds=time.thread_time() - c0,
        )

    @staticmethod
    def _tcp_spline(tcp: list, start: float, period: float, q0: np.ndarray, v0: np.ndarray, kin: Kinematics) -> Spline:
        """The TCP waypoints' spline, started at the TCP velocity the joints' one starts at (J v), so the two agree
        between knots; a lone anchor is held for one period."""
        if len(tcp) < 2:
            knots, tcp = np.array([start, start + period]), [tcp[0]] * 2
        else:
            knots = start + period * np.arange(len(tcp))
        return Spline(knots, np.stack(tcp), kin.jacobian(q0)[:3] @ v0, stop=period)

    @staticmethod
    def _gripper(actions: np.ndarray, n: int) -> np.ndarray:
        """The gripper entries of the first n actions (at least one; closed-open -1 for an empty chunk)."""
        return np.asarray(actions[: max(n, 1), GRIPPER_INDEX] if len(actions) else np.array([-1.0]), float)


def install(plan: Plan, sol: Solution) -> None:
    """Put a solved plan's joints in place (the joints before the bridge is cleared: a cycle reading the plan sees
    one or the other), counting its slots again where IK stopped it short."""
    plan.q_knots, plan.tcp_knots, plan.tcp_spline, plan.gripper = (
        sol.q_knots,
        sol.tcp_knots,
        sol.tcp_spline,
        sol.gripper,
    )
    changed = sol.reachable != plan.reachable
    plan.reachable, plan.truncated = sol.reachable, sol.truncated
    plan.joints = sol.joints
    plan.bridge, plan.pending = None, None
    plan.solve_s += sol.seconds
    plan.solve_cpu_s += sol.cpu_seconds
    if changed:
        recount(plan)


def count_takeover(old: Plan | None, new: Plan, t: float, cycle: float = 0.0) -> None:
    """Account both plans' slots when `new` takes over at the servo cycle t: the old plan's slots not yet begun are
    superseded (the rest executed); the new plan's slots already begun are frozen where the old one covered them,
    else late. A slot that began less than one servo `cycle` before t counts as begun by the new plan (no cycle
    could have carried it sooner: a first chunk starts at its arrival, between two cycles)."""
    t_own = t - cycle
    if old is not None:
        close_count(old, t_own)
    new.took = (t_own, old.end if old is not None else -math.inf)
    _count_begun(new)


def _count_begun(plan: Plan) -> None:
    """The plan's reachable slots begun before it took over: frozen where the plan before covered them, else late."""
    t_own, covered_until = plan.took
    for i in range(plan.reachable):
        begin = plan.slot_start(i)
        if begin >= t_own - 1e-9:
            break
        if begin < covered_until - 1e-9:
            plan.count.frozen += 1
        else:
            plan.count.late += 1


def recount(plan: Plan) -> None:
    """Count a plan's slots again once its IK has settled how many it reaches (a bridged plan was counted by its
    TCP waypoints when it took over, or when it was dropped)."""
    trial = copy.copy(plan)  # counted apart, then put in place at once (a reader sees the old or the new counts)
    trial.count, trial.superseded_at = PlanCount(), None
    if plan.took is not None:
        _count_begun(trial)
        if plan.superseded_at is not None:
            close_count(trial, plan.superseded_at)
    elif plan.superseded_at is not None:
        never_steered(trial, plan.superseded_at)
    plan.count = trial.count


def close_count(plan: Plan, t: float) -> None:
    """The plan stops steering at t (a newer one took over, or the run ended): its reachable slots begun by then are
    executed (less those frozen or late), the rest superseded; the unreachable ones refused."""
    if plan.superseded_at is None:
        begun = sum(1 for i in range(plan.reachable) if plan.slot_start(i) < t - 1e-9)
        plan.count.executed = begun - plan.count.frozen - plan.count.late
        plan.count.superseded = plan.reachable - begun
        plan.count.refused = plan.slots - plan.reachable
        plan.superseded_at = t


def never_steered(plan: Plan, t: float) -> None:
    """A plan dropped before it took over (queued behind a newer one, or across a stop): every slot superseded."""
    plan.count.superseded, plan.count.refused = plan.reachable, plan.slots - plan.reachable
    plan.superseded_at = t
