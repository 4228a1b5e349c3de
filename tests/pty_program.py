"""A program on a pseudo-terminal for the tests that type keys: teleop recording, policy runs."""

import os
import pty
import select
import signal
import subprocess
import time


class PtyProgram:
    """A command in a child process whose terminal is a pty we type into (keys in, the screen out)."""

    def __init__(self, cmd: list[str]) -> None:
        self.master, slave = pty.openpty()
        env = {**os.environ, "DISPLAY": ""}
        self.cmd = cmd
        self.proc = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=subprocess.PIPE, env=env)
        os.close(slave)
        self.screen = b""

    def read(self, seconds: float = 0.0) -> str:
        end = time.monotonic() + seconds
        while True:
            left = max(0.0, end - time.monotonic())
            if select.select([self.master], [], [], left)[0]:
                try:
                    self.screen += os.read(self.master, 65536)
                except OSError:
                    break
            elif time.monotonic() >= end:
                break
        return self.screen.decode(errors="ignore")

    def wait_for(self, text: str, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while text not in self.read(0.1)[-3000:]:
            if time.monotonic() > end or self.proc.poll() is not None:
                raise AssertionError(f"never saw {text!r}; stderr: {self.proc.stderr.read().decode()[-2000:]}")

    def press(self, key: str) -> float:
        os.write(self.master, key.encode())
        return time.monotonic()

    def hold(self, key: str, seconds: float) -> tuple[float, float]:
        """As a terminal sends a held key: one byte, a 0.5 s pause, then repeats at 30 Hz."""
        first = last = self.press(key)
        time.sleep(0.5)
        while time.monotonic() - first < seconds:
            last = self.press(key)
            time.sleep(1 / 30)
        return first, last

    def close(self) -> int:
        """Wait for the process to end, reading its screen all the while (a full pty would block its writes)."""
        end = time.monotonic() + 60
        try:
            while self.proc.poll() is None:
                if time.monotonic() > end:
                    self.proc.send_signal(signal.SIGUSR1)  # faulthandler: every thread's stack to stderr
                    time.sleep(1.0)
                    self.proc.kill()
                    err = self.proc.stderr.read().decode(errors="ignore")[-6000:]
                    raise AssertionError(f"{self.cmd[2:4]} did not exit within 60 s; its stacks:\n{err}")
                self.read(0.05)
        finally:
            os.close(self.master)
        return self.proc.returncode
