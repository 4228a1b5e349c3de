"""FAME's phase rules: what each of the three phases (and the DP baselines) trains, fits and records.

The mechanics (optimiser, EMA, resuming, DDP, checkpoints) are the kit's one loop, fame.training.
"""

from __future__ import annotations

import datetime as dt
import logging
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

import fame
from fame.checkpoint import save_policy
from fame.contracts import delta_dims
from fame.data.dataset import EpisodeArrays, SequenceDataset
from fame.data.episode import Episode
from fame.data.normalize import MinMaxNormalizer
from fame.errors import ConfigError
from fame.features import cached_features
from fame.models.policy import DiffusionPolicy, PolicyConfig
from fame.training import TrainConfig, Trainer, TrainResult, is_main_process
from fame.training import dist as _dist

__all__ = [
    "PHASES",
    "Normalization",
    "TrainConfig",
    "TrainResult",
    "configure_phase",
    "fraction_outside",
    "is_main_process",
    "observed",
    "param_group",
    "train_phase",
]

log = logging.getLogger(__name__)

PHASES = ("warmup", "adapter", "moe", "baseline")


# ----- the normalised frame a head works in -------------------------------------------------------------------------
@dataclass
class Normalization:
    """A head's normalisers by batch key ("action", "proprio", ...) and the datasets they were fit on."""

    normalizers: dict[str, MinMaxNormalizer]
    sources: list[str]

    @classmethod
    def fit(
        cls, columns: Sequence[dict[str, np.ndarray]], action_dim: int, sources: Sequence[str] = ()
    ) -> Normalization:
        """One normaliser per key, fit on the union of the rows of every dict in `columns` (as `observed` gives them).
        The ranges of the position deltas include 0, so the "hold still" padding is inside [-1, 1] where DDIM can
        reach it."""
        hold = delta_dims(action_dim)
        return cls(
            {
                key: MinMaxNormalizer.fit(np.concatenate([c[key] for c in columns]), hold if key == "action" else ())
                for key in columns[0]
            },
            list(sources),
        )

    def apply(self, policy: DiffusionPolicy) -> None:
        """Set these normalisers on `policy`."""
        n = self.normalizers
        policy.set_normalizers(n["action"], n["proprio"], n.get("state"))


def observed(data: EpisodeArrays | Episode, config: PolicyConfig) -> dict[str, np.ndarray]:
    """What a head's normalisers cover, by batch key: the actions (N, A) and proprio (N, P) and, for a state
    policy, the simulator's state (N, S)."""
    columns = {"action": data.actions, "proprio": data.proprio}
    if config.uses_state:
        columns["state"] = data.require_state() if isinstance(data, EpisodeArrays) else data.state
    return columns


def fraction_outside(norm: MinMaxNormalizer, x: np.ndarray) -> float:
    """The fraction of rows of `x` (N, D) with an entry outside the normaliser's range: beyond [-1, 1] once
    normalised, where a sampler that clips there cannot reach them."""
    tol = 1e-6
    return float(np.mean(((x < norm.min - tol) | (x > norm.max + tol)).any(axis=1)))


# ----- which parameters each phase trains --------------------------------------------------------------------------
def configure_phase(policy: DiffusionPolicy, phase: str, factor: str | None = None) -> list[str]:
    """Freeze and unfreeze for `phase`, switch the policy's mode; returns the names of the trainable parameters.

    warmup: the DP head on f' (mode dp). adapter: only the adapter of `factor` (created if new), head frozen.
    moe: the gate and a fresh DP head over the frozen adapters. baseline: the head (and the encoder if
    config.train_encoder, for ResNet-DP end to end).
    """
    if phase not in PHASES:
        raise ConfigError(f"unknown phase {phase!r}; choose from {PHASES}")
    cfg = policy.config
    if not cfg.uses_image and phase not in ("warmup", "baseline"):
        raise ConfigError(f"a state policy trains its head only (warmup or baseline), not the {phase} phase")
    if phase == "adapter" and not factor:
        raise ConfigError("the adapter phase needs the factor the adapter is for (e.g. factor='lighting')")
    if phase == "moe" and not cfg.factors:
        raise ConfigError("the moe phase needs trained adapters: run the adapter phase for each factor first")
    if cfg.train_encoder and phase != "baseline":
        raise ConfigError("train_encoder is only for the baseline phase: FAME's encoder stays frozen")
    # Structure first (new modules start trainable), then freeze everything and unfreeze the phase's part.
    if phase == "adapter" and factor not in cfg.factors:
        policy.add_factor(factor)
    device = next(policy.head.parameters()).device
    if phase == "moe":
        policy.reset_head()
        policy.moe.reset_gate()
        policy.moe.to(device)
    else:
        policy.moe.gate = None  # a gate is only meaningful over the adapters it was trained with (phase 3)
    policy.requires_grad_(False)
    if phase in ("warmup", "baseline"):
        cfg.mode = "dp"
        policy.head.requires_grad_(True)
        if policy.encoder is not None:
            policy.encoder.requires_grad_(cfg.train_encoder)
    elif phase == "adapter":
        cfg.mode = f"adapter:{factor}"
        policy.moe.adapters[cfg.factors.index(factor)].requires_grad_(True)
    else:
        cfg.mode = "moe"
        policy.head.requires_grad_(True)
        policy.moe.gate.requires_grad_(True)
    return [n for n, p in policy.named_parameters() if p.requires_grad]


