"""The one training loop: any module whose forward(batch) is a loss, resumable bit for bit, with DDP, EMA, checkpoints.

Every trainer of the kit (the FAME phases and the baselines in fame/train.py, distillation and fine-tuning in
distill/) builds its module, loss and dataset and hands them to `Trainer`; what a run writes as its product (a policy
checkpoint, a student) is the caller's `save` function.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from tqdm import tqdm

from fame.checkpoint import write_json_atomic
from fame.errors import ConfigError
from fame.models.ema import EMA
from fame.training import dist
from fame.training.state import (
    STATE_DIR,
    History,
    Progress,
    check_identity,
    clear_state,
    has_state,
    load_state,
    load_weights,
    save_state,
)

log = logging.getLogger(__name__)
TRAIN_LOG = "train_log.json"  # a finished run's summary; its presence marks the run as done

# Settings that may change between an interrupted run and its resumption without changing what is trained.
RESUME_FREE = ("device", "num_workers", "checkpoint_every", "cache_dir", "resume", "progress", "feature_cache")


@dataclass
class TrainConfig:
    """Optimisation settings shared by every trainer (defaults follow diffusion policy's)."""

    epochs: int = 100
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-6
    lr_warmup_steps: int = 100
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    num_workers: int = 0
    checkpoint_every: int = 10  # epochs between checkpoints (product + resumable state)
    use_ema: bool = True
    feature_cache: bool = True  # cache frozen-encoder features (or teacher targets) on disk instead of recomputing
    cache_dir: str | None = None
    resume: bool = True  # continue from out_dir/train_state when it exists
    progress: bool = True

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.checkpoint_every < 1:
            raise ConfigError("epochs, batch_size and checkpoint_every must be at least 1")
        if self.lr <= 0 or self.lr_warmup_steps < 0 or self.num_workers < 0:
            raise ConfigError("lr must be positive; lr_warmup_steps and num_workers must not be negative")

    def identity(self) -> dict[str, Any]:
        """The settings a resumed run must share with the interrupted one."""
        return {k: v for k, v in asdict(self).items() if k not in RESUME_FREE}


@dataclass
class TrainResult:
    """What a run did: per-epoch and per-step mean losses, which parameters trained, where the product went."""

    phase: str
    factor: str | None = None
    epoch_losses: list[float] = field(default_factory=list)
    step_losses: list[float] = field(default_factory=list)
    trainable: list[str] = field(default_factory=list)
    checkpoint: Path | None = None  # None on the ranks that do not write
    seconds: float = 0.0
    samples_per_second: float = 0.0
    curve: list[dict[str, Any]] = field(default_factory=list)  # what on_checkpoint returned, with the epoch


class Trainer:
    """Trains `module` in place on a dataset: AdamW (per-group learning rates), cosine schedule with warm-up, EMA of
    the trainable weights, DistributedDataParallel under torchrun, a resumable state every `checkpoint_every` epochs
    and on Ctrl-C, a progress bar, and `on_checkpoint(epochs_done, out_dir)` after each product written (e.g. an
    evaluation), whose answers form the training curve.

    `module(batch)` must return the scalar loss of a batch (a dict of tensors). `save(module, out_dir)` writes the
    run's product and returns its path; it receives the EMA weights when EMA is on. `identity` names what a saved
    state must agree with to be resumed (the data, the phase), besides the TrainConfig. Construct it before anything
    is computed from the weights: a resumed run's weights are loaded here. It seeds torch with cfg.seed (+ rank)
    unless `seed=False` (a caller that builds new modules for the run seeds before building them).
    """

    def __init__(
        self,
        module: nn.Module,
        cfg: TrainConfig,
        out_dir: str | Path,
        save: Callable[[nn.Module, Path], Path],
        identity: dict[str, Any],
        name: str = "train",
        seed: bool = True,
    ) -> None:
        self.module, self.cfg, self.save, self.name = module, cfg, save, name
        self.out_dir = Path(out_dir)
        self.state_dir = self.out_dir / STATE_DIR
        self.rank, self.world, self.device = dist.setup(cfg.device)
        if seed:  # False: the caller seeded with dist.seed_everything before building what trains
            dist.seed_everything(cfg.seed)
        module.to(self.device)
        dist.broadcast_weights(module, self.world)
        # Through JSON, as the saved state holds it (tuples become lists), so the comparison on resume is exact.
        self.identity = json.loads(json.dumps({**identity, "train_config": cfg.identity()}))
        self.resuming = cfg.resume and has_state(self.state_dir)
        if self.resuming:
            check_identity(self.state_dir, self.identity)
            load_weights(self.state_dir, module)

    @property
    def is_main(self) -> bool:
        """Whether this process writes files and reports."""
        return self.rank == 0

    def fit(
        self,
        dataset: Dataset,
        param_groups: list[dict[str, Any]] | None = None,
        on_checkpoint: Callable[[int, Path], dict[str, Any]] | None = None,
        on_finish: Callable[[TrainResult], None] | None = None,
        log_extra: dict[str, Any] | None = None,
    ) -> TrainResult:
        """Train for cfg.epochs; returns the losses and the product's path.

        `param_groups`: AdamW groups (default: every trainable parameter at cfg.lr). `on_finish(result)` runs after the
        last epoch, before the final product is written (e.g. to record provenance in it). `log_extra`: fields for
        out_dir/train_log.json, which marks a finished run (written last, with the losses and the curve).
        """
        cfg, module = self.cfg, self.module
        result = TrainResult(phase=self.name, trainable=[n for n, p in module.named_parameters() if p.requires_grad])
        if not result.trainable:
            raise ConfigError(f"{self.name}: nothing to train (every parameter is frozen)")
        loader_gen = torch.Generator().manual_seed(cfg.seed)
        sampler = DistributedSampler(dataset, self.world, self.rank, seed=cfg.seed) if self.world > 1 else None
        loader = DataLoader(
            dataset,
            batch_size=cfg.batch_size,
            shuffle=sampler is None,
            sampler=sampler,
            generator=loader_gen,
            num_workers=cfg.num_workers,
            drop_last=len(dataset) > cfg.batch_size * self.world,
        )
        groups = param_groups or [{"params": [p for p in module.parameters() if p.requires_grad]}]
        opt = _adamw(groups, cfg, self.device)
        total_steps = len(loader) * cfg.epochs
        from diffusers.optimization import get_cosine_schedule_with_warmup

        sched = get_cosine_schedule_with_warmup(opt, min(cfg.lr_warmup_steps, total_steps // 10), total_steps)
        ema = EMA(module) if cfg.use_ema else None
        model: nn.Module = module
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            model = DistributedDataParallel(module, device_ids=ids)

        history = History()
        progress = Progress(0, 0, [], loader_gen.get_state())
        if self.resuming:
            progress, history = load_state(self.state_dir, opt, sched, ema, self.rank, cfg.seed)
            loader_gen.set_state(progress.epoch_gen)
            log.warning("resuming %s from %s at epoch %d, batch %d", self.name, self.state_dir, progress.epoch,
                        progress.batch)  # fmt: skip

        def checkpoint(evaluate: bool = False) -> None:
            if not self.is_main:
                return
            save_state(self.state_dir, module, opt, sched, ema, progress, history, self.identity)
            self._write_product(ema)
            if evaluate and on_checkpoint is not None:
                history.curve.append({"epoch": progress.epoch, **self._evaluate(on_checkpoint, progress.epoch, ema)})
                save_state(self.state_dir, module, opt, sched, ema, progress, history, self.identity)

        t0, samples = time.perf_counter(), 0
        module.train()
        bar = tqdm(
            range(progress.epoch, cfg.epochs),
            desc=self.name,
            unit="epoch",
            disable=True if not cfg.progress or not self.is_main else None,  # None: off when not a terminal
            leave=False,
            initial=progress.epoch,
            total=cfg.epochs,
        )
        try:
            for epoch in bar:
                if sampler is not None:
                    sampler.set_epoch(epoch)
                if epoch != progress.epoch or progress.epoch_gen is None:
                    progress = Progress(epoch, 0, [], loader_gen.get_state())
                samples += self._epoch(model, loader, opt, sched, ema, progress)
                losses = progress.losses
                if not all(math.isfinite(v) for v in losses):
                    raise ConfigError(
                        f"{self.name}: the loss became NaN/Inf in epoch {epoch}: lower the learning rate (now {cfg.lr})"
                    )
                history.step_losses += losses
                history.epoch_losses.append(dist.mean_over_ranks(sum(losses) / len(losses), self.world, self.device))
                bar.set_postfix(loss=f"{history.epoch_losses[-1]:.4f}")
                progress = Progress(epoch + 1, 0, [], loader_gen.get_state())
                if (epoch + 1) % cfg.checkpoint_every == 0 and epoch + 1 < cfg.epochs:
                    checkpoint(evaluate=True)
        except KeyboardInterrupt:
            checkpoint()
            log.warning("interrupted: state saved in %s; run the same command again to resume", self.state_dir)
            raise
        result.seconds = time.perf_counter() - t0
        result.samples_per_second = samples / max(result.seconds, 1e-9)
        result.epoch_losses, result.step_losses = history.epoch_losses, history.step_losses
        if ema is not None:
            with torch.no_grad():  # the module returned is the one that is saved: the averaged weights
                params = dict(module.named_parameters())
                for n, v in ema.shadow.items():
                    params[n].copy_(v)
        if on_finish is not None:
            on_finish(result)
        if self.is_main:
            result.checkpoint = self.save(module, self.out_dir)
            if on_checkpoint is not None:
                history.curve.append({"epoch": cfg.epochs, **on_checkpoint(cfg.epochs, self.out_dir)})
            result.curve = history.curve
            log_fields = ("epoch_losses", "seconds", "samples_per_second", "curve")
            summary = {"name": self.name, **{k: getattr(result, k) for k in log_fields}, **(log_extra or {})}
            write_json_atomic(self.out_dir / TRAIN_LOG, summary)
            clear_state(self.state_dir)
        result.curve = history.curve
        dist.barrier(self.world)
        return result

    def _epoch(
        self, model: nn.Module, loader: DataLoader, opt: torch.optim.Optimizer, sched: Any, ema: EMA | None, p: Progress
    ) -> int:
        """The rest of the epoch `p` is in (batches before p.batch were trained on before an interruption)."""
        samples = 0
        for i, batch in enumerate(loader):
            if i < p.batch:
                continue
            batch = {k: v.to(self.device, non_blocking=True) for k, v in batch.items()}
            loss = model(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            with _ctrl_c_deferred():  # an update and its bookkeeping are one unit in the saved state
                opt.step()
                sched.step()
                if ema is not None:
                    ema.update(self.module)
                p.losses.append(loss.item())
                p.batch = i + 1
            samples += len(next(iter(batch.values()))) * self.world
        return samples

    def _evaluate(self, on_checkpoint: Callable[[int, Path], dict[str, Any]], epoch: int, ema: EMA | None) -> dict:
        """The hook on the weights the product holds (the averaged ones when EMA is on)."""
        if ema is None:
            return on_checkpoint(epoch, self.out_dir)
        with ema.applied(self.module):
            return on_checkpoint(epoch, self.out_dir)

    def _write_product(self, ema: EMA | None) -> Path:
        if ema is None:
            return self.save(self.module, self.out_dir)
        with ema.applied(self.module):
            return self.save(self.module, self.out_dir)


def _adamw(groups: list[dict[str, Any]], cfg: TrainConfig, device: torch.device) -> torch.optim.AdamW:
    """AdamW with diffusion policy's betas; the fused kernel where torch has one for the device (on 2 CPU cores it
    steps a ResNet-18's 11 M parameters in ~9 ms instead of ~42 ms)."""
    kw = {"lr": cfg.lr, "weight_decay": cfg.weight_decay, "betas": (0.95, 0.999)}
    try:
        return torch.optim.AdamW(groups, fused=device.type in ("cpu", "cuda"), **kw)
    except (RuntimeError, TypeError):  # an older torch, or parameters the fused kernel does not take
        return torch.optim.AdamW(groups, **kw)


@contextlib.contextmanager
def _ctrl_c_deferred() -> Iterator[None]:
    """Ctrl-C (SIGINT) waits until the block is done, then acts as it would have: a state saved on the interrupt
    never holds an optimiser step without its schedule step, EMA update and batch count."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signals reach the main thread only
        return
    pending: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if pending and callable(previous):
            previous(signal.SIGINT, None)  # Python's default handler raises KeyboardInterrupt
        elif pending and previous == signal.SIG_DFL:
            raise KeyboardInterrupt
