"""Episodes as flat arrays, and the windowed diffusion-policy dataset over them (padding at episode edges)."""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from fame.contracts import delta_dims
from fame.data.episode import Episode, read_episodes
from fame.data.frames import recorded_view
from fame.data.normalize import MinMaxNormalizer
from fame.errors import DatasetError

log = logging.getLogger(__name__)


@dataclass
class EpisodeArrays:
    """One or more folders of episodes concatenated along time.

    images (N, H, W, 3) uint8 RGB, proprio (N, P) float32, actions (N, A) float32, episode_ends (E,) int64
    (exclusive end of each episode in the flat arrays), one metadata dict per episode; states (N, S) float32, the
    simulator's privileged state, when every episode recorded one (see `require_state`).
    """

    images: np.ndarray
    proprio: np.ndarray
    actions: np.ndarray
    episode_ends: np.ndarray
    meta: list[dict[str, Any]] = field(default_factory=list)
    num_incomplete: int = 0  # episodes used although they were cut short (recover=True)
    frame_size: tuple[int, int] | None = None  # (H, W) the frames were recorded at, before resizing; None if mixed
    states: np.ndarray | None = None
    state_source: str = ""  # which privileged state (the episodes' extra.state.source)
    without_state: list[str] = field(default_factory=list)  # episodes that recorded no state (then states is None)

    @property
    def num_frames(self) -> int:
        """Frames in all episodes together."""
        return len(self.actions)

    @property
    def num_episodes(self) -> int:
        """How many episodes."""
        return len(self.episode_ends)

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the images."""
        return int(self.images.shape[1]), int(self.images.shape[2])

    def require_state(self) -> np.ndarray:
        """The privileged states (N, S), or a DatasetError saying which episodes lack them and why that matters."""
        if self.states is None:
            some = ", ".join(self.without_state[:3]) + (" ..." if len(self.without_state) > 3 else "")
            raise DatasetError(
                f"{len(self.without_state)} of {self.num_episodes} episodes recorded no simulator state (e.g. {some}), "
                "so a state policy cannot train on them (they are not zero-filled): record them again with this "
                "fame-kit on the mock (fame-teleop record / twin) or in Meta-World (fame-train collect)"
            )
        return self.states

    def episode_slices(self) -> list[slice]:
        """Each episode's slice of the flat arrays."""
        starts = np.concatenate([[0], self.episode_ends[:-1]])
        return [slice(int(s), int(e)) for s, e in zip(starts, self.episode_ends)]

    def content_hash(self) -> str:
        """Digest of everything a cached feature depends on in the data (the images, in order, with episode bounds)."""
        h = hashlib.blake2b(digest_size=16)
        h.update(np.ascontiguousarray(self.episode_ends).tobytes())
        h.update(str(self.images.shape).encode())
        h.update(np.ascontiguousarray(self.images).tobytes())
        return h.hexdigest()

    @classmethod
    def from_episodes(cls, episodes: Sequence[Episode], image_size: tuple[int, int] | None = None) -> EpisodeArrays:
        """Concatenate episodes; images become what a policy of `image_size` (H, W) sees (fame.data.frames)."""
        if not episodes:
            raise DatasetError("no episodes to build a dataset from")
        for what, dims in (
            ("action", {ep.actions.shape[1] for ep in episodes}),
            ("proprio", {ep.proprio.shape[1] for ep in episodes}),
        ):
            if len(dims) > 1:
                raise DatasetError(
                    f"episodes disagree on the {what} size ({sorted(dims)}): train on one kind at a time"
                )
        images, proprio, actions, meta = [], [], [], []
        without = [str(ep.path) for ep in episodes if ep.state is None]
        sources = {str((ep.meta.extra.get("state") or {}).get("source", "")) for ep in episodes}
        states = None
        if not without:
            sizes = {ep.state.shape[1] for ep in episodes}
            if len(sizes) > 1 or len(sources) > 1:
                raise DatasetError(
                    f"episodes disagree on their simulator state (sizes {sorted(sizes)}, sources {sorted(sources)}): "
                    "train on one kind at a time"
                )
            states = np.concatenate([ep.state.astype(np.float32) for ep in episodes])
        recorded = {tuple(int(v) for v in ep.images.shape[1:3]) for ep in episodes}
        for ep in episodes:
            images.append(ep.images if image_size is None else recorded_view(ep.images, tuple(image_size)))
            proprio.append(ep.proprio.astype(np.float32))
            actions.append(ep.actions.astype(np.float32))
            meta.append({"path": str(ep.path), **ep.meta.__dict__})
        sizes = {im.shape[1:3] for im in images}
        if len(sizes) > 1:
            raise DatasetError(f"episodes have different image sizes {sorted(sizes)}: pass image_size to resize them")
        return cls(
            images=np.concatenate(images),
            proprio=np.concatenate(proprio),
            actions=np.concatenate(actions),
            episode_ends=np.cumsum([len(a) for a in actions]).astype(np.int64),
            meta=meta,
            num_incomplete=sum(not ep.complete for ep in episodes),
            frame_size=recorded.pop() if len(recorded) == 1 else None,
            states=states,
            state_source=sources.pop() if states is not None else "",
            without_state=without,
        )

    @classmethod
    def load(
        cls,
        folders: str | Path | Sequence[str | Path],
        image_size: tuple[int, int] | None = None,
        recover: bool = False,
    ) -> EpisodeArrays:
        """Read every episode in one folder or several.

        Episodes that were cut short (a crash, Ctrl-C, a truncated copy) are refused unless `recover`, and then
        used with a warning each: a partial demonstration can teach the policy to stop half way.
        """
        if isinstance(folders, str | Path):
            folders = [folders]
        episodes = [ep for folder in folders for ep in read_episodes(folder, recover=recover)]
        incomplete = [str(ep.path) for ep in episodes if not ep.complete]
        if incomplete and not recover:
            raise DatasetError(
                f"{len(incomplete)} episode(s) were not closed as complete, e.g. {incomplete[0]}: delete them, or "
                "pass --recover (recover=True) to train on them anyway"
            )
        for ep in episodes:
            if ep.problems or not ep.complete:
                log.warning("%s: %s", ep.path, "; ".join(ep.problems) or "incomplete episode")
        return cls.from_episodes(episodes, image_size)


