"""Distillation data: frames of any episode folders (sim datasets, robot demos) in the student's and the teacher's view,
a split into training and held-out frames by episode, and the teacher's targets for them (cached)."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from distill.teacher import TeacherFeatures
from fame.data.dataset import EpisodeArrays
from fame.errors import DatasetError
from fame.features import cached_features


@dataclass
class FrameSet:
    """One folder's frames: the student's view (N, h, w, 3) uint8, the teacher's targets f (N, D), and which frames
    belong to held-out episodes (N,) bool."""

    name: str
    folder: Path
    images: np.ndarray
    targets: torch.Tensor
    held_out: np.ndarray
    episodes: int
    episode_of: np.ndarray  # (N,) the episode index of each frame within the folder
    content_hash: str
    frame_size: tuple[int, int] | None = None  # (H, W) the folder's frames were recorded at (None: several)
    teacher_view: EpisodeArrays | None = None  # the frames as the teacher sees them, until the targets are attached

    @property
    def train_frames(self) -> int:
        """How many frames the student trains on."""
        return int((~self.held_out).sum())


def held_out_episodes(num_episodes: int, fraction: float, seed: int) -> np.ndarray:
    """Which episodes (E,) bool are held out: round(fraction * E), at least one when there are two or more."""
    if num_episodes < 2 or fraction <= 0:
        return np.zeros(num_episodes, bool)
    k = min(num_episodes - 1, max(1, round(fraction * num_episodes)))
    chosen = np.random.default_rng(seed).choice(num_episodes, size=k, replace=False)
    out = np.zeros(num_episodes, bool)
    out[chosen] = True
    return out


def load_frame_sets(
    folders: list[str | Path],
    student_size: tuple[int, int],
    teacher_size: tuple[int, int],
    held_out: float,
    seed: int,
    recover: bool = False,
) -> list[FrameSet]:
    """Every folder's frames in the student's view, split by episode; the teacher's view waits in `teacher_view`
    for attach_targets (so what a run trains on is known, and hashed, before any target is computed)."""
    if not folders:
        raise DatasetError("name at least one folder of episodes to distil on (--data DIR ...)")
    sets = []
    for i, folder in enumerate(folders):
        folder = Path(folder)
        student_view = EpisodeArrays.load(folder, image_size=student_size, recover=recover)
        teacher_view = EpisodeArrays.load(folder, image_size=teacher_size, recover=recover)
        bounds = student_view.episode_slices()
        episode_of = np.concatenate([np.full(s.stop - s.start, k) for k, s in enumerate(bounds)])
        held = held_out_episodes(len(bounds), held_out, seed + i)[episode_of]
        name = folder.name if folder.name not in [s.name for s in sets] else f"{folder.parent.name}/{folder.name}"
        sets.append(
            FrameSet(
                name,
                folder,
                student_view.images,
                torch.zeros(0),
                held,
                len(bounds),
                episode_of,
                student_view.content_hash(),
                student_view.frame_size,
                teacher_view,
            )
        )
    return sets


def attach_targets(
    sets: list[FrameSet],
    teacher: TeacherFeatures,
    cache_dir: str | None,
    device: torch.device | str = "cpu",
    progress: bool = True,
    write: bool = True,
) -> list[FrameSet]:
    """The teacher's targets of every set's frames, from the feature cache or computed (and stored when `write`)."""
    for s in sets:
        s.targets = cached_features(teacher, s.teacher_view, cache_dir, device, progress=progress, write=write)
        s.teacher_view = None  # the images are no longer needed
    return sets


def data_hash(sets: list[FrameSet]) -> str:
    """One digest of every folder's content, in order (what a resumed distillation must agree with)."""
    h = hashlib.blake2b(digest_size=16)
    for s in sets:
        h.update(s.content_hash.encode())
    return h.hexdigest()


class FrameDataset(Dataset):
    """Training frames of several FrameSets: {"image": (3, h, w) uint8, "target": (D,) float32}."""

    def __init__(self, sets: list[FrameSet], held_out: bool = False) -> None:
        keep = [s.held_out if held_out else ~s.held_out for s in sets]
        self.images = np.concatenate([s.images[k] for s, k in zip(sets, keep)])
        self.targets = torch.cat([s.targets[torch.from_numpy(k)] for s, k in zip(sets, keep)])
        if len(self.images) == 0:
            raise DatasetError(
                f"no {'held-out' if held_out else 'training'} frames: give more episodes (each folder keeps "
                "whole episodes on one side of the split)"
            )

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"image": torch.from_numpy(self.images[i]).permute(2, 0, 1).contiguous(), "target": self.targets[i]}
