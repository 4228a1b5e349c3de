"""JSON files from outside the kit's own writers (a foreign dataset, a hand-edited board): read, then checked key by
key before use, each refusal naming the file, the key, what is there and what was expected."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

from fame.errors import FameError

NUMBER = (int, float)  # bool is not a number here, though Python's bool is an int
_REQUIRED = object()
_NAMES = {dict: "an object", list: "a list", str: "a string", int: "an integer", float: "a number", bool: "a boolean",
          type(None): "null"}  # fmt: skip


def describe(value: Any) -> str:
    """A JSON value as a message shows it: `7 (a number)`, `a list of 3 items`, `null`."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"{str(value).lower()} (a boolean)"
    if isinstance(value, NUMBER):
        return f"{value!r} (a number)"
    if isinstance(value, str):
        return f"{json.dumps(value[:40] + ('...' if len(value) > 40 else ''))} (a string)"
    if isinstance(value, list):
        return f"a list of {len(value)} items"
    if isinstance(value, dict):
        return "an object" if value else "an empty object"
    return type(value).__name__


def is_kind(value: Any, kind: type | tuple[type, ...]) -> bool:
    """isinstance, except that a boolean is not an int or float unless `kind` names bool."""
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) and bool not in kinds:
        return False
    return isinstance(value, kinds)


def load(path: str | Path, error: type[FameError], hint: str = "") -> Any:
    """The JSON value in `path`; `error` naming the file where it cannot be read or is not JSON (`hint`: what to do)."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{path}: cannot read it ({e}){hint}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{path}: not valid JSON ({e}){hint}") from None


@dataclass(frozen=True)
class Where:
    """A place in a JSON file (the file, the keys down to a value) and the error a bad value there raises; `hint`
    ends every message with what to do. An empty `file`: a document whose reader names its file itself."""

    file: str | Path
    error: type[FameError]
    hint: str = ""
    keys: tuple[str | int, ...] = ()

    def __truediv__(self, key: str | int) -> Where:
        return Where(self.file, self.error, self.hint, (*self.keys, key))

    def __str__(self) -> str:
        if not self.keys:
            return f"{self.file}"
        first, *rest = self.keys
        return (f"{self.file}: " if str(self.file) else "") + f"{first}" + "".join(f"[{json.dumps(k)}]" for k in rest)

    def fail(self, problem: str) -> NoReturn:
        """Raise this place's error: `<file>: <keys> <problem>; <hint>`."""
        raise self.error(f"{self} {problem}" + (f"; {self.hint}" if self.hint else ""))

    def check(self, value: Any, kind: type | tuple[type, ...], want: str | None = None) -> Any:
        """`value` when it is a `kind`; else this place's error saying what it is and `want` (default: the kind)."""
        if not is_kind(value, kind):
            kinds = kind if isinstance(kind, tuple) else (kind,)
            what = " or ".join(_NAMES.get(k, k.__name__) for k in kinds)
            self.fail(f"{'is' if self.keys else 'holds'} {describe(value)}, not {want or what}")
        return value

    def get(self, doc: dict[str, Any], key: str, kind: type | tuple[type, ...], want: str | None = None,
            default: Any = _REQUIRED) -> Any:  # fmt: skip
        """doc[key] checked to be a `kind`; `default` where the key may be absent (else its absence is refused)."""
        if key not in doc:
            if default is _REQUIRED:
                (self / key).fail(f"is missing ({want or 'required'})")
            return default
        return (self / key).check(doc[key], kind, want)


def load_object(path: str | Path, error: type[FameError], want: str = "an object", hint: str = "") -> dict[str, Any]:
    """The JSON object in `path`, refused (naming the file) where it is unreadable, not JSON or another JSON value."""
    where = Where(path, error, hint)
    return where.check(load(path, error, f"; {hint}" if hint else ""), dict, want)
