"""Training throughput of FAME phases 2 and 3: cached encoder features versus re-encoding every batch.

Runs both variants side by side in one process on the same data and model, prints a table with ratios and writes
JSON. Usage: python benchmarks/train_throughput.py [--encoder dinov2_vits14] [--image-size 126] [--steps 10]
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import tempfile
import time
from pathlib import Path

import torch
from machine_info import machine
from torch.utils.data import DataLoader

from fame.data.dataset import EpisodeArrays, SequenceDataset
from fame.data.normalize import MinMaxNormalizer
from fame.features import encode_all
from fame.models.policy import DiffusionPolicy, PolicyConfig
from fame.synthetic import SyntheticConfig, make_datasets
from fame.train import configure_phase


def time_steps(
    policy: DiffusionPolicy, dataset: SequenceDataset, batch: int, steps: int, warmup: int, device: torch.device
) -> list[float]:
    """Seconds per optimiser step (data loading, encoding if any, forward, backward, step)."""
    loader = DataLoader(
        dataset, batch_size=batch, shuffle=True, drop_last=True, generator=torch.Generator().manual_seed(0)
    )
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-4)
    times: list[float] = []
    it = iter(loader)
    policy.train()
    while len(times) < steps:
        t0 = time.perf_counter()
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            b = next(it)
        b = {k: v.to(device) for k, v in b.items()}
        loss = policy.compute_loss(b)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        if warmup > 0:
            warmup -= 1
        else:
            times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    """Run the benchmark, print the table and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--encoder", default="dinov2_vits14")
    ap.add_argument("--weights", default="none", help="timing does not depend on the weights' values")
    ap.add_argument("--image-size", type=int, default=126)
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=10, help="timed steps per variant (after 2 warm-up steps)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--json", default="benchmarks/results/train_throughput.json")
    a = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    device = torch.device(a.device)
    size = (a.image_size, a.image_size)
    with tempfile.TemporaryDirectory() as tmp:
        folders = make_datasets(tmp, a.episodes, factors=("lighting", "camera"), cfg=SyntheticConfig(image_size=size))
        data = {k: EpisodeArrays.load(v) for k, v in folders.items()}
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(encoder=a.encoder, encoder_weights=a.weights, image_size=size)).to(device)
    c = policy.config
    policy.set_normalizers(MinMaxNormalizer.fit(data["D0"].actions), MinMaxNormalizer.fit(data["D0"].proprio))
    configure_phase(policy, "warmup")

    rows = []
    for phase, name, factor in (("adapter", "D_lighting", "lighting"), ("moe", "Dmulti", None)):
        if phase == "moe":
            configure_phase(policy, "adapter", "camera")  # the gate needs two experts
        configure_phase(policy, phase, factor)
        d = data[name]
        t0 = time.perf_counter()
        feats = encode_all(policy.encoder, torch.from_numpy(d.images), device=device, progress=False)
        cache_s = time.perf_counter() - t0
        cached = SequenceDataset(
            d, c.obs_horizon, c.pred_horizon, c.action_horizon, policy.action_norm, policy.proprio_norm, feats
        )
        raw = SequenceDataset(
            d, c.obs_horizon, c.pred_horizon, c.action_horizon, policy.action_norm, policy.proprio_norm
        )
        t_cache = statistics.median(time_steps(policy, cached, a.batch_size, a.steps, 2, device))
        t_raw = statistics.median(time_steps(policy, raw, a.batch_size, a.steps, 2, device))
        rows.append(
            {
                "phase": phase,
                "dataset": name,
                "frames": d.num_frames,
                "windows": len(cached),
                "cached_samples_per_s": a.batch_size / t_cache,
                "reencode_samples_per_s": a.batch_size / t_raw,
                "speedup": t_raw / t_cache,
                "cache_build_s": cache_s,
                "cache_pays_off_after_steps": cache_s / max(t_raw - t_cache, 1e-9),
            }
        )

    info = machine()
    print(
        f"\nTraining throughput, encoder {a.encoder} at {a.image_size}x{a.image_size} (weights: {a.weights}), "
        f"U-Net {c.down_dims}, batch {a.batch_size}, T_obs {c.obs_horizon}, median of {a.steps} steps"
    )
    print(
        f"machine: {info['cpu']}, {info['threads']} threads, GPU {info['gpu']}, torch {info['torch']}, "
        f"device {a.device}\n"
    )
    print("| phase | data | cached (samples/s) | re-encode (samples/s) | cached / re-encode | building the cache (s) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['phase']} | {r['dataset']} ({r['frames']} frames) | {r['cached_samples_per_s']:.1f} | "
            f"{r['reencode_samples_per_s']:.1f} | {r['speedup']:.1f}x | {r['cache_build_s']:.2f} |"
        )
    out = Path(a.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": info, "args": vars(a), "rows": rows}, indent=2))
    print(f"\nwritten: {out}")


if __name__ == "__main__":
    main()
