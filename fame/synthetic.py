"""A synthetic reaching task with image-space factor variations, for the demo and the tests (no simulator needed).

A point end effector moves in the plane towards a target disc drawn in the image; the expert action is a capped
step towards the target and the gripper closes on arrival. The factors are stand-ins of the paper's, applied to
the picture: lighting (brightness and tint), colour (the target's), texture (background stripes) and camera (an
image shift and zoom). Real factors on MuJoCo models live in fame/factors/.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fame.contracts import POLICY_RATE_HZ
from fame.data.episode import EpisodeMeta
from fame.data.folder import EpisodeFolder
from fame.errors import ConfigError

SYNTHETIC_FACTORS = ("lighting", "colour", "texture", "camera")
_WORKSPACE = 0.1  # metres: targets and starts lie in [-0.1, 0.1]^2


@dataclass
class SyntheticConfig:
    """Sizes of the synthetic task."""

    image_size: tuple[int, int] = (56, 56)
    episodes: int = 8  # per dataset
    max_steps: int = 60
    step_cap: float = 0.006  # metres per policy step: episodes of 10-40 steps
    rate_hz: float = POLICY_RATE_HZ


def sample_factors(rng: np.random.Generator, factors: tuple[str, ...]) -> dict[str, float | list[float]]:
    """Random values for the named factors; the others stay at the standard setting."""
    values: dict[str, float | list[float]] = {}
    for name in factors:
        if name == "lighting":
            values[name] = [float(rng.uniform(0.4, 1.4)), float(rng.uniform(-40, 40))]  # brightness, tint
        elif name == "colour":
            values[name] = [float(v) for v in rng.uniform(40, 255, size=3)]
        elif name == "texture":
            values[name] = [float(rng.uniform(3, 12)), float(rng.uniform(0, np.pi))]  # stripe period, angle
        elif name == "camera":
            values[name] = [float(v) for v in rng.uniform(-0.15, 0.15, size=2)] + [float(rng.uniform(0.85, 1.15))]
        else:
            raise ConfigError(f"unknown synthetic factor {name!r}; choose from {SYNTHETIC_FACTORS}")
    return values


def render(target: np.ndarray, ee: np.ndarray, factors: dict, size: tuple[int, int]) -> np.ndarray:
    """Picture (H, W, 3) uint8 RGB of the target disc and the end effector under the factor values."""
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    image = np.full((h, w, 3), 90.0, np.float32)
    if "texture" in factors:
        period, angle = factors["texture"]
        stripes = np.sin((xx * np.cos(angle) + yy * np.sin(angle)) * 2 * np.pi / period)
        image += 35.0 * stripes[..., None]
    shift_x, shift_y, zoom = factors.get("camera", [0.0, 0.0, 1.0])

    def to_px(p: np.ndarray) -> tuple[float, float]:
        u = (p[0] / _WORKSPACE * 0.4 * zoom + 0.5 + shift_x) * w
        v = (p[1] / _WORKSPACE * 0.4 * zoom + 0.5 + shift_y) * h
        return u, v

    colour = np.asarray(factors.get("colour", [230.0, 60.0, 40.0]), np.float32)
    u, v = to_px(target)
    image[(xx - u) ** 2 + (yy - v) ** 2 <= (0.09 * w * zoom) ** 2] = colour
    u, v = to_px(ee)
    image[(np.abs(xx - u) <= 0.04 * w) & (np.abs(yy - v) <= 0.04 * h)] = (40.0, 200.0, 255.0)
    if "lighting" in factors:
        gain, tint = factors["lighting"]
        image = image * gain + np.asarray([tint, 0.0, -tint], np.float32)
    return np.clip(image, 0, 255).astype(np.uint8)


def write_episode(
    folder: EpisodeFolder, index: int, rng: np.random.Generator, factors: tuple[str, ...], cfg: SyntheticConfig
) -> int:
    """Roll out the expert once with fresh factor values into episode `index` of `folder`; returns its length."""
    values = sample_factors(rng, factors)
    target = rng.uniform(-_WORKSPACE, _WORKSPACE, size=2)
    ee = rng.uniform(-_WORKSPACE, _WORKSPACE, size=2)
    grip = 1.0  # opening in [0, 1], 1 = open
    held = 0
    meta = EpisodeMeta(task="synthetic-reach", robot="synthetic", rate_hz=cfg.rate_hz, camera="top", factors=values)
    period_ns = int(1e9 / cfg.rate_hz)
    writer, final = folder.open(meta, index)
    with writer:
        for step in range(cfg.max_steps):
            delta = target - ee
            dist = float(np.linalg.norm(delta))
            move = delta if dist <= cfg.step_cap else delta / dist * cfg.step_cap
            close = dist < 0.01
            action = np.array([move[0], move[1], 0.0, 1.0 if close else -1.0], np.float32)
            proprio = np.array([ee[0], ee[1], 0.0, grip], np.float32)
            writer.add_step(step * period_ns, render(target, ee, values, cfg.image_size), proprio, action)
            ee = ee + move
            grip = 0.0 if close else 1.0
            held += close
            if held >= 3:  # a few closed, still steps so the policy learns to stop
                break
        folder.finish(writer, final, success=True)
    return writer.num_steps


def make_datasets(
    out: str | Path,
    episodes: int | None = None,
    factors: tuple[str, ...] = SYNTHETIC_FACTORS,
    seed: int = 0,
    cfg: SyntheticConfig | None = None,
) -> dict[str, Path]:
    """Write D0, one D_<factor> per factor and Dmulti (a random subset of two or more factors per episode).

    Returns {dataset name: folder}. Existing episodes are kept, so a rerun only fills up.
    """
    cfg = cfg or SyntheticConfig()
    episodes = cfg.episodes if episodes is None else episodes
    out = Path(out)
    rng = np.random.default_rng(seed)
    sets: dict[str, list[tuple[str, ...]]] = {"D0": [() for _ in range(episodes)]}
    for f in factors:
        sets[f"D_{f}"] = [(f,) for _ in range(episodes)]
    multi = []
    for _ in range(episodes):
        k = int(rng.integers(min(2, len(factors)), len(factors) + 1))
        multi.append(tuple(sorted(rng.choice(factors, size=k, replace=False))))
    sets["Dmulti"] = multi
    folders = {}
    for name, per_episode in sets.items():
        with EpisodeFolder(out / name) as folder:
            done = set(folder.indices())
            for i, fs in enumerate(per_episode):
                ep_rng = np.random.default_rng([seed, len(folders), i])
                if i not in done:
                    write_episode(folder, i, ep_rng, fs, cfg)
        folders[name] = folder.out
    return folders


__all__ = ["SYNTHETIC_FACTORS", "SyntheticConfig", "make_datasets", "render", "sample_factors"]
