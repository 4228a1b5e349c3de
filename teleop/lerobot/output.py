"""The folder an export or import writes: staged beside its place and moved in at the end, never over its input."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from fame.errors import InteropError


@contextmanager
def staged(out: Path, source: Path, overwrite: bool, kind: str, is_kind: Callable[[Path], bool]) -> Iterator[Path]:
    """Yield OUT.partial/ to write into; on success it replaces `out`, on any error or Ctrl-C it is removed.

    `--overwrite` replaces only a folder that `is_kind` recognises (a `kind`), and never the input or a folder that
    holds it or lies inside it.
    """
    o, s = out.resolve(), source.resolve()
    if o == s or s in o.parents or o in s.parents:
        raise InteropError(f"{out} overlaps the input {source}; write the {kind} somewhere else")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if not overwrite:
            raise InteropError(f"{out} exists and is not empty; pass --overwrite or choose another folder")
        if not out.is_dir() or not is_kind(out):
            raise InteropError(f"--overwrite replaces only a {kind}, and {out} is not one: choose another folder")
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
