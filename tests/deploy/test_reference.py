"""The splice execution: the C2 reference, the fade, the take-over at arrival and its per-chunk counting."""

import itertools
import json
import time

import numpy as np
import pytest

from deploy.camera import MockCamera
from deploy.expert_policy import ExpertPolicy, load_expert
from deploy.factory import make_robot
from deploy.loop import ControlLoop
from deploy.reference import Blend, PlanBuilder, Spline
from deploy.runner import PolicyRunner, RunnerConfig
from fame.errors import ConfigError

P = 0.1


def _finite_difference(f, t, h=1e-6):
    return (f(t + h) - f(t - h)) / (2 * h)


def test_the_spline_passes_its_knots_with_continuous_velocity_and_acceleration():
    rng = np.random.default_rng(0)
    t = np.arange(6) * P
    y = np.cumsum(rng.normal(0, 0.01, (6, 3)), axis=0)
    v0 = rng.normal(0, 0.1, 3)
    s = Spline(t, y, v0)
    for ti, yi in zip(t[:-1], y[:-1]):
        np.testing.assert_allclose(s.at(ti)[0], yi, atol=1e-12)
    np.testing.assert_allclose(s.at(t[-1] - 1e-12)[0], y[-1], atol=1e-9)
    np.testing.assert_allclose(s.at(0.0)[1], v0, atol=1e-12)  # joins the motion it starts from
    assert np.abs(s.at(t[-1] - 1e-12)[2]).max() < 1e-6  # no planned stop: zero curvature at the end
    for ti in t[1:-1]:  # C2 at every inner knot: both sides agree on velocity and acceleration
        before, after = s.at(ti - 1e-9), s.at(ti + 1e-9)
        np.testing.assert_allclose(before[1], after[1], atol=1e-6)
        np.testing.assert_allclose(before[2], after[2], atol=1e-4)
    for ti in (0.033, 0.21, 0.38):  # the velocity and acceleration are the position's derivatives
        np.testing.assert_allclose(_finite_difference(lambda x: s.at(x)[0], ti), s.at(ti)[1], atol=1e-6)
        np.testing.assert_allclose(_finite_difference(lambda x: s.at(x)[1], ti), s.at(ti)[2], atol=1e-4)
    # After the last knot it comes to rest within `stop` (C2: no jump for a plan that nothing follows), v_end * stop / 2
    # past the last value, then stays there.
    end, v_end = t[-1], s.at(t[-1] - 1e-12)[1]
    for got, want in zip(s.at(end), s.at(end - 1e-9)):
        np.testing.assert_allclose(got, want, atol=1e-6)
    for x in (end + 0.02, end + 0.07):
        np.testing.assert_allclose(_finite_difference(lambda z: s.at(z)[0], x), s.at(x)[1], atol=1e-6)
        np.testing.assert_allclose(_finite_difference(lambda z: s.at(z)[1], x), s.at(x)[2], atol=1e-4)
    p, v, a = s.at(end + 1.0)
    np.testing.assert_allclose(p, y[-1] + v_end * s.stop / 2, atol=1e-12)
    assert not v.any() and not a.any()
    with pytest.raises(ConfigError, match="increasing knots"):
        Spline(np.array([0.0, 0.0]), y[:2], v0)


class _Line:
    """A track moving at constant velocity (a stand-in reference only where its own shape is the point)."""

    end = np.inf

    def __init__(self, p0, v):
        self.p0, self.v = np.asarray(p0, float), np.asarray(v, float)

    def at(self, t):
        return self.p0 + self.v * t, self.v.copy(), np.zeros_like(self.v)

    def tcp(self, t):
        return self.at(t)[0][:3]


