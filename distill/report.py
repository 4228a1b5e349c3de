"""Distillation's pictures and summary: loss and held-out cosine over training, and the paper's t-SNE of two
trajectories from different conditions, teacher's features beside the student's."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from distill.data import FrameSet
from fame.checkpoint import write_json_atomic
from fame.models.policy import DiffusionPolicy
from fame.plots import training_curves, tsne_scatter
from fame.training import TrainResult


def _two_trajectories(sets: list[FrameSet]) -> list[tuple[str, FrameSet, np.ndarray]]:
    """Two episodes from different conditions: the first held-out episode of the first two folders, else two
    episodes of the one folder."""
    picks = []
    for s in sets:
        pool = np.unique(s.episode_of[s.held_out]) if s.held_out.any() else np.unique(s.episode_of)
        for e in pool[: 2 if len(sets) == 1 else 1]:
            picks.append((f"{s.name} episode {int(e)}", s, np.flatnonzero(s.episode_of == e)))
        if len(picks) >= 2:
            break
    return picks[:2]


@torch.no_grad()
def _tsne(path: Path, sets: list[FrameSet], student: DiffusionPolicy) -> Path | None:
    picks = _two_trajectories(sets)
    if len(picks) < 2:
        return None
    device = next(student.parameters()).device
    was = student.training
    student.eval()
    teacher_f, student_f = {}, {}
    for label, s, idx in picks:
        teacher_f[label] = s.targets[torch.from_numpy(idx)].numpy()
        images = torch.from_numpy(s.images[idx]).permute(0, 3, 1, 2).to(device)
        student_f[label] = student.frame_features(images).cpu().numpy()
    student.train(was)
    return tsne_scatter({"teacher f": teacher_f, "student f": student_f}, path)


def distill_report(
    out: Path,
    result: TrainResult,
    before: dict[str, float],
    after: dict[str, float],
    frames: dict[str, dict[str, int]],
    sets: list[FrameSet],
    teacher: DiffusionPolicy,
    student: DiffusionPolicy,
) -> list[Path]:
    """Write distill.json, summary.md and the PNGs into `out`; returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    loss = {"training loss": [[(i + 1, v) for i, v in enumerate(result.epoch_losses)]]}
    written.append(training_curves(loss, out / "loss.png", ylabel="loss", title="distillation", ylim=None, logy=True))
    curves: dict[str, list[list[tuple[float, float]]]] = {}
    for point in result.curve:
        for name, cos in point.get("held_out_cosine", {}).items():
            curves.setdefault(name, [[(0, before.get(name, 0.0))]])[0].append((point["epoch"], cos))
    if curves:
        written.append(
            training_curves(
                curves,
                out / "held_out_cosine.png",
                ylabel="held-out cosine to the teacher",
                title="student vs teacher features",
                ylim=(-0.05, 1.02),
            )
        )
    tsne = _tsne(out / "tsne.png", sets, student)
    if tsne is not None:
        written.append(tsne)
    summary: dict[str, Any] = {
        "checkpoint": str(result.checkpoint),
        "teacher": student.config.teacher,
        "held_out_cosine_untrained": before,
        "held_out_cosine": after,
        "frames": frames,
        "epochs": len(result.epoch_losses),
        "final_loss": result.epoch_losses[-1] if result.epoch_losses else None,
        "seconds": result.seconds,
        "samples_per_second": result.samples_per_second,
        "student_encoder_weights": student.config.encoder_weights_source,
        "teacher_encoder_weights": teacher.config.encoder_weights_source,
    }
    write_json_atomic(out / "distill.json", summary)
    written.append(out / "distill.json")
    rows = [
        "| data | frames (train / held out) | held-out cosine, untrained | after distillation |",
        "|---|---|---|---|",
    ]
    for name, n in frames.items():
        b, a = before.get(name), after.get(name)
        fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
        rows.append(f"| {name} | {n['train']} / {n['held_out']} | {fmt(b)} | {fmt(a)} |")
    notes = []
    for who, p in (("teacher", teacher), ("student", student)):
        if p.config.encoder_weights_source == "random":
            notes.append(f"The {who}'s encoder had no pretrained weights (random initialisation).")
    pictures = [f"![{p.stem}]({p.name})" for p in written if p.suffix == ".png"]
    text = ["# Distillation", "", *rows, "", *pictures, "", *notes, ""]
    (out / "summary.md").write_text("\n".join(text))
    written.append(out / "summary.md")
    return written