# ----- one phase ---------------------------------------------------------------------------------------------------
def train_phase(
    policy: DiffusionPolicy,
    data: EpisodeArrays,
    phase: str,
    cfg: TrainConfig,
    out_dir: str | Path,
    factor: str | None = None,
    data_sources: Sequence[str] = (),
    configure: bool = True,
    on_checkpoint: Callable[[int, Path], dict[str, Any]] | None = None,
    normalization: Normalization | None = None,
    encoder_lr_scale: float = 1.0,
) -> TrainResult:
    """Train `policy` in place for one phase on `data`; writes a checkpoint (EMA weights) to `out_dir`.

    Interrupting (Ctrl-C) saves a resumable state first; running the same call again continues from it exactly.
    `configure=False` trains the parameters already marked trainable (the caller ran configure_phase).
    `normalization`: the frame a new head (warmup, moe, baseline) trains in; None fits it on `data`. The adapter phase
    keeps the frozen head's, so a warm-up before adapters wants one fit on every phase's datasets (the pipeline's).
    `on_checkpoint(epochs_done, out_dir)` runs after every periodic checkpoint and at the end (e.g. an evaluation
    of the checkpoint just written); what it returns is kept in `result.curve` and train_log.json.
    `encoder_lr_scale`: a trainable encoder (and a student's projection) learns at this times cfg.lr, the rest at
    cfg.lr (DiffusionPolicy.param_groups, as fine-tuning does).
    """
    if not 0 < encoder_lr_scale <= 10:
        raise ConfigError(f"encoder_lr_scale must lie in (0, 10], not {encoder_lr_scale}")
    _dist.seed_everything(cfg.seed)  # what configure_phase builds (a new adapter, gate or head) follows the seed
    trainable = configure_phase(policy, phase, factor) if configure else None
    pcfg = policy.config
    if pcfg.uses_image and data.image_size != pcfg.image_size:
        raise ConfigError(
            f"data images are {data.image_size}, the policy wants {pcfg.image_size}: load with image_size"
        )
    if data.frame_size is not None:  # evaluation renders live frames at this size before the one preprocessing
        pcfg.frame_size = data.frame_size
    hold = delta_dims(pcfg.action_dim)
    frame = _set_frame(policy, data, phase, normalization, data_sources)

    identity = {"phase": phase, "factor": factor, "data_hash": data.content_hash()}
    if encoder_lr_scale != 1.0:  # a resumed run must keep its rates (absent at 1, so older states still resume)
        identity["encoder_lr_scale"] = encoder_lr_scale
    name = f"{phase}{':' + factor if factor else ''}"
    trainer = Trainer(policy, cfg, out_dir, save_policy, identity, name=name, seed=False)
    features = _features(policy, data, cfg, trainer)
    if pcfg.uses_image and (phase == "warmup" or (phase == "baseline" and not pcfg.train_encoder)):
        # The standardisation belongs to the frozen encoder side: fitted once, on the warm-up data.
        stats_from = features
        if stats_from is None:
            stats_from = cached_features(
                policy.encoder, data, cfg.cache_dir, trainer.device, progress=False, write=False
            )
        policy.set_feature_stats(stats_from.to(trainer.device))
    dataset = SequenceDataset(
        data,
        pcfg.obs_horizon,
        pcfg.pred_horizon,
        pcfg.action_horizon,
        policy.action_norm,
        policy.proprio_norm,
        features,
        hold_dims=hold,
        state_norm=policy.state_norm if pcfg.uses_state else None,
        images=pcfg.uses_image,
    )
    trainable = trainable or [n for n, p in policy.named_parameters() if p.requires_grad]

    def record(result: TrainResult) -> None:  # provenance goes into the checkpoint that is about to be written
        pcfg.provenance.append(
            {
                "phase": phase,
                "factor": factor,
                "datasets": list(data_sources),
                "data_hash": identity["data_hash"],
                "episodes": data.num_episodes,
                "frames": data.num_frames,
                "incomplete_episodes": data.num_incomplete,
                "normalization": frame,
                "epochs": cfg.epochs,
                "seed": cfg.seed,
                "final_loss": result.epoch_losses[-1] if result.epoch_losses else None,
                "trainable": _groups(trainable),
                "world_size": trainer.world,
                "kit_version": fame.__version__,
                "finished": dt.datetime.now(dt.UTC).isoformat(),
                "train_config": asdict(cfg),
                "encoder_lr_scale": encoder_lr_scale,
            }
        )

    log_extra = {"phase": phase, "factor": factor, "trainable": _groups(trainable)}
    groups = None
    if encoder_lr_scale != 1.0:
        groups = policy.param_groups(cfg.lr, encoder_lr_scale)
        log_extra["encoder_lr_scale"] = encoder_lr_scale
    result = trainer.fit(
        dataset, param_groups=groups, on_checkpoint=on_checkpoint, on_finish=record, log_extra=log_extra
    )
    result.phase, result.factor, result.trainable = phase, factor, trainable
    return result


