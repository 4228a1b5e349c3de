"""`fame-deploy run`: a policy drives the mock or an xArm6 for some episodes, each logged as a kit episode."""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from deploy.runner import PolicyRunner, RunnerConfig, RunStopped
from deploy.session import Screen, Session, SessionConfig, end_like_ctrl_c
from fame.contracts import POLICY_RATE_HZ
from fame.errors import ConfigError, Interrupted
from fame.models.policy import ChunkPolicy

log = logging.getLogger(__name__)

RUN_HELP = [
    "space: pause/resume (the arm holds)    s: stop (decelerate, hold, end the episode)",
    "y: end the episode as a success    n: as a failure    Q or Esc: quit (Ctrl-C: interrupt)",
]
RUN_KEYS = {" ": "pause", "s": "stop", "y": "success", "n": "failure", "Q": "quit", "\x1b": "quit"}


@dataclass
class RunConfig:
    """A policy run's session: episodes, their length, the scene (mock), the runner and where the log goes."""

    out: str
    episodes: int = 1
    max_seconds: float = 60.0  # an episode ends here (a failure on the mock, unmarked on a real arm)
    rate_hz: float = POLICY_RATE_HZ
    vary: tuple[str, ...] = ()  # mock: scene factors drawn afresh every episode
    split: str = "train"  # the factor values' range
    ood: bool = False  # mock: out-of-distribution task layouts
    seed: int = 0
    stop_on_success: bool = True  # mock: the episode ends when the task succeeds
    runner: RunnerConfig = field(default_factory=RunnerConfig)
    calibration: dict[str, Any] | None = None  # calibration.json, stored in every episode
    reference_calibration: dict[str, Any] | None = None  # camera_pose recorded as the camera's move since this one
    record: SessionConfig | None = None  # built from the above (the session's folder, scene and loop settings)

    def __post_init__(self) -> None:
        if self.episodes < 1 or not (math.isfinite(self.max_seconds) and self.max_seconds > 0) or not self.rate_hz > 0:
            raise ConfigError("episodes must be >= 1, max_seconds and rate_hz positive")
        if self.record is None:
            self.record = SessionConfig(
                out=self.out,
                episodes=self.episodes,
                task="policy run",
                rate_hz=self.rate_hz,
                max_seconds=self.max_seconds,
                vary=tuple(self.vary),
                split=self.split,
                ood=self.ood,
                seed=self.seed,
                calibration=self.calibration,
                reference_calibration=self.reference_calibration,
            )


@dataclass
class EpisodeResult:
    """One episode of a run: where it was logged, its outcome, and the runner's figures."""

    path: str
    success: bool | None
    complete: bool
    steps: int
    seconds: float  # on the robot's clock
    stats: dict[str, Any]
    stop_reason: str | None = None
    factors: dict[str, Any] = field(default_factory=dict)
    final_tcp: list[float] = field(default_factory=list)
    gate_weights: list[float] | None = None  # an MoE policy's mean gate weights over the episode's steps


def gate_bars(weights: np.ndarray | None, names: list[str], width: int = 20) -> list[str]:
    """Live bars of an MoE policy's gate weights, one line per expert."""
    if weights is None:
        return []
    return [f"  {n:<14} {'#' * round(width * float(w)):<{width}} {float(w):.2f}" for n, w in zip(names, weights)]


def policy_record(policy: ChunkPolicy, directory: str, runtime: str) -> dict[str, Any]:
    """What an episode records of the policy that drove it: where, which weights, its provenance and runtime."""
    from fame.checkpoint import WEIGHTS_FILE
    from fame.runtime import file_sha256

    weights = Path(directory) / WEIGHTS_FILE
    c = policy.config
    return {
        "path": str(Path(directory).resolve()),
        "weights_sha256": file_sha256(weights) if weights.is_file() else None,
        "runtime": runtime,
        "encoder": c.encoder,
        "encoder_weights": c.encoder_weights_source,
        "mode": c.mode,
        "factors": list(c.factors),
        "provenance": c.provenance,
        "teacher": c.teacher,
    }


