"""The paper's Table I protocol on this machine: FAME against DP baselines, success rates beside the paper's numbers.

Quick (default, meant for under two hours on 2 CPU cores): 2 tasks, FAME vs DINO-DP vs ResNet-DP, 1 seed, 98x98 images
(a multiple of the ViT patch 14), 10 demonstrations per dataset, 3 evaluation episodes per test environment,
15 epochs per phase; ResNet-DP, which trains its encoder end to end and cannot use the feature cache, gets 2 epochs
over the union (a step costs ~2.6 s there against ~0.4 s with cached features). Projected from the step times
measured on 2 cores (handle-pull, at 20 and 3 epochs): FAME ~17 min, DINO-DP ~18 min and ResNet-DP ~15 min per
task, so about 1 h 45 min for the two. `--full` follows the paper where it says (9 tasks, 5 methods, "we run 3 random
seeds", "Each dataset contains 50 successful demonstrations", "the 2000-epoch training run", 224x224 images, the
paper-size U-Net 256/512/1024) and the kit where it is silent (50 evaluation episodes per test environment, at most
500 steps each: fame.evaluate.EvalConfig). Cells are mean +- standard deviation over the seeds, as the paper reports.
Every step is resumable: rerun the same command to continue.

    python benchmarks/table1.py [--full] [--out runs/table1] [--weights PATH_TO_DINOV2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

# The paper's Table I (mean over 3 seeds, success rate in %).
PAPER = {
    "coffee-pull-v3": {"ResNet-DP": 22.67, "R3M-DP": 0.33, "CLIP-DP": 18.33, "DINO-DP": 20.00, "FAME": 28.00},
    "door-lock-v3": {"ResNet-DP": 32.33, "R3M-DP": 14.67, "CLIP-DP": 45.67, "DINO-DP": 29.67, "FAME": 59.33},
    "push-wall-v3": {"ResNet-DP": 17.67, "R3M-DP": 0.00, "CLIP-DP": 7.67, "DINO-DP": 19.00, "FAME": 42.00},
    "sweep-v3": {"ResNet-DP": 11.67, "R3M-DP": 0.33, "CLIP-DP": 14.67, "DINO-DP": 13.00, "FAME": 25.33},
    "lever-pull-v3": {"ResNet-DP": 26.33, "R3M-DP": 0.00, "CLIP-DP": 13.67, "DINO-DP": 23.00, "FAME": 84.00},
    "door-unlock-v3": {"ResNet-DP": 40.33, "R3M-DP": 29.33, "CLIP-DP": 54.67, "DINO-DP": 36.00, "FAME": 93.67},
    "handle-pull-v3": {"ResNet-DP": 12.33, "R3M-DP": 26.00, "CLIP-DP": 0.67, "DINO-DP": 20.00, "FAME": 57.00},
    "handle-pull-side-v3": {"ResNet-DP": 7.67, "R3M-DP": 0.00, "CLIP-DP": 1.00, "DINO-DP": 9.67, "FAME": 37.67},
    "peg-insert-side-v3": {"ResNet-DP": 10.00, "R3M-DP": 0.00, "CLIP-DP": 3.67, "DINO-DP": 6.67, "FAME": 60.33},
}
BASELINES = {
    "ResNet-DP": ("resnet18", True),
    "R3M-DP": ("r3m_resnet18", False),
    "CLIP-DP": ("clip_vitb32", False),
    "DINO-DP": ("dinov2_vits14", False),
}


def main() -> None:
    """Run the protocol (resumable), print Table I beside the paper's and write table1.json."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the paper's protocol (days on a CPU; use a GPU)")
    ap.add_argument("--out", default="runs/table1")
    ap.add_argument(
        "--weights",
        action="append",
        default=[],
        metavar="ENCODER=PATH",
        help="a pretrained encoder's weights file, e.g. dinov2_vits14=dinov2_vits14_pretrain.pth "
        "(repeat per encoder; the others use auto: hub/cache, else random with a warning)",
    )
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    weights = dict(w.split("=", 1) for w in a.weights)
    from machine_info import machine, machine_line

    from fame.evaluate import EvalConfig
    from fame.models.policy import CPU_DOWN_DIMS, PAPER_DOWN_DIMS, PolicyConfig
    from fame.pipeline import ChainConfig, evaluate_once, run_all, run_baseline
    from fame.sim.metaworld import FACTOR_NAMES
    from fame.train import TrainConfig

    if a.full:
        tasks, methods, seeds, episodes, eval_episodes, epochs, e2e_epochs, size = (
            list(PAPER),
            ["FAME", *BASELINES],
            3,
            50,
            50,
            2000,
            2000,
            224,
        )
    else:
        tasks, methods, seeds, episodes, eval_episodes, epochs, e2e_epochs, size = (
            ["handle-pull-v3", "door-unlock-v3"],
            ["FAME", "DINO-DP", "ResNet-DP"],
            1,
            10,
            3,
            15,
            2,
            98,
        )
    down_dims = PAPER_DOWN_DIMS if a.full else CPU_DOWN_DIMS
    out = Path(a.out)
    table: dict[str, dict[str, list[float]]] = {}
    seconds: dict[str, float] = {}  # wall time per method, summed over tasks and seeds
    weights_used: set[str] = set()
    t0 = time.perf_counter()
    for task in tasks:
        for seed in range(seeds):
            run = out / task / f"seed{seed}"
            cfg = TrainConfig(epochs=epochs, seed=seed, checkpoint_every=max(1, epochs // 10))
            fame_cfg = PolicyConfig(
                encoder="dinov2_vits14",
                encoder_weights=weights.get("dinov2_vits14", "auto"),
                image_size=(size, size),
                down_dims=down_dims,
            )
            evaluation = EvalConfig(task=task, episodes=eval_episodes, workers=a.workers)
            if "FAME" in methods:
                t = time.perf_counter()
                r = run_all(fame_cfg, run / "fame", cfg, ChainConfig(episodes=episodes, evaluation=evaluation))
                seconds["FAME"] = seconds.get("FAME", 0.0) + time.perf_counter() - t
                table.setdefault(task, {}).setdefault("FAME", []).append(100 * r["average"])
                weights_used.add(f"dinov2_vits14: {r['encoder_weights']}")
            # The baselines see the union of the data FAME saw, so the comparison is fair.
            data = [
                run / "fame" / "data" / d for d in ("D0", *(f"D{k}" for k in range(1, len(FACTOR_NAMES) + 1)), "Dmulti")
            ]
            for method in methods[1:]:
                encoder, end_to_end = BASELINES[method]
                bdir = run / method
                t = time.perf_counter()
                if not (bdir / "train_log.json").is_file():
                    bcfg = PolicyConfig(
                        encoder=encoder,
                        encoder_weights="none" if end_to_end else weights.get(encoder, "auto"),
                        image_size=(size, size),
                        train_encoder=end_to_end,
                        group_norm=end_to_end,
                        down_dims=down_dims,
                    )
                    bcfg_train = dataclasses.replace(cfg, epochs=e2e_epochs) if end_to_end else cfg
                    run_baseline(bcfg, data, bdir, bcfg_train)
                r = evaluate_once(bdir, evaluation, bdir)
                seconds[method] = seconds.get(method, 0.0) + time.perf_counter() - t
                table.setdefault(task, {}).setdefault(method, []).append(100 * r["average"])
                weights_used.add(f"{encoder}: {'trained from scratch' if end_to_end else r['encoder_weights']}")
    random = any(w.endswith("random") for w in weights_used)  # frozen encoders only: ResNet-DP trains its own
    print(
        f"\nTable I ({'full' if a.full else 'quick'} protocol), success rate in % (ours, mean +- std over "
        f"{seeds} seed(s) / paper), "
        f"machine: {machine_line()}, {time.perf_counter() - t0:.0f} s"
    )
    print("| task | " + " | ".join(methods) + " |")
    print("|---" * (len(methods) + 1) + "|")
    for task, row in table.items():
        cells = [f"{np.mean(row[m]):.1f} ± {np.std(row[m]):.1f} / {PAPER[task][m]:.1f}" for m in methods]
        print(f"| {task} | " + " | ".join(cells) + " |")
    print("| wall time (s) | " + " | ".join(f"{seconds.get(m, 0):.0f}" for m in methods) + " |")
    protocol = (
        f"{len(tasks)} tasks, {seeds} seed(s), {size}x{size} images, U-Net {down_dims}, {episodes} demos per dataset, "
        f"{eval_episodes} eval episodes per test env, {epochs} epochs per phase ({e2e_epochs} for end-to-end encoders)"
    )
    print("Protocol: " + protocol)
    caption = "Encoder weights: " + "; ".join(sorted(weights_used))
    if random:
        caption += ". NOTE: some encoders ran WITHOUT pretrained weights (random initialisation): not comparable."
    print(caption)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table1.json").write_text(
        json.dumps(
            {
                "table": table,  # per task and method, one success rate (%) per seed
                "mean_std": {
                    t: {m: [float(np.mean(v)), float(np.std(v))] for m, v in row.items()} for t, row in table.items()
                },
                "paper": PAPER,
                "caption": caption,
                "protocol": protocol,
                "seconds": seconds,
                "total_seconds": time.perf_counter() - t0,
                "machine": machine(),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
