"""What every fame-kit command does around its work: the kit's errors and Ctrl-C as one-line messages and exit codes."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from typing import Any


def default(cls: type, name: str) -> Any:
    """The default of dataclass `cls`'s field `name`: what a command-line option uses, so it is written once."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise TypeError(f"{cls.__name__}.{name} has no default")


def guarded(prog: str, run: Callable[[], int], interrupted: str = "interrupted") -> int:
    """run(), with a FameError printed as `prog: error: ...` (exit 2) and Ctrl-C as `prog: interrupted` (130)."""
    from fame.errors import FameError

    try:
        return run()
    except FameError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\n{prog}: {interrupted}", file=sys.stderr)
        return 130