def _num(x: float) -> float | None:
    """A figure for the JSON log: None where there was nothing to measure (NaN)."""
    return None if not math.isfinite(x) else float(x)


def _summary(runner: PolicyRunner, seconds: float) -> dict[str, Any]:
    st = runner.stats
    p50, p99 = (_num(v) for v in st.percentiles(st.latencies))
    a50, a99 = (_num(v) for v in st.percentiles(st.ages))
    return {
        **runner.execution_stats(),
        "latency_ms": {"p50": p50, "p99": p99, "per_chunk": [1000 * v for v in st.latencies]},
        "chunk_age_ms": {"p50": a50, "p99": a99},
        "policy_rate_hz": float(1 / np.mean(st.periods)) if st.periods else None,
        "interventions": runner.loop.interventions,
        "seconds": seconds,
    }


def run_episodes(
    session: Session,
    policy: ChunkPolicy,
    cfg: RunConfig,
    record: dict[str, Any] | None = None,
    keys: Any = None,
) -> list[EpisodeResult]:
    """cfg.episodes episodes of `policy` through the session's control loop; each is logged and closed whatever
    happens (a RunStopped stops the arm, closes the episode incomplete and is raised again)."""
    results: list[EpisodeResult] = []
    screen = session.screen
    clock = session.robot.clock
    dt = 1.0 / cfg.rate_hz
    quit_ = False
    try:
        for episode in range(cfg.episodes):
            extra = session.reset_scene()
            rcfg = replace(cfg.runner, seed=cfg.runner.seed + episode)
            state_source = session.task.state_vector if session.mock else None  # a real arm has no privileged state
            runner = PolicyRunner(policy, session.robot, session.camera, session.loop, rcfg, cfg.rate_hz, state_source)
            meta = session.meta(extra, "policy")
            meta.extra["policy"] = record or {}
            meta.extra["runner"] = {k: v for k, v in vars(rcfg).items()}
            meta.extra["clock"] = "wall" if clock.realtime else "simulated"
            writer, final = session.folder.open(meta)
            success: bool | None = None
            reason: str | None = None
            gates: list[np.ndarray] = []
            start = clock.now()
            try:
                runner.warm_up()
                start = next_t = clock.now()
                while True:
                    # A desktop listener reports presses and releases: act on the press (a terminal sends taps).
                    events = keys.poll() if keys else []
                    commands = [RUN_KEYS[k] for k, kind in events if k in RUN_KEYS and kind in ("tap", "press")]
                    if "pause" in commands:
                        runner.resume() if runner.paused else runner.pause()
                    result = runner.tick()
                    o = result.observed
                    gate = result.chunk.gate_weights if result.chunk is not None else None
                    if gate is not None:
                        gates.append(np.asarray(gate, float))
                    session.write(
                        writer,
                        o.frame,
                        o.state,
                        result.action,
                        proprio=o.proprio,
                        gate_weights=gate,
                        sim_state=o.sim_state,
                    )
                    _log_chunks(writer, runner)
                    elapsed = clock.now() - start
                    if session.mock and cfg.stop_on_success and session.task.success():
                        success = True
                        break
                    if "success" in commands or "failure" in commands:
                        success = "success" in commands
                        break
                    if "stop" in commands or "quit" in commands:
                        quit_ = "quit" in commands
                        reason = "stopped at the keyboard"
                        break
                    if elapsed >= cfg.max_seconds:
                        success = False if session.mock else None
                        reason = f"reached --max-seconds {cfg.max_seconds:g}"
                        break
                    _draw(screen, runner, episode, cfg, elapsed, o.state.tcp_position, policy, gate)
                    next_t = session.pace(next_t + dt)
                runner.stop_arm()
                _log_chunks(writer, runner, final=True)
                writer.meta.extra["run"] = {**_summary(runner, clock.now() - start), "stop_reason": reason}
                path = session.folder.finish(writer, final, success)
                results.append(_result(path, success, True, runner, clock.now() - start, reason, extra, o, gates))
            except RunStopped as e:
                runner.stop_arm()
                writer.meta.extra["run"] = {**_summary(runner, clock.now() - start), "stop_reason": str(e)}
                path = session.folder.finish(writer, final, None, complete=False)
                log.error("episode %s stopped: %s (kept, marked incomplete)", path.name, e)
                results.append(_result(path, None, False, runner, clock.now() - start, str(e), extra, None, gates))
                e.results = results  # the episodes before it, for whoever counts them (eval)
                raise
            except BaseException:
                runner.stop_arm()
                session.abort(writer, final)
                raise
            finally:
                runner.close()
            screen.message = f"episode {episode}: {'success' if success else 'failure' if success is False else '-'}"
            if quit_:
                break
    finally:
        session.close()
    return results


