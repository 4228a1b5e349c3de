"""Keyboard teleoperation: keys from a plain terminal (cbreak mode, works over SSH) or a desktop listener, turned into
actions in the kit's contract with a key-repeat dead-man switch."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from deploy.keys import KeySource
from fame.contracts import GRIPPER_OPEN, POLICY_RATE_HZ

# key -> what it does. Motion keys are held; the others act once per press.
MOTION: dict[str, tuple[int, float]] = {  # key -> (axis, sign); axes x, y, z, yaw
    "w": (0, 1.0),
    "s": (0, -1.0),
    "a": (1, 1.0),
    "d": (1, -1.0),
    "up": (0, 1.0),
    "down": (0, -1.0),
    "left": (1, 1.0),
    "right": (1, -1.0),
    "r": (2, 1.0),
    "f": (2, -1.0),
    "q": (3, 1.0),
    "e": (3, -1.0),
}
COMMANDS: dict[str, str] = {
    " ": "gripper",
    "g": "gripper",
    "=": "faster",
    "+": "faster",
    "-": "slower",
    "\r": "record",
    "\n": "record",
    "y": "success",
    "n": "failure",
    "x": "discard",
    "Q": "quit",
    "\x1b": "quit",  # a lone Escape (arrow keys arrive as escape sequences and are parsed first)
}
HELP = [
    "w/s or up/down: TCP +x/-x    a/d or left/right: +y/-y    r/f: up/down    q/e: yaw (with --yaw)",
    "space: gripper open/close    +/-: speed    Enter: start/stop recording",
    "after a stop: y = success, n = failure, x = discard    Q or Esc: quit (Ctrl-C: interrupt)",
]


@dataclass
class KeyboardConfig:
    """Speeds and the dead-man switch. A terminal sends a held key as one byte, then (after ~0.5 s) repeats at
    ~30 Hz; motion continues `first_hold` after a first byte and `repeat_hold` after a repeat."""

    speeds: tuple[float, ...] = (0.01, 0.025, 0.05, 0.1)  # m/s
    speed_index: int = 2
    yaw_speed: float = 0.5  # rad/s, when yaw is on
    first_hold: float = 0.55  # s
    repeat_hold: float = 0.12  # s
    rate_hz: float = POLICY_RATE_HZ
    yaw: bool = False
    clock: Callable[[], float] = field(default=time.monotonic)


class KeyboardTeleop:
    """Turns key events into one action per policy step and session commands (record, success, quit, ...)."""

    def __init__(self, keys: KeySource, cfg: KeyboardConfig | None = None) -> None:
        self.keys = keys
        self.cfg = cfg or KeyboardConfig()
        self.speed_index = self.cfg.speed_index
        self.gripper = GRIPPER_OPEN
        self._until: dict[str, float] = {}  # motion key -> time its hold expires

    @property
    def speed(self) -> float:
        """The current TCP speed (m/s)."""
        return self.cfg.speeds[self.speed_index]

    def step(self) -> tuple[np.ndarray, list[str]]:
        """Read the keys; returns the action for this step ((4,) or (5,) with yaw) and the commands pressed."""
        now = self.cfg.clock()
        commands = []
        for key, kind in self.keys.poll():
            if key in MOTION:
                if kind == "release":
                    self._until.pop(key, None)
                else:  # a tap or a (repeated) press: held a little longer each time
                    held = self._until.get(key, 0.0) > now
                    self._until[key] = now + (self.cfg.repeat_hold if held else self.cfg.first_hold)
            elif key in COMMANDS and kind != "release":
                cmd = COMMANDS[key]
                if cmd == "gripper":
                    self.gripper = -self.gripper
                elif cmd == "faster":
                    self.speed_index = min(self.speed_index + 1, len(self.cfg.speeds) - 1)
                elif cmd == "slower":
                    self.speed_index = max(self.speed_index - 1, 0)
                commands.append(cmd)
        direction = np.zeros(4)
        for key, until in list(self._until.items()):
            if until > now:
                axis, sign = MOTION[key]
                direction[axis] += sign
            else:
                del self._until[key]  # the dead-man switch: no repeat came, so the key is up
        direction = np.clip(direction, -1, 1)
        delta = direction[:3] * self.speed / self.cfg.rate_hz
        action = [*delta, self.gripper]
        if self.cfg.yaw:
            action.append(direction[3] * self.cfg.yaw_speed / self.cfg.rate_hz)
        return np.array(action), commands

    @property
    def moving(self) -> bool:
        """Whether a motion key is held."""
        now = self.cfg.clock()
        return any(until > now for until in self._until.values())