def test_the_fade_joins_plans_that_disagree_in_position_velocity_and_acceleration():
    old = _Line(np.zeros(6), np.full(6, 0.2))
    t = 0.3 + np.arange(5) * P
    new = Spline(t, 0.05 + np.cumsum(np.full((5, 6), -0.01), axis=0), np.full(6, -0.1))  # 5 cm off, going back

    class _Plan:  # the spline as a plan (Blend reads at, tcp and end)
        end = new.end

        def at(self, x):
            return new.at(x)

        def tcp(self, x):
            return new.at(x)[0][:3]

    b = Blend(old, _Plan(), 0.3, P)
    for x, ref in ((0.3, old), (0.3 + 1e-9, old), (0.4, new), (0.45, new)):
        for got, want in zip(b.at(x), ref.at(x)):
            np.testing.assert_allclose(got, want, atol=1e-5)
    for x in (0.32, 0.35, 0.38):  # inside the fade, the derivatives are the blend's own
        np.testing.assert_allclose(_finite_difference(lambda s: b.at(s)[0], x), b.at(x)[1], atol=1e-5)
        np.testing.assert_allclose(_finite_difference(lambda s: b.at(s)[1], x), b.at(x)[2], atol=1e-2)
    assert b.settled(0.39) is b and b.settled(0.4).at(0.45)[0] == pytest.approx(new.at(0.45)[0])


class _Shifted(ExpertPolicy):
    """An oracle whose chunks disagree: each moves 4 mm a slot along the next of four directions, so every join
    turns the TCP by 90 degrees (what a policy changing its mind looks like)."""

    DIRECTIONS = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], float)

    def __init__(self, action_horizon=8):
        super().__init__(action_horizon=action_horizon)
        self.calls = 0

    def plan(self, window, horizon=None):
        d = self.DIRECTIONS[self.calls % 4] * 0.004
        self.calls += 1
        return np.tile([*d, -1.0], (horizon or self.config.action_horizon, 1))


class _Learned(_Shifted):
    """The same chunks from a policy without a plan memory (what a trained policy is)."""

    continues_plans = False


def _drive(policy, cfg, ticks, trace=False):
    """`ticks` policy ticks of the runner on the simulated-clock mock; the runner and its (closed) loop."""
    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=32, height=24) as cam, ControlLoop(arm) as loop:
        loop.trace = [] if trace else None
        runner = PolicyRunner(policy, arm, cam, loop, cfg, state_source=lambda: np.zeros(policy.config.state_dim))
        runner.warm_up()
        for _ in range(ticks):
            runner.tick()
            loop.wait(P)
        runner.stop_arm()
        return runner, loop


def test_a_chunk_arriving_mid_period_steers_the_very_next_servo_cycle():
    runner, loop = _drive(_Shifted(), RunnerConfig(execution="splice", sim_latency=0.043), 30)
    took = [p for p in runner.plans if p.spliced is not None]
    assert len(took) >= 4
    for p in took:  # arrived 43 ms after its tick, between two 4 ms servo cycles: taken at the first after it
        assert p.ready == pytest.approx(p.stamp + 0.043)
        assert 0 <= p.spliced - p.ready < loop.dt
    # The slot scheme waits for the next policy tick: 57 ms later here.
    stats = runner.execution_stats()
    assert stats["arrival_to_cycle_ms"]["max"] < 1000 * loop.dt
    # No time passes on the simulated clock while the waypoints are solved: the whole wait is for the cycle.
    assert stats["build_ms"]["max"] == 0 and stats["queued_to_cycle_ms"] == stats["arrival_to_cycle_ms"]


