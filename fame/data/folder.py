"""A folder of numbered episode files, written atomically: the one place the kit decides where an episode file goes.

Every writer (Meta-World collection, the synthetic sets, teleoperation, deployment logs) opens its episodes here.
A file is written under `OUT/.partial/` and moved into place when it is closed, so `OUT/*.mcap` only ever holds
closed files. The process that owns a folder holds a lock on it (a second writer is refused, not interleaved); when
it takes the lock, files left in `.partial/` by a process that was killed are stale, and the one policy for them is:
keep them, out of the dataset, in `OUT/incomplete/` (a folder of its own: `--data OUT/incomplete --recover` reads
them), and say so.
"""

from __future__ import annotations

import fcntl
import logging
import os
import re
from pathlib import Path
from typing import Any

from fame.data.episode import EpisodeMeta, EpisodeWriter
from fame.errors import EpisodeError

log = logging.getLogger(__name__)

PARTIAL = ".partial"
INCOMPLETE = "incomplete"
_NAME = re.compile(r"^episode_(\d{4,})\.mcap$")
_LOCK = ".lock"


def episode_name(index: int) -> str:
    """The file name of episode `index`: episode_0000.mcap, ..."""
    return f"episode_{index:04d}.mcap"


class EpisodeFolder:
    """Numbered episodes in `out`: `open` a writer (under .partial/), then `finish` (moved into place) or `discard`.

    `owner=True` (one per folder at a time) locks the folder and moves stale partial files to `incomplete/`;
    worker processes of the owner pass `owner=False` and write the indices the owner hands them.
    """

    def __init__(self, out: str | Path, owner: bool = True) -> None:
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise EpisodeError(f"{self.out} is a file, not a folder of episodes: choose a folder (it is created)")
        self.partial = self.out / PARTIAL
        try:
            self.partial.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise EpisodeError(f"cannot create the episode folder {self.out}: {e}") from e
        self._lock: Any = None
        if owner:
            self._take_lock()
            self._keep_stale()

    # ------------------------------------------------------------------ ownership
    def _take_lock(self) -> None:
        lock = open(self.partial / _LOCK, "w")  # held for the folder's life: the kernel releases it if we die
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            raise EpisodeError(
                f"another process is writing episodes into {self.out}: wait for it to finish or choose another folder"
            ) from None
        self._lock = lock

    def _keep_stale(self) -> None:
        stale = sorted(self.partial.glob("*.mcap"))
        if not stale:
            return
        keep = self.out / INCOMPLETE
        keep.mkdir(exist_ok=True)
        for path in stale:
            target, n = keep / path.name, 1
            while target.exists():
                target, n = keep / f"{path.stem}-{n}.mcap", n + 1
            os.replace(path, target)
            log.warning(
                "%s was left unfinished by a process that was killed: kept as %s, outside the dataset (see it with "
                "`fame-teleop info %s`; train on it with --data %s --recover)",
                path.name,
                target,
                keep,
                keep,
            )

    def close(self) -> None:
        """Release the folder (the lock); idempotent."""
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def __enter__(self) -> EpisodeFolder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ numbering
    def path(self, index: int) -> Path:
        """Where episode `index` lives once closed."""
        return self.out / episode_name(index)

    def indices(self) -> list[int]:
        """The indices of the closed episodes in the folder, sorted."""
        return sorted(int(m.group(1)) for p in self.out.glob("episode_*.mcap") if (m := _NAME.match(p.name)))

    def next_index(self) -> int:
        """One past the highest episode in the folder (numbering continues across sessions)."""
        return max(self.indices(), default=-1) + 1

    # ------------------------------------------------------------------ writing
    def open(self, meta: EpisodeMeta, index: int | None = None, **writer_options: Any) -> tuple[EpisodeWriter, Path]:
        """A writer for episode `index` (default: the next free one) under .partial/, and the path it will get."""
        final = self.path(self.next_index() if index is None else index)
        if final.exists():
            raise EpisodeError(f"{final} exists already: an episode file is never overwritten")
        tmp = self.partial / final.name
        tmp.unlink(missing_ok=True)  # an attempt of this same index that this process abandoned
        return EpisodeWriter(tmp, meta, **writer_options), final

    @staticmethod
    def finish(writer: EpisodeWriter, final: Path, success: bool | None, complete: bool = True) -> Path:
        """Close the episode with its outcome and move it into place (atomically); returns its path."""
        writer.close(success=success, complete=complete)
        os.replace(writer.path, final)
        return final

    @staticmethod
    def discard(writer: EpisodeWriter) -> None:
        """Close and delete an episode that is not to be kept."""
        writer.close(success=None, complete=False)
        writer.path.unlink(missing_ok=True)