def _set_frame(
    policy: DiffusionPolicy,
    data: EpisodeArrays,
    phase: str,
    normalization: Normalization | None,
    data_sources: Sequence[str],
) -> dict[str, Any]:
    """A new head's normalisers set (given, or fit on `data`); the adapter phase keeps the frozen head's and warns when
    its actions fall beyond them. Returns the frame's provenance: what it was fit on, the share of frames outside."""
    if phase in ("warmup", "baseline", "moe"):
        normalization = normalization or Normalization.fit(
            [observed(data, policy.config)], policy.config.action_dim, data_sources
        )
        normalization.apply(policy)
        frame: dict[str, Any] = {"fit_on": normalization.sources}
    elif policy.action_norm is None or policy.proprio_norm is None:
        raise ConfigError("the adapter phase starts from a warmed-up policy: run the warmup phase first")
    elif normalization is not None:
        raise ConfigError("the adapter phase keeps the frozen head's normalisation: pass none to it")
    else:
        frame = {"fit_on": "the frozen head's"}
    frame["actions_outside"] = outside = fraction_outside(policy.action_norm, data.actions)
    if outside:
        log.warning(
            "%.0f %% of the %s phase's frames have an action beyond the head's normalisation range, which the policy "
            "cannot produce: fit the warm-up's normalisation on every phase's datasets (run_warmup's norm_data)",
            100 * outside, phase,
        )  # fmt: skip
    return frame


def _features(policy: DiffusionPolicy, data: EpisodeArrays, cfg: TrainConfig, trainer: Trainer) -> Any:
    """The frozen encoder's features of every frame, from the cache (rank 0 writes it), or None to encode per batch."""
    if not cfg.feature_cache or policy.config.train_encoder or not policy.config.uses_image:
        return None
    features = None
    if trainer.is_main:
        features = cached_features(policy.encoder, data, cfg.cache_dir, trainer.device, progress=cfg.progress)
    _dist.barrier(trainer.world)
    if not trainer.is_main:
        features = cached_features(policy.encoder, data, cfg.cache_dir, trainer.device, progress=False, write=False)
    return features


def param_group(name: str) -> str:
    """A parameter's module group: encoder, head, moe.gate or moe.adapters.K."""
    parts = name.split(".")
    if parts[:2] == ["moe", "adapters"]:
        return ".".join(parts[:3])
    return ".".join(parts[:2]) if parts[0] == "moe" else parts[0]


def _groups(names: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(param_group(n) for n in names))