def test_joins_of_disagreeing_chunks_are_continuous_in_position_and_velocity():
    runner, loop = _drive(_Shifted(), RunnerConfig(execution="splice", sim_latency=0.2), 40, trace=True)
    times = np.array([t for t, _, _ in loop.trace])
    ref = np.array([r if r is not None else q for _, q, r in loop.trace])  # the reference each cycle followed
    q = np.array([x for _, x, _ in loop.trace])
    took = [p for p in runner.plans if p.spliced is not None]
    assert len(took) >= 5 and all(p.mismatch > 1e-3 for p in took[1:])  # each turns the motion by 90 degrees
    # The reference itself joins without a step: its second difference at each take-over is of the size of the
    # motion's own (a switch without the fade steps by the plans' millimetres of disagreement: ~1e-2 rad here).
    d2 = np.abs(ref[2:] - 2 * ref[1:-1] + ref[:-2]).max(axis=1)
    at = [int(np.searchsorted(times, p.spliced)) for p in took[1:]]
    ordinary = np.delete(d2, [k - 2 + o for k in at for o in range(-1, 3)])
    assert max(d2[k - 2] for k in at) <= 3 * np.percentile(ordinary, 99) + 1e-9
    # The fade is longer than a policy period where the plans disagree by more than the limits take up in one; the
    # arm trails the reference (its jerk limit cannot start a plan from rest, nor turn by 90 degrees, on time) by a
    # bounded lag that does not grow from join to join (measured: 0.040 rad at most, 0.032-0.040 in every fade).
    assert all(p.fade >= runner.period for p in took) and any(p.fade > runner.period for p in took)
    lag = np.abs(q - ref).max(axis=1)
    assert lag.max() < 0.06 and lag[-len(lag) // 3 :].max() < 1.5 * lag[: len(lag) // 3].max() + 0.01
    # And every commanded step stays inside the limits (velocity changes by at most a_max * dt a cycle).
    v = np.diff(q, axis=0) / loop.dt
    assert np.abs(np.diff(v, axis=0)).max() <= loop.cfg.limits.max_acceleration * loop.dt * (1 + 1e-6)
    assert loop.interventions == {}  # no safety layer interventions caused by the joins


def test_every_slot_of_every_chunk_is_counted_once_under_random_latencies(monkeypatch):
    """Latencies drawn at random (0-350 ms, charged as if measured: the draw replaces the wall time, so the run does
    not depend on this machine's speed). Each slot's fate is derived here from the take-over times alone: executed
    by the plan steering when its period began, frozen or late when that was an older plan (covering it or run out),
    superseded when a newer one had taken over."""
    from deploy.runner import Inference

    rng = np.random.default_rng(3)
    real = Inference.compute
    monkeypatch.setattr(Inference, "compute", lambda self, w, *a: (*real(self, w, *a)[:2], float(rng.uniform(0, 0.35))))
    runner, loop = _drive(_Shifted(), RunnerConfig(execution="splice", sim_latency="measured", action_horizon=4), 40)
    e = runner.execution_stats()
    assert e["chunks"] >= 8 and e["unaccounted"] == 0 and e["frozen"] > 0 and e["executed"] > 0
    took = [p for p in runner.plans if p.spliced is not None]
    for p in runner.plans:
        want = {"frozen": 0, "late": 0, "executed": 0, "superseded": 0}
        for i in range(p.slots):
            begin = p.slot_start(i)
            steering = [x for x in took if x.spliced - loop.dt <= begin + 1e-9]  # a cycle's grace
            ruler = steering[-1] if steering else None
            ended = begin >= runner.plans[-1].superseded_at - 1e-9  # the run stopped before the slot began
            if p.spliced is None or ended or (ruler is not None and ruler.spliced > p.spliced):
                want["superseded"] += 1
            elif ruler is p:
                want["executed"] += 1
            elif ruler is not None and begin < ruler.end - 1e-9:
                want["frozen"] += 1
            else:
                want["late"] += 1
        assert {k: getattr(p.count, k) for k in want} == want, (p.start, p.spliced)
    assert sum(p.count.late for p in runner.plans) > 0 or sum(p.count.frozen for p in runner.plans) > 0


def test_the_expert_succeeds_with_the_splice_execution_and_its_counts_reach_the_log(tmp_path):
    from deploy.run import RunConfig, run_episodes
    from deploy.session import Session
    from fame.data.episode import read_episodes

    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=32, height=24) as cam:
        cfg = RunConfig(out=str(tmp_path), episodes=1, max_seconds=30, seed=7,
                        runner=RunnerConfig(sim_latency=0.3, execution="splice"))  # fmt: skip
        [r] = run_episodes(Session(arm, cam, cfg.record), load_expert("expert:scripted"), cfg)
    assert r.success
    run = read_episodes(tmp_path)[0].meta.extra["run"]
    assert run["execution"] == "splice" and run["unaccounted"] == 0 and run["frozen"] >= 3 * (run["chunks"] - 1)


def test_the_splice_execution_refuses_the_slot_schemes_options():
    with pytest.raises(ConfigError, match="slot scheme"):
        RunnerConfig(execution="splice", ensemble=0.01)
    with pytest.raises(ConfigError, match="slot scheme"):
        RunnerConfig(execution="splice", sync=True)
    with pytest.raises(ConfigError, match="execution is one of"):
        RunnerConfig(execution="rtc")


