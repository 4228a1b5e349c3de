"""The FAME teacher on the robot cell's twin: the mock pick-and-place scene as a factor environment (D0, one D_k per
scene factor and Dmulti from the scripted expert), the three phases, Table II on the mock, and the report."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from deploy.evaluate import EVAL_MAX_SECONDS, DeployEvalConfig
from deploy.scene import SCENE_FACTORS
from fame.data.folder import EpisodeFolder
from fame.errors import ConfigError
from fame.models.policy import PolicyConfig
from fame.pipeline import PhaseConfig, StepTimings, dataset_names, run_phases
from fame.train import TrainConfig
from teleop.record import RecordConfig, SessionStats

log = logging.getLogger(__name__)

TWIN_ENV = "xarm-pick-place"
FACTORS = SCENE_FACTORS  # D1 camera_pose, D2 table_texture, D3 lighting
# D_multi: "any subset of i factors vary simultaneously, with i in {2,3,4,K}" (paper, III-A); K = 3 here.
MULTI_SIZES = (2, 3)
DATASETS = tuple(dataset_names(FACTORS))


def dataset_vary(dataset: str) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """The scene factors a twin dataset varies, and the subset sizes for Dmulti: () for D0, one for D_k."""
    if dataset not in DATASETS:
        raise ConfigError(
            f"unknown twin dataset {dataset!r}: D0 (standard), "
            + ", ".join(f"D{k + 1} ({f})" for k, f in enumerate(FACTORS))
            + " or Dmulti"
        )
    if dataset == "D0":
        return (), ()
    if dataset == "Dmulti":
        return FACTORS, MULTI_SIZES
    return (FACTORS[int(dataset[1:]) - 1],), ()


def dataset_seed(seed: int, dataset: str) -> int:
    """The recording seed of one dataset: every dataset its own layouts and factor draws."""
    return int(np.random.SeedSequence([seed, DATASETS.index(dataset), 7]).generate_state(1)[0] % 2**31)


def record_scripted(
    out: str | Path,
    episodes: int,
    vary: tuple[str, ...] = (),
    vary_sizes: tuple[int, ...] = (),
    seed: int = 0,
    size: tuple[int, int] = (320, 240),
    max_seconds: float = 40.0,
) -> SessionStats | None:
    """`episodes` successful scripted-expert episodes in `out` through the same recording path as `fame-teleop record
    --expert scripted`; resumable (the episodes already there count). None when the folder was complete."""
    from teleop.run import RecordSetup, record

    have = len(EpisodeFolder(out, owner=False).indices()) if Path(out).is_dir() else 0
    if have >= episodes:
        return None
    cfg = RecordConfig(
        out=str(out),
        episodes=episodes - have,
        max_seconds=max_seconds,
        on_interrupt="discard",
        vary=vary,
        vary_sizes=vary_sizes,
        seed=seed,
    )
    stats = record(cfg, RecordSetup(expert="scripted", size=size))
    log.info("%s: %d episodes, %d failed attempts", out, len(stats.kept), stats.failures)
    return stats


def collect_twin(
    dataset: str,
    episodes: int,
    out: str | Path,
    seed: int = 0,
    size: tuple[int, int] = (320, 240),
    max_seconds: float = 40.0,
) -> SessionStats | None:
    """One twin dataset (D0, D1..D3 or Dmulti) of `episodes` scripted demonstrations in `out`, resumable."""
    vary, sizes = dataset_vary(dataset)
    return record_scripted(out, episodes, vary, sizes, dataset_seed(seed, dataset), size, max_seconds)


def _default_evaluation() -> DeployEvalConfig:
    return DeployEvalConfig(out="", max_seconds=EVAL_MAX_SECONDS)


@dataclass
class TwinConfig(PhaseConfig):
    """The twin chain: datasets recorded at `size` (W, H) by the scripted expert, the three phases, then Table II
    on the mock (evaluation.out is set to OUT/eval)."""

    size: tuple[int, int] = (320, 240)  # the recorded frames (W, H); the policy resizes to its image size
    max_seconds: float = 40.0  # per recorded episode; the expert's slowest measured took 14.1 s (EVAL_MAX_SECONDS)
    evaluation: DeployEvalConfig = field(default_factory=_default_evaluation)


def evaluate_twin(policy_dir: str | Path, cfg: DeployEvalConfig, runtime: str = "torch") -> dict[str, Any]:
    """Table II on the mock for a checkpoint, resumed cell by cell: the cells cfg.out holds for this checkpoint's
    weights under the same protocol are kept, the unfinished ones rerun from empty folders, and those of other weights
    (the checkpoint was trained further) or another protocol evaluated afresh."""
    from deploy.evaluate import evaluate_policy

    return evaluate_policy(str(policy_dir), cfg, runtime, restart=True)


def train_twin(
    policy_cfg: PolicyConfig, out: Path, cfg: TrainConfig, twin: TwinConfig, timed: StepTimings | None = None
) -> Path:
    """Record the twin's datasets into OUT/data and train the three phases on them; returns OUT/moe (resumable)."""
    if policy_cfg.camera != "realsense":
        raise ConfigError(f"the twin's camera is the mock's 'realsense', not {policy_cfg.camera!r}: --camera realsense")
    timed = timed or StepTimings(out)
    bar = tqdm(DATASETS, desc="twin datasets", unit="set", disable=not cfg.progress)
    for name in bar:
        bar.set_postfix_str(f"{name}: {twin.episodes} scripted episodes")
        with timed(f"collect {name}"):
            collect_twin(name, twin.episodes, out / "data" / name, cfg.seed, twin.size, twin.max_seconds)
    return run_phases(policy_cfg, out, FACTORS, cfg, twin, timed)


def run_twin(policy_cfg: PolicyConfig, out: str | Path, cfg: TrainConfig, twin: TwinConfig | None = None) -> dict:
    """The chain on the twin: record D0, D1..D3, Dmulti -> warmup -> adapters -> moe -> Table II on the mock.

    Resumable like `fame-train all`: rerunning the same command skips complete datasets and finished phases, and an
    evaluation already done for the same weights and protocol. Returns the evaluation (OUT/eval/eval.json, eval.md).
    """
    twin = twin or TwinConfig()
    out = Path(out)
    timed = StepTimings(out)
    moe = train_twin(policy_cfg, out, cfg, twin, timed)
    evaluation = replace(twin.evaluation, out=str(out / "eval"), seed=cfg.seed)
    with timed("eval"):
        return evaluate_twin(moe, evaluation)
