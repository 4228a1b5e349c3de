"""Keyboard teleoperation: keys from a plain terminal (cbreak mode, works over SSH) or a desktop listener, turned into
actions in the kit's contract with a key-repeat dead-man switch."""

from __future__ import annotations

import os
import queue
import select
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from fame.contracts import GRIPPER_OPEN, POLICY_RATE_HZ
from fame.errors import ConfigError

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
_ESCAPES = {"\x1b[A": "up", "\x1b[B": "down", "\x1b[C": "right", "\x1b[D": "left"}


class KeySource(Protocol):
    """Where key events come from. `poll()` returns (key, kind) pairs since the last poll; kind is "tap" (a terminal
    byte: the key was pressed or auto-repeated), "press" or "release" (a desktop listener that sees both)."""

    def poll(self) -> list[tuple[str, str]]:
        """The keys pressed since the last poll."""

    def close(self) -> None:
        """Release the keyboard (restore the terminal)."""


class TerminalKeys:
    """Keys from a terminal in cbreak mode: no echo, one byte at a time, Ctrl-C still raises KeyboardInterrupt. The
    terminal's settings are restored on close (and on any exit through the context manager)."""

    def __init__(self, fd: int | None = None) -> None:
        import termios
        import tty

        self.fd = sys.stdin.fileno() if fd is None else fd
        if not os.isatty(self.fd):
            raise ConfigError("keyboard teleoperation needs a terminal on stdin (run it in a terminal or over ssh -t)")
        self._saved = termios.tcgetattr(self.fd)
        tty.setcbreak(self.fd)
        self._buf = ""
        self._tail_since = 0.0

    def poll(self) -> list[tuple[str, str]]:
        """Bytes read from the terminal since the last poll, as key names."""
        out = []
        while select.select([self.fd], [], [], 0)[0]:
            data = os.read(self.fd, 1024)
            if not data:
                break
            self._buf += data.decode(errors="ignore")
        buf, self._buf = self._buf, ""
        # An escape sequence cut between two reads: keep its start for the next poll, unless nothing followed it
        # (then it was a lone Escape).
        for tail in ("\x1b[", "\x1bO", "\x1b"):
            if buf.endswith(tail):
                now = time.monotonic()
                self._tail_since = self._tail_since or now
                if now - self._tail_since < 0.05:
                    self._buf, buf = tail, buf[: -len(tail)]
                else:
                    self._tail_since = 0.0
                break
        else:
            self._tail_since = 0.0
        i = 0
        while i < len(buf):
            seq = buf[i : i + 3]
            if seq in _ESCAPES:
                out.append((_ESCAPES[seq], "tap"))
                i += 3
                continue
            if buf[i] == "\x1b" and i + 1 < len(buf) and buf[i + 1] in "[O":  # another escape sequence: skip it
                j = i + 2
                while j < len(buf) and not buf[j].isalpha() and buf[j] != "~":
                    j += 1
                i = j + 1
                continue
            out.append((buf[i], "tap"))
            i += 1
        return out

    def close(self) -> None:
        """Restore the terminal's mode (idempotent)."""
        import termios

        # TCSANOW, not TCSADRAIN: draining waits for the screen output to be read, which never happens on a
        # terminal that went away (a dropped SSH session), and the process would hang on exit.
        termios.tcsetattr(self.fd, termios.TCSANOW, self._saved)


class DesktopKeys:
    """Keys from the desktop (pynput), which reports presses (auto-repeated while held) and releases: motion stops when
    a key is let go, and also when its repeats stop (a lost release, a dead listener). It hears keys typed into any
    window, so the terminal is the default wherever one exists."""

    def __init__(self) -> None:
        try:
            from pynput import keyboard
        except ImportError as e:  # pragma: no cover - optional
            raise ConfigError("the desktop keyboard needs pynput: pip install pynput (or use --keys terminal)") from e
        self._events: queue.SimpleQueue[tuple[str, str]] = queue.SimpleQueue()
        names = {keyboard.Key.up: "up", keyboard.Key.down: "down", keyboard.Key.left: "left",
                 keyboard.Key.right: "right", keyboard.Key.space: " ", keyboard.Key.enter: "\r",
                 keyboard.Key.esc: "\x1b"}  # fmt: skip

        def name(key) -> str | None:
            char = names.get(key) or getattr(key, "char", None)
            return char if char in ("Q",) else (char.lower() if char else None)  # Shift must not strand a motion key

        def on(kind: str) -> Callable:
            return lambda key: self._events.put((n, kind)) if (n := name(key)) else None

        self._listener = keyboard.Listener(on_press=on("press"), on_release=on("release"))
        self._listener.start()

    def poll(self) -> list[tuple[str, str]]:
        """Keys the desktop listener saw since the last poll."""
        events = []
        while True:
            try:
                events.append(self._events.get_nowait())
            except queue.Empty:
                return events

    def close(self) -> None:
        """Stop the listener (idempotent)."""
        self._listener.stop()


KEY_SOURCES = ("auto", "terminal", "desktop")


def open_keys(kind: str = "auto") -> KeySource:
    """`terminal`, `desktop`, or `auto`: the terminal when stdin is one, else the desktop listener (a display and
    pynput needed)."""
    if kind == "desktop" or (kind == "auto" and not os.isatty(sys.stdin.fileno()) and os.environ.get("DISPLAY")):
        try:
            return DesktopKeys()
        except ConfigError:
            if kind == "desktop":
                raise
    return TerminalKeys()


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