def test_the_cli_runs_the_splice_execution_and_logs_each_chunks_take_over(tmp_path, capsys):
    from mcap.reader import make_reader

    from deploy.cli import main
    from fame.data.episode import CHUNK_TOPIC, read_episodes

    log = tmp_path / "log"
    code = main(["run", "--robot", "mock", "--clock", "sim", "--policy", "expert:scripted", "--execution", "splice",
                 "--sim-latency", "150", "--max-seconds", "25", "--size", "32", "24", "--record", str(log),
                 "--keys", "none"])  # fmt: skip
    assert code == 0, capsys.readouterr().err
    ep = read_episodes(log)[0]
    assert ep.meta.success is True and ep.meta.extra["runner"]["execution"] == "splice"
    with open(next(log.rglob("*.mcap")), "rb") as f:
        rows = [json.loads(m.data)["values"] for _, ch, m in make_reader(f).iter_messages() if ch.topic == CHUNK_TOPIC]
    assert len(rows) == ep.meta.extra["run"]["chunks"] >= 5
    run = ep.meta.extra["run"]
    for _, age, took, mismatch, _, _ in rows:
        assert age == pytest.approx(150, abs=0.01) and 0 <= took < 4 and mismatch >= 0
    # A continuing chunk's two slots that began in its 150 ms ran on the plan before, except where the reference had
    # run ahead of the arm (lead_cap: the plan starts from the arm when it arrives instead).
    continued = sum(frozen + late == 2 for *_, frozen, late in rows[1:])
    assert continued >= len(rows) - 1 - run["interventions"].get("lead_cap", 0) and continued > 0
    assert main(["run", "--robot", "mock", "--clock", "sim", "--policy", "expert:scripted", "--execution", "splice",
                 "--ensemble", "--keys", "none"]) == 2  # fmt: skip
    assert "slot scheme" in capsys.readouterr().err


class _Fast(_Shifted):
    """Chunks of 2 actions asking for 5 cm a slot along +x: faster than the joint limits let the arm go."""

    def __init__(self):
        super().__init__(action_horizon=2)

    def plan(self, window, horizon=None):
        return np.tile([0.05, 0.0, 0.0, -1.0], (horizon or self.config.action_horizon, 1))


def test_a_reference_the_arm_cannot_follow_does_not_wind_up():
    _, loop = _drive(_Fast(), RunnerConfig(execution="splice", sim_latency=0.1), 12, trace=True)
    assert loop.interventions.get("lead_cap", 0) > 0  # new plans were anchored on the arm, not on the reference
    fk = loop.kin.fk
    ahead = max(np.linalg.norm(fk(r)[0] - fk(q)[0]) for _, q, r in loop.trace if r is not None)
    # At most max_lead plus one chunk's 2 x 5 cm (measured 0.159 m); anchored on the reference every time it runs
    # away until the box stops it (0.244 m here with the cap lifted).
    assert ahead < loop.cfg.safety.max_lead + 0.1 + 0.01


class _Slow(_Shifted):
    """An oracle that takes 0.3 s of wall time per chunk."""

    def plan(self, window, horizon=None):
        time.sleep(0.3)
        return super().plan(window, horizon)


def test_a_chunk_computed_across_a_stop_never_steers_the_arm():
    """Wall clock, inference in its thread: the arm is stopped while a chunk is computed; when it arrives it is
    discarded, and a plan built before a hold is refused by the loop itself (its generation is gone)."""
    arm = make_robot("mock", realtime=True)
    policy = _Slow()
    with arm, MockCamera(arm, width=32, height=24) as cam, ControlLoop(arm) as loop:
        runner = PolicyRunner(policy, arm, cam, loop, RunnerConfig(execution="splice"),
                              state_source=lambda: np.zeros(policy.config.state_dim))  # fmt: skip
        runner.tick()  # submits the first chunk: 0.3 s in the inference thread
        assert runner.inference.busy
        runner.stop_arm()
        deadline = time.monotonic() + 5.0
        while runner.inference.busy and time.monotonic() < deadline:
            runner.inference.collect(arm.clock.now())
            time.sleep(0.02)
        loop.wait(0.05)
        assert policy.calls == 1 and runner.plans == [] and loop.plan is None  # computed, then dropped unplanned
        # The loop's own guard: a plan read at one generation and spliced after a hold is refused and counted.
        plan = runner.builder.build(np.zeros((4, 4)), arm.clock.now(), 0.1, loop.commanded_q, np.zeros(6), None,
                                    arm.clock.now(), arm.clock.now())  # fmt: skip
        generation = loop.generation
        loop.hold()
        assert loop.splice(plan, arm.clock.now(), generation) is False
        assert plan.count.superseded == plan.slots == 4 and loop.plan is None
        runner.close()


