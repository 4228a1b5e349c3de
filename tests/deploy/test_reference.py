"""The splice execution: the C2 reference, the fade, the take-over at arrival and its per-chunk counting."""

import json
import time

import numpy as np
import pytest

from deploy.camera import MockCamera
from deploy.expert_policy import ExpertPolicy, load_expert
from deploy.factory import make_robot
from deploy.loop import ControlLoop
from deploy.reference import Blend, Spline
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
    p, v, a = s.at(t[-1] + 1.0)  # after the last knot: held there
    np.testing.assert_array_equal(p, y[-1])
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
    turns the TCP by 90 degrees (what a policy changing its mind looks like); optionally a sleep per chunk."""

    DIRECTIONS = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], float)

    def __init__(self, sleep=None):
        super().__init__(action_horizon=8)
        self.calls, self.sleep = 0, sleep

    def plan(self, window):
        if self.sleep is not None:
            time.sleep(self.sleep(self.calls))
        d = self.DIRECTIONS[self.calls % 4] * 0.004
        self.calls += 1
        return np.tile([*d, -1.0], (self.config.action_horizon, 1))


def _drive(policy, cfg, ticks, trace=False):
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
    assert runner.execution_stats()["arrival_to_cycle_ms"]["max"] < 1000 * loop.dt


def test_joins_of_disagreeing_chunks_are_continuous_in_position_and_velocity():
    runner, loop = _drive(_Shifted(), RunnerConfig(execution="splice", sim_latency=0.2), 40, trace=True)
    q = np.array([x for _, x in loop.trace])
    times = np.array([t for t, _ in loop.trace])
    v = np.diff(q, axis=0) / loop.dt
    dv = np.abs(np.diff(v, axis=0)).max(axis=1)
    joins = [p.spliced for p in runner.plans if p.spliced is not None][1:]  # the first starts from rest
    assert len(joins) >= 4
    at = [int(np.argmin(np.abs(times - t))) for t in joins]
    # Every commanded step is bounded by the limits: velocity changes by at most a_max * dt per cycle, so no join
    # can jump, however much the chunks disagree (each turns the motion by 90 degrees).
    a_max = loop.cfg.limits.max_acceleration
    assert dv.max() <= a_max * loop.dt * (1 + 1e-6)
    for k in at:  # and the reference itself is continuous there: the new plan's first cycle continues the old
        assert np.abs(v[k] - v[k - 1]).max() <= a_max * loop.dt * (1 + 1e-6)
    assert all(p.mismatch is not None and p.mismatch > 1e-3 for p in runner.plans[1:] if p.spliced)
    assert loop.interventions == {}  # no safety layer interventions caused by the joins


def test_every_slot_of_every_chunk_is_counted_once_under_random_latencies():
    rng = np.random.default_rng(3)
    delays = rng.uniform(0.0, 0.35, 200)
    policy = _Shifted(sleep=lambda i: float(delays[i]))
    runner, _ = _drive(policy, RunnerConfig(execution="splice", sim_latency="measured", action_horizon=4), 40)
    e = runner.execution_stats()
    assert e["chunks"] >= 8 and e["unaccounted"] == 0
    for p in runner.plans:
        c = p.count
        assert min(c.frozen, c.late, c.executed, c.superseded) >= 0
        assert c.frozen + c.late + c.executed + c.superseded == p.slots == 4
    assert e["frozen"] > 0 and e["executed"] > 0
    # A chunk's slots that began while it was computed are frozen (the plan before covered them) or late (it had
    # run out): exactly as many as its delay's periods.
    for p in runner.plans[1:]:
        if p.spliced is not None:
            begun = int(np.ceil((p.spliced - p.start) / P - 1e-9))
            assert p.count.frozen + p.count.late == min(begun, p.slots)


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
    for _, age, took, mismatch, frozen, late in rows[1:]:  # continuing chunks: 150 ms, 2 slots run meanwhile
        assert age == pytest.approx(150, abs=0.01) and 0 <= took < 4 and mismatch >= 0 and frozen + late == 2
    assert main(["run", "--robot", "mock", "--clock", "sim", "--policy", "expert:scripted", "--execution", "splice",
                 "--ensemble", "--keys", "none"]) == 2  # fmt: skip
    assert "slot scheme" in capsys.readouterr().err


class _Fast(_Shifted):
    """Chunks asking for 5 cm a slot, always along +x: faster than the joint limits let the arm go."""

    def plan(self, window):
        return np.tile([0.05, 0.0, 0.0, -1.0], (self.config.action_horizon, 1))


def test_a_reference_the_arm_cannot_follow_does_not_wind_up():
    runner, loop = _drive(_Fast(), RunnerConfig(execution="splice", sim_latency=0.1), 25)
    assert loop.interventions.get("lead_cap", 0) > 0  # new plans were anchored on the arm, not on the reference
    last = runner.plans[-1]
    assert np.all(last.tcp_knots[:, 0] <= loop.cfg.safety.workspace_max[0] + 1e-9)  # the box holds the waypoints
