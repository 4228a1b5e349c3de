"""`fame-distill`: distil a teacher into a ResNet-18 student, fine-tune it on demonstrations, export it to ONNX."""

from __future__ import annotations

import argparse
import logging
import sys

import fame.startup  # noqa: F401  (first of the kit: Ctrl-C while the command starts ends it quietly)
from distill.augment import AUGMENTS, AugmentConfig
from distill.distill import DistillConfig
from distill.finetune import HEADS, STATS, FinetuneConfig
from distill.head import LOSSES, HeadDistillConfig
from distill.student import StudentConfig
from fame.cliutil import add_train_args, guarded, train_config
from fame.errors import ConfigError

log = logging.getLogger("distill")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `fame-distill` and its subcommands."""
    ap = argparse.ArgumentParser(prog="fame-distill", description=__doc__)
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True)
    dd, sd = DistillConfig(), StudentConfig()

    p = sub.add_parser("distill", help="a ResNet-18 student learns the teacher's feature f, frame by frame")
    p.add_argument("--teacher", required=True, help="the teacher's checkpoint directory (phase 3 for FAME)")
    p.add_argument("--data", nargs="+", required=True, help="folders of episodes: sim datasets and robot demos")
    p.add_argument("--out", required=True, help="the student's checkpoint directory (rerun to resume)")
    p.add_argument("--weights", default=sd.weights, help="the student's ResNet-18 weights: auto, hub, none or PATH")
    p.add_argument("--batch-norm", action="store_true", help="keep BatchNorm (default: GroupNorm)")
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=sd.image_size)
    p.add_argument("--camera", default=sd.camera, help="the camera the student is for (the robot's)")
    p.add_argument("--augment", choices=AUGMENTS, default=dd.augment.kind)
    p.add_argument("--held-out", type=float, default=dd.held_out, help="fraction of each folder's episodes")
    p.add_argument("--cos-weight", type=float, default=dd.cos_weight)
    p.add_argument("--l1-weight", type=float, default=dd.l1_weight)
    p.add_argument("--require-moe", action="store_true", help="refuse a teacher without a phase-3 gate")
    add_train_args(p, dd.train, "compute the teacher's targets without storing them in the cache", "teacher target")

    fd = FinetuneConfig()
    p = sub.add_parser("finetune", help="the student on demonstrations (the DP loss; end to end or the head alone)")
    p.add_argument("--student", required=True)
    p.add_argument("--data", nargs="+", required=True, help="folders of demonstrations")
    p.add_argument("--out", required=True)
    p.add_argument("--head", choices=HEADS, default=fd.head, help="start from the teacher's head or a fresh one")
    p.add_argument("--stats", choices=STATS, default=fd.stats,
                   help="the action/proprio normalisation to fine-tune in (default: teacher for the copied head, "
                   "demos for a fresh one; union widens the teacher's to cover the demos)")  # fmt: skip
    p.add_argument("--encoder-lr-scale", type=float, default=fd.encoder_lr_scale)
    p.add_argument("--anchor", type=float, default=fd.anchor_weight, help="weight of the teacher anchoring (0: off)")
    p.add_argument("--augment", choices=AUGMENTS, default=fd.augment.kind)
    p.add_argument("--freeze-encoder", action="store_true",
                   help="only the head trains, on the encoder's cached features of the demos (minutes on a "
                   "CPU; no augmentation or anchoring then; a head's rate and batch suit it: --batch-size 256 "
                   "--lr 1e-3)")  # fmt: skip
    no_cache = "compute the anchoring targets (with --freeze-encoder: the features) without storing them in the cache"
    add_train_args(p, fd.train, no_cache, "teacher target")

    hd = HeadDistillConfig()
    p = sub.add_parser("head", help="a one- or few-step head distilled from a policy's own head (the rest frozen)")
    p.add_argument("--policy", required=True, help="the policy whose head teaches (a student, a teacher, any)")
    p.add_argument("--data", nargs="+", required=True, help="folders of episodes (the policy's training data)")
    p.add_argument("--out", required=True, help="the few-step policy's checkpoint directory (rerun to resume)")
    p.add_argument("--steps", type=int, default=hd.steps, help="the new head's DDIM steps per chunk")
    p.add_argument("--teacher-steps", type=int, default=None, help="the teacher's steps (default: the policy's)")
    p.add_argument("--draws", type=int, default=hd.draws, help="start noises per window, each with its target")
    p.add_argument("--dp-weight", type=float, default=hd.dp_weight, help="the DP loss on the demos beside it")
    p.add_argument("--loss", choices=LOSSES, default=hd.loss, help="the error per entry (l1: medians, sharp switches)")
    add_train_args(p, hd.train, "compute the policy's features without storing them in the cache")
    p.set_defaults(lr=None)  # chosen by the head's width (distill.head.head_lr), unless given

    p = sub.add_parser("export", help="ONNX graphs beside the checkpoint, after a parity check against PyTorch")
    p.add_argument("--policy", required=True, help="a checkpoint directory (teacher or student)")
    p.add_argument("--steps", type=int, default=None, help="DDIM steps of the parity check (default: the policy's)")
    p.add_argument("--int8", choices=["encoder"], default=None,
                   help="also an INT8 encoder (static, calibrated on --calibration), gated on the actions")  # fmt: skip
    p.add_argument("--calibration", default=None, help="a folder of episodes (the robot's camera) to calibrate on")

    p = sub.add_parser("latency", help="per-chunk latency of policies (batch 1), PyTorch and ONNX where exported")
    p.add_argument("--policy", nargs="+", required=True, help="checkpoint directories, e.g. a teacher and its student")
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--threads", type=int, nargs="+", default=None,
                   help="thread settings (default: 1, all cores but one as fame-deploy run sets, and all)")  # fmt: skip
    p.add_argument("--steps", type=int, nargs="+", default=None, help="DDIM step counts (default: each policy's)")
    return ap


def main(argv: list[str] | None = None) -> int:
    """`fame-distill`'s entry point; returns the exit status."""
    a = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if a.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s"
    )
    logging.getLogger("OpenGL").setLevel(logging.WARNING)
    resume = "interrupted; the training state saved so far is kept: rerun the same command to resume"
    trains = a.command in ("distill", "finetune", "head")
    return guarded("fame-distill", lambda: _run(a), resume if trains else "interrupted")