def test_on_a_wall_clock_a_plan_is_handed_over_before_its_ik_and_solved_in_the_inference_thread():
    """Wall clock, inference and IK in the inference thread: each chunk, once computed, is anchored and given its TCP
    waypoints by the next servo cycle, which takes it over there and then (bridged), and its IK is installed after;
    the summary reports the waits apart."""
    arm = make_robot("mock", realtime=True)
    policy = _Shifted(action_horizon=4)
    with arm, MockCamera(arm, width=32, height=24) as cam, ControlLoop(arm) as loop:
        loop.trace = []
        runner = PolicyRunner(policy, arm, cam, loop, RunnerConfig(execution="splice", action_horizon=4),
                              state_source=lambda: np.zeros(policy.config.state_dim))  # fmt: skip
        runner.warm_up()
        for _ in range(8):
            runner.tick()
            loop.wait(P)
        runner.stop_arm()
        runner.close()
    took = [p for p in runner.plans if p.spliced is not None]
    assert len(took) >= 3
    for p in took:
        assert p.ready <= p.queued == p.spliced  # planned and taken by the first cycle after its arrival
        assert p.queued < p.solved and p.joints is not None and p.bridge is None  # solved after, bridge released
        assert p.handover_s > 0 and p.solve_s > 0 and p.sent >= p.spliced  # its command left after the work
    # No cycle that began after a chunk's arrival passes it by (a cycle already past its clock read when the chunk
    # reached the lock may, rarely: 1 of 360 in the benchmark's runs)
    cycles = np.array([c[0] for c in loop.trace])
    passed = [int(np.sum((cycles > p.ready) & (cycles < p.spliced))) for p in took]
    assert sum(x > 0 for x in passed) <= 1 and max(passed) <= 1, passed
    stats = runner.execution_stats()
    assert stats["build_ms"]["max"] > 0  # on a wall clock: arrival to the cycle that built it, that cycle took it
    assert stats["queued_to_cycle_ms"]["max"] == 0
    assert all(p.bridged for p in took) and loop.timings.table()["handover"]["n"] >= len(took)
    assert all(sum(vars(p.count).values()) == p.slots for p in runner.plans)


def test_a_plan_handed_over_before_its_ik_steers_the_next_cycle_bridged_and_meets_its_solved_self():
    """Simulated clock, the IK held back by hand: a plan whose joints are not solved yet takes over at the first
    servo cycle after its arrival, evaluated from the reference it continues (first order in the join's mismatch);
    installing its joints three cycles later leaves no step in the commanded motion."""
    arm = make_robot("mock", realtime=False)
    with arm, ControlLoop(arm) as loop:
        builder = PlanBuilder(loop.safety, loop.target_rotation, loop.cfg.ik, loop.kin)
        now = arm.clock.now()
        a = builder.begin(np.tile([0.004, 0.0, 0.0, -1.0], (8, 1)), now, P, loop.commanded_q, np.zeros(6), None,
                          now, now)  # fmt: skip
        assert a.joints is None and loop.splice(a, now, loop.generation)  # the first: bridged from the held arm
        loop.wait(0.01)
        assert a.spliced is not None and a.joints is None
        bridged = [a.at(x) for x in (a.spliced, a.spliced + loop.dt)]
        loop.install(a, builder.solve(a))
        for got, x in zip(bridged, (a.spliced, a.spliced + loop.dt)):
            np.testing.assert_allclose(got[0], a.at(x)[0], atol=1e-5)
        loop.wait(0.25)
        t = arm.clock.now() + 0.4 * loop.dt  # arrives between two cycles, captured 100 ms before, turning by 90 deg
        q, v, _ = a.at(t - P)
        b = builder.begin(np.tile([0.0, 0.004, 0.0, -1.0], (8, 1)), t - P, P, q, v, a.tcp(t - P), t, t - P)
        loop.trace = []
        assert loop.splice(b, t, loop.generation)
        loop.wait(3 * loop.dt)
        assert b.spliced is not None and 0 <= b.spliced - t < loop.dt  # the very next cycle, unsolved
        assert b.joints is None and b.mismatch > 3e-3 and b.count.frozen == 1
        times = [b.spliced + k * loop.dt for k in range(4)]
        bridged = [b.at(x) for x in times]
        loop.install(b, builder.solve(b))
        assert b.solved > b.spliced and b.bridge is None
        # A first-order bridge across a 5 mm disagreement (measured: 1.3e-4 rad, 1.6e-3 rad/s of the solved plan);
        # the fade weighs it by less than 1e-2 in these cycles.
        for got, x in zip(bridged, times):
            np.testing.assert_allclose(got[0], b.at(x)[0], atol=5e-4)
            np.testing.assert_allclose(got[1], b.at(x)[1], atol=1e-2)
        loop.wait(0.4)
    stamps = np.array([x for x, _, _ in loop.trace])
    cmd = np.array([x for _, x, _ in loop.trace])
    d2 = np.abs(cmd[2:] - 2 * cmd[1:-1] + cmd[:-2]).max(axis=1)
    k = int(np.searchsorted(stamps, b.solved))
    assert d2[k - 3 : k + 2].max() <= 1.5 * np.percentile(d2, 99)  # no step where the joints were installed
    assert loop.interventions == {}


