"""Distillation and on-device inference, side by side in one run: what the student buys and what the export costs.

1. Distillation throughput: samples per second with the teacher's targets cached (what fame-distill does) against
   computing them with the teacher in every batch.
2. Per-frame encoder latency (batch 1), p50/p99: the teacher's DINOv2 ViT-S/14 (its features through an MoE of five
   adapters) against the student's ResNet-18 at 96 and 128 px, each in PyTorch and in ONNX Runtime.
3. The sampler's two forms: ONNX Runtime calling the exported one-step denoiser in the kit's DDIM loop (what
   fame-distill export writes) against one graph with the whole 10-step loop unrolled.

Random weights throughout (latency does not depend on them; this machine cannot download DINOv2's).

    python benchmarks/distill.py [--repeats 100] [--threads N] [--out benchmarks/results/distill.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bench_policies import teacher_policy
from bench_policies import timed as timed_with
from machine_info import machine, machine_line

# This file is benchmarks/distill.py: with its folder first on sys.path, `import distill` would find it, not the kit.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
from distill.distill import DistillConfig, DistillModule  # noqa: E402
from distill.export import _export_graphs  # noqa: E402
from distill.student import StudentConfig, build_student  # noqa: E402
from fame.checkpoint import save_policy  # noqa: E402
from fame.models.policy import DiffusionPolicy  # noqa: E402
from fame.runtime import OnnxPolicy  # noqa: E402


def percentiles(times_s: list[float]) -> dict[str, float]:
    """p50 / p99 / mean in milliseconds."""
    a = 1000 * np.asarray(times_s)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean())}


def timed(fn, repeats: int, warmup: int = 5) -> dict[str, float]:
    """Call fn() warmup + repeats times; the repeats' latency percentiles."""
    return timed_with(fn, repeats, percentiles, warmup)


def encoder_latency(policy: DiffusionPolicy, directory: Path, repeats: int, threads: int) -> dict[str, dict]:
    """One frame through the policy's encoder and feature fusion, PyTorch vs ONNX Runtime."""
    save_policy(policy, directory)
    _export_graphs(policy, directory)
    from fame.runtime import file_sha256

    (directory / "onnx.json").write_text(json.dumps({"weights_sha256": file_sha256(directory / "model.safetensors")}))
    onnx = OnnxPolicy(directory, threads=threads)
    frame = torch.randint(0, 256, (1, 3, *policy.config.image_size), dtype=torch.uint8)
    return {
        "torch": timed(lambda: policy.frame_features(frame), repeats),
        "onnx": timed(lambda: onnx.frame_features(frame), repeats),
    }


def sampler_forms(student: DiffusionPolicy, directory: Path, repeats: int, threads: int) -> dict[str, dict]:
    """A 10-step chunk from ready features: PyTorch, ONNX Runtime calling the one-step denoiser in the kit's DDIM
    loop, and ONNX Runtime running the unrolled 10-step sampler graph (both written by the export)."""
    c = student.config
    onnx = OnnxPolicy(directory, threads=threads)
    noise = torch.randn(1, c.pred_horizon, c.action_dim)
    features = torch.randn(1, c.obs_horizon, student.feature_dim)
    proprio = torch.zeros(1, c.obs_horizon, c.proprio_dim)

    def onnx_chunk(unrolled: bool) -> None:
        onnx.unrolled_steps = 10 if unrolled else 0
        onnx.chunk_from_features(features, proprio, 10, noise=noise)

    return {
        "torch (10 steps)": timed(lambda: student.chunk_from_features(features, proprio, 10, noise=noise), repeats),
        "onnx one-step graph x 10": timed(lambda: onnx_chunk(False), repeats),
        "onnx unrolled 10-step graph (default)": timed(lambda: onnx_chunk(True), repeats),
    }