def _log_chunks(writer: Any, runner: PolicyRunner, final: bool = False) -> None:
    """The chunks that arrived, in /fame/chunks; a spliced one once the loop has taken it or let it go (or at the end
    of the episode), so its record says at which cycle and how far the plans differed."""
    keep = []
    for c in runner.ready_chunks:
        splice: tuple[float, ...] = ()
        if c.plan is not None:
            p = c.plan
            if p.spliced is None and p.superseded_at is None and not final:
                keep.append(c)
                continue
            took = -1.0 if p.spliced is None else 1000 * max(0.0, p.spliced - p.ready)  # -1: it never steered
            mismatch = -1.0 if p.mismatch is None else 1000 * p.mismatch
            splice = (took, mismatch, p.count.frozen, p.count.late)
        writer.write_chunk(round(max(c.ready, 0.0) * 1e9), 1000 * c.latency, 1000 * (c.ready - c.stamp), splice)
    runner.ready_chunks[:] = keep


def _result(path, success, complete, runner, seconds, reason, extra, obs, gates) -> EpisodeResult:
    if obs is not None:
        tcp = obs.state.tcp_position.tolist()
    else:  # stopped: the last reading, if there was one (a camera can fail before the first)
        tcp = runner.states[-1].tcp_position.tolist() if runner.states else []
    return EpisodeResult(
        path=str(path),
        success=success,
        complete=complete,
        steps=runner.stats.ticks,
        seconds=seconds,
        stats=_summary(runner, seconds),
        stop_reason=reason,
        factors=extra.get("factor_values", {}),
        final_tcp=tcp,
        gate_weights=np.mean(gates, axis=0).tolist() if gates else None,
    )


def _counts_line(e: dict[str, Any]) -> str:
    """The execution's counts for the screen."""
    if e.get("execution", "slots") == "slots":
        return f"chunks {e['chunks']}, dropped {e['dropped']}, starved {e['starved']}"
    return (f"chunks {e['chunks']}, frozen {e['frozen']}, late {e['late']}, superseded {e['superseded']}, "
            f"starved {e['starved_s']:.2f} s")  # fmt: skip


def _draw(screen, runner: PolicyRunner, episode, cfg, elapsed, tcp, policy, gate) -> None:
    if screen.stream is None:
        return
    st = runner.stats
    p50, p99 = st.percentiles(st.latencies)
    rate = 1 / np.mean(st.periods) if st.periods else 0.0
    age = 1000 * st.ages[-1] if st.ages else math.nan
    lines = [
        f"episode {episode + 1}/{cfg.episodes}   elapsed {elapsed:6.1f} s   {'PAUSED' if runner.paused else ''}"
        + ("   SHADOW: the arm holds" if runner.cfg.shadow else ""),
        f"policy rate {rate:5.1f} Hz (of {cfg.rate_hz:g})   inference p50 {p50:6.1f} ms  p99 {p99:6.1f} ms",
        f"chunk age {age:6.1f} ms   {_counts_line(runner.execution_stats())}",
        f"safety {runner.loop.interventions}",
        f"TCP {np.round(tcp, 3).tolist()} m",
        *gate_bars(gate, list(policy.config.factors)),
    ]
    screen.draw(lines)


