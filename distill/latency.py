"""Per-chunk latency of policies as deployed (batch 1, obs_horizon frames to one action chunk), in each runtime."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fame.errors import CheckpointError, ConfigError
from fame.runtime import load_runtime


@dataclass
class ChunkLatency:
    """One policy in one runtime: p50 and p99 of a whole chunk (ms), and what ran."""

    policy: str
    runtime: str
    encoder: str
    image_size: tuple[int, int]
    steps: int
    p50_ms: float
    p99_ms: float


def chunk_latency(directory: str | Path, runtime: str, repeats: int = 20, threads: int | None = None) -> ChunkLatency:
    """Time predict_action on random frames: `repeats` chunks after three warm-up ones."""
    if repeats < 1:
        raise ConfigError(f"--repeats must be at least 1, got {repeats}")
    policy = load_runtime(directory, runtime, threads=threads)
    c = policy.config
    g = torch.Generator().manual_seed(0)
    obs = {
        "image": torch.randint(0, 256, (1, c.obs_horizon, 3, *c.image_size), dtype=torch.uint8, generator=g),
        "proprio": torch.zeros(1, c.obs_horizon, c.proprio_dim),
    }
    times = []
    for i in range(repeats + 3):
        t0 = time.perf_counter()
        policy.predict_action(obs, generator=torch.Generator().manual_seed(i))
        if i >= 3:
            times.append(time.perf_counter() - t0)
    ms = 1000 * np.asarray(times)
    return ChunkLatency(str(directory), runtime, c.encoder, c.image_size, c.num_inference_steps,
                        float(np.percentile(ms, 50)), float(np.percentile(ms, 99)))  # fmt: skip


def latency_table(directories: list[str | Path], repeats: int = 20, threads: int | None = None) -> str:
    """A markdown table of every policy in PyTorch, and in ONNX Runtime where it was exported."""
    rows = [
        "| policy | runtime | encoder @ size | DDIM steps | chunk p50 ms | chunk p99 ms |",
        "|---|---|---|---|---|---|",
    ]
    for d in directories:
        for runtime in ("torch", "onnx"):
            try:
                r = chunk_latency(d, runtime, repeats, threads)
            except CheckpointError as e:
                if runtime == "onnx":
                    rows.append(f"| {d} | onnx | - | - | not exported ({str(e).split(':')[0]}) | - |")
                    continue
                raise
            size = f"{r.image_size[0]}x{r.image_size[1]}"
            rows.append(f"| {d} | {runtime} | {r.encoder} @ {size} | {r.steps} | {r.p50_ms:.1f} | {r.p99_ms:.1f} |")
    return "\n".join(rows)
