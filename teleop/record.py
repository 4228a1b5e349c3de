"""Recording demonstrations: a fixed-rate session that drives the control loop from a keyboard or the scripted expert
and writes one episode file per episode, losing nothing on Ctrl-C or a crash."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deploy.expert import ExpertConfig, ScriptedExpert
from deploy.session import DEFAULT_TASK, Screen, Session, SessionConfig, SessionStats
from fame.data.episode import EpisodeWriter
from fame.errors import ConfigError
from teleop.keyboard import KeyboardTeleop

__all__ = ["DEFAULT_TASK", "RecordConfig", "Screen", "Session", "SessionStats", "record_expert", "record_keyboard"]


@dataclass
class RecordConfig(SessionConfig):
    """One recording session: the session's settings, and what the scripted expert does with failed attempts."""

    keep_failures: bool = False  # expert: failed attempts are normally deleted and retried
    max_attempts: int = 3  # expert: attempts per kept episode before giving up


def record_expert(session: Session, expert_cfg: ExpertConfig | None = None) -> SessionStats:
    """The scripted expert on the mock, as fast as the simulation runs: cfg.episodes successful episodes (failed
    attempts deleted unless keep_failures), each through the same action interface a person or a policy uses."""
    cfg, stats = session.cfg, session.stats
    if not session.mock:
        raise ConfigError("the scripted expert needs the mock robot (it reads the task's privileged state)")
    expert = ScriptedExpert(session.task, expert_cfg or ExpertConfig(rate_hz=cfg.rate_hz), seed=cfg.seed)
    t0, c0 = time.perf_counter(), time.process_time()
    dt = 1.0 / cfg.rate_hz
    try:
        kept = 0
        while kept < cfg.episodes:
            if stats.attempts >= cfg.episodes * cfg.max_attempts:
                raise ConfigError(f"the expert failed {stats.failures} of {stats.attempts} attempts; giving up")
            stats.attempts += 1
            extra = session.reset_scene()
            expert.reset()
            writer, final = session.folder.open(session.meta(extra, "scripted"))
            try:
                next_t = session.robot.clock.now()
                steps = int(cfg.max_seconds * cfg.rate_hz)
                for _ in range(steps):
                    frame, state = session.observe()
                    action = expert.act(state)
                    session.loop.command(action)
                    session.write(writer, frame, state, action)
                    if expert.done:
                        break
                    next_t = session.pace(next_t + dt)
                success = session.task.success()
                if success or cfg.keep_failures:
                    stats.kept.append(str(session.folder.finish(writer, final, success)))
                    kept += int(success or cfg.keep_failures)
                else:
                    session.folder.discard(writer)
                    stats.discarded += 1
                stats.failures += int(not success)
            except BaseException:
                session.abort(writer, final)
                raise
            session.screen.draw([f"expert: {kept}/{cfg.episodes} kept, {stats.failures} failed"], force=True)
    finally:
        stats.seconds += time.perf_counter() - t0
        stats.cpu_seconds += time.process_time() - c0
        session.close()
    return stats


def record_keyboard(session: Session, teleop: KeyboardTeleop) -> SessionStats:
    """A person at the keyboard: moves the arm at any time, Enter starts and stops an episode, y/n/x keep it as a
    success or failure or discard it; ends after cfg.episodes kept episodes or on quit."""
    cfg, stats, screen = session.cfg, session.stats, session.screen
    dt = 1.0 / cfg.rate_hz
    t0, c0 = time.perf_counter(), time.process_time()
    state_name = "idle"
    writer: EpisodeWriter | None = None
    final: Path | None = None
    extra = session.reset_scene()
    started = 0.0
    frames = 0
    try:
        next_t = session.robot.clock.now()
        last_t = None
        while True:
            action, commands = teleop.step()
            frame, robot_state = session.observe()
            now = frame.stamp
            tick = session.robot.clock.now()  # the loop's own pace, whatever clock the camera stamps with
            if last_t is not None:
                session._periods.append(tick - last_t)
            last_t = tick
            if "quit" in commands:
                if writer is not None:
                    raise KeyboardInterrupt  # handled as an interrupt of the open episode
                break
            if state_name == "idle" and "record" in commands:
                if session.mock and (stats.kept or stats.discarded):  # a fresh layout for every further episode
                    extra = session.reset_scene()
                    frame, robot_state = session.observe()
                    now, next_t, last_t = frame.stamp, session.robot.clock.now(), None
                writer, final = session.folder.open(session.meta(extra, "keyboard"))
                state_name, started, frames = "recording", now, 0
            elif state_name == "recording" and "record" in commands:
                state_name = "review"
            elif state_name == "review" and any(c in commands for c in ("success", "failure", "discard")):
                if "discard" in commands:
                    session.folder.discard(writer)
                    stats.discarded += 1
                    screen.message = "discarded: press Enter to record it again"
                else:
                    ok = "success" in commands
                    path = session.folder.finish(writer, final, ok)
                    stats.kept.append(str(path))
                    screen.message = f"saved {path.name} ({'success' if ok else 'failure'})"
                writer, state_name = None, "idle"
                if len(stats.kept) >= cfg.episodes:
                    break
            session.loop.command(action if state_name != "review" else np.array([0, 0, 0, action[3], *action[4:]]))
            if state_name == "recording":
                session.write(writer, frame, robot_state, action)
                frames += 1
                if now - started > cfg.max_seconds:
                    state_name = "review"
                    screen.message = f"stopped at {cfg.max_seconds:.0f} s: y/n/x"
            rate = session.rate()
            slow = rate < 0.95 * cfg.rate_hz
            number = int(final.stem.split("_")[-1]) if writer else session.folder.next_index()
            screen.draw(
                [
                    f"state: {state_name.upper():<10} episode {number}   kept {len(stats.kept)}/{cfg.episodes}",
                    f"elapsed {now - started if writer else 0.0:6.1f} s   frames {frames if writer else 0}"
                    f"   rate {rate:5.1f} Hz (declared {cfg.rate_hz:.0f})"
                    + ("   SLOW: stamps are the true capture times" if slow else ""),
                    f"speed {100 * teleop.speed:.1f} cm/s   gripper {'CLOSED' if teleop.gripper > 0 else 'open'}"
                    f" ({1000 * robot_state.gripper:.0f} mm)   moving {'yes' if teleop.moving else 'no'}",
                    f"TCP {np.round(robot_state.tcp_position, 3).tolist()} m   safety {session.loop.interventions}",
                ]
            )
            next_t = session.pace(next_t + dt)
    except BaseException:
        session.abort(writer, final)
        raise
    finally:
        stats.seconds += time.perf_counter() - t0
        stats.cpu_seconds += time.process_time() - c0
        session.close()
    return stats
