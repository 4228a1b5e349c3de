"""One trainer for FAME's three phases and the DP baselines, on CPU, one GPU, or several under torchrun."""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as torch_dist
from diffusers.optimization import get_cosine_schedule_with_warmup
from safetensors.torch import load_file
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

import fame
from fame.checkpoint import save_policy, save_tensors_atomic, write_json_atomic
from fame.data.dataset import EpisodeArrays, SequenceDataset, delta_dims
from fame.data.normalize import MinMaxNormalizer
from fame.errors import ConfigError
from fame.features import cached_features
from fame.models.ema import EMA
from fame.models.policy import DiffusionPolicy

log = logging.getLogger(__name__)

PHASES = ("warmup", "adapter", "moe", "baseline")
STATE_DIR = "train_state"
# Settings that may change between an interrupted run and its resumption without changing what is trained.
_RESUME_FREE = ("device", "num_workers", "checkpoint_every", "cache_dir", "resume", "progress", "feature_cache")


@dataclass
class TrainConfig:
    """Optimisation settings shared by every phase (defaults follow diffusion policy's)."""

    epochs: int = 100
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-6
    lr_warmup_steps: int = 100
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    num_workers: int = 0
    checkpoint_every: int = 10  # epochs between checkpoints (policy + resumable state)
    use_ema: bool = True
    feature_cache: bool = True  # cache frozen-encoder features on disk instead of re-encoding every batch
    cache_dir: str | None = None
    resume: bool = True  # continue from out_dir/train_state when it exists
    progress: bool = True

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.checkpoint_every < 1:
            raise ConfigError("epochs, batch_size and checkpoint_every must be at least 1")
        if self.lr <= 0 or self.lr_warmup_steps < 0 or self.num_workers < 0:
            raise ConfigError("lr must be positive; lr_warmup_steps and num_workers must not be negative")


@dataclass
class TrainResult:
    """What a phase did: per-epoch mean losses, which parameters trained, where the checkpoint went."""

    phase: str
    factor: str | None = None
    epoch_losses: list[float] = field(default_factory=list)
    step_losses: list[float] = field(default_factory=list)
    trainable: list[str] = field(default_factory=list)
    checkpoint: Path | None = None  # None on the ranks that do not write
    seconds: float = 0.0
    samples_per_second: float = 0.0
    curve: list[dict[str, Any]] = field(default_factory=list)  # what on_checkpoint returned, with the epoch


def is_main_process() -> bool:
    """True unless this is a non-zero rank under torchrun: only the main process writes files and reports."""
    return int(os.environ.get("RANK", "0")) == 0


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
        policy.encoder.requires_grad_(cfg.train_encoder)
    elif phase == "adapter":
        cfg.mode = f"adapter:{factor}"
        policy.moe.adapters[cfg.factors.index(factor)].requires_grad_(True)
    else:
        cfg.mode = "moe"
        policy.head.requires_grad_(True)
        policy.moe.gate.requires_grad_(True)
    return [n for n, p in policy.named_parameters() if p.requires_grad]


