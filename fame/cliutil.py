"""What every fame-kit command shares: errors and Ctrl-C as one-line messages, defaults, the training options."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fame.training import TrainConfig


def default(cls: type, name: str) -> Any:
    """The default of dataclass `cls`'s field `name`: what a command-line option uses, so it is written once."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise TypeError(f"{cls.__name__}.{name} has no default")


def guarded(prog: str, run: Callable[[], int], interrupted: str = "interrupted") -> int:
    """run(), with a FameError printed as `prog: error: ...` (exit 2) and Ctrl-C as `prog: <interrupted>` (130):
    `interrupted` says what was kept, unless the interrupt is an Interrupted that says it. Before and after run(),
    Ctrl-C exits quietly too (fame.startup)."""
    from fame.errors import FameError, Interrupted
    from fame.startup import command_running

    try:
        with command_running():
            return run()
    except FameError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        print(f"\n{prog}: {e if isinstance(e, Interrupted) else interrupted}", file=sys.stderr)
        return 130


def add_train_args(
    p: argparse.ArgumentParser,
    defaults: TrainConfig,
    no_cache: str = "re-encode every batch instead of caching the frozen encoder's features",
    cached: str = "feature",
) -> None:
    """The training loop's options (every trainer's command line), their defaults from `defaults`."""
    g = p.add_argument_group("training")
    g.add_argument("--epochs", type=int, default=defaults.epochs)
    g.add_argument("--batch-size", type=int, default=defaults.batch_size)
    g.add_argument("--lr", type=float, default=defaults.lr)
    g.add_argument("--seed", type=int, default=defaults.seed)
    g.add_argument("--device", default=defaults.device, help="auto, cpu, cuda or cuda:N")
    g.add_argument("--workers", type=int, default=defaults.num_workers, help="data-loader worker processes")
    g.add_argument("--checkpoint-every", type=int, default=defaults.checkpoint_every, help="epochs")
    g.add_argument("--no-cache", action="store_true", help=no_cache)
    g.add_argument("--cache-dir", default=None, help=f"{cached} cache (default ~/.cache/fame-kit/features)")
    g.add_argument("--no-resume", action="store_true", help="start over even if OUT/train_state exists")
    g.add_argument("--no-ema", action="store_true")
    g.add_argument("--recover", action="store_true", help="use the intact prefix of truncated episode files")


def add_policy_args(
    p: argparse.ArgumentParser, encoder_default: str | None = None, camera_default: str | None = None
) -> None:
    """The policy's options (PolicyConfig's fields): encoder and its weights, image size, camera, U-Net, DDIM steps."""
    from fame.models.policy import OBS_MODES, PAPER_DOWN_DIMS, PolicyConfig

    g = p.add_argument_group("policy")
    g.add_argument("--encoder", default=encoder_default or default(PolicyConfig, "encoder"))
    g.add_argument(
        "--weights",
        default=default(PolicyConfig, "encoder_weights"),
        help="encoder weights: auto (hub/cache, else random with a warning), hub, none, or a file path",
    )
    g.add_argument("--group-norm", action="store_true", help="ResNet encoders: GroupNorm instead of BatchNorm")
    g.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=default(PolicyConfig, "image_size"))
    g.add_argument("--camera", default=camera_default or default(PolicyConfig, "camera"))
    g.add_argument("--crop", type=float, default=default(PolicyConfig, "crop"),
                   help="side fraction the encoder sees: random crops while it trains end to end, centred otherwise "
                   "(Diffusion Policy: 0.875; default 1, the whole frame)")  # fmt: skip
    size = g.add_mutually_exclusive_group()
    size.add_argument("--paper-size", action="store_true", help=f"the paper-size U-Net, down_dims {PAPER_DOWN_DIMS}")
    size.add_argument(
        "--down-dims", type=int, nargs="+", help=f"U-Net widths (default {default(PolicyConfig, 'down_dims')})"
    )
    g.add_argument("--inference-steps", type=int, default=default(PolicyConfig, "num_inference_steps"))
    g.add_argument(
        "--obs",
        choices=OBS_MODES,
        default=default(PolicyConfig, "obs"),
        help="what the policy observes beside proprio: camera frames (the paper's), the simulator's privileged state "
        "(mock or Meta-World only: a diagnosis of the head and the runner), or both",
    )


def policy_config(a: argparse.Namespace, train_encoder: bool = False) -> Any:
    """The PolicyConfig the options of add_policy_args say."""
    from fame.models.policy import PAPER_DOWN_DIMS, PolicyConfig

    kw = {"down_dims": PAPER_DOWN_DIMS} if a.paper_size else {"down_dims": tuple(a.down_dims)} if a.down_dims else {}
    return PolicyConfig(
        encoder=a.encoder,
        encoder_weights=a.weights,
        group_norm=a.group_norm,
        image_size=tuple(a.image_size),
        camera=a.camera,
        crop=getattr(a, "crop", 1.0),
        num_inference_steps=a.inference_steps,
        train_encoder=train_encoder,
        obs=a.obs,
        **kw,
    )


def train_config(a: argparse.Namespace, defaults: TrainConfig) -> TrainConfig:
    """The TrainConfig the options of add_train_args say (what they do not set comes from `defaults`)."""
    return dataclasses.replace(
        defaults,
        epochs=a.epochs,
        batch_size=a.batch_size,
        lr=a.lr,
        seed=a.seed,
        device=a.device,
        num_workers=a.workers,
        checkpoint_every=a.checkpoint_every,
        feature_cache=not a.no_cache,
        cache_dir=a.cache_dir,
        resume=not a.no_resume,
        use_ema=not a.no_ema,
    )
