"""A training run's resumable state: weights, optimiser, schedule, EMA, random states, progress (safetensors + JSON)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file
from torch import nn

from fame.checkpoint import save_tensors_atomic, write_json_atomic
from fame.errors import ConfigError
from fame.models.ema import EMA

STATE_DIR = "train_state"


@dataclass
class Progress:
    """Where training stands: the epoch in progress, how many of its batches ran, and their losses.

    `epoch_gen` is the loader generator's state at the start of that epoch, so a resumed run replays the epoch's
    batch order and skips the batches already trained on: the result equals an uninterrupted run.
    """

    epoch: int = 0
    batch: int = 0
    losses: list[float] = field(default_factory=list)
    epoch_gen: torch.Tensor | None = None


@dataclass
class History:
    """What the run has recorded so far, saved with the state: per-epoch and per-step losses, the evaluation curve."""

    epoch_losses: list[float] = field(default_factory=list)
    step_losses: list[float] = field(default_factory=list)
    curve: list[dict[str, Any]] = field(default_factory=list)


def has_state(directory: Path) -> bool:
    """Whether `directory` holds an interrupted run's state."""
    return (directory / "state.json").is_file()


def check_identity(directory: Path, want: dict[str, Any]) -> None:
    """Refuse to resume a state saved by a run of other settings, naming each difference."""
    have = json.loads((directory / "state.json").read_text()).get("identity", {})
    diffs = [f"{k}: saved {have.get(k)!r}, now {v!r}" for k, v in want.items() if have.get(k) != v]
    if diffs:
        raise ConfigError(
            f"{directory} holds an interrupted run of something else ({'; '.join(diffs)}): "
            "rerun with the same settings to resume it, or pass --no-resume (resume=False) to start over"
        )


def save_state(
    directory: Path,
    module: nn.Module,
    opt: torch.optim.Optimizer,
    sched: Any,
    ema: EMA | None,
    progress: Progress,
    history: History,
    identity: dict[str, Any],
    extra: dict[str, Any] | None = None,
) -> None:
    """Write everything a resumed run needs (tensors to state.safetensors, the rest to state.json)."""
    tensors = {f"model.{k}": v for k, v in module.state_dict().items()}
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
            "curve": history.curve,
            "epoch_losses": history.epoch_losses,
            "step_losses": history.step_losses,
            **(extra or {}),
        },
    )


def load_weights(directory: Path, module: nn.Module) -> None:
    """The weights of a saved state (before anything is computed from them, such as cached features)."""
    tensors = load_file(directory / "state.safetensors")
    module.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})


def load_state(
    directory: Path, opt: torch.optim.Optimizer, sched: Any, ema: EMA | None, rank: int, seed: int
) -> tuple[Progress, History]:
    """Restore the optimiser, schedule, EMA and random states; returns where to continue and the history so far."""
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
    history = History(meta["epoch_losses"], meta["step_losses"], meta.get("curve", []))
    return Progress(meta["epoch"], meta["batch"], meta["partial_losses"], tensors["rng.epoch_loader"]), history


def clear_state(directory: Path) -> None:
    """Delete a finished run's state, so a later run starts fresh."""
    if directory.is_dir():
        for f in directory.iterdir():
            f.unlink()
        directory.rmdir()
