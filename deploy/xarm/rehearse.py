"""`fame-deploy xarm-sim`: the simulated controller on its own, or around a kit command in the same process."""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from deploy.xarm.sim import XArmSim, XArmSimConfig, sdk_control_port
from fame.errors import ConfigError

# KIND[=VALUE]@SECONDS: what each fault kind does to the simulator (VALUE where it takes one).
FAULTS: dict[str, tuple[str, Callable[[XArmSim, float | None], None]]] = {
    "error": ("raise controller error CODE (e.g. error=31)", lambda s, v: s.raise_error(int(v))),
    "warning": ("raise controller warning CODE (e.g. warning=11)", lambda s, v: s.raise_warning(int(v))),
    "estop": ("press the emergency stop", lambda s, v: s.press_estop(True)),
    "release-estop": ("release the emergency stop", lambda s, v: s.press_estop(False)),
    "gripper": ("fault the gripper with CODE (e.g. gripper=23; 0 clears)", lambda s, v: s.fault_gripper(int(v))),
    "drop": (
        "drop the connections, refusing new ones for VALUE s (default 0)",
        lambda s, v: s.drop_connections(v or 0),
    ),
    "stall": ("stop sending reports", lambda s, v: s.stall_reports(True)),
    "resume": ("send reports again", lambda s, v: s.stall_reports(False)),
    "delay": ("answer every command VALUE s late (0 ends it)", lambda s, v: s.delay_replies(v or 0.0)),
}
_NEEDS_VALUE = ("error", "warning", "gripper", "delay")


@dataclass(frozen=True)
class ScheduledFault:
    """One fault at a time after the simulator starts."""

    kind: str
    value: float | None
    at_s: float

    @classmethod
    def parse(cls, spec: str) -> ScheduledFault:
        """'error=31@5' -> error 31 five seconds in."""
        what, sep, when = spec.partition("@")
        kind, _, value = what.partition("=")
        if kind not in FAULTS:
            raise ConfigError(f"fault {spec!r}: unknown kind {kind!r}; use one of {', '.join(FAULTS)}")
        if not sep:
            raise ConfigError(f"fault {spec!r} needs a time: KIND[=VALUE]@SECONDS, e.g. error=31@5")
        if kind in _NEEDS_VALUE and not value:
            raise ConfigError(f"fault {spec!r} needs a value: {FAULTS[kind][0]}")
        try:
            return cls(kind, float(value) if value else None, float(when))
        except ValueError:
            raise ConfigError(f"fault {spec!r}: the value and the time are numbers") from None


def _schedule(sim: XArmSim, faults: Sequence[ScheduledFault], say: Callable[[str], None]) -> threading.Thread:
    def run() -> None:
        for f in sorted(faults, key=lambda f: f.at_s):
            if not sim.running:
                return
            sim.wait(max(0.0, sim.started + f.at_s - time.monotonic()))
            if not sim.running:
                return
            FAULTS[f.kind][1](sim, f.value)
            say(f"xarm-sim: {f.kind}{'' if f.value is None else f'={f.value:g}'} at {f.at_s:g} s")

    t = threading.Thread(target=run, name="xarm-sim-faults", daemon=True)
    t.start()
    return t


DISTRIBUTION = "fame-kit"
IN_PROCESS = ("fame-deploy", "fame-teleop")  # the kit's commands that may run inside the simulator's process


def entry_point(program: str) -> Callable[[list[str]], int]:
    """The main function of the kit's console script `program` (fame-deploy, fame-teleop), looked up by name in the
    installed distribution: this module imports no command line, so the CLIs that import it make no circle."""
    try:
        scripts = metadata.distribution(DISTRIBUTION).entry_points.select(group="console_scripts")
    except metadata.PackageNotFoundError:
        raise ConfigError(
            f"xarm-sim runs {program} from the installed {DISTRIBUTION}, which this Python does not have; "
            "install the kit (pip install -e .) and run the .venv's fame-deploy"
        ) from None
    if program not in scripts.names:
        raise ConfigError(f"{DISTRIBUTION} has no console script {program!r}; reinstall it (pip install -e .)")
    return scripts[program].load()


def program_of(command: Sequence[str], say: Callable[[str], None] = print) -> str:
    """The kit command a command line runs: `fame-deploy ...`, or a path to the kit's own entry point as a user
    pastes it (`.venv/bin/fame-deploy ...`); anything else is refused with what to type instead."""
    name = Path(command[0]).name
    if name not in IN_PROCESS:
        raise ConfigError(
            f"xarm-sim runs {' or '.join(IN_PROCESS)} in its process, not {command[0]!r}: put the kit command after "
            "--, e.g. `fame-deploy xarm-sim -- fame-teleop record --robot xarm --ip 127.0.0.1 --out demos`"
        )
    if name != command[0]:
        ours = Path(sys.executable).parent / name
        if Path(command[0]).resolve() != ours.resolve():
            say(f"xarm-sim: runs this environment's {name} ({ours}) in its process, not {command[0]}")
    return name


def rehearse(
    cfg: XArmSimConfig,
    faults: Sequence[ScheduledFault] = (),
    command: Sequence[str] = (),
    seconds: float | None = None,
    say: Callable[[str], None] = print,
) -> int:
    """Run the simulator until `seconds` pass (or Ctrl-C, or its lifetime ends); with a `command` (a kit command
    line), run that in this process against it instead and return its exit status."""
    command = list(command)
    if command and command[0] == "--":
        command = command[1:]
    run = entry_point(program_of(command, say)) if command else None
    with XArmSim(cfg) as sim:
        port = cfg.control_port if cfg.transport == "tcp" else None
        say(
            f"xarm-sim: a simulated xArm6 ({cfg.version_string()}) listens on "
            + (f"the SDK's Unix socket: use --robot xarm --ip {cfg.host}" if port is None else f"{cfg.host}:{port}")
        )
        _schedule(sim, faults, say)
        if run is None:
            sim.wait(seconds)
            say(f"xarm-sim: stopped after {time.monotonic() - sim.started:.0f} s; {sim.counts}")
            return 0
        with sdk_control_port(port) if port else contextlib.nullcontext():
            return int(run(command[1:]) or 0)
