"""Ctrl-C outside a kit command's own handling (while it imports, parses, exits) ends it quietly with status 130.

Imported first, before anything heavy, by every command's entry module (`fame/cli.py`, `deploy/__init__.py`,
`teleop/cli.py`, `distill/cli.py`, `calib/cli.py`). It acts only in a process that runs a kit command (its console
script, or `python -m PACKAGE.cli`), never in a library use or a test process. While the command runs
(`fame.cliutil.guarded`), Ctrl-C raises KeyboardInterrupt as usual and the command says what it kept. A command's
spawned worker (Meta-World evaluation, collection) ends silently at Ctrl-C unless its pool says otherwise.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

PROGRAMS = {
    "fame.cli": "fame-train",
    "deploy.cli": "fame-deploy",
    "teleop.cli": "fame-teleop",
    "distill.cli": "fame-distill",
    "calib.cli": "fame-calib",
}
INTERRUPTED = 130  # the shell's status for a program ended by SIGINT (128 + 2)


def program_name() -> str | None:
    """The kit command this process runs (e.g. `fame-deploy`), or None where it is not one (or is its worker)."""
    if _is_worker():
        return None  # a command's worker: its parent reports the interrupt
    module = _module_run()
    if module is not None:  # python -m deploy.cli (or another module: not a kit command)
        return PROGRAMS.get(module)
    name = os.path.basename(sys.argv[0]) if sys.argv else ""
    return name if name in PROGRAMS.values() else None  # the console script .venv/bin/fame-deploy


def _is_worker() -> bool:
    """Whether this is a multiprocessing worker: started by spawn or forkserver (whose command line says so; while
    the worker imports its parent's main module, parent_process() is not set yet), or run by one."""
    if "--multiprocessing-fork" in getattr(sys, "orig_argv", []):
        return True
    mp = sys.modules.get("multiprocessing")
    return mp is not None and mp.parent_process() is not None


def worker_of() -> str | None:
    """The kit command whose worker process this is (multiprocessing's spawn re-imports the command's module in each
    worker, and gives it the command's sys.argv), or None."""
    if not _is_worker() or not sys.argv:
        return None
    name = os.path.basename(sys.argv[0])
    if name in PROGRAMS.values():  # the parent ran the console script
        return name
    root = Path(__file__).resolve().parents[1]  # the parent ran python -m PACKAGE.cli: argv[0] is that file
    files = {root.joinpath(*m.split(".")).with_suffix(".py"): prog for m, prog in PROGRAMS.items()}
    with contextlib.suppress(OSError):
        return files.get(Path(sys.argv[0]).resolve())
    return None


def _module_run() -> str | None:
    """MODULE where this interpreter was started as `python [options] -m MODULE ...`, else None.

    Read from the interpreter's own command line: while `-m` imports the module's package (deploy/__init__.py),
    sys.argv[0] is still "-m" and __main__ is not the module yet.
    """
    args = list(getattr(sys, "orig_argv", []))[1:]
    i = 0
    while i < len(args):
        arg = args[i]
        if arg == "-m":
            return args[i + 1] if i + 1 < len(args) else None
        if arg.startswith("-m"):
            return arg[2:]
        if arg in ("-X", "-W", "--check-hash-based-pycs"):  # an option and its value
            i += 2
            continue
        if arg == "-" or not arg.startswith("-") or arg.startswith("-c"):  # a script, stdin or -c: not -m
            return None
        i += 1
    return None


_program = program_name()
_note = "interrupted while starting; nothing was done"


def _exit_silently(signum: int, frame: Any) -> None:
    """Ctrl-C in a command's worker: exit at once, without a word (the command's own process says what it kept)."""
    os._exit(INTERRUPTED)


def _exit_quietly(signum: int, frame: Any) -> None:
    """Ctrl-C before or after the command's own handling: one line, then exit 130 (nothing to save or close)."""
    with contextlib.suppress(Exception):
        sys.stdout.flush()
        sys.stderr.write(f"\n{_program}: {_note}\n")
        sys.stderr.flush()
    os._exit(INTERRUPTED)  # not SystemExit: a half-done import or a library's `except BaseException` cannot stop it


@contextlib.contextmanager
def command_running() -> Iterator[None]:
    """Inside: Ctrl-C raises KeyboardInterrupt, for the command to handle and say what it kept; after it, Ctrl-C
    exits quietly again (the command has ended). Does nothing outside a kit command's process."""
    global _note
    ours = signal.getsignal(signal.SIGINT) is _exit_quietly
    if ours:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if ours:
            _note = "interrupted while exiting; the command had ended"
            signal.signal(signal.SIGINT, _exit_quietly)


if _program is not None:
    # Unconditionally, as deploy.session.end_like_ctrl_c does: Ctrl-C ends a command even where it was started with
    # SIGINT ignored (a script's background job). Only the main thread may set a handler.
    with contextlib.suppress(ValueError):
        signal.signal(signal.SIGINT, _exit_quietly)
elif worker_of() is not None and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
    # A worker ends silently, not with a KeyboardInterrupt traceback of its own; a pool's initializer may still
    # decide otherwise (fame.sim.collect's ignore Ctrl-C: the parent terminates them).
    with contextlib.suppress(ValueError):
        signal.signal(signal.SIGINT, _exit_silently)
