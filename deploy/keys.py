"""Key sources: a plain terminal (cbreak mode, works over SSH) or a desktop listener; what teleop and policy runs read
their keys from."""

from __future__ import annotations

import os
import queue
import select
import sys
import time
from collections.abc import Callable
from typing import Protocol

from fame.errors import ConfigError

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
