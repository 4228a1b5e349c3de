"""The fixed-rate control loop: actions (TCP deltas + gripper) -> IK -> safety -> ruckig -> robot.servo, timed."""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from deploy.kinematics import IKConfig, Kinematics
from deploy.model import GRIPPER_MAX
from deploy.reference import Blend, Bridge, Plan, Solution, Track, close_count, count_takeover, install, never_steered
from deploy.robot import Robot
from deploy.safety import Safety, SafetyConfig
from deploy.trajectory import JointTrajectory, TrajectoryLimits
from fame.contracts import GRIPPER_INDEX, POLICY_RATE_HZ, gripper_target
from fame.errors import ConfigError, FameError, SafetyError
from fame.geometry import rot_z

log = logging.getLogger(__name__)

SECTIONS = ("ik", "handover", "ruckig", "servo", "cycle", "period")


@dataclass(frozen=True)
class LoopConfig:
    """Servo and command rates, limits, safety and IK settings; one place for the loop's defaults."""

    rate_hz: float | None = None  # None: the robot's servo_rate_hz (MockConfig's, XArmConfig's)
    policy_rate_hz: float = POLICY_RATE_HZ  # actions per second the command source sends (reports; not enforced)
    yaw: bool = False  # actions carry a fifth entry, a TCP yaw change (rad)
    limits: TrajectoryLimits = field(default_factory=TrajectoryLimits)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    ik: IKConfig = field(default_factory=IKConfig)
    timing_window: int = 20_000  # cycles kept for the timing statistics
    overrun_factor: float = 1.5  # a cycle period beyond this x the nominal counts as an overrun
    gripper_deadband: float = 0.002  # m: smaller gripper changes are not sent (gripper commands are slow)
    gripper_interval: float = 0.1  # s between gripper commands at most
    fade: float | None = None  # s a spliced plan takes over in (None: one policy period)
    # Wall clock only: the most seconds another thread's Python (inference glue, a plan's IK) holds the interpreter
    # while the servo thread waits for it (sys.setswitchinterval; Python's default 5 ms is longer than a servo
    # period). Set while the loop runs, restored after; None leaves Python's own.
    switch_interval: float | None = 0.0005


# The switch interval is the process's: loops that run at once share one lowering, undone when the last closes.
_switch_lock = threading.Lock()
_switch_state: dict[str, Any] = {"holders": 0, "before": None}


def _lower_switch_interval(seconds: float) -> None:
    """One more loop holds the interval at most `seconds` (the first remembers Python's to restore)."""
    with _switch_lock:
        if _switch_state["holders"] == 0:
            _switch_state["before"] = sys.getswitchinterval()
        _switch_state["holders"] += 1
        sys.setswitchinterval(min(sys.getswitchinterval(), seconds))


def _restore_switch_interval() -> None:
    """One loop fewer holds it; the last gives Python its own back."""
    with _switch_lock:
        _switch_state["holders"] -= 1
        if _switch_state["holders"] == 0:
            sys.setswitchinterval(_switch_state["before"])


class _Timings:
    """Ring buffers of per-section durations (s), summarised as percentiles in milliseconds."""

    def __init__(self, n: int) -> None:
        self.data = {s: deque(maxlen=n) for s in SECTIONS}

    def add(self, section: str, seconds: float) -> None:
        """Record one duration (s) of `section`."""
        self.data[section].append(seconds)

    def table(self) -> dict[str, dict[str, float]]:
        """{section: {n, p50, p95, p99, max}} in milliseconds."""
        out = {}
        for s, d in self.data.items():
            if d:
                a = 1000 * np.asarray(d)
                p50, p95, p99 = np.percentile(a, [50, 95, 99])
                out[s] = {"n": len(a), "p50": p50, "p95": p95, "p99": p99, "max": float(a.max())}
        return out


def format_timings(table: dict[str, dict[str, float]]) -> str:
    """The timing table as aligned text (milliseconds)."""
    rows = [f"{'section':<8} {'n':>7} {'p50 ms':>8} {'p95 ms':>8} {'p99 ms':>8} {'max ms':>8}"]
    for s, v in table.items():
        rows.append(f"{s:<8} {v['n']:>7} {v['p50']:>8.3f} {v['p95']:>8.3f} {v['p99']:>8.3f} {v['max']:>8.3f}")
    return "\n".join(rows)


