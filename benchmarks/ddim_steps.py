"""DDIM step counts side by side on one trained policy: held-out action error and per-chunk time, old vs exact sampler.

Trains a tiny policy (phase 1 on synthetic D0; or takes --policy DIR), then samples the same held-out windows with
the same noise under each sampler: diffusers' DDIMScheduler as the kit used it before (16 trailing steps, each step
moving t to t - 100 // 16, off the schedule at most steps) and the kit's exact sampler at 16, 10 (the default),
4, 2 and 100 steps. Reports the mean absolute error of the first action's position change against the expert's
(mm per step), its ratio to the 100-step sampler's, and the time per chunk; prints a table, writes JSON.

    python benchmarks/ddim_steps.py [--policy DIR] [--epochs 150] [--out benchmarks/results/ddim_steps.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from diffusers import DDIMScheduler
from machine_info import machine, machine_line

from fame.checkpoint import load_policy
from fame.data.dataset import EpisodeArrays
from fame.metrics import action_error
from fame.models.policy import DiffusionPolicy, PolicyConfig
from fame.pipeline import run_warmup
from fame.synthetic import SyntheticConfig, make_datasets
from fame.training import TrainConfig


def legacy_sample(policy: DiffusionPolicy, steps: int):
    """DiffusionPolicy.sample as it was: diffusers' DDIMScheduler (trailing), whose step goes to t - T // n."""
    scheduler = DDIMScheduler.from_config(policy.noise_scheduler.config, timestep_spacing="trailing")

    @torch.no_grad()
    def sample(cond, num_inference_steps=None, generator=None):
        scheduler.set_timesteps(steps)
        shape = (cond.shape[0], policy.config.pred_horizon, policy.config.action_dim)
        x = torch.randn(shape, generator=generator, device="cpu" if generator is None else generator.device)
        for t in scheduler.timesteps:
            x = scheduler.step(policy.head(x, t.reshape(1), cond), t, x).prev_sample
        return x

    return sample


def train_tiny(out: Path, epochs: int) -> Path:
    """A tiny phase-1 policy on synthetic D0 (random ResNet-18: no weights are downloaded)."""
    data = make_datasets(
        out / "train", episodes=12, factors=("lighting",), seed=0, cfg=SyntheticConfig(image_size=(56, 56))
    )
    cfg = PolicyConfig(
        encoder="resnet18", encoder_weights="none", image_size=(56, 56), down_dims=(64, 128, 256), camera="top"
    )
    train = TrainConfig(epochs=epochs, batch_size=64, lr=1e-3, lr_warmup_steps=20, cache_dir=str(out / "cache"))
    run_warmup(cfg, [data["D0"]], out / "policy", train)
    return out / "policy"


def main() -> None:
    """Train (or load) the policy, measure every sampler, print the table and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", help="a trained checkpoint (default: train a tiny one on synthetic data)")
    ap.add_argument("--epochs", type=int, default=150)
    ap.add_argument("--windows", type=int, default=512, help="held-out windows per measurement")
    ap.add_argument("--seeds", type=int, default=3, help="noise seeds (errors are averaged over them)")
    ap.add_argument("--out", default="benchmarks/results/ddim_steps.json")
    a = ap.parse_args()
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(a.policy) if a.policy else train_tiny(Path(tmp), a.epochs)
        policy = load_policy(path)
        if policy.config.prediction != "epsilon":
            raise SystemExit(
                f"{path} has a {policy.config.prediction!r} head: this benchmark compares noise heads' samplers "
                "(diffusers' reads the head as noise); judge a few-step head with benchmarks/fewstep.py"
            )
        # Held-out: episodes from another seed, never seen in training.
        held = make_datasets(
            Path(tmp) / "held", episodes=12, factors=("lighting",), seed=1, cfg=SyntheticConfig(image_size=(56, 56))
        )
        data = EpisodeArrays.load(held["D0"], image_size=policy.config.image_size)
        samplers = [("diffusers DDIM (before)", 16, True)] + [(f"exact DDIM{' (default)' * (n == 10)}", n, False)
                                                             for n in (16, 10, 4, 2, 100)]  # fmt: skip
        rows = []
        exact_sample = policy.sample
        for name, steps, legacy in samplers:
            policy.sample = legacy_sample(policy, steps) if legacy else exact_sample
            policy.config.num_inference_steps = steps
            errors = [1000 * action_error(policy, data, a.windows, seed=s) for s in range(a.seeds)]
            obs = {
                "image": torch.from_numpy(data.images[:2]).permute(0, 3, 1, 2)[None],
                "proprio": torch.from_numpy(data.proprio[:2])[None],
            }
            policy.predict_action(obs)
            t0 = time.perf_counter()
            for _ in range(20):
                policy.predict_action(obs)
            rows.append({"sampler": name, "steps": steps, "error_mm": sum(errors) / len(errors),
                         "error_mm_per_seed": errors, "chunk_ms": 1000 * (time.perf_counter() - t0) / 20})  # fmt: skip
    ref = next(r["error_mm"] for r in rows if r["steps"] == 100)
    info = machine()
    print(f"DDIM samplers on one policy ({path if a.policy else 'tiny, trained here'}), {data.num_frames} held-out "
          f"frames, {a.windows} windows x {a.seeds} noise seeds; machine: {machine_line(info)}")  # fmt: skip
    print("| sampler | steps | action error (mm/step) | vs 100 exact steps | chunk (ms, batch 1) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['sampler']} | {r['steps']} | {r['error_mm']:.3f} | {r['error_mm'] / ref:.2f} | {r['chunk_ms']:.1f} |"
        )
    if not a.policy:
        print("Encoder: ResNet-18 without pretrained weights (random initialisation), synthetic data.")
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(
        json.dumps({"rows": rows, "machine": info, "windows": a.windows, "seeds": a.seeds}, indent=2)
    )
    print(f"written: {a.out}")


if __name__ == "__main__":
    main()