def distill_throughput(teacher: DiffusionPolicy, student: DiffusionPolicy, batch: int, steps: int) -> dict[str, float]:
    """Samples per second of distillation steps, targets cached vs computed by the teacher per batch."""
    module = DistillModule(student, DistillConfig()).train()
    opt = torch.optim.AdamW([p for p in student.parameters() if p.requires_grad], lr=1e-4, fused=True)
    t_images = torch.randint(0, 256, (batch, 3, *teacher.config.image_size), dtype=torch.uint8)
    s_images = torch.randint(0, 256, (batch, 3, *student.config.image_size), dtype=torch.uint8)
    cached = teacher.frame_features(t_images)
    out = {}
    for name, per_batch in (("targets cached", False), ("teacher per batch", True)):
        times = []
        for i in range(steps + 2):
            t0 = time.perf_counter()
            target = teacher.frame_features(t_images) if per_batch else cached
            loss = module({"image": s_images, "target": target})
            opt.zero_grad()
            loss.backward()
            opt.step()
            if i >= 2:
                times.append(time.perf_counter() - t0)
        out[name] = batch / float(np.median(times))
    return out


def main() -> None:
    """Run the three measurements, print the tables and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads(), help="torch and ONNX Runtime threads")
    ap.add_argument("--batch", type=int, default=32, help="distillation batch")
    ap.add_argument("--steps", type=int, default=10, help="distillation steps timed per variant")
    ap.add_argument("--out", default="benchmarks/results/distill.json")
    a = ap.parse_args()
    logging.disable(logging.WARNING)  # the no-pretrained-weights warnings: said once below
    torch.set_num_threads(a.threads)
    teacher = teacher_policy()
    results: dict = {"machine": machine(), "threads": a.threads, "weights": "random (latency only)"}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        latency = {}
        for size in (126, 224):
            name = f"teacher DINOv2 ViT-S/14 + MoE @{size}"
            latency[name] = encoder_latency(teacher_policy(size), root / f"t{size}", a.repeats, a.threads)
        students = {}
        for size in (96, 128):
            torch.manual_seed(0)
            s = build_student(teacher, StudentConfig(weights="none", image_size=(size, size)), {"path": "-"}).eval()
            students[size] = s
            latency[f"student ResNet-18 @{size}"] = encoder_latency(s, root / f"s{size}", a.repeats, a.threads)
        results["encoder_ms"] = latency
        results["sampler_ms"] = sampler_forms(students[96], root / "s96", a.repeats, a.threads)
    student = students[96].train()
    for p in student.parameters():
        p.requires_grad_(False)
    student.encoder.requires_grad_(True)
    student.projection.requires_grad_(True)
    results["distill_samples_per_s"] = distill_throughput(teacher, student, a.batch, a.steps)

    print(f"machine: {machine_line(results['machine'])}; {a.threads} threads; random weights (latency only)")
    print("\nPer-frame encoder (+ feature fusion), batch 1, ms")
    print(
        "| encoder | torch p50 | torch p99 | ONNX p50 | ONNX p99 | ONNX / torch | teacher@126 / it | teacher@224 / it |"
    )
    print("|---|---|---|---|---|---|---|---|")
    t126, t224 = (latency[f"teacher DINOv2 ViT-S/14 + MoE @{s}"]["onnx"]["p50"] for s in (126, 224))
    for name, r in latency.items():
        t, o = r["torch"], r["onnx"]
        print(f"| {name} | {t['p50']:.2f} | {t['p99']:.2f} | {o['p50']:.2f} | {o['p99']:.2f} | "
              f"{o['p50'] / t['p50']:.2f} | {t126 / o['p50']:.1f}x | {t224 / o['p50']:.1f}x |")  # fmt: skip
    print("(the ratios compare ONNX Runtime p50s)")
    print("\nA 10-step chunk from ready features (student head, U-Net 128/256/512), ms")
    print("| form | p50 | p99 |")
    print("|---|---|---|")
    for name, r in results["sampler_ms"].items():
        print(f"| {name} | {r['p50']:.2f} | {r['p99']:.2f} |")
    d = results["distill_samples_per_s"]
    ratio = d["targets cached"] / d["teacher per batch"]
    print(f"\nDistillation, batch {a.batch} (student @96): {d['targets cached']:.0f} samples/s with cached targets, "
          f"{d['teacher per batch']:.0f} with the teacher per batch ({ratio:.1f}x)")  # fmt: skip
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(results, indent=2))
    print(f"written: {a.out}")


if __name__ == "__main__":
    main()
