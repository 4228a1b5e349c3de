"""`fame-teleop info` and contact sheets: a table of a folder's episodes with the problems found, and frame grids."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fame.data.episode import read_episode
from fame.data.folder import INCOMPLETE
from fame.errors import EpisodeError


@dataclass
class EpisodeSummary:
    """One row of `fame-teleop info`."""

    name: str
    steps: int = 0
    duration: float = 0.0
    rate: float = 0.0  # measured from the frame stamps
    declared_rate: float = 0.0
    success: bool | None = None
    complete: bool = False
    factors: dict[str, Any] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)


def summarise(path: Path, rate_tolerance: float = 0.1) -> EpisodeSummary:
    """Read one episode as far as it goes (a truncated file is read up to its cut) and note what is wrong with it."""
    s = EpisodeSummary(path.name)
    try:
        ep = read_episode(path, recover=True, decode_images=False)
    except EpisodeError as e:
        s.problems.append(f"unreadable: {e}")
        return s
    s.steps, s.complete, s.success = len(ep), ep.complete, ep.meta.success
    s.declared_rate, s.factors = ep.meta.rate_hz, ep.meta.factors
    s.problems += ep.problems
    if not ep.complete:
        s.problems.append("incomplete (interrupted or truncated)")
    if len(ep) >= 2:
        t = ep.timestamps.astype(np.float64) / 1e9
        s.duration = float(t[-1] - t[0])
        s.rate = (len(ep) - 1) / s.duration if s.duration > 0 else 0.0
        if s.declared_rate and abs(s.rate - s.declared_rate) > rate_tolerance * s.declared_rate:
            s.problems.append(f"rate {s.rate:.2f} Hz differs from the declared {s.declared_rate:g} Hz")
        gaps = np.diff(t)
        if s.declared_rate and np.any(gaps > 2.0 / s.declared_rate):
            s.problems.append(
                f"{int(np.sum(gaps > 2.0 / s.declared_rate))} gaps over two periods (max {gaps.max():.2f} s)"
            )
    elif len(ep) < 2:
        s.problems.append("fewer than 2 frames")
    return s


def incomplete_note(folder: str | Path) -> str | None:
    """A line about the unfinished files a killed session left (kept in FOLDER/incomplete/), or None."""
    kept = sorted((Path(folder) / INCOMPLETE).glob("*.mcap"))
    if not kept:
        return None
    return (
        f"{len(kept)} unfinished episode file(s) left by a killed session in {Path(folder) / INCOMPLETE}/ (not part "
        "of the dataset; read them with --recover, or delete them)"
    )


def summarise_folder(folder: str | Path) -> list[EpisodeSummary]:
    """One summary row per episode file in `folder`, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise EpisodeError(f"{folder} is not a folder of episodes")
    return [summarise(p) for p in sorted(folder.glob("*.mcap"))]


def _short(factors: dict[str, Any]) -> str:
    parts = []
    for name, v in factors.items():
        if isinstance(v, dict):
            inner = ",".join(
                f"{k}={x:.3g}" if isinstance(x, float) else f"{k}={x}" for k, x in v.items() if k != "target"
            )
            parts.append(f"{name}({inner})")
        else:
            parts.append(f"{name}={v}")
    return "; ".join(parts) or "-"


def format_table(rows: list[EpisodeSummary]) -> str:
    """The rows as a markdown table, then totals."""
    out = ["| episode | steps | seconds | rate Hz | success | complete | factors | problems |", "|---" * 8 + "|"]
    for r in rows:
        success = "-" if r.success is None else ("yes" if r.success else "no")
        out.append(
            f"| {r.name} | {r.steps} | {r.duration:.1f} | {r.rate:.2f} | {success} | {'yes' if r.complete else 'NO'} "
            f"| {_short(r.factors)} | {'; '.join(r.problems) or 'ok'} |"
        )
    bad = sum(bool(r.problems) for r in rows)
    ok = sum(r.success is True for r in rows)
    out.append(f"\n{len(rows)} episodes, {ok} successful, {bad} with problems, {sum(r.steps for r in rows)} frames")
    return "\n".join(out)


def contact_sheet(path: str | Path, out: str | Path, frames: int = 12, columns: int = 4) -> Path:
    """A PNG grid of `frames` evenly spaced frames of one episode, each labelled with its index and time."""
    ep = read_episode(path, recover=True)
    if len(ep) == 0:
        raise EpisodeError(f"{path} has no frames to show")
    idx = np.unique(np.linspace(0, len(ep) - 1, min(frames, len(ep))).round().astype(int))
    t0 = ep.timestamps[0]
    tiles = []
    for i in idx:
        tile = cv2.cvtColor(ep.images[i], cv2.COLOR_RGB2BGR)
        label = f"{i} {(ep.timestamps[i] - t0) / 1e9:.1f}s"
        cv2.putText(tile, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[r : r + columns]) for r in range(0, len(tiles), columns)]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), np.vstack(rows)):
        raise EpisodeError(f"could not write {out}")
    return out


def foxglove_note(folder: str | Path) -> str:
    """Write a Foxglove layout matched to the folder's episodes (gate weights, action size) beside them, and say how
    to open an episode with it."""
    from teleop.foxglove import LAYOUT_FILE, SHIPPED_EXPERTS, how_to_open, shipped_layout, write_layout

    folder = Path(folder)
    paths = sorted(folder.glob("*.mcap"))
    if not paths:
        raise EpisodeError(f"{folder} has no episode files (*.mcap) to open in Foxglove")
    experts, action_dim = SHIPPED_EXPERTS, 4
    for p in paths:
        try:
            ep = read_episode(p, recover=True, decode_images=False)
        except EpisodeError:
            continue
        action_dim = max(action_dim, ep.actions.shape[1])
        if ep.gate_weights is not None:
            experts = ep.gate_weights.shape[1]
            break
        if ep.meta.robot not in ("mock-xarm6", "xarm6") or "policy" not in ep.meta.extra:
            break  # recordings carry no gate weights: one look is enough
    try:
        out = write_layout(folder / LAYOUT_FILE, experts, min(action_dim, 5))
    except OSError as e:
        raise EpisodeError(
            f"cannot write the layout into {folder} ({e}); the kit's default is {shipped_layout()}"
        ) from e
    return (
        how_to_open(paths[0], out)
        + f"\n  (this layout plots {experts} gate weights and {min(action_dim, 5)} action entries; the kit's default "
        f"layout is {shipped_layout()})"
    )