# ----- distributed helpers -----------------------------------------------------------------------------------------
def _dist_setup(device: str) -> tuple[int, int, torch.device]:
    """(rank, world size, device); initialises the process group when launched by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if world > 1:
        if not torch_dist.is_initialized():
            torch_dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
        rank = torch_dist.get_rank()
        if device.startswith("cuda"):
            local = int(os.environ.get("LOCAL_RANK", "0"))
            torch.cuda.set_device(local)
            return rank, world, torch.device("cuda", local)
        return rank, world, torch.device(device)
    return 0, 1, torch.device(device)


def _mean_over_ranks(value: float, world: int, device: torch.device) -> float:
    if world == 1:
        return value
    t = torch.tensor([value], device=device)
    torch_dist.all_reduce(t)
    return float(t) / world


def _barrier(world: int) -> None:
    if world > 1:
        torch_dist.barrier()


# ----- resumable state ---------------------------------------------------------------------------------------------
@dataclass
class _Progress:
    """Where training stands: the epoch in progress, how many of its batches ran, and their losses.

    `epoch_gen` is the loader generator's state at the start of that epoch, so a resumed run replays the epoch's
    batch order and skips the batches already trained on: the result equals an uninterrupted run.
    """

    epoch: int = 0
    batch: int = 0
    losses: list[float] = field(default_factory=list)
    epoch_gen: torch.Tensor | None = None


def _identity(phase: str, factor: str | None, data: EpisodeArrays, cfg: TrainConfig) -> dict[str, Any]:
    """What a saved state must agree with to be resumed."""
    settings = {k: v for k, v in asdict(cfg).items() if k not in _RESUME_FREE}
    return {"phase": phase, "factor": factor, "data_hash": data.content_hash(), "train_config": settings}


def _check_identity(directory: Path, want: dict[str, Any]) -> None:
    have = json.loads((directory / "state.json").read_text()).get("identity", {})
    diffs = [f"{k}: saved {have.get(k)!r}, now {v!r}" for k, v in want.items() if have.get(k) != v]
    if diffs:
        raise ConfigError(
            f"{directory} holds an interrupted run of something else ({'; '.join(diffs)}): "
            "rerun with the same settings to resume it, or pass --no-resume (resume=False) to start over"
        )


def _save_state(
    directory: Path,
    policy: DiffusionPolicy,
    opt: torch.optim.Optimizer,
    sched: Any,
    ema: EMA | None,
    progress: _Progress,
    result: TrainResult,
    identity: dict[str, Any],
) -> None:
    tensors = {f"model.{k}": v for k, v in policy.state_dict().items()}
    opt_state = opt.state_dict()
    scalars: dict[str, Any] = {}
    for idx, st in opt_state["state"].items():
        for key, val in st.items():
            if torch.is_tensor(val):
                tensors[f"optim.{idx}.{key}"] = val
            else:
                scalars[f"{idx}.{key}"] = val
    if ema is not None:
        tensors.update(ema.state_dict())
    tensors["rng.torch"] = torch.get_rng_state()
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    tensors["rng.epoch_loader"] = progress.epoch_gen
    save_tensors_atomic(directory / "state.safetensors", tensors)
    write_json_atomic(
        directory / "state.json",
        {
            "identity": identity,
            "epoch": progress.epoch,
            "batch": progress.batch,
            "partial_losses": progress.losses,
            "param_groups": opt_state["param_groups"],
            "optim_scalars": scalars,
            "scheduler": {k: v for k, v in sched.state_dict().items() if k != "lr_lambdas"},
            "ema_steps": ema.step_count if ema else 0,
            "curve": result.curve,
            "epoch_losses": result.epoch_losses,
            "step_losses": result.step_losses,
            "policy": policy.config.to_dict(),
        },
    )


def _load_model_state(directory: Path, policy: DiffusionPolicy) -> None:
    """The weights of a saved state (before anything is computed from them, such as cached features)."""
    tensors = load_file(directory / "state.safetensors")
    policy.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})


def _load_state(
    directory: Path, opt: torch.optim.Optimizer, sched: Any, ema: EMA | None, result: TrainResult, rank: int, seed: int
) -> _Progress:
    """Restore the optimiser, schedule, EMA, random states and losses; returns where to continue."""
    meta = json.loads((directory / "state.json").read_text())
    tensors = load_file(directory / "state.safetensors")
    state: dict[int, dict[str, Any]] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, idx, key = k.split(".", 2)
            state.setdefault(int(idx), {})[key] = v
    for k, v in meta["optim_scalars"].items():
        idx, key = k.split(".", 1)
        state.setdefault(int(idx), {})[key] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
    sched_state = sched.state_dict()
    sched_state.update(meta["scheduler"])
    sched.load_state_dict(sched_state)
    if ema is not None:
        ema.load_state_dict(tensors, meta["ema_steps"])
    if rank == 0:
        torch.set_rng_state(tensors["rng.torch"])
        cuda = [tensors[k] for k in sorted(k for k in tensors if k.startswith("rng.cuda."))]
        if cuda and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(cuda[: torch.cuda.device_count()])
    else:  # only rank 0's generator was saved: the others draw fresh, distinct noise
        torch.manual_seed(seed + rank + 7919 * (meta["epoch"] + 1))
    result.epoch_losses, result.step_losses = meta["epoch_losses"], meta["step_losses"]
    result.curve = meta.get("curve", [])
    return _Progress(meta["epoch"], meta["batch"], meta["partial_losses"], tensors["rng.epoch_loader"])


# ----- the trainer -------------------------------------------------------------------------------------------------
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
) -> TrainResult:
    """Train `policy` in place for one phase on `data`; writes a checkpoint (EMA weights) to `out_dir`.

    Interrupting (Ctrl-C) saves a resumable state first; running the same call again continues from it exactly.
    `configure=False` trains the parameters already marked trainable (the caller ran configure_phase).
    `on_checkpoint(epochs_done, out_dir)` runs after every periodic checkpoint and at the end (e.g. an evaluation
    of the checkpoint just written); what it returns is kept in `result.curve` and train_log.json.
    """
    out_dir = Path(out_dir)
    rank, world, device = _dist_setup(cfg.device)
    torch.manual_seed(cfg.seed + rank)
    result = TrainResult(phase=phase, factor=factor)
    if configure:
        result.trainable = configure_phase(policy, phase, factor)
    else:
        result.trainable = [n for n, p in policy.named_parameters() if p.requires_grad]
    pcfg = policy.config
    policy.to(device)
    if world > 1:  # every rank starts from rank 0's weights (a randomly initialised encoder differs per process)
        for t in policy.state_dict().values():
            torch_dist.broadcast(t, 0)
    if data.image_size != pcfg.image_size:
        raise ConfigError(
            f"data images are {data.image_size}, the policy wants {pcfg.image_size}: load with image_size"
        )
    if data.frame_size is not None:  # evaluation renders live frames at this size before the one preprocessing
        pcfg.frame_size = data.frame_size
    hold = delta_dims(pcfg.action_dim)
    if phase in ("warmup", "baseline", "moe"):
        # A new head learns its own normalisation; the adapter phase keeps the frozen head's. The ranges of the
        # position deltas include 0, so the "hold still" padding is inside [-1, 1] where DDIM can reach it.
        policy.set_normalizers(
            MinMaxNormalizer.fit(data.actions, include_zero=hold), MinMaxNormalizer.fit(data.proprio)
        )
    elif policy.action_norm is None or policy.proprio_norm is None:
        raise ConfigError("the adapter phase starts from a warmed-up policy: run the warmup phase first")

    state_dir = out_dir / STATE_DIR
    identity = _identity(phase, factor, data, cfg)
    resuming = cfg.resume and (state_dir / "state.json").is_file()
    if resuming:
        _check_identity(state_dir, identity)
        _load_model_state(state_dir, policy)

    features = None
    if cfg.feature_cache and not pcfg.train_encoder:
        if rank == 0:
            features = cached_features(policy.encoder, data, cfg.cache_dir, device, progress=cfg.progress)
        _barrier(world)
        if rank != 0:
            features = cached_features(policy.encoder, data, cfg.cache_dir, device, progress=False, write=False)
    if phase == "warmup" or (phase == "baseline" and not pcfg.train_encoder):
        # The standardisation belongs to the frozen encoder side: fitted once, on the warm-up data.
        stats_from = features
        if stats_from is None:
            stats_from = cached_features(policy.encoder, data, cfg.cache_dir, device, progress=False, write=False)
        policy.set_feature_stats(stats_from.to(device))
    dataset = SequenceDataset(
        data,
        pcfg.obs_horizon,
        pcfg.pred_horizon,
        pcfg.action_horizon,
        policy.action_norm,
        policy.proprio_norm,
        features,
        hold_dims=hold,
    )
    loader_gen = torch.Generator().manual_seed(cfg.seed)
    sampler = DistributedSampler(dataset, world, rank, seed=cfg.seed) if world > 1 else None
    loader = DataLoader(
        dataset,
        batch_size=cfg.batch_size,
        shuffle=sampler is None,
        sampler=sampler,
        generator=loader_gen,
        num_workers=cfg.num_workers,
        drop_last=len(dataset) > cfg.batch_size * world,
    )
    params = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.95, 0.999))
    total_steps = len(loader) * cfg.epochs
    sched = get_cosine_schedule_with_warmup(opt, min(cfg.lr_warmup_steps, total_steps // 10), total_steps)
    ema = EMA(policy) if cfg.use_ema else None
    model = policy
    if world > 1:
        model = DistributedDataParallel(policy, device_ids=[device.index] if device.type == "cuda" else None)

    progress = _Progress(0, 0, [], loader_gen.get_state())
    if resuming:
        progress = _load_state(state_dir, opt, sched, ema, result, rank, cfg.seed)
        loader_gen.set_state(progress.epoch_gen)
        log.warning("resuming %s from %s at epoch %d, batch %d", phase, state_dir, progress.epoch, progress.batch)

    def checkpoint(evaluate: bool = False) -> None:
        if rank == 0:
            _save_state(state_dir, policy, opt, sched, ema, progress, result, identity)
            _write_policy(policy, ema, out_dir)
            if evaluate and on_checkpoint is not None:
                result.curve.append({"epoch": progress.epoch, **on_checkpoint(progress.epoch, out_dir)})
                _save_state(state_dir, policy, opt, sched, ema, progress, result, identity)

    t0, samples = time.perf_counter(), 0
    policy.train()
    bar = tqdm(
        range(progress.epoch, cfg.epochs),
        desc=f"{phase}{':' + factor if factor else ''}",
        unit="epoch",
        disable=True if not cfg.progress or rank != 0 else None,  # None: off when not a terminal
        leave=False,
        initial=progress.epoch,
        total=cfg.epochs,
    )
    try:
        for epoch in bar:
            if sampler is not None:
                sampler.set_epoch(epoch)
            if epoch != progress.epoch or progress.epoch_gen is None:
                progress = _Progress(epoch, 0, [], loader_gen.get_state())
            skip = progress.batch
            for i, batch in enumerate(loader):
                if i < skip:  # trained on before the interruption
                    continue
                batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
                loss = model(batch)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                if ema is not None:
                    ema.update(policy)
                progress.losses.append(loss.item())
                progress.batch = i + 1
                samples += len(batch["action"]) * world
            losses = progress.losses
            if not all(math.isfinite(v) for v in losses):
                raise ConfigError(f"the loss became NaN/Inf in epoch {epoch}: lower the learning rate (now {cfg.lr})")
            result.step_losses += losses
            result.epoch_losses.append(_mean_over_ranks(sum(losses) / len(losses), world, device))
            bar.set_postfix(loss=f"{result.epoch_losses[-1]:.4f}")
            progress = _Progress(epoch + 1, 0, [], loader_gen.get_state())
            if (epoch + 1) % cfg.checkpoint_every == 0 and epoch + 1 < cfg.epochs:
                checkpoint(evaluate=True)
    except KeyboardInterrupt:
        checkpoint()
        log.warning("interrupted: state saved in %s; run the same command again to resume", state_dir)
        raise
    result.seconds = time.perf_counter() - t0
    result.samples_per_second = samples / max(result.seconds, 1e-9)
    pcfg.provenance.append(
        {
            "phase": phase,
            "factor": factor,
            "datasets": list(data_sources),
            "data_hash": identity["data_hash"],
            "episodes": data.num_episodes,
            "frames": data.num_frames,
            "incomplete_episodes": data.num_incomplete,
            "epochs": cfg.epochs,
            "seed": cfg.seed,
            "final_loss": result.epoch_losses[-1] if result.epoch_losses else None,
            "trainable": _groups(result.trainable),
            "world_size": world,
            "kit_version": fame.__version__,
            "finished": dt.datetime.now(dt.UTC).isoformat(),
            "train_config": asdict(cfg),
        }
    )
    if ema is not None:
        with torch.no_grad():  # the policy returned is the one that is saved: the averaged weights
            params_by_name = dict(policy.named_parameters())
            for n, v in ema.shadow.items():
                params_by_name[n].copy_(v)
    if rank == 0:
        result.checkpoint = save_policy(policy, out_dir)
        if on_checkpoint is not None:
            result.curve.append({"epoch": cfg.epochs, **on_checkpoint(cfg.epochs, out_dir)})
        write_json_atomic(
            out_dir / "train_log.json",
            {
                "curve": result.curve,
                "phase": phase,
                "factor": factor,
                "epoch_losses": result.epoch_losses,
                "seconds": result.seconds,
                "samples_per_second": result.samples_per_second,
                "trainable": _groups(result.trainable),
            },
        )
        if state_dir.is_dir():  # finished: a later run starts fresh
            for f in state_dir.iterdir():
                f.unlink()
            state_dir.rmdir()
    _barrier(world)
    return result


def _write_policy(policy: DiffusionPolicy, ema: EMA | None, out_dir: Path) -> Path:
    if ema is None:
        return save_policy(policy, out_dir)
    with ema.applied(policy):
        return save_policy(policy, out_dir)


def param_group(name: str) -> str:
    """A parameter's module group: encoder, head, moe.gate or moe.adapters.K."""
    parts = name.split(".")
    if parts[:2] == ["moe", "adapters"]:
        return ".".join(parts[:3])
    return ".".join(parts[:2]) if parts[0] == "moe" else parts[0]


def _groups(names: Sequence[str]) -> list[str]:
    return list(dict.fromkeys(param_group(n) for n in names))
