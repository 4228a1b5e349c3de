"""`fame-train`: the FAME phases, the baselines and the demo as subcommands (argument parsing only)."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

import fame.startup  # noqa: F401  (first of the kit: Ctrl-C while the command starts ends it quietly)
from fame.cliutil import add_policy_args, add_train_args, default, guarded, policy_config, train_config
from fame.demo import DemoConfig
from fame.errors import FameError
from fame.synthetic import SyntheticConfig
from fame.train import TrainConfig, is_main_process

_TRAIN_DEFAULTS = TrainConfig()
_RESUME = "interrupted; the training state and finished phases are kept: rerun the same command to resume"
_INTERRUPTED = {  # what Ctrl-C leaves, per subcommand
    **dict.fromkeys(("warmup", "adapters", "moe", "baseline", "all", "pretrain-encoder"), _RESUME),
    "collect": "interrupted; the episodes written so far are kept: rerun the same command to add the rest",
}


def _eval_default(name: str) -> object:
    from fame.evaluate import EvalConfig

    return default(EvalConfig, name)


def _policy_default(name: str) -> object:
    from fame.models.policy import PolicyConfig

    return default(PolicyConfig, name)


def _factor_data(
    items: list[str], option: str = "--data", example: str = "lighting=data/D1", form: str = "FACTOR=DIR"
) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for item in items:
        factor, sep, folder = item.partition("=")
        if not sep or not factor or not folder:
            raise FameError(f"{option} takes {form}, got {item!r} (e.g. {option} {example})")
        out.setdefault(factor, []).append(folder)
    return out


def _chain_default(name: str) -> object:
    from fame.pipeline import ChainConfig

    return default(ChainConfig, name)


def _add_eval_args(p: argparse.ArgumentParser, prefix: str = "") -> None:
    """The evaluation protocol's options (EvalConfig's fields); `prefix` for `all`, where --episodes means demos."""
    g = p.add_argument_group("evaluation")
    g.add_argument("--task", required=True, help="a Meta-World v3 task, e.g. handle-pull-v3")
    g.add_argument(f"--{prefix}episodes", dest="eval_episodes", type=int, default=_eval_default("episodes"),
                   help="episodes per test environment")  # fmt: skip
    g.add_argument("--envs", type=int, nargs="+", default=list(_eval_default("envs")),
                   help="test environments: i varies the first i of the five factors")  # fmt: skip
    g.add_argument("--factors", nargs="+", default=None,
                   help="instead of --envs: one environment varying exactly these factors (ablations)")  # fmt: skip
    g.add_argument("--split", choices=("eval", "train"), default=_eval_default("split"),
                   help="factor values from the ranges unseen in training (eval) or the training ranges")  # fmt: skip
    g.add_argument(f"--{prefix}max-steps", dest="eval_max_steps", type=int, default=_eval_default("max_steps"),
                   help="steps per evaluation episode (Meta-World's own limit)")  # fmt: skip
    g.add_argument("--sim-workers", type=int, default=_eval_default("workers"),
                   help="processes for evaluation (and for collection in `all`)")  # fmt: skip
    if not prefix:  # `all` has the policy's --inference-steps and the training --device
        g.add_argument("--inference-steps", type=int, default=None, help="DDIM steps (default: the checkpoint's)")
        g.add_argument("--device", default=_eval_default("device"), help="auto, cpu, cuda or cuda:N")


def _eval_config(a: argparse.Namespace) -> object:
    from fame.evaluate import EvalConfig

    return EvalConfig(
        task=a.task,
        episodes=a.eval_episodes,
        envs=tuple(a.envs),
        factors=tuple(a.factors) if a.factors else None,
        split=a.split,
        max_steps=a.eval_max_steps,
        num_inference_steps=getattr(a, "inference_steps", None) if a.command == "eval" else None,
        workers=a.sim_workers,
        device=a.device,
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `fame-train` and its subcommands."""
    parser = argparse.ArgumentParser(prog="fame-train", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("warmup", help="phase 1: DP head on the frozen encoder, standard dataset D0")
    p.add_argument("--data", nargs="+", required=True, help="folder(s) of episodes (D0)")
    p.add_argument("--out", required=True, help="checkpoint directory to write")
    p.add_argument("--norm-data", nargs="+", default=[], metavar="DIR",
                   help="the later phases' datasets (D1..DK, Dmulti): the action and proprio normalisation then "
                   "covers them too, since the adapter phases keep this head's (default: --data alone)")  # fmt: skip
    add_policy_args(p)
    add_train_args(p, _TRAIN_DEFAULTS)

    p = sub.add_parser("adapters", help="phase 2: one adapter per factor on its D_k, encoder and head frozen")
    p.add_argument("--from", dest="start", required=True, help="the warm-up checkpoint")
    p.add_argument("--data", nargs="+", required=True, metavar="FACTOR=DIR", help="e.g. lighting=data/D_lighting")
    p.add_argument("--out", required=True)
    add_train_args(p, _TRAIN_DEFAULTS)

    p = sub.add_parser("moe", help="phase 3: gate + new DP head on D_multi, encoder and adapters frozen")
    p.add_argument("--from", dest="start", required=True, help="the checkpoint with the adapters")
    p.add_argument("--data", nargs="+", required=True, help="folder(s) of episodes (D_multi)")
    p.add_argument("--out", required=True)
    add_train_args(p, _TRAIN_DEFAULTS)

    p = sub.add_parser("baseline", help="a plain DP with any encoder (frozen, or end to end with --train-encoder)")
    p.add_argument("--data", nargs="+", required=True, help="folder(s) of episodes: give it all the data FAME saw")
    p.add_argument("--out", required=True)
    p.add_argument("--train-encoder", action="store_true", help="train the encoder end to end (ResNet-DP)")
    add_policy_args(p, encoder_default="resnet18")
    add_train_args(p, _TRAIN_DEFAULTS)

    from fame.pretrain import OBJECTIVES, PretrainConfig

    pre = PretrainConfig()
    p = sub.add_parser("pretrain-encoder", help="pretrain a ResNet-18 on rendered episodes (no weights to download)")
    p.add_argument("--data", nargs="+", required=True, help="folder(s) of mock episodes with their state (not the "
                   "evaluation's): the standard scene by default, leaving the factor shifts to the method")  # fmt: skip
    p.add_argument("--out", required=True, help="folder for encoder.safetensors, pretrain.json and the run's state")
    p.add_argument("--objective", choices=OBJECTIVES, default=pre.objective,
                   help="state: regress the privileged state and proprio from augmented frames; contrastive: SimCLR "
                   "between two augmented views; both: the sum")  # fmt: skip
    p.add_argument("--encoder", default=pre.encoder, help="resnet18 or r3m_resnet18 (one layout)")
    p.add_argument("--batch-norm", action="store_true", help="BatchNorm instead of GroupNorm (a BatchNorm student)")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=pre.image_size)
    p.add_argument("--crop", type=float, default=pre.crop, help="random-crop side fraction (Diffusion Policy: 0.875)")
    p.add_argument("--jitter", type=float, default=pre.jitter, help="brightness and contrast scaled by 1 +- this")
    p.add_argument("--stride", type=int, default=pre.stride, help="every N-th frame of each episode")
    p.add_argument("--feature-norm", action=argparse.BooleanOptionalAction, default=pre.feature_norm,
                   help="BatchNorm on the pooled features before the heads (lets short runs learn)")  # fmt: skip
    add_train_args(p, pre.train)

    p = sub.add_parser("probe-encoder", help="linear probe: how well frozen features locate the workpieces")
    p.add_argument("--weights", nargs="+", required=True, metavar="[NAME=]PATH",
                   help="weights files to compare (none: random), e.g. state=runs/pre/encoder.safetensors")  # fmt: skip
    p.add_argument("--train", nargs="+", required=True, help="episode folder(s) the probe is fitted on")
    p.add_argument("--test", nargs="+", required=True, metavar="NAME=DIR", help="e.g. standard=... lighting=...")
    p.add_argument("--encoder", default=pre.encoder)
    p.add_argument("--batch-norm", action="store_true")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=pre.image_size)
    p.add_argument("--json", default=None, help="also write the scores here")

    p = sub.add_parser("collect", help="Meta-World episodes from the scripted policy (successes only)")
    p.add_argument("--task", required=True, help="a Meta-World v3 task, e.g. handle-pull-v3")
    p.add_argument("--dataset", required=True, help="D0 (standard), D1..D5 (one factor varies) or Dmulti")
    p.add_argument("--episodes", type=int, default=_chain_default("episodes"))
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=_eval_default("workers"))
    p.add_argument("--seed", type=int, default=_TRAIN_DEFAULTS.seed)
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=_policy_default("image_size"))
    p.add_argument("--camera", default=_policy_default("camera"))

    p = sub.add_parser("eval", help="success rates in the five test environments (the paper's protocol)")
    p.add_argument("checkpoint")
    _add_eval_args(p)
    p.add_argument("--out", default=None, help="where eval.json and eval.md go (default: the checkpoint directory)")

    p = sub.add_parser("all", help="collect -> warmup -> adapters -> moe -> eval on one Meta-World task")
    p.add_argument("--out", required=True, help="run directory (rerun the same command to resume)")
    p.add_argument("--episodes", type=int, default=_chain_default("episodes"), help="demonstrations per dataset")
    for phase in ("warmup", "adapter", "moe"):
        p.add_argument(f"--epochs-{phase}", type=int, default=None, help=f"epochs of the {phase} phase (--epochs)")
    p.add_argument(
        "--curve-episodes",
        type=int,
        default=_chain_default("curve_episodes"),
        help="episodes per test environment at each checkpoint, for training curves (0: off)",
    )
    _add_eval_args(p, prefix="eval-")
    add_policy_args(p)
    add_train_args(p, _TRAIN_DEFAULTS)

    p = sub.add_parser("report", help="training curves, gate heatmaps and a t-SNE from a run directory")
    p.add_argument("run_dir")
    p.add_argument("--cross-task", default=None, help="a data folder of another task (its D1..D5) for the gate")

    p = sub.add_parser("synthetic", help="write the synthetic datasets (D0, D_<factor>, Dmulti) used by the demo")
    p.add_argument("--out", required=True)
    p.add_argument("--episodes", type=int, default=SyntheticConfig.episodes)
    p.add_argument("--image-size", type=int, nargs=2, default=SyntheticConfig.image_size, metavar=("H", "W"))
    p.add_argument("--seed", type=int, default=_TRAIN_DEFAULTS.seed)

    p = sub.add_parser("demo", help="a tiny FAME policy through all three phases on synthetic data")
    p.add_argument("--out", default=str(DemoConfig.out))
    p.add_argument("--encoder", default=DemoConfig.encoder)
    p.add_argument("--weights", default=DemoConfig.weights)
    p.add_argument("--episodes", type=int, default=DemoConfig.episodes)
    p.add_argument("--device", default=DemoConfig.device)

    p = sub.add_parser("info", help="print a checkpoint's configuration and training provenance")
    p.add_argument("checkpoint")
    return parser