def test_a_hand_over_is_built_by_the_first_cycle_after_its_arrival_and_nobody_waits_for_it_forever(caplog):
    """The servo cycle builds a handed-over chunk's plan and takes it over; what its build raises reaches the waiter
    (the loop goes on); one not due yet is left for a later cycle, and withdrawn when its waiter gives up; closing the
    loop releases a waiter at once."""
    import threading

    arm = make_robot("mock", realtime=False)
    with arm, ControlLoop(arm) as loop:
        builder = PlanBuilder(loop.safety, loop.target_rotation, loop.cfg.ik, loop.kin)
        now = arm.clock.now()
        actions = np.tile([0.004, 0.0, 0.0, -1.0], (4, 1))
        h = loop.hand_over(lambda: builder.begin(actions, now, P, loop.commanded_q, np.zeros(6), None, now, now),
                           loop.generation, now)  # fmt: skip
        loop.wait(loop.dt / 2)
        plan = loop.wait_planned(h, timeout=0.01)
        assert h.accepted and plan.queued == plan.spliced == now and plan.bridged and plan.joints is None
        loop.install(plan, builder.solve(plan))

        def broken():
            raise ValueError("a bad chunk")

        h = loop.hand_over(broken, loop.generation, arm.clock.now())
        loop.wait(loop.dt)
        with pytest.raises(ValueError, match="a bad chunk"):
            loop.wait_planned(h, timeout=0.01)
        loop.wait(loop.dt)  # the loop itself goes on
        later = loop.hand_over(broken, loop.generation, arm.clock.now() + 1.0)
        loop.wait(2 * loop.dt)
        assert not later.done  # not due: no cycle builds a chunk before its arrival
        with caplog.at_level("WARNING", logger="deploy.loop"):
            assert loop.wait_planned(later, timeout=0.01) is None
        assert "dropped" in caplog.text and not loop._incoming
        waiting = loop.hand_over(broken, loop.generation, arm.clock.now() + 1.0)
        got = []
        waiter = threading.Thread(target=lambda: got.append(loop.wait_planned(waiting, timeout=30.0)))
        waiter.start()
        time.sleep(0.05)
        loop.close()
        waiter.join(timeout=5.0)
        assert not waiter.is_alive() and got == [None]


