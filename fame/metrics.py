"""Offline measures of a policy on recorded episodes: action error against the expert, and mean gate weights."""

from __future__ import annotations

import numpy as np
import torch

from fame.data.dataset import EpisodeArrays, SequenceDataset
from fame.models.policy import DiffusionPolicy


def _windows(
    policy: DiffusionPolicy, data: EpisodeArrays, max_windows: int, seed: int
) -> tuple[SequenceDataset, np.ndarray]:
    c = policy.config
    ds = SequenceDataset(data, c.obs_horizon, c.pred_horizon, c.action_horizon, policy.action_norm, policy.proprio_norm)
    rng = np.random.default_rng(seed)
    idx = np.arange(len(ds)) if len(ds) <= max_windows else np.sort(rng.choice(len(ds), max_windows, replace=False))
    return ds, idx


@torch.no_grad()
def action_error(
    policy: DiffusionPolicy,
    data: EpisodeArrays,
    max_windows: int = 256,
    batch_size: int = 64,
    seed: int = 0,
    dims: tuple[int, ...] = (0, 1, 2),
) -> float:
    """Mean absolute error (real units) of the first predicted action against the expert's, over sampled windows.

    `dims` picks the action entries compared; by default the position change (metres per step).
    """
    ds, idx = _windows(policy, data, max_windows, seed)
    device = next(policy.head.parameters()).device
    gen = torch.Generator(device=device).manual_seed(seed)
    errors = []
    t_obs = policy.config.obs_horizon
    for i in range(0, len(idx), batch_size):
        items = [ds[int(j)] for j in idx[i : i + batch_size]]
        images = torch.stack([it["image"] for it in items]).to(device)
        proprio = policy.proprio_norm.unnormalize(torch.stack([it["proprio"] for it in items])).to(device)
        expert = policy.action_norm.unnormalize(torch.stack([it["action"] for it in items]))[:, t_obs - 1]
        pred = policy.predict_action({"image": images, "proprio": proprio}, generator=gen)[:, 0].cpu()
        errors.append((pred - expert)[:, list(dims)].abs().mean(dim=-1))
    return float(torch.cat(errors).mean())


@torch.no_grad()
def mean_gate_weights(policy: DiffusionPolicy, data: EpisodeArrays, batch_size: int = 128) -> np.ndarray:
    """Gate weights (K,) averaged over every frame of `data`."""
    device = next(policy.head.parameters()).device
    total = torch.zeros(len(policy.config.factors))
    for i in range(0, data.num_frames, batch_size):
        images = torch.from_numpy(data.images[i : i + batch_size]).permute(0, 3, 1, 2)[:, None].to(device)
        total += policy.gate_weights(policy.encode(images)).reshape(-1, len(total)).sum(0).cpu()
    return (total / data.num_frames).numpy()