def main(argv: list[str] | None = None) -> int:
    """`fame-train`'s entry point; returns the exit status."""
    a = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if a.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    logging.getLogger("fame.features").setLevel(logging.DEBUG if a.verbose else logging.WARNING)
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL announces what it did not find at INFO
    return guarded("fame-train", lambda: _run(a), _INTERRUPTED.get(a.command, "interrupted"))


def _run(a: argparse.Namespace) -> int:
    from fame import pipeline

    if not is_main_process():  # under torchrun only rank 0 reports
        sys.stdout = open(os.devnull, "w")  # kept open for the life of the process

    if a.command == "warmup":
        _, r = pipeline.run_warmup(policy_config(a), a.data, a.out, train_config(a, _TRAIN_DEFAULTS), a.recover,
                                   norm_data=a.norm_data)  # fmt: skip
        print(f"phase 1 done: loss {r.epoch_losses[0]:.4f} -> {r.epoch_losses[-1]:.4f}; checkpoint {r.checkpoint}")
    elif a.command == "adapters":
        _, rs = pipeline.run_adapters(a.start, _factor_data(a.data), a.out, train_config(a, _TRAIN_DEFAULTS), a.recover)
        for r in rs:
            print(f"adapter {r.factor}: loss {r.epoch_losses[0]:.4f} -> {r.epoch_losses[-1]:.4f}")
        print(f"phase 2 done: checkpoint with every adapter in {a.out}")
    elif a.command == "moe":
        _, r = pipeline.run_moe(a.start, a.data, a.out, train_config(a, _TRAIN_DEFAULTS), a.recover)
        print(f"phase 3 done: loss {r.epoch_losses[0]:.4f} -> {r.epoch_losses[-1]:.4f}; checkpoint {r.checkpoint}")
    elif a.command == "baseline":
        _, r = pipeline.run_baseline(
            policy_config(a, a.train_encoder), a.data, a.out, train_config(a, _TRAIN_DEFAULTS), a.recover
        )
        print(f"baseline done: loss {r.epoch_losses[0]:.4f} -> {r.epoch_losses[-1]:.4f}; checkpoint {r.checkpoint}")
    elif a.command == "pretrain-encoder":
        from fame.pretrain import PretrainConfig, pretrain_encoder

        cfg = PretrainConfig(objective=a.objective, encoder=a.encoder, group_norm=not a.batch_norm,
                             image_size=tuple(a.image_size), crop=a.crop, jitter=a.jitter, stride=a.stride,
                             feature_norm=a.feature_norm,
                             train=train_config(a, PretrainConfig().train))  # fmt: skip
        r = pretrain_encoder(a.data, a.out, cfg)
        losses = r.train.epoch_losses
        print(f"pretrained ({cfg.objective}): loss {losses[0]:.4f} -> {losses[-1]:.4f} in "
              f"{r.train.seconds / 60:.1f} min; weights {r.weights} (use --weights {r.weights})")  # fmt: skip
    elif a.command == "probe-encoder":
        from fame.probe import probe_table

        tests = _factor_data(a.test, "--test", "lighting=runs/probe/lighting", "NAME=DIR")
        print(probe_table(a.weights, a.train, tests, a.encoder, not a.batch_norm, tuple(a.image_size), a.json))
    elif a.command == "collect":
        from fame.sim.collect import collect

        s = collect(
            a.task,
            a.dataset,
            a.episodes,
            a.out,
            workers=a.workers,
            seed=a.seed,
            image_size=tuple(a.image_size),
            camera=a.camera,
        )
        print(f"{a.out}: {s}")
    elif a.command == "eval":
        from fame.evaluate import evaluate, markdown_table, write_results

        r = evaluate(a.checkpoint, _eval_config(a))
        json_path, _ = write_results(r, a.out or a.checkpoint)
        print(markdown_table(r) + f"written: {json_path}")
    elif a.command == "all":
        from fame.evaluate import markdown_table

        chain = pipeline.ChainConfig(
            episodes=a.episodes,
            epochs_warmup=a.epochs_warmup,
            epochs_adapter=a.epochs_adapter,
            epochs_moe=a.epochs_moe,
            curve_episodes=a.curve_episodes,
            evaluation=_eval_config(a),
        )
        print(markdown_table(pipeline.run_all(policy_config(a), a.out, train_config(a, _TRAIN_DEFAULTS), chain)))
    elif a.command == "report":
        from fame.report import make_report

        print(f"report: {make_report(a.run_dir, a.cross_task)}")
    elif a.command == "synthetic":
        from fame.synthetic import SyntheticConfig, make_datasets

        for name, folder in make_datasets(
            a.out, a.episodes, seed=a.seed, cfg=SyntheticConfig(image_size=tuple(a.image_size))
        ).items():
            print(f"{name}: {folder}")
    elif a.command == "demo":
        from fame.demo import DemoConfig, run_demo

        run_demo(
            DemoConfig(out=Path(a.out), encoder=a.encoder, weights=a.weights, episodes=a.episodes, device=a.device)
        )
    elif a.command == "info":
        import json

        from fame.checkpoint import read_config

        print(json.dumps(read_config(a.checkpoint).to_dict(), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