def test_a_bridged_plan_that_its_ik_cuts_short_is_counted_again():
    """The take-over counts a bridged plan by its TCP waypoints; when IK then refuses its third waypoint (a joint
    jump over the limit set here), its slots are counted again over the two it reaches, each slot once."""
    from deploy.loop import LoopConfig
    from deploy.safety import SafetyConfig

    arm = make_robot("mock", realtime=False)
    with arm, ControlLoop(arm, LoopConfig(safety=SafetyConfig(max_joint_jump=0.05))) as loop:
        builder = PlanBuilder(loop.safety, loop.target_rotation, loop.cfg.ik, loop.kin)
        now = arm.clock.now()
        a = builder.build(np.tile([0.004, 0.0, 0.0, -1.0], (8, 1)), now, P, loop.commanded_q, np.zeros(6), None,
                          now, now)  # fmt: skip
        assert loop.splice(a, now, loop.generation)
        loop.wait(0.3)
        t = arm.clock.now()
        actions = np.array([[0.0, 0.004, 0.0, -1.0]] * 2 + [[0.0, 0.05, 0.0, -1.0]] * 4)
        q, v, _ = a.at(t - 2.5 * P)
        b = builder.begin(actions, t - 2.5 * P, P, q, v, a.tcp(t - 2.5 * P), t, t - 2.5 * P)
        assert loop.splice(b, t, loop.generation)
        loop.wait(2 * loop.dt)
        assert b.joints is None and (b.reachable, b.count.frozen) == (6, 3)  # three slots begun, covered by a
        loop.install(b, builder.solve(b))
        assert b.reachable == 2 and "refused" in b.truncated and (b.count.frozen, b.count.late) == (2, 0)
        assert loop.interventions.get("joint_jump_refused") == 1
        loop.wait(0.3)
        loop.hold()
    assert b.superseded_at is not None and sum(vars(b.count).values()) == b.slots == 6 and b.count.refused == 4


def test_a_plan_takes_as_many_actions_as_cover_twice_the_delay_and_a_fixed_horizon_is_warned_about(caplog):
    """4 actions at 300 ms: a chunk arrives every 3 slots with 3 begun, so 4 leave the arm waiting. By default each
    plan takes 6 of the chunk's actions (up to what the policy predicts), and the arm never starves between plans; at
    0 ms it keeps the 4 it was given. --fixed-horizon keeps 4, starves the arm, and the run says so once."""
    runner, loop = _drive(_Shifted(action_horizon=4), RunnerConfig(execution="splice", sim_latency=0.3,
                                                                   action_horizon=4), 16)  # fmt: skip
    took = [p for p in runner.plans if p.spliced is not None]
    assert len(took) >= 4 and all(p.slots == 6 for p in runner.plans)
    assert runner.execution_stats()["starved_s"] == pytest.approx(0.0, abs=loop.dt)
    for p in took[1:-1]:  # the plan before covered the 3 slots run while this one was computed; 3 executed
        assert (p.count.frozen, p.count.late, p.count.executed, p.count.superseded) == (3, 0, 3, 0)
    # Each chunk is captured the moment the plan before takes over: it is anchored on that plan itself, not on the
    # fade into it (which starts at the plan before that one: every other plan would continue a chain of its own).
    for before, p in itertools.pairwise(took):
        np.testing.assert_allclose(p.q_knots[0], before.at(p.start)[0], atol=1e-12)
    # A learned policy's deltas are steps of the target commanded at its frame: anchored there, which at the take-over
    # instant is still the plan before the newest one (continuing from the newest plan would add motion it never saw).
    runner, _ = _drive(_Learned(action_horizon=4), RunnerConfig(execution="splice", sim_latency=0.3,
                                                                action_horizon=4), 16)  # fmt: skip
    took = [p for p in runner.plans if p.spliced is not None]
    assert len(took) >= 4 and not runner.anchor_on_plan
    np.testing.assert_allclose(took[2].q_knots[0], took[0].at(took[2].start)[0], atol=1e-12)  # a one-period fade
    for before, p in itertools.pairwise(took[1:]):
        assert np.linalg.norm(runner.builder.kin.fk(p.q_knots[0])[0] - before.tcp(p.start)) > 1e-3
    # With the committed prefix (a learned policy's sampler keeps the newest plan's actions) auto anchors on the plan.
    kept = RunnerConfig(execution="splice", sim_latency=0.3, action_horizon=4, prefix=True)
    assert _drive(_Learned(action_horizon=4), kept, 2)[0].anchor_on_plan
    runner, _ = _drive(_Shifted(action_horizon=4), RunnerConfig(execution="splice", action_horizon=4), 8)
    assert runner.plans and all(p.slots == 4 for p in runner.plans)
    with caplog.at_level("WARNING", logger="deploy.runner"):
        fixed = RunnerConfig(execution="splice", sim_latency=0.3, action_horizon=4, fixed_horizon=True)
        runner, _ = _drive(_Shifted(action_horizon=4), fixed, 16)
    said = [r.getMessage() for r in caplog.records if "chunks of 4 actions" in r.getMessage()]
    assert len(said) == 1 and "delay of 3 slots (300 ms)" in said[0]
    assert "without --fixed-horizon a plan takes up to 6" in said[0]
    assert all(p.slots == 4 for p in runner.plans) and runner.execution_stats()["starved_s"] > 0.3


