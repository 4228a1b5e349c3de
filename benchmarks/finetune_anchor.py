"""The anchoring term of fine-tuning, side by side: held-out action error of a student fine-tuned with each weight.

Records scripted pick-and-place demonstrations on the mock (or takes --demos DIR), distils a teacher (--teacher DIR)
into a student on them, then fine-tunes copies of that one student with each anchoring weight on the same training
episodes, same seed, and measures the mean position-action error (mm per step) on held-out episodes, plus the
student's feature cosine to the teacher there (how far fine-tuning moved it away).

    python benchmarks/finetune_anchor.py --teacher runs/hp/moe [--demos DIR] [--weights 0 0.1 1] [--epochs 30]
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from machine_info import machine, machine_line

# This folder holds benchmarks/distill.py: keep it off sys.path so `import distill` finds the kit.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
from distill.data import attach_targets, load_frame_sets  # noqa: E402
from distill.distill import DistillConfig, DistillModule, held_out_cosine, run_distill  # noqa: E402
from distill.finetune import FinetuneConfig, run_finetune  # noqa: E402
from distill.student import StudentConfig  # noqa: E402
from distill.teacher import TeacherFeatures, load_teacher  # noqa: E402
from fame.checkpoint import load_policy  # noqa: E402
from fame.data.dataset import EpisodeArrays  # noqa: E402
from fame.metrics import action_error  # noqa: E402
from fame.training import TrainConfig  # noqa: E402


def record(out: Path, episodes: int, seed: int) -> Path:
    """Scripted demos on the mock, through the kit's own recorder."""
    cmd = [sys.executable, "-m", "teleop.cli", "record", "--robot", "mock", "--expert", "scripted", "--episodes",
           str(episodes), "--size", "160x120", "--seed", str(seed), "--out", str(out)]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True)
    return out


def split(folder: Path, held: int, root: Path) -> tuple[Path, Path]:
    """The first episodes for training, the last `held` for evaluation, as two folders."""
    files = sorted(folder.glob("episode_*.mcap"))
    train, test = root / "train", root / "held"
    for d, part in ((train, files[:-held]), (test, files[-held:])):
        d.mkdir(parents=True, exist_ok=True)
        for f in part:
            shutil.copy2(f, d / f.name)
    return train, test


def main() -> None:
    """Record (or take) demos, distil once, fine-tune per weight, print the table and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--teacher", required=True)
    ap.add_argument("--demos", help="a folder of mock demos (default: record 10 here)")
    ap.add_argument("--held", type=int, default=3, help="episodes held out for the evaluation")
    ap.add_argument("--weights", type=float, nargs="+", default=[0.0, 0.1, 1.0])
    ap.add_argument("--distill-epochs", type=int, default=10)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--out", default="benchmarks/results/finetune_anchor.json")
    a = ap.parse_args()
    logging.disable(logging.WARNING)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        demos = Path(a.demos) if a.demos else record(root / "demos", 10, seed=7)
        train, held = split(demos, a.held, root)
        student_cfg = StudentConfig(weights="none")
        distill_cfg = DistillConfig(
            student=student_cfg, train=TrainConfig(epochs=a.distill_epochs, lr=3e-4, batch_size=32, progress=False)
        )
        student = run_distill(a.teacher, [train], root / "student", distill_cfg).checkpoint
        teacher = load_teacher(a.teacher)
        held_sets = load_frame_sets([held], student_cfg.image_size, teacher.config.image_size, 0.0, 0)
        attach_targets(held_sets, TeacherFeatures(teacher), None, progress=False)
        held_sets[0].held_out[:] = True  # every frame of the held-out episodes
        held_data = EpisodeArrays.load(held, image_size=student_cfg.image_size)
        for w in a.weights:
            torch.manual_seed(0)
            cfg = FinetuneConfig(anchor_weight=w, train=TrainConfig(epochs=a.epochs, batch_size=16, progress=False))
            tuned, _ = run_finetune(student, [train], root / f"tuned_{w}", cfg)
            tuned = load_policy(root / f"tuned_{w}").eval()
            module = DistillModule(tuned, distill_cfg)
            module.set_target_stats(held_sets[0].targets)
            cos = held_out_cosine(module, held_sets)[held_sets[0].name]
            err = 1000 * sum(action_error(tuned, held_data, seed=s) for s in range(3)) / 3
            rows.append({"anchor_weight": w, "held_out_action_error_mm": err, "held_out_cosine_to_teacher": cos})
    info = machine()
    print(f"Fine-tuning with anchoring, {a.epochs} epochs, {len(list(train.glob('*.mcap')))} training / {a.held} "
          f"held-out mock demos; machine: {machine_line(info)}; random encoder weights")  # fmt: skip
    print("| anchor weight | held-out action error (mm/step) | held-out cosine to the teacher |")
    print("|---|---|---|")
    for r in rows:
        print(
            f"| {r['anchor_weight']:g} | {r['held_out_action_error_mm']:.2f} | {r['held_out_cosine_to_teacher']:.3f} |"
        )
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(
        json.dumps({"rows": rows, "machine": info, "teacher": a.teacher, "epochs": a.epochs}, indent=2)
    )
    print(f"written: {a.out}")


if __name__ == "__main__":
    main()
