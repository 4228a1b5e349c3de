"""A benchmark run in steps that resumes: OUT/protocol.json holds its settings (a run of other settings in the same
folder is refused) and OUT/timings.json the steps it finished, which a rerun skips."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from fame.errors import ConfigError
from fame.pipeline import StepTimings


def differing_keys(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The keys, of either dict, whose values differ (a missing key differs from any value but None)."""
    return sorted(k for k in {*a, *b} if a.get(k) != b.get(k))


class ResumableRun:
    """OUT, its protocol (a dataclass) checked against the one saved there, and `step` to run each step once."""

    def __init__(self, out: str | Path, protocol: Any) -> None:
        self.out = Path(out)
        self.p = protocol
        self.out.mkdir(parents=True, exist_ok=True)
        saved = self.out / "protocol.json"
        mine = json.loads(json.dumps(asdict(protocol)))
        theirs = json.loads(saved.read_text()) if saved.is_file() else mine
        if theirs != mine:
            raise ConfigError(
                f"{self.out} holds a run of other settings ({saved}; they differ in "
                f"{', '.join(differing_keys(theirs, mine))}): rerun "
                "with the same ones to resume, or choose another --out"
            )
        saved.write_text(json.dumps(mine, indent=2))
        self.timed = StepTimings(self.out)

    def step(self, name: str, fn: Callable[[], Any]) -> None:
        """Run a step unless it finished before (timings.json has it)."""
        if name in self.timed.steps:
            print(f"[done] {name} ({self.timed.steps[name]:.0f} s)", flush=True)
            return
        print(f"[....] {name}", flush=True)
        t0 = time.perf_counter()
        with self.timed(name):
            fn()
        print(f"[done] {name} ({time.perf_counter() - t0:.0f} s)", flush=True)