def run(
    policy_dir: str,
    cfg: RunConfig,
    robot: str = "mock",
    ip: str | None = None,
    camera: str = "mock",
    runtime: str = "torch",
    device: str = "cpu",
    threads: int | None = None,
    clock: str = "wall",
    keys: str | None = "auto",
    size: tuple[int, int] | None = None,
) -> list[EpisodeResult]:
    """Load the policy, open robot and camera, and run cfg.episodes episodes (see run_episodes)."""
    import sys

    import torch

    from deploy.camera import make_camera
    from deploy.factory import make_robot

    if clock not in ("wall", "sim"):
        raise ConfigError(f"--clock is wall or sim, not {clock!r}")
    if clock == "sim" and robot != "mock":
        raise ConfigError("--clock sim needs --robot mock (a real arm lives on the wall clock)")
    if cfg.runner.shadow and robot == "mock" and clock == "sim":
        log.info("--shadow on the mock: the arm holds while the policy runs")
    if threads is None and clock == "wall":  # leave a core to the servo thread (benchmarks/control_loop.py)
        threads = max(1, (os.cpu_count() or 1) - 1)
    if threads:
        torch.set_num_threads(threads)
    try:
        policy = load_run_policy(policy_dir, runtime, device, threads, cfg.rate_hz)
    except KeyboardInterrupt:  # before the robot or the log: the command's usual line would say they were kept
        raise Interrupted("interrupted while loading the policy; nothing was written") from None
    c = policy.config
    if size is None:
        h, w = c.frame_size or (240, 320)
        size = (w, h)
    end_like_ctrl_c()
    arm = make_robot(robot, ip, realtime=clock == "wall")
    source = None
    with arm, make_camera(camera, robot=arm, width=size[0], height=size[1]) as cam:
        if keys == "desktop" or (keys and sys.stdin.isatty()):  # a terminal's keys need a terminal
            from deploy.keys import open_keys

            source = open_keys(keys)
        try:
            title = f"fame-deploy run: {robot} robot, policy {policy_dir} ({runtime}), log {cfg.out}"
            stream = sys.stdout if source is not None else None
            session = Session(arm, cam, cfg.record, Screen(stream, title, RUN_HELP))
            return run_episodes(session, policy, cfg, policy_record(policy, policy_dir, runtime), source)
        finally:
            if source is not None:
                source.close()


def load_run_policy(
    name: str, runtime: str = "torch", device: str = "cpu", threads: int | None = None, rate_hz: float = POLICY_RATE_HZ
) -> ChunkPolicy:
    """What `--policy NAME` names: a checkpoint folder loaded for `runtime`, or `expert:scripted` (the mock's scripted
    expert as a policy, deploy.expert_policy)."""
    from deploy.expert_policy import is_expert, load_expert

    if is_expert(name):
        return load_expert(name, rate_hz)  # type: ignore[return-value]
    from fame.runtime import load_runtime

    return load_runtime(name, runtime, device=device, threads=threads)


def default_out() -> str:
    """Where a run is logged without --record: runs/run-YYYYmmdd-HHMMSS."""
    return str(Path("runs") / time.strftime("run-%Y%m%d-%H%M%S"))


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f} ms"


def report_line(results: list[EpisodeResult]) -> str:
    """One line per episode, then how many succeeded (of those marked), for the terminal."""
    rows = []
    for r in results:
        outcome = {True: "success", False: "failure", None: "unmarked"}[r.success]
        s = r.stats
        rows.append(
            f"{Path(r.path).name}: {outcome}{'' if r.complete else ' (incomplete)'}, {r.steps} steps in "
            f"{r.seconds:.1f} s; inference p50 {_ms(s['latency_ms']['p50'])} p99 {_ms(s['latency_ms']['p99'])}; "
            f"{_counts_line(s)}" + (f"; {r.stop_reason}" if r.stop_reason else "")
        )
    marked = [r for r in results if r.success is not None]
    if marked:
        ok = sum(bool(r.success) for r in marked)
        rows.append(f"success: {ok} of {len(marked)} episodes ({100 * ok / len(marked):.0f} %)")
    return "\n".join(rows)