class SequenceDataset(Dataset):
    """Training windows as in diffusion policy: T_obs observations and the T_pred actions starting with the first.

    Windows start up to T_obs - 1 steps before an episode and end up to T_action - 1 steps after it; indices past
    the edges repeat the edge observation. Padded actions hold still: the deltas in `hold_dims` (default: all but
    the gripper) are zero
    (repeating the last delta would teach the policy to keep moving after the task ends) and the rest (the gripper)
    repeat the edge value.

    Each item: "proprio" (T_obs, P) and "action" (T_pred, A), normalised to [-1, 1], plus either "image"
    (T_obs, 3, H, W) uint8 or, when `features` (N, D) are given, "feature" (T_obs, D) float32 (neither with
    `images=False`); "state" (T_obs, S) normalised, when `state_norm` is given; and each of `frame_extras` (per-frame
    arrays (N, ...), e.g. a teacher's targets) at the observed frames (T_obs, ...).
    """

    def __init__(
        self,
        data: EpisodeArrays,
        obs_horizon: int,
        pred_horizon: int,
        action_horizon: int,
        action_norm: MinMaxNormalizer,
        proprio_norm: MinMaxNormalizer,
        features: torch.Tensor | None = None,
        hold_dims: Sequence[int] | None = None,
        frame_extras: dict[str, torch.Tensor] | None = None,
        state_norm: MinMaxNormalizer | None = None,
        images: bool = True,
    ) -> None:
        if features is not None and len(features) != data.num_frames:
            raise DatasetError(f"{len(features)} cached features for {data.num_frames} frames: the cache is stale")
        self.data = data
        self.obs_horizon, self.pred_horizon = obs_horizon, pred_horizon
        self.features = features
        self.frame_extras = frame_extras or {}
        for key, values in self.frame_extras.items():
            if len(values) != data.num_frames:
                raise DatasetError(f"{key}: {len(values)} values for {data.num_frames} frames")
        self.hold_dims = delta_dims(data.actions.shape[1]) if hold_dims is None else list(hold_dims)
        self.actions = action_norm.normalize(data.actions)
        self.proprio = proprio_norm.normalize(data.proprio)
        self.states = state_norm.normalize(data.require_state()) if state_norm is not None else None
        self.images = images
        # The normalised value of a held (zero) delta, per dimension.
        self.hold_value = action_norm.normalize(np.zeros(data.actions.shape[1], np.float32))
        pad_before, pad_after = obs_horizon - 1, action_horizon - 1
        windows = []
        for sl in data.episode_slices():
            length = sl.stop - sl.start
            last_start = max(length - pred_horizon + pad_after, -pad_before)
            windows += [(sl.start, length, s) for s in range(-pad_before, last_start + 1)]
        self.windows = np.asarray(windows, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        ep_start, length, start = (int(v) for v in self.windows[i])
        steps = start + np.arange(self.pred_horizon)
        clipped = ep_start + np.clip(steps, 0, length - 1)
        action = self.actions[clipped].copy()
        outside = (steps < 0) | (steps >= length)
        if outside.any():
            action[np.ix_(outside, self.hold_dims)] = self.hold_value[self.hold_dims]
        obs = clipped[: self.obs_horizon]
        item = {"proprio": torch.from_numpy(self.proprio[obs]), "action": torch.from_numpy(action)}
        if self.states is not None:
            item["state"] = torch.from_numpy(self.states[obs])
        if self.features is not None:
            item["feature"] = self.features[torch.from_numpy(obs)]
        elif self.images:
            item["image"] = torch.from_numpy(self.data.images[obs]).permute(0, 3, 1, 2).contiguous()
        for key, values in self.frame_extras.items():
            item[key] = values[torch.from_numpy(obs)]
        return item
