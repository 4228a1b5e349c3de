"""`fame-deploy eval`: the paper's real-world protocol on the mock, success per context, in Table II's layout.

The paper (V-B, Evaluation): "we define both In-Distribution (ID) and Out-of-Distribution (OOD) scenarios within three
generalization contexts ... we create OOD conditions by randomly adjusting the initial positions of workpieces and
making slight modifications to the relative positions between workpieces and the drawer ... For each generalization
context, the ID scenarios are evaluated 15 times, and the OOD scenarios are evaluated 5 times." The contexts are
Table II's columns: camera position, table texture, and both. Its "Average" is the pooled success over all 60 episodes
(FAME: (15·87 + 5·60 + 15·80 + 5·40 + 15·67 + 5·40) / 60 = 70, as printed), so the kit pools the same way.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from deploy.run import RunConfig, policy_record, run_episodes
from deploy.runner import RunnerConfig, RunStopped
from fame.errors import ConfigError

log = logging.getLogger(__name__)

CONTEXTS: dict[str, tuple[str, ...]] = {
    "camera_pose": ("camera_pose",),
    "table_texture": ("table_texture",),
    "camera_pose+table_texture": ("camera_pose", "table_texture"),
}
TITLES = {
    "camera_pose": "Camera Pos",
    "table_texture": "Table Texture",
    "camera_pose+table_texture": "Camera Pos & Table Texture",
}


@dataclass
class DeployEvalConfig:
    """The protocol: contexts, episodes per ID and OOD cell (the paper's 15 and 5), seed, episode length."""

    out: str
    contexts: tuple[str, ...] = tuple(CONTEXTS)
    episodes_id: int = 15
    episodes_ood: int = 5
    seed: int = 0
    max_seconds: float = 60.0
    split: str = "train"  # the factor values' range; the paper's ID/OOD axis is the task layout
    runner: RunnerConfig = field(default_factory=RunnerConfig)

    def __post_init__(self) -> None:
        unknown = [c for c in self.contexts if c not in CONTEXTS]
        if unknown:
            raise ConfigError(f"unknown contexts {unknown}: use {', '.join(CONTEXTS)}")
        if self.episodes_id < 0 or self.episodes_ood < 0 or self.episodes_id + self.episodes_ood == 0:
            raise ConfigError("episodes_id and episodes_ood must be >= 0, and not both 0")

    def record(self) -> dict[str, Any]:
        """The protocol as eval.json stores it (JSON types), to compare a finished evaluation with."""
        return json.loads(json.dumps(asdict(self)))


def evaluate_on_mock(policy: Any, policy_dir: str, cfg: DeployEvalConfig, runtime: str = "torch") -> dict[str, Any]:
    """Every context x {ID, OOD} on a simulated-clock mock (inference pauses simulated time unless cfg.runner says
    otherwise); episodes are logged under cfg.out/<context>-<id|ood>/. Returns the results (also eval.json, eval.md)."""
    from deploy.camera import make_camera
    from deploy.factory import make_robot
    from deploy.session import Screen, Session

    out = Path(cfg.out)
    record = policy_record(policy, policy_dir, runtime)
    h, w = policy.config.frame_size or (240, 320)
    cells: dict[str, dict[str, Any]] = {}
    arm = make_robot("mock", realtime=False)
    with arm, make_camera("mock", robot=arm, width=w, height=h) as cam:
        for ci, context in enumerate(cfg.contexts):
            for li, (layout, n) in enumerate((("id", cfg.episodes_id), ("ood", cfg.episodes_ood))):
                if n == 0:
                    continue
                # Each cell its own draws (layouts, factor values, sampler noise), reproducible from the seed.
                seed = int(np.random.SeedSequence([cfg.seed, ci, li]).generate_state(1)[0] % 2**31)
                run_cfg = RunConfig(
                    out=str(out / f"{context}-{layout}"),
                    episodes=n,
                    max_seconds=cfg.max_seconds,
                    vary=CONTEXTS[context],
                    split=cfg.split,
                    ood=layout == "ood",
                    seed=seed,
                    runner=replace(cfg.runner, seed=seed),
                )
                stopped = None
                arm.recover()  # the previous cell's session stopped the mock as it closed
                session = Session(arm, cam, run_cfg.record, Screen(None, ""))
                try:
                    results = run_episodes(session, policy, run_cfg, record)
                except RunStopped as e:  # the stopped episode and those not run count as failures
                    log.error("%s %s: %s", context, layout, e)
                    results, stopped = list(getattr(e, "results", [])), str(e)
                ok = sum(bool(r.success) for r in results)
                gates = [r.gate_weights for r in results if r.gate_weights is not None]
                cells[f"{context}/{layout}"] = {
                    "context": context,
                    "layout": layout,
                    "episodes": n,  # planned; a stop ends the cell, the rest count as failures
                    "episodes_run": len(results),
                    "stopped": stopped,
                    "successes": ok,
                    "success_rate": ok / n,
                    "gate_weights": np.mean(gates, axis=0).tolist() if gates else None,  # MoE: mean over episodes
                    "episodes_detail": [asdict(r) for r in results],
                }
                log.info("%s %s: %d/%d", context, layout, ok, len(results))
    total = sum(c["episodes"] for c in cells.values())
    result = {
        "policy": record,
        "protocol": cfg.record(),
        "cells": cells,
        "average": sum(c["successes"] for c in cells.values()) / total if total else 0.0,
        "factors": list(policy.config.factors),
        "robot": arm.info(),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "eval.json").write_text(json.dumps(result, indent=2, default=str))
    (out / "eval.md").write_text(table_ii(result))
    return result


def table_ii(result: dict[str, Any], name: str = "policy") -> str:
    """The results as Table II: one row, ID and OOD success (%) per context, then the pooled average."""
    contexts = [c for c in CONTEXTS if any(k.startswith(c + "/") for k in result["cells"])]
    head = "| | " + " | ".join(f"{TITLES[c]} ID | {TITLES[c]} OOD" for c in contexts) + " | Average |"
    sep = "|---" * (2 * len(contexts) + 2) + "|"
    cells = []
    for c in contexts:
        for layout in ("id", "ood"):
            cell = result["cells"].get(f"{c}/{layout}")
            cells.append(
                "-" if cell is None else f"{100 * cell['success_rate']:.0f} ({cell['successes']}/{cell['episodes']})"
            )
    row = f"| {name} | " + " | ".join(cells) + f" | {100 * result['average']:.0f} |"
    note = (
        "\nSuccess rate (%) on the MuJoCo mock, simulated clock; ID: training-region layouts, OOD: workpieces outside "
        "it and the drawer shifted (the paper's Table II layout; Average pools all episodes, as the paper's does).\n"
    )
    return "\n".join([head, sep, row]) + "\n" + note