class _Held:
    """The reference of an arm holding still at q (6,), TCP p (3,): what the first plan of an episode fades in from."""

    end = math.inf

    def __init__(self, q: np.ndarray, p: np.ndarray) -> None:
        self.q, self.p = np.asarray(q, float), np.asarray(p, float)

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At rest at q."""
        z = np.zeros_like(self.q)
        return self.q.copy(), z, z.copy()

    def tcp(self, t: float) -> np.ndarray:
        """The held TCP."""
        return self.p.copy()


class HandOver:
    """A chunk handed to the servo cycle to be planned there (ControlLoop.hand_over): the cycle calls `build` (its
    anchor read then, its TCP waypoints, no IK) and queues the plan it returns; the caller waits for it."""

    def __init__(self, build: Callable[[], Plan | None], generation: int, at: float) -> None:
        self.build, self.generation, self.at = build, generation, at
        self.plan: Plan | None = None
        self.accepted = False  # queued (not refused: the reference was dropped since `generation`)
        self.done = False
        self.error: BaseException | None = None


class ControlLoop:
    """Runs the servo cycle at a fixed rate and turns actions into joint targets. On a wall-clock robot the cycle runs
    on its own thread; on a simulated clock `wait()` runs the cycles in the caller's thread, as fast as it can.

    Use it as a context manager (after the robot's): on exit, or on an error in the servo thread, the robot is stopped.
    """

    def __init__(self, robot: Robot, cfg: LoopConfig | None = None, kin: Kinematics | None = None) -> None:
        self.robot = robot
        self.cfg = cfg or LoopConfig()
        self.kin = kin or Kinematics()
        rate = self.cfg.rate_hz or robot.servo_rate_hz
        if not 0 < rate <= robot.max_servo_rate:
            raise ConfigError(f"servo rate {rate} Hz is outside 0..{robot.max_servo_rate} Hz that {robot.name} accepts")
        self.rate = rate
        self.dt = 1.0 / rate
        if self.cfg.fade is not None and not self.cfg.fade > 0:
            raise ConfigError(f"the fade into a new plan must be positive seconds, got {self.cfg.fade}")
        if self.cfg.switch_interval is not None and not 0 < self.cfg.switch_interval <= 0.1:
            raise ConfigError(f"switch_interval is seconds in (0, 0.1] or None, got {self.cfg.switch_interval}")
        self._switch_held = False  # this loop holds the lowered switch interval (start() to close())
        self.safety = Safety(self.cfg.safety, self.kin)
        self.clock = robot.clock
        self.timings = _Timings(self.cfg.timing_window)
        self.overruns = 0
        self.cycles = 0
        self._lock = threading.RLock()  # re-entered: a hand-over's build reads the reference from inside the cycle
        self._planned = threading.Condition(self._lock)  # a hand-over was planned by a cycle
        self._incoming: list[HandOver] = []
        self._thread: threading.Thread | None = None
        self._running = False
        self._error: BaseException | None = None
        self._estopped = False
        self.traj: JointTrajectory | None = None
        self._tag: float | None = None
        # (tag, time) of the servo cycle that first carried a tagged command: a runner tags a chunk's first action
        # with its frame's capture stamp, so capture-to-servo latency is measured where the command leaves.
        self.served: deque[tuple[float, float]] = deque(maxlen=1000)
        # The reference mode (deploy.reference): plans queued with the time they may take over, the track the cycle
        # evaluates, the plan in force, servo time with no plan left to follow.
        self._queued: list[tuple[float, Plan]] = []
        self._track: Track | None = None
        self._plan: Plan | None = None
        self.starved_s = 0.0
        self._bridge_kin = self.kin.fresh()  # an unsolved plan's bridge, evaluated under the lock in any thread
        self.generation = 0  # bumped whenever the reference is dropped: a plan built before that is refused
        # Set to a list to record every cycle's (time, commanded joints (6,), the reference's joints (6,) or None):
        # benchmarks read joins off it.
        self.trace: list[tuple[float, np.ndarray, np.ndarray | None]] | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> ControlLoop:
        """Take over from the robot's measured state, at rest, holding position."""
        state = self.robot.read_state()
        q = np.asarray(state.q, float)
        s = self.safety
        if np.any(q < s.q_lower) or np.any(q > s.q_upper):
            raise SafetyError(
                f"the arm starts at {np.round(q, 3)}, within {self.cfg.safety.joint_margin} rad of a joint limit: "
                "move it away (teach mode or the vendor's UI) before starting the loop"
            )
        p, r = self.kin.fk(q)
        if np.any(p < s.lo) or np.any(p > s.hi):
            raise SafetyError(
                f"the TCP starts at {np.round(p, 3).tolist()} m, outside the workspace box {s.lo.tolist()} .. "
                f"{s.hi.tolist()}: move the arm into the box (vendor UI or teach mode) or widen SafetyConfig's box"
            )
        self.traj = JointTrajectory(q, self.dt, self.cfg.limits)
        self._q_target = q.copy()  # joint target ruckig heads for
        self._p_target = p  # TCP target (base frame)
        self._r_target = r
        self._yaw = 0.0
        self._r0 = r
        self._pending = False
        self._streaming = False
        self._holding = True
        self._gripper_target = float(state.gripper) if np.isfinite(state.gripper) else GRIPPER_MAX
        self._gripper_sent: float | None = None  # unknown: the first gripper command is always sent
        self._gripper_time = -np.inf
        self._last_command = self.clock.now()
        self._queued, self._track, self._plan = [], None, None
        self._next = self.clock.now()
        self._last_start: float | None = None
        self._handover_s = 0.0  # the last cycle's hand-over work (s)
        self._running = True
        if self.clock.realtime:
            if self.cfg.switch_interval is not None and not self._switch_held:
                _lower_switch_interval(self.cfg.switch_interval)
                self._switch_held = True
            self._thread = threading.Thread(target=self._run, name="servo-loop", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the servo thread and the robot (idempotent)."""
        self._running = False
        self._join()
        self._release_incoming()
        if self._switch_held:
            _restore_switch_interval()
            self._switch_held = False
        try:
            self.robot.stop()
        except FameError as e:  # already stopped or disconnected: nothing more to do, but say so
            log.warning("stopping the robot on loop exit: %s", e)

    def __enter__(self) -> ControlLoop:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ commands
    def _check(self) -> None:
        if self._error is not None:
            raise SafetyError(f"the servo loop stopped on an error: {self._error}") from self._error
        if self._estopped:
            raise SafetyError("emergency stop engaged: call reset_estop() once the cause is fixed")
        if not self._running:
            raise SafetyError("the control loop is not running: use it as a context manager or call start()")

    def command(self, action: np.ndarray, tag: float | None = None) -> bool:
        """One action in the kit's contract: [dx, dy, dz] m (base frame) + gripper in [-1 open, +1 closed] (+ dyaw rad
        when cfg.yaw). Returns False when the safety layer rejected it (non-finite); clamps are applied silently here
        and counted in `interventions`. A `tag` is recorded in `served` with the time of the servo cycle that sends
        the command."""
        self._check()
        a = np.asarray(action, float).reshape(-1)
        size = 5 if self.cfg.yaw else 4
        if a.size != size:
            raise ConfigError(f"an action has {size} entries (dx, dy, dz, gripper{', dyaw' if self.cfg.yaw else ''})")
        if not self.safety.finite(a, "action"):
            return False
        s = self.safety
        with self._lock:
            delta = s.cap_norm(a[:3], self.cfg.safety.max_action_step, "action_step_cap")
            p_cmd, _ = self.kin.fk(self.traj.position)
            target = s.clamp_workspace(self._p_target + delta)
            # After the clamp, so no target is ever more than max_lead from the commanded TCP (the box is convex
            # and the commanded TCP is inside it, so the result stays inside too).
            target = p_cmd + s.cap_norm(target - p_cmd, self.cfg.safety.max_lead, "lead_cap")
            self._p_target = target
            if self.cfg.yaw:
                self._yaw += float(a[4])
                self._r_target = rot_z(self._yaw) @ self._r0
            self._gripper_target = gripper_target(float(a[GRIPPER_INDEX]), GRIPPER_MAX)
            self._drop_reference()
            self._pending = True
            self._streaming = True
            self._holding = False
            self._last_command = self.clock.now()
            if tag is not None:
                self._tag = tag
        return True

    def move_to(self, position: np.ndarray, rotation: np.ndarray | None = None) -> None:
        """An absolute TCP goal (base frame, m) reached at rest; the watchdog does not apply to it."""
        self._check()
        p = np.asarray(position, float).reshape(3)
        if not self.safety.finite(p, "goal"):
            raise SafetyError(f"goal {p} is not finite")
        with self._lock:
            self._p_target = self.safety.clamp_workspace(p)
            if rotation is not None:
                self._r_target = np.asarray(rotation, float)
            self._drop_reference()
            self._pending = True
            self._streaming = False
            self._holding = False

    def splice(self, plan: Plan, at: float, generation: int) -> bool:
        """Queue a chunk's plan: it takes over at the first servo cycle at or after `at` (its arrival on a wall
        clock; the end of the charged latency on a simulated one) that began after this hand-over, faded in from what
        the arm is doing then. A plan handed over before its IK (PlanBuilder.begin) is bridged from the reference it
        continues until `install` gives it its joints.
        Refused (False, every slot counted superseded) when the reference was dropped since `generation` was read:
        a hold, a pause or a stop while the plan was computed or built."""
        self._check()
        with self._lock:
            return self._queue(plan, at, generation)

    def _queue(self, plan: Plan, at: float, generation: int, cycle: float | None = None) -> bool:
        """`splice` under the lock; `cycle`: the servo cycle that queues it itself (a hand-over), which takes it."""
        if generation != self.generation:
            never_steered(plan, self.clock.now())
            return False
        if plan.joints is None:
            base = self._queued[-1][1] if self._queued else self._track
            if isinstance(base, Blend):
                base = base.settled(self.clock.now())
            if base is None:
                base = _Held(self.traj.position, self._bridge_kin.fk(self.traj.position)[0])
            plan.bridge = Bridge(base, self._bridge_kin, self.cfg.ik.damping)
        elif plan.solved is None:  # solved before it was handed over
            plan.solved = self.clock.now()
        # Handed over: a servo cycle may take it from then on (the one queueing it, for a hand-over).
        plan.queued = max(at, self.clock.now()) if cycle is None else cycle
        self._queued.append((at, plan))
        return True

    def hand_over(self, build: Callable[[], Plan | None], generation: int, at: float) -> HandOver:
        """On a wall clock: the first servo cycle at or after `at` (the chunk's arrival) calls `build` (the chunk's
        anchor and TCP side; None: discarded), queues its plan as `splice` does and takes it over in that cycle, so
        no cycle after the chunk's arrival passes it by. `wait_planned` returns the plan; its IK is the caller's
        (then `install`)."""
        h = HandOver(build, generation, at)
        with self._lock:
            self._check()  # under the lock: a loop that stopped meanwhile has released its waiters already
            self._incoming.append(h)
        return h

    def wait_planned(self, h: HandOver, timeout: float = 1.0) -> Plan | None:
        """The plan a cycle built for the hand-over (None: discarded, refused, or no cycle within `timeout` s, then
        withdrawn); raises what its build raised."""
        with self._planned:
            if not self._planned.wait_for(lambda: h.done, timeout):
                self._incoming = [x for x in self._incoming if x is not h]
                h.done = True
                log.warning(
                    "a chunk waited %.2f s for a servo cycle to take it: dropped (is the loop running?)", timeout
                )
        if h.error is not None:
            raise h.error
        return h.plan

    def _release_incoming(self) -> None:
        """Nobody waits for a cycle that will not come (closed, stopped, or the servo thread died)."""
        with self._lock:
            for h in self._incoming:
                h.done = True
            self._incoming = []
            self._planned.notify_all()

    def _plan_incoming(self, now: float) -> None:
        """The hand-overs due: planned in this cycle, queued due now (under the lock). One that arrived after this
        cycle read its clock waits for the next (no plan is taken before it existed)."""
        due = [h for h in self._incoming if h.at <= now]
        self._incoming = [h for h in self._incoming if h.at > now]
        try:
            for h in due:
                try:
                    t0 = time.perf_counter()
                    h.plan = h.build()
                    if h.plan is not None:
                        h.plan.handover_s = time.perf_counter() - t0  # the anchor and the TCP side, in this cycle
                        h.accepted = self._queue(h.plan, now, h.generation, cycle=now)
                except Exception as e:  # the caller's to raise (its run stops); the arm goes on holding its reference
                    h.error = e
        finally:  # whatever else a build raised (the servo thread then stops), no waiter is left behind
            for h in due:
                h.done = True
            if due:
                self._planned.notify_all()

    def install(self, plan: Plan, solution: Solution) -> None:
        """A handed-over plan's IK (PlanBuilder.solve), put in place between two servo cycles."""
        with self._lock:
            install(plan, solution)
            plan.solved = self.clock.now()

    def reference(self, t: float, settled: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The reference's joints (6,), joint velocities (6,) and TCP (3,) at t, with the queued plans that will
        have taken over by then; None when no plan steers (the arm holds or streams slot commands). `settled`: the
        newest plan handed over itself, whenever it takes over, not the fade into it (what the arm is committed to
        once the fade is over: on a wall clock a frame can predate the arrival of the plan that runs after it)."""
        with self._lock:
            track = self._track
            if settled:
                track = self._queued[-1][1] if self._queued else track
                track = track.new if isinstance(track, Blend) else track
            else:
                for at, plan in self._queued:
                    if at <= t + 1e-9:
                        track = plan if track is None else Blend(track, plan, max(at, self.clock.now()), self._fade())
            if track is None:
                return None
            q, v, _ = track.at(t)
            return q, v, track.tcp(t)

    @property
    def target_rotation(self) -> np.ndarray:
        """The TCP orientation (3, 3) the loop holds."""
        return self._r_target.copy()

    @property
    def plan(self) -> Plan | None:
        """The plan in force (None in the slot mode)."""
        return self._plan

    def set_gripper(self, opening: float) -> None:
        """Gripper opening in metres (0 .. 0.085)."""
        if not np.isfinite(opening):
            self.safety.note("non_finite_rejected", f"gripper {opening}")
            return
        self._gripper_target = float(np.clip(opening, 0.0, GRIPPER_MAX))

    def hold(self) -> None:
        """Decelerate and hold wherever the arm gets to (a soft stop)."""
        with self._lock:
            self._start_hold()

    def estop(self) -> None:
        """Emergency stop: the robot halts now and the loop refuses commands until reset_estop()."""
        self._estopped = True
        self._running = False
        self.robot.stop()
        self._join()
        self._release_incoming()
        log.error("emergency stop")

    def reset_estop(self) -> None:
        """Recover the robot and restart the loop from its measured state (the servo thread is gone first, so no
        stale target can reach the recovered robot)."""
        self._join()
        self.robot.recover()
        self._estopped = False
        self._error = None
        self.start()

    def _join(self) -> None:
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
            self._thread = None

    def wait(self, seconds: float) -> None:
        """Let `seconds` pass on the robot's clock: sleep (wall clock) or run the servo cycles (simulated clock)."""
        self._check()
        end = self.clock.now() + seconds
        if self.clock.realtime:
            while self.clock.now() < end:
                self.clock.sleep_until(min(end, self.clock.now() + 0.01))
                self._check()
            return
        while self._next <= end - 1e-12:
            self._cycle_and_sleep()
            self._check()

    # ------------------------------------------------------------------ state
    @property
    def target_position(self) -> np.ndarray:
        """The TCP target (3,) m the loop is heading for: when a plan steers, the newest plan's TCP now (the one due
        now included, the fade into it left out: what a chunk computed now continues from, see the runner)."""
        ref = self.reference(self.clock.now(), settled=True)
        if ref is not None:
            return ref[2]
        with self._lock:
            return self._p_target.copy()

    @property
    def commanded_v(self) -> np.ndarray:
        """The joint velocities (6,) rad/s last commanded."""
        return self.traj.velocity

    @property
    def commanded_q(self) -> np.ndarray:
        """The joints (6,) rad last commanded to the robot."""
        return self.traj.position

    @property
    def interventions(self) -> dict[str, int]:
        """How often each kind of safety intervention happened."""
        return dict(self.safety.interventions)

    @property
    def at_rest(self) -> bool:
        """Whether the commanded trajectory has come to rest."""
        return self.traj is not None and self.traj.at_rest

    def stats(self) -> dict[str, Any]:
        """Rate, cycles, overruns, interventions and the timing table."""
        return {
            "rate_hz": self.rate,
            "cycles": self.cycles,
            "overruns": self.overruns,
            "interventions": self.interventions,
            "timings_ms": self.timings.table(),
        }

    # ------------------------------------------------------------------ the cycle
    def _run(self) -> None:
        try:
            while self._running:
                self._cycle_and_sleep()
        except BaseException as e:
            self._error = e
            self._running = False
            log.error("servo loop stopped: %s", e)
            self._release_incoming()
            try:
                self.robot.stop()
            except BaseException as stop_error:
                log.error("and stopping the robot failed too: %s", stop_error)

    def _cycle_and_sleep(self) -> None:
        try:
            self._cycle()
        except BaseException as e:
            self._error = e
            self._running = False
            if not self.clock.realtime:  # no thread to do it: stop here, then raise in the caller
                self.robot.stop()
            raise
        self._next += self.dt
        now = self.clock.now()
        if now > self._next + self.dt:  # far behind (a stall): skip the missed cycles instead of bursting
            self._next = now
        self.clock.sleep_until(self._next)

    def _fade(self) -> float:
        return self.cfg.fade if self.cfg.fade is not None else 1.0 / self.cfg.policy_rate_hz

    def _drop_reference(self) -> None:
        self.generation += 1
        if self._track is not None:  # slot commands and holds go on from where the arm is, not a stale target
            self._q_target = self.traj.position
            self._p_target, _ = self.kin.fk(self._q_target)
        if self._plan is not None:
            close_count(self._plan, self.clock.now())
        for _, p in self._queued:
            never_steered(p, self.clock.now())
        self._queued, self._track, self._plan = [], None, None

    def _take_over(self, plan: Plan, now: float) -> None:
        """`plan` steers from this cycle: counted, faded in from the track (or the held arm)."""
        old = self._track if self._track is not None else _Held(self.traj.position, self.kin.fk(self.traj.position)[0])
        plan.mismatch = float(np.linalg.norm(plan.tcp(now) - old.tcp(now)))
        (qo, vo, _), (qn, vn, _) = old.at(now), plan.at(now)
        plan.fade = self._fade_for(np.abs(qn - qo), np.abs(vn - vo))
        plan.bridged = plan.joints is None  # taken before its IK: the first cycles run through the bridge
        count_takeover(self._plan, plan, now, self.dt)
        settled = old.settled(now) if isinstance(old, Blend) else old
        self._track = Blend(settled, plan, now, plan.fade)
        self._plan = plan
        plan.spliced = now
        self.served.append((plan.stamp, now))
        self._streaming = self._holding = self._pending = False

    def _fade_for(self, dq: np.ndarray, dv: np.ndarray) -> float:
        """How long the fade over a disagreement dq (6,) rad, dv (6,) rad/s takes: one policy period (cfg.fade), or
        longer where that would ask the arm for more than half its acceleration or jerk limit (the quintic's peaks:
        5.77 dq / T^2 + 3.75 dv / T and 60 dq / T^3), so the trajectory generator can follow the fade exactly instead
        of lagging behind it."""
        _, a_max, j_max = self.cfg.limits.arrays(dq.size)
        t = self._fade()
        t = max(t, float(np.max(np.sqrt(2 * 5.77 * dq / a_max))), float(np.max(2 * 3.75 * dv / a_max)))
        t = max(t, float(np.max(np.cbrt(2 * 60 * dq / j_max))))
        for _ in range(20):  # both terms of the acceleration together
            if np.all(5.77 * dq / t**2 + 3.75 * dv / t <= 0.5 * a_max):
                break
            t *= 1.1
        return t

    def _follow(self, now: float) -> None:
        """This cycle's reference state, one period on, to the trajectory generator; the plan's gripper."""
        # Due at its time, and handed over by this cycle's start (a cycle that read its clock before the hand-off
        # leaves it to the next: no plan is taken before it existed).
        due = [x for x in self._queued if x[1].queued <= now + 1e-9]
        if due:
            self._queued = [x for x in self._queued if x[1].queued > now + 1e-9]
            for _, stale in due[:-1]:  # two arrived within one cycle: the older never steers
                never_steered(stale, now)
            self._take_over(due[-1][1], now)
        if self._track is None:
            return
        t = now + self.dt
        if isinstance(self._track, Blend):
            self._track = self._track.settled(now)
        if t > self._track.end + 1e-9:  # the plan ran out: its reference comes to rest past the last waypoint
            self.starved_s += self.dt
        q, v, a = self._track.at(t)
        self.traj.follow(q, v, a)
        self._q_target = q
        self._gripper_target = gripper_target(self._plan.gripper_at(now), GRIPPER_MAX)

    def _start_hold(self) -> None:
        self._drop_reference()
        self.traj.decelerate()
        self._holding = True
        self._streaming = False
        self._pending = False

    def _cycle(self) -> None:
        clock, t = time, self.timings  # sections in wall time; the period on the robot's clock
        start = clock.perf_counter()
        now = self.clock.now()
        if self._last_start is not None:
            period = now - self._last_start
            t.add("period", period)
            if period > self.cfg.overrun_factor * self.dt:
                self._overrun(period)
        self._last_start = now
        with self._lock:
            self._handover_s = 0.0
            if self._incoming:
                t0 = clock.perf_counter()
                self._plan_incoming(now)
                self._handover_s = clock.perf_counter() - t0
                t.add("handover", self._handover_s)
            if self._queued or self._track is not None:
                self._follow(now)
            if self._pending:
                t0 = clock.perf_counter()
                self._solve()
                t.add("ik", clock.perf_counter() - t0)
            if self._streaming and now - self._last_command > self.cfg.safety.watchdog_timeout:
                self.safety.note("watchdog", f"no command for {now - self._last_command:.2f} s: holding")
                self._start_hold()
            t0 = clock.perf_counter()
            q_prev, fallbacks = self.traj.position, self.traj.fallbacks
            q = self.traj.step()
            if self.traj.fallbacks > fallbacks:
                self.safety.note("reference_unfollowable", "ruckig found no profile to the reference: held at rest")
            t.add("ruckig", clock.perf_counter() - t0)
            q, capped = self.safety.cap_cycle(q, q_prev)
            if capped:  # continue from the shortened step at the speed it implies, not from rest
                self.traj.reset(q, (q - q_prev) / self.dt)
                self.traj.set_target(self._q_target)  # a plan's next cycle gives its reference again
            if self._holding and self.traj.at_rest:
                self.traj.set_target(q)  # hold exactly where it came to rest, on the position interface
                self._q_target = q.copy()
                self._p_target, _ = self.kin.fk(q)
                self._holding = False
            gripper = self._gripper_target
            tag, self._tag = self._tag, None
            ref = None if self._track is None else self._q_target.copy()
            took = self._plan if self._plan is not None and self._plan.spliced == now else None
        t0 = clock.perf_counter()
        if took is not None:  # the command carrying it is handed to the robot now (the mock then steps its physics)
            took.sent = self.clock.now()
        self.robot.servo(q)
        if self.trace is not None:  # with the reference the cycle followed (None in the slot scheme)
            self.trace.append((now, q.copy(), ref))
        if tag is not None:
            self.served.append((tag, self.clock.now()))
        # Gripper commands are slow on a real gripper (a serial round trip): only real changes, at most every
        # gripper_interval seconds.
        due = now - self._gripper_time >= self.cfg.gripper_interval
        if due and (self._gripper_sent is None or abs(gripper - self._gripper_sent) > self.cfg.gripper_deadband):
            self.robot.set_gripper(gripper)
            self._gripper_sent, self._gripper_time = gripper, now
        t.add("servo", clock.perf_counter() - t0)
        t.add("cycle", clock.perf_counter() - start)
        self.cycles += 1

    def _solve(self) -> None:
        self._pending = False
        result = self.kin.ik(self._p_target, self._r_target, self._q_target, self.cfg.ik)
        if not result.success:
            self.safety.note("ik_failed", result.message)
            self._fall_back()
            return
        if not self.safety.check_joints(result.q, self._q_target):
            self._fall_back()
            return
        self._q_target = result.q
        self.traj.set_target(result.q)

    def _fall_back(self) -> None:
        """Stay with the last reachable target: position and orientation (with yaw) roll back together."""
        self._p_target, r = self.kin.fk(self._q_target)
        if self.cfg.yaw:
            rel = r @ self._r0.T
            self._yaw = float(np.arctan2(rel[1, 0], rel[0, 0]))
        self._r_target = r

    def _overrun(self, period: float) -> None:
        self.overruns += 1
        if self.overruns == 1 or self.overruns % 100 == 0:
            last = {s: (self.timings.data[s][-1] if self.timings.data[s] else 0.0) for s in ("ik", "ruckig", "servo")}
            last["handover"] = self._handover_s  # the cycle before's own (0 without one), not an older cycle's
            cause, worst = max(last.items(), key=lambda kv: kv[1])
            if worst > 0.5 * self.dt:
                why = f"the {cause} section took {1000 * worst:.2f} ms"
            else:
                why = "the loop thread was not scheduled in time (CPU load, or the GIL held by other Python work)"
            log.warning(
                "servo loop overrun %d: a %.2f ms period at %.0f Hz (%.2f ms nominal); %s",
                self.overruns,
                1000 * period,
                self.rate,
                1000 * self.dt,
                why,
            )
