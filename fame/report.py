"""`fame-train report RUN_DIR`: the paper's pictures and tables from what a run directory holds."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import torch

from fame.checkpoint import load_policy
from fame.data.dataset import EpisodeArrays
from fame.errors import FameError
from fame.metrics import mean_gate_weights
from fame.pipeline import dataset_label
from fame.plots import gate_heatmap, training_curves, tsne_scatter

log = logging.getLogger(__name__)


def _curves(run_dir: Path) -> dict[str, list[list[tuple[float, float]]]]:
    """Evaluation curves from every train_log.json below run_dir, grouped by phase directory name across seeds."""
    curves: dict[str, list[list[tuple[float, float]]]] = {}
    for log_file in sorted(run_dir.rglob("train_log.json")):
        points = [
            (p["epoch"], p["average"]) for p in json.loads(log_file.read_text()).get("curve", []) if "average" in p
        ]
        if points:
            curves.setdefault(log_file.parent.name, []).append(points)
    return curves


@torch.no_grad()
def _tsne_groups(policy, data_dir: Path) -> dict[str, dict[str, np.ndarray]]:
    """Encoder and MoE features of one standard and one varied trajectory."""
    sets = [d for d in ("D0", "Dmulti") if (data_dir / d).is_dir()]
    if len(sets) < 2:
        return {}
    trajectories = {}
    for name in sets:
        data = EpisodeArrays.load(data_dir / name, image_size=policy.config.image_size)
        first = data.episode_slices()[0]
        images = torch.from_numpy(data.images[first]).permute(0, 3, 1, 2)[:, None]
        trajectories[name] = policy.encode(images.to(policy.feature_mean.device))[:, 0]
    groups = {"encoder feature f'": {k: v.cpu().numpy() for k, v in trajectories.items()}}
    if policy.config.mode == "moe":
        groups["FAME feature f (MoE)"] = {k: policy.fuse(v).cpu().numpy() for k, v in trajectories.items()}
    return groups


def _dataset_gates(policy, folder: Path, png: Path, heading: str, title: str) -> list[str]:
    """A heatmap of the mean gate weights (experts x datasets) over every episode folder in `folder`."""
    sets = sorted(d for d in folder.iterdir() if d.is_dir() and any(d.glob("*.mcap")))
    if not sets:
        return []
    size = policy.config.image_size
    w = np.stack([mean_gate_weights(policy, EpisodeArrays.load(d, image_size=size)) for d in sets]).T
    factors = policy.config.factors
    gate_heatmap(w, factors, [dataset_label(d.name, factors) for d in sets], png, title=title)
    return [f"## {heading}", "", f"![{heading}]({png.name})", ""]


def _is_eval(path: Path) -> bool:
    """Whether a JSON file holds evaluation results: Meta-World's (per_env) or the mock's Table II (cells)."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return isinstance(doc, dict) and ("per_env" in doc or "cells" in doc)


def _success_section(r: dict, path: Path, out: Path) -> list[str]:
    """One evaluation's table and, for an MoE policy, its gate weights per test environment (Meta-World) or per
    Table II context and layout (the mock)."""
    md = path.with_suffix(".md")
    if "cells" in r:  # the mock's Table II: eval.md is the table itself
        table = md.read_text() if md.exists() else f"{path}: average {r['average']:.2f}\n"
        columns = {_cell_label(k, c, r.get("contexts", {})): c.get("gate_weights") for k, c in r["cells"].items()}
        factors, title = r.get("factors", []), "gate weights per context (mock, Table II protocol)"
    else:
        table = md.read_text().split("\n", 2)[2] if md.exists() else f"{path}: average {r['average']:.2f}\n"
        columns = {_env_label(i, v.get("factors")): v["gate_weights"] for i, v in r["per_env"].items()}
        factors, title = r["factors"], f"gate weights per test environment ({r['task']})"
    lines = [table.strip()]
    if columns and all(g is not None for g in columns.values()) and factors:
        png = gate_heatmap(
            np.array(list(columns.values())).T, factors, list(columns), out / f"gate_heatmap_{path.stem}.png", title
        )
        lines += ["", f"![gate weights]({png.name})"]
    return [*lines, ""]


def _cell_label(key: str, cell: dict, contexts: dict) -> str:
    """A Table II cell as a heatmap column: its context's title and layout, then the factors the context varies
    ("Camera Pos ID" over "camera_pose"); from eval.json's `contexts` (older files: the context's own name)."""
    context, layout = cell.get("context"), cell.get("layout")
    if context is None or layout is None:
        return key
    about = contexts.get(context)
    if about is None:  # an eval.json from before `contexts`: the context's name is its factors (or "standard")
        return f"{context} {layout.upper()}"
    return f"{about['title']} {layout.upper()}\n{' + '.join(about['varies']) or 'no factor'}"


def _env_label(name: str, factors: list[str] | None) -> str:
    """A Meta-World test environment as a heatmap column: its number, then the factors it varies, one a line."""
    if not name.isdigit():  # an ablation's environment: named by its factors
        return name
    return "\n".join([f"env {name}", *(factors or ["standard"])]) if factors is not None else f"env {name}"


def make_report(run_dir: str | Path, cross_task: str | Path | None = None) -> Path:
    """Write PNGs and summary.md into RUN_DIR/report; returns the summary's path."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FameError(f"{run_dir} is not a run directory (make one with `fame-train all --out {run_dir}`)")
    out = run_dir / "report"
    lines = [f"# FAME report: {run_dir}", ""]
    evals = sorted(p for p in run_dir.rglob("eval*.json") if "report" not in p.parts and _is_eval(p))
    if evals:
        lines += ["## Success rates", ""]
        for path in evals:
            lines += _success_section(json.loads(path.read_text()), path, out)
    curves = _curves(run_dir)
    if curves:
        png = training_curves(curves, out / "training_curves.png", title="periodic evaluation")
        lines += ["## Training curves", "", f"![training curves]({png.name})", ""]
    moe = next((d for d in (run_dir / "moe", run_dir) if (d / "config.json").is_file()), None)
    if moe is not None:
        policy = load_policy(moe)
        data_dir = run_dir / "data"
        if policy.config.mode == "moe" and data_dir.is_dir():
            lines += _dataset_gates(
                policy,
                data_dir,
                out / "gate_heatmap_datasets.png",
                "Gate weights per dataset",
                "mean gate weights on the training datasets",
            )
        groups = _tsne_groups(policy, data_dir) if data_dir.is_dir() else {}
        if groups:
            png = tsne_scatter(groups, out / "tsne.png")
            lines += ["## Features of two trajectories (t-SNE)", "", f"![t-SNE]({png.name})", ""]
        if cross_task is not None and policy.config.mode == "moe":
            cross = Path(cross_task)
            lines += _dataset_gates(
                policy,
                cross,
                out / "cross_task_gates.png",
                "Cross-task gate weights",
                f"gate trained on {run_dir.name}, fed {cross.name}",
            )
        if policy.config.encoder_weights_source == "random":
            lines += ["Note: the encoder had no pretrained weights (random initialisation).", ""]
    if len(lines) == 2:
        raise FameError(f"{run_dir} holds no evaluation results, training logs or checkpoints to report on")
    out.mkdir(parents=True, exist_ok=True)
    summary = out / "summary.md"
    summary.write_text("\n".join(lines))
    return summary
