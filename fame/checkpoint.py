"""Policy checkpoints: a directory with config.json and model.safetensors, never a pickle."""

from __future__ import annotations

import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

import fame
from fame.errors import CheckpointError, ConfigError
from fame.jsondoc import describe, load
from fame.models.encoders import build_encoder
from fame.models.policy import DiffusionPolicy, PolicyConfig

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
FORMAT = "fame-policy/1"
_PICKLE_SUFFIXES = (".pt", ".pth", ".pkl", ".pickle", ".ckpt", ".bin")


def _publish(tmp: str, path: Path) -> None:
    """Give a finished temporary file the permissions of a normal one (mkstemp makes it 0600), then rename it."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def write_json_atomic(path: Path, data: Any) -> None:
    """Write JSON through a temporary file and a rename, so a crash never leaves half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        json.dump(data, f, indent=2)
    _publish(tmp, path)


def save_tensors_atomic(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    """safetensors through a temporary file and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, tmp, metadata=metadata)
    _publish(tmp, path)


def save_policy(policy: DiffusionPolicy, directory: str | Path) -> Path:
    """Write `policy` (its current weights) as a checkpoint directory; returns the directory."""
    directory = Path(directory)
    save_tensors_atomic(directory / WEIGHTS_FILE, policy.state_dict(), metadata={"format": FORMAT})
    write_json_atomic(
        directory / CONFIG_FILE, {"format": FORMAT, "kit_version": fame.__version__, "policy": policy.config.to_dict()}
    )
    return directory


def read_config(directory: str | Path) -> PolicyConfig:
    """The PolicyConfig of a checkpoint directory."""
    directory = Path(directory)
    if not directory.is_dir():
        hint = (
            " (a pickle is never loaded: re-export it as a fame-kit checkpoint)"
            if directory.suffix in _PICKLE_SUFFIXES
            else ""
        )
        raise CheckpointError(f"{directory} is not a checkpoint directory with {CONFIG_FILE} and {WEIGHTS_FILE}{hint}")
    path = directory / CONFIG_FILE
    if not path.exists():
        raise CheckpointError(f"{path} is missing: {directory} is not a fame-kit checkpoint")
    raw = load(path, CheckpointError)  # unreadable (a folder, no permission, binary) or not JSON: named
    if not isinstance(raw, dict):
        raise CheckpointError(f"{path} holds {describe(raw)}, not a fame-kit checkpoint's config (an object)")
    if "format" not in raw:
        raise CheckpointError(
            f"{path} has no format key: {directory} is not a fame-kit checkpoint (another library's model? an "
            "encoder's weights go in with --weights PATH, a .safetensors or .pth file)"
        )
    if raw.get("format") != FORMAT:
        raise CheckpointError(f"{path} has format {raw.get('format')!r}; this fame-kit reads {FORMAT!r}")
    if not isinstance(raw.get("policy"), dict):
        raise CheckpointError(f"{path}: policy is {describe(raw.get('policy'))}, not an object of the policy's fields")
    try:
        return PolicyConfig.from_dict(raw["policy"])
    except (ConfigError, TypeError, KeyError, ValueError) as e:
        raise CheckpointError(f"{path}: {e}") from None


def check_config(config: PolicyConfig, expect: dict[str, Any], where: str) -> None:
    """Raise CheckpointError naming every field of `config` that differs from `expect`."""
    wrong = []
    for key, want in expect.items():
        if not hasattr(config, key):
            raise CheckpointError(f"cannot check unknown policy field {key!r}")
        have = getattr(config, key)
        if isinstance(want, list | tuple):
            want, have = tuple(want), tuple(have) if isinstance(have, list | tuple) else have
        if have != want:
            wrong.append(f"{key}: checkpoint has {have!r}, needed {want!r}")
    if wrong:
        raise CheckpointError(f"{where} does not fit: " + "; ".join(wrong))


def load_policy(
    directory: str | Path, expect: dict[str, Any] | None = None, device: str | torch.device = "cpu"
) -> DiffusionPolicy:
    """Load a checkpoint directory; `expect` (e.g. {"action_dim": 4, "image_size": (96, 96)}) is checked first."""
    directory = Path(directory)
    config = read_config(directory)
    check_config(config, expect or {}, str(directory))
    weights = directory / WEIGHTS_FILE
    if not weights.is_file():
        pickles = [p.name for p in directory.iterdir() if p.suffix in _PICKLE_SUFFIXES]
        extra = f"; found {pickles}, which fame-kit never unpickles" if pickles else ""
        raise CheckpointError(f"{weights} is missing{extra}")
    try:
        state = load_file(weights)
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{weights} is not a safetensors file ({e}); fame-kit never loads pickles") from None
    # The weights come from the file: build the encoder bare, without a hub lookup or the no-weights warning.
    logger = logging.getLogger("fame.models.encoders")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        encoder = (
            build_encoder(config.encoder, weights="none", group_norm=config.group_norm) if config.uses_image else None
        )
    finally:
        logger.setLevel(level)
    policy = DiffusionPolicy(config, encoder=encoder)
    own = policy.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
        for k in own
        if k in state and state[k].shape != own[k].shape
    ]
    if missing or unexpected or shapes:
        parts = [
            f"{name}: {items[:4]}{' ...' if len(items) > 4 else ''}"
            for name, items in (("missing", missing), ("unexpected", unexpected), ("shape mismatch", shapes))
            if items
        ]
        raise CheckpointError(f"{weights} does not match its config.json ({'; '.join(parts)})")
    policy.load_state_dict(state)
    return policy.to(device).eval()
