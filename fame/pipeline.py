"""The three FAME phases (and the baselines) from folders of episodes to checkpoints: what the CLI and the demo call."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import torch

from fame.checkpoint import load_policy, save_policy
from fame.data.dataset import EpisodeArrays
from fame.errors import ConfigError
from fame.models.policy import DiffusionPolicy, PolicyConfig
from fame.train import TrainConfig, TrainResult, is_main_process, train_phase

log = logging.getLogger(__name__)


def _load(folders: Sequence[str | Path], policy: DiffusionPolicy, recover: bool) -> EpisodeArrays:
    return EpisodeArrays.load(list(folders), image_size=policy.config.image_size, recover=recover)


def run_warmup(
    policy_cfg: PolicyConfig, data: Sequence[str | Path], out: str | Path, cfg: TrainConfig, recover: bool = False
) -> tuple[DiffusionPolicy, TrainResult]:
    """Phase 1: a DP head on the frozen encoder's features of the standard dataset D0."""
    torch.manual_seed(cfg.seed)  # the head's (and a random encoder's) initialisation follows the seed
    policy = DiffusionPolicy(policy_cfg)
    result = train_phase(policy, _load(data, policy, recover), "warmup", cfg, out, data_sources=[str(d) for d in data])
    return policy, result


def run_adapters(
    start: str | Path | DiffusionPolicy,
    factor_data: dict[str, Sequence[str | Path]],
    out: str | Path,
    cfg: TrainConfig,
    recover: bool = False,
) -> tuple[DiffusionPolicy, list[TrainResult]]:
    """Phase 2: one adapter per factor, each on its own D_k, with encoder and head frozen.

    Each adapter's checkpoint goes to out/<factor>/; the policy with every adapter goes to out/.
    """
    if not factor_data:
        raise ConfigError("name at least one factor and its dataset (FACTOR=DIR)")
    policy = start if isinstance(start, DiffusionPolicy) else load_policy(start)
    results = []
    for factor, folders in factor_data.items():
        data = _load(folders, policy, recover)
        results.append(
            train_phase(
                policy, data, "adapter", cfg, Path(out) / factor, factor=factor, data_sources=[str(d) for d in folders]
            )
        )
    if is_main_process():
        save_policy(policy, out)
    return policy, results


def run_moe(
    start: str | Path | DiffusionPolicy,
    data: Sequence[str | Path],
    out: str | Path,
    cfg: TrainConfig,
    recover: bool = False,
) -> tuple[DiffusionPolicy, TrainResult]:
    """Phase 3: the gate and a new DP head on D_multi, with encoder and adapters frozen."""
    policy = start if isinstance(start, DiffusionPolicy) else load_policy(start)
    result = train_phase(policy, _load(data, policy, recover), "moe", cfg, out, data_sources=[str(d) for d in data])
    return policy, result


def run_baseline(
    policy_cfg: PolicyConfig, data: Sequence[str | Path], out: str | Path, cfg: TrainConfig, recover: bool = False
) -> tuple[DiffusionPolicy, TrainResult]:
    """A plain DP with any encoder (frozen, or trained end to end with policy_cfg.train_encoder)."""
    torch.manual_seed(cfg.seed)
    policy = DiffusionPolicy(policy_cfg)
    if policy_cfg.train_encoder and cfg.feature_cache:
        log.info("the encoder trains end to end: features are not cached")
    result = train_phase(
        policy, _load(data, policy, recover), "baseline", cfg, out, data_sources=[str(d) for d in data]
    )
    return policy, result