def _run(a: argparse.Namespace) -> int:
    if a.command == "distill":
        from distill.distill import run_distill

        dd = DistillConfig()
        cfg = DistillConfig(
            student=StudentConfig(
                weights=a.weights, group_norm=not a.batch_norm, image_size=tuple(a.image_size), camera=a.camera
            ),
            augment=AugmentConfig(kind=a.augment),
            held_out=a.held_out,
            cos_weight=a.cos_weight,
            l1_weight=a.l1_weight,
            require_moe=a.require_moe,
            recover=a.recover,
            train=train_config(a, dd.train),
        )
        r = run_distill(a.teacher, a.data, a.out, cfg)
        for name, cos in r.cosine_after.items():
            print(f"{name}: held-out cosine to the teacher {r.cosine_before.get(name, 0):.3f} -> {cos:.3f}")
        print(f"student: {r.checkpoint}; report: {a.out}/report/summary.md")
    elif a.command == "finetune":
        from distill.finetune import FROZEN_IGNORES, run_finetune

        fd = FinetuneConfig()
        cfg = FinetuneConfig(
            head=a.head,
            stats=a.stats,
            encoder_lr_scale=a.encoder_lr_scale,
            anchor_weight=a.anchor,
            augment=AugmentConfig(kind=a.augment),
            freeze_encoder=a.freeze_encoder,
            recover=a.recover,
            train=train_config(a, fd.train),
        )
        flags = {"anchor_weight": "--anchor", "augment": "--augment", "encoder_lr_scale": "--encoder-lr-scale"}
        moot = [flags[k] for k in FROZEN_IGNORES if getattr(cfg, k) != getattr(fd, k)] if cfg.freeze_encoder else []
        if moot:
            log.warning("%s: no effect with --freeze-encoder (the encoder's features cannot move)", ", ".join(moot))
        _, r = run_finetune(a.student, a.data, a.out, cfg)
        print(f"fine-tuned: loss {r.epoch_losses[0]:.4f} -> {r.epoch_losses[-1]:.4f}; checkpoint {r.checkpoint}")
    elif a.command == "head":
        from distill.head import head_lr, run_head_distill
        from fame.checkpoint import read_config

        hd = HeadDistillConfig()
        if a.lr is None:  # 1e-3 up to a 128-wide head, 1e-4 wider: measured, see distill.head.NARROW_HEAD
            a.lr = head_lr(read_config(a.policy))
        cfg = HeadDistillConfig(
            steps=a.steps,
            teacher_steps=a.teacher_steps,
            draws=a.draws,
            dp_weight=a.dp_weight,
            loss=a.loss,
            recover=a.recover,
            train=train_config(a, hd.train),
        )
        r = run_head_distill(a.policy, a.data, a.out, cfg)
        e = r.chunk_error
        print(
            f"{a.steps}-step head: chunks {e['head']:.4f} from the teacher's (mean abs, normalised, same noise); the "
            f"policy's own head at {a.steps} steps {e['teacher_at_steps']:.4f}, two teacher draws "
            f"{e['teachers_two_draws']:.4f}; "
            f"checkpoint {r.checkpoint}. Judge it by task success: fame-deploy eval --policy {a.policy} {a.out} "
            "--out DIR (README: A one-step head)"
        )
    elif a.command == "latency":
        from distill.latency import latency_table

        print(latency_table(a.policy, a.repeats, a.threads, a.steps))
    elif a.command == "export":
        from distill.export import export_policy

        if (a.int8 is None) != (a.calibration is None):
            raise ConfigError("--int8 encoder and --calibration DIR go together: give both, or neither")
        r = export_policy(a.policy, a.steps, int8_calibration=a.calibration)
        print(
            f"exported {', '.join(p.name for p in r.files)} to {r.directory}; ONNX Runtime vs PyTorch over "
            f"{r.steps} DDIM steps: largest action difference {r.parity.chunk:.2e} (normalised), noise prediction "
            f"{r.parity.noise:.2e}, features {r.parity.features:.2e} (relative), on {r.providers[0]}"
        )
        if r.int8 is not None:
            print(
                f"INT8 encoder: chunks {r.int8['action_error_mean_abs']:.4f} from the fp32 encoder's on average "
                f"(normalised; bound {r.int8['action_error_bound']}), features {r.int8['feature_error_rel']:.1%} off; "
                "task success is not measured by the export: compare both forms with `fame-deploy eval`"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