def test_the_settled_reference_is_the_newest_plan_handed_over_even_before_it_takes_over():
    """On a wall clock a frame can predate the arrival of the plan that runs after it: a chunk computed from that frame
    continues the newest plan (settled), while the reference itself still follows the plan in force until then."""
    arm = make_robot("mock", realtime=False)
    with arm, ControlLoop(arm) as loop:
        builder = PlanBuilder(loop.safety, loop.target_rotation, loop.cfg.ik, loop.kin)
        now = arm.clock.now()
        q0 = loop.commanded_q
        a = builder.build(np.tile([0.004, 0.0, 0.0, -1.0], (6, 1)), now, P, q0, np.zeros(6), None, now, now)
        assert loop.splice(a, now, loop.generation)
        loop.wait(0.05)
        t = arm.clock.now()
        b = builder.build(np.tile([0.0, 0.004, 0.0, -1.0], (6, 1)), t, P, *a.at(t)[:2], a.tcp(t), t + 0.2, t)
        assert loop.splice(b, t + 0.2, loop.generation)  # arrives 0.2 s on
        np.testing.assert_allclose(loop.reference(t + 0.1)[0], a.at(t + 0.1)[0], atol=1e-12)
        np.testing.assert_allclose(loop.reference(t + 0.1, settled=True)[0], b.at(t + 0.1)[0], atol=1e-12)
        np.testing.assert_allclose(loop.target_position, b.tcp(arm.clock.now()), atol=1e-12)


def test_waypoint_joints_warm_started_ahead_still_reach_their_waypoints_on_the_same_winding():
    """The IK of each waypoint starts where the joints are heading; every knot reaches its TCP waypoint within the
    IK tolerance and stays next to the knot before (no other winding or elbow)."""
    arm = make_robot("mock", realtime=False)
    with arm, ControlLoop(arm) as loop:
        builder = PlanBuilder(loop.safety, loop.target_rotation, loop.cfg.ik, loop.kin)
        turn = np.array([[np.cos(0.3 * i), np.sin(0.3 * i), -0.3] for i in range(12)]) * 0.012  # a curve, 12-15 mm
        actions = np.concatenate([turn, -np.ones((12, 1))], axis=1)
        plan = builder.build(actions, 0.0, P, loop.commanded_q, np.zeros(6), None, 0.0, 0.0)
        assert plan.reachable == 12 and plan.truncated is None
        assert plan.solve_s > 0 and plan.solve_cpu_s > 0  # the build's own time, recorded for the wall-clock report
        for q, p in zip(plan.q_knots, plan.tcp_knots):
            assert np.linalg.norm(loop.kin.fk(q)[0] - p) <= loop.cfg.ik.pos_tolerance
        assert np.abs(np.diff(plan.q_knots, axis=0)).max() < 0.2
        # Asking about a candidate the builder may still replace counts no refusal; checking it does.
        q, far, before = loop.commanded_q, loop.commanded_q + 1.0, sum(loop.safety.interventions.values())
        assert not loop.safety.check_joints(far, q, count=False)
        assert sum(loop.safety.interventions.values()) == before
        assert not loop.safety.check_joints(far, q) and sum(loop.safety.interventions.values()) == before + 1


def test_splice_only_settings_are_refused_on_the_slot_scheme_and_left_out_of_its_resume_record():
    from deploy.evaluate import SPLICE_ONLY, DeployEvalConfig

    with pytest.raises(ConfigError, match="--anchor sets where a spliced plan starts"):
        RunnerConfig(anchor="plan")
    with pytest.raises(ConfigError, match="--fixed-horizon"):
        RunnerConfig(fixed_horizon=True)
    slots, splice = (
        DeployEvalConfig(out="x", runner=r).cell_protocol("standard", "id")["runner"]
        for r in (RunnerConfig(), RunnerConfig(execution="splice"))
    )
    assert not set(SPLICE_ONLY) & set(slots) and set(SPLICE_ONLY) <= set(splice)
