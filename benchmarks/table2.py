"""Table II on the mock: the paper's real-world protocol (V-B) run on the MuJoCo twin of the xArm6 cell.

Demonstrations as in the paper ("For the standard environment ... we collect 50 demonstrations ... For each type of
variation, we collect 5 demonstrations"): 50 standard, 5 with the camera moved, 5 with the table texture changed,
5 with both, recorded by the scripted expert through the same path as `fame-teleop record` (it stands in for the
keyboard). The methods learn from them:

- ResNet-DP: ResNet-18 trained end to end with the DP head on the demos;
- DINO-DP: a frozen encoder (the paper's DINOv2 ViT-S/14) with a DP head on the demos;
- FAME (Meta-World teacher), as the paper does it: a FAME teacher trained through the three phases in Meta-World,
  distilled into a ResNet-18 student, the student fine-tuned on the demos;
- FAME (twin teacher): the same distillation and fine-tuning from a teacher trained on the cell's twin
  (`fame-teleop twin`'s chain: D0, one D_k per scene factor and Dmulti recorded on the mock);
- FAME teacher (twin): that teacher itself (frozen encoder, adapters, gate, head), whose gate weights per cell show
  whether each context's episodes reach its factor's adapter (OUT/twin/report/gate_heatmap_eval.png).

Each is evaluated with `fame-deploy eval`'s protocol: three contexts (camera position, table texture, both), ID and
OOD layouts, 15 and 5 episodes as in the paper, every method on the same seeded draws. The table prints beside the
paper's numbers, with a caption naming the encoder weights and the protocol's settings, then every method paired
against FAME's student (differences with their 95 % intervals); OUT/table2.json and OUT/table2.md hold it, and the
JSON is copied to benchmarks/results/table2[_full].json.

    python benchmarks/table2.py [--full] [--out runs/table2] [--weights pretrain|auto|none|hub|FILE] [--methods ...]
        [--down-dims C ...]   # other head widths: the results file is then table2[_full]_dC1-C2-C3.json

Resumable: every finished step is in OUT/timings.json, and the same command continues after an interruption (a
half-trained model continues from its last checkpoint). --full is the paper's size and DINOv2, for a GPU.

The quick protocol (the default) runs on encoders that see, on a 2-core machine: no DINOv2 or ImageNet weights can be
fetched there and a frozen random encoder carries nothing a policy can use (the earlier random-weight runs: 0 % in
every cell). Its first step pretrains a ResNet-18 (GroupNorm) on 120 standard-scene episodes with the kit's state
objective (benchmarks/pretrain.py's recipe; `--weights FILE` gives one made before and skips it). That encoder is
DINO-DP's and the teachers' frozen encoder and the students' and ResNet-DP's initialisation, at 48x64 on frames
recorded at 64x48. Heads on cached frozen features train at batch 256 and lr 1e-3 (benchmarks/pretrain.py: 90 % ID
with this encoder after 200 epochs on 50 demos); the end-to-end steps keep Diffusion Policy's batch 64. Sizes were
chosen from that benchmark's step times on the 2-core AMD EPYC VM: about 1.3 ms per sample for a head on cached
features, 14 ms per sample end to end at 48x64, an evaluation episode 8-20 s. The evaluation charges 100 ms per chunk
(the simulated clock; the frozen-encoder policy measured 83 ms p50 there) and runs 4 actions a chunk.

The Meta-World teacher's task is handle-pull-v3: the paper does not say which task its real-world teacher was trained
on; handle-pull is the one it studies most (the data-scaling and gate analyses). The quick protocol leaves that row out
(`--methods` adds it): its pretrained encoder learnt the mock's scene, not Meta-World's.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from machine_info import machine, machine_line
from resumable import ResumableRun

# This folder holds benchmarks/distill.py: off sys.path while `import distill` finds the kit's package, then back
# (Meta-World's collection workers are spawned: they import this file again and need machine_info on the path).
_saved = list(sys.path)
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
from deploy.evaluate import (  # noqa: E402
    TABLE_II_CONTEXTS,
    TITLES,
    DeployEvalConfig,
    compare_results,
    compare_table,
    context_legend,
    context_record,
)
from distill.distill import DistillConfig, run_distill  # noqa: E402
from distill.finetune import FinetuneConfig, run_finetune  # noqa: E402
from distill.student import StudentConfig  # noqa: E402
from fame.checkpoint import read_config  # noqa: E402
from fame.errors import ConfigError  # noqa: E402
from fame.models.policy import PolicyConfig  # noqa: E402
from fame.pipeline import PhaseConfig, StepTimings, dataset_names, run_baseline, run_phases  # noqa: E402
from fame.train import TrainConfig  # noqa: E402

sys.path = _saved

log = logging.getLogger("table2")

# Table II of the paper (success %, 15 ID and 5 OOD trials per context on the real xArm6).
PAPER = {
    "ResNet-DP": {"camera_pose": (47, 20), "table_texture": (40, 0), "camera_pose+table_texture": (33, 20), "avg": 33},
    "DINO-DP": {"camera_pose": (53, 0), "table_texture": (47, 0), "camera_pose+table_texture": (40, 0), "avg": 35},
    "FAME": {"camera_pose": (87, 60), "table_texture": (80, 40), "camera_pose+table_texture": (67, 40), "avg": 70},
}
METHODS = ("ResNet-DP", "DINO-DP", "FAME (Meta-World teacher)", "FAME (twin teacher)", "FAME teacher (twin)")
# The quick protocol's rows: the Meta-World teacher is left out, as the kit-pretrained encoder never saw Meta-World's
# corner camera (it learnt the mock's standard scene); --methods adds it back.
QUICK_METHODS = ("ResNet-DP", "DINO-DP", "FAME (twin teacher)", "FAME teacher (twin)")
# The demonstrations: folder, episodes (the paper's counts), the scene factors drawn per episode.
DEMOS = (
    ("standard", 50, ()),
    ("camera_pose", 5, ("camera_pose",)),
    ("table_texture", 5, ("table_texture",)),
    ("camera_pose+table_texture", 5, ("camera_pose", "table_texture")),
)


@dataclass(frozen=True)
class Protocol:
    """One size of the protocol: demonstrations, encoders, models, training, evaluation (defaults: the quick one).

    The quick protocol's encoder, in every role, is a ResNet-18 (GroupNorm) the kit pretrains on the mock's standard
    scene (`fame-train pretrain-encoder`, benchmarks/pretrain.py's recipe: 120 episodes, the state objective, 20
    epochs): no pretrained DINOv2 or ImageNet weights can be fetched here, and a random encoder carries nothing a policy
    can use (every earlier quick run: 0 % in all cells). It stands in for DINOv2 as DINO-DP's and the teachers'
    frozen encoder, and is the student's and ResNet-DP's initialisation.
    """

    name: str = "quick"
    demos: tuple[tuple[str, int, tuple[str, ...]], ...] = DEMOS
    frame_size: tuple[int, int] = (64, 48)  # recorded (W, H), demos and twin datasets alike (the pretraining's)
    student_image: tuple[int, int] = (48, 64)  # (H, W): ResNet-DP and the students
    teacher_image: tuple[int, int] = (48, 64)  # (H, W): DINO-DP's and the teachers' frozen encoder
    down_dims: tuple[int, ...] = (32, 64, 128)
    inference_steps: int = 10
    batch_size: int = 64  # end-to-end training (ResNet-DP, distillation, fine-tuning end to end)
    head_batch_size: int = 256  # heads on cached frozen features (DINO-DP, the teachers' phases)
    head_lr: float = 1e-3  # benchmarks/pretrain.py: 90 % ID at this rate and batch, 200 epochs
    teacher_task: str = "handle-pull-v3"  # the Meta-World teacher's task: the paper names none (see below)
    teacher_episodes: int = 20  # per teacher dataset (D0, D_k, Dmulti), Meta-World and twin
    teacher_epochs: tuple[int, int, int] = (120, 20, 120)  # warm-up, each adapter, gate and its fresh head
    # ResNet-DP end to end, as benchmarks/pretrain.py's --e2e recipe (tests/benchmarks/test_table2.py holds them
    # equal): DP's random crop, the head at the kit's head rate and the encoder at a tenth of it (about 80 s an epoch)
    baseline_epochs: int = 20
    baseline_crop: float = 0.875
    baseline_lr: float = 1e-3
    baseline_encoder_lr_scale: float = 0.1
    frozen_epochs: int = 70  # DINO-DP's head on cached features
    distill_epochs: int = 4
    # The student's fine-tuning on the demos: its head on the distilled encoder's cached features, at the heads' batch
    # and rate for DINO-DP's epochs (measured on the run of 2026-12-24: 20 of 60 on the same draws, against 4 of 60
    # fine-tuned 3 epochs end to end, the earlier quick protocol's); False: end to end (the full protocol's).
    finetune_frozen_encoder: bool = True
    finetune_epochs: int = 70
    episodes_id: int = 15  # per context, as the paper
    episodes_ood: int = 5
    max_seconds: float = 20.0  # per evaluation episode; the expert needs about 11 s
    sim_latency: float = 0.1  # s charged per chunk: near the frozen ResNet-18 policy's measured 83 ms p50 here
    action_horizon: int | None = 4  # actions per chunk (benchmarks/results/success.json: 4 beats 8)
    weights: str = "pretrain"  # pretrain (the kit's, within the run) | auto | none | hub | PATH, in every role
    teacher_encoder: str = "resnet18"  # DINO-DP's and the teachers' frozen encoder (the paper's: DINOv2)
    methods: tuple[str, ...] = QUICK_METHODS  # the rows to run (a subset skips the others' steps)
    pretrain_episodes: int = 120  # the pretraining's standard-scene episodes (weights "pretrain")
    pretrain_epochs: int = 20

    def settings(self) -> str:
        """The protocol's settings in one line, for the caption."""
        n = sum(d[1] for d in self.demos)
        return (
            f"{self.name} protocol: {n} demos ({', '.join(f'{d[1]} {d[0]}' for d in self.demos)}) at "
            f"{self.frame_size[0]}x{self.frame_size[1]}; ResNet-18 @{_hw(self.student_image)}, "
            f"{self.teacher_encoder} @{_hw(self.teacher_image)} frozen; U-Net {list(self.down_dims)}, "
            f"{self.inference_steps} DDIM steps; teachers {self.teacher_episodes} episodes per dataset, epochs "
            f"{list(self.teacher_epochs)}; DINO-DP {self.frozen_epochs} epochs, ResNet-DP {self.baseline_epochs} end "
            f"to end (crop {self.baseline_crop:g}, lr {self.baseline_lr:g}, encoder "
            f"x{self.baseline_encoder_lr_scale:g}), "
            f"distillation {self.distill_epochs}, fine-tuning {self.finetune_epochs} "
            f"({'the head on the frozen encoder' if self.finetune_frozen_encoder else 'end to end'}); "
            f"{self.episodes_id} ID + "
            f"{self.episodes_ood} OOD episodes per context, {self.max_seconds:g} s each, "
            f"{1000 * self.sim_latency:.0f} ms charged per chunk, {self.action_horizon or 'all'} actions a chunk"
        )


def _hw(size: tuple[int, int]) -> str:
    return f"{size[0]}" if size[0] == size[1] else f"{size[0]}x{size[1]}"


QUICK = Protocol()
FULL = Protocol(
    name="full",
    frame_size=(320, 240),
    student_image=(96, 96),
    teacher_image=(224, 224),
    down_dims=(256, 512, 1024),
    head_batch_size=64,
    head_lr=1e-4,
    teacher_episodes=50,  # "Each dataset contains 50 successful demonstrations" (IV-A)
    teacher_epochs=(100, 50, 100),
    baseline_epochs=100,
    baseline_lr=1e-4,  # Diffusion Policy's for an end-to-end ResNet, everything at one rate
    baseline_encoder_lr_scale=1.0,
    frozen_epochs=100,
    distill_epochs=50,
    finetune_frozen_encoder=False,
    finetune_epochs=100,
    max_seconds=60.0,
    weights="auto",  # DINOv2 and ImageNet weights where they can be fetched
    teacher_encoder="dinov2_vits14",
    methods=METHODS,
)


class Table2(ResumableRun):
    """The protocol's steps in order, each skipped when OUT/timings.json says it finished."""

    def __init__(self, out: str | Path, protocol: Protocol, device: str = "auto", cache_dir: str | None = None) -> None:
        super().__init__(out, protocol)
        self.device = device
        self.cache_dir = cache_dir  # the frozen encoders' features and the teachers' targets

    # ------------------------------------------------------------------ helpers
    def train_cfg(self, epochs: int, head: bool = False, **kw: Any) -> TrainConfig:
        """The training settings of one step; `head`: a head on cached frozen features (its own batch and rate)."""
        if head:
            kw = {"batch_size": self.p.head_batch_size, "lr": self.p.head_lr, **kw}
        return TrainConfig(
            epochs=epochs,
            batch_size=kw.pop("batch_size", self.p.batch_size),
            device=self.device,
            checkpoint_every=max(1, epochs // 4),
            cache_dir=self.cache_dir,
            **kw,
        )

    @property
    def weights(self) -> str:
        """The encoder weights every role starts from: the run's own pretrained file, or the protocol's choice."""
        if self.p.weights == "pretrain":
            return str(self.out / "encoder" / "encoder.safetensors")
        return self.p.weights

    def policy(self, encoder: str, image: tuple[int, int], camera: str = "realsense", **kw: Any) -> PolicyConfig:
        """A policy of the protocol's size (a ResNet with GroupNorm: the students' and the pretraining's norm)."""
        if encoder.startswith(("resnet", "r3m")):
            kw.setdefault("group_norm", True)
        return PolicyConfig(
            encoder=encoder,
            encoder_weights=self.weights,
            image_size=image,
            camera=camera,
            down_dims=self.p.down_dims,
            num_inference_steps=self.p.inference_steps,
            **kw,
        )

    @property
    def demo_dirs(self) -> list[Path]:
        """The demonstration folders."""
        return [self.out / "demos" / name for name, _, _ in self.p.demos]

    # ------------------------------------------------------------------ the steps
    def demos(self) -> None:
        """50 + 5 + 5 + 5 scripted demonstrations on the mock, through the recording path."""
        from teleop.twin import record_scripted

        for i, (name, n, vary) in enumerate(self.p.demos):
            record_scripted(self.out / "demos" / name, n, vary, seed=1000 + i, size=self.p.frame_size)

    def pretraining_data(self) -> None:
        """Standard-scene episodes for the encoder's pretraining (benchmarks/pretrain.py's seed: neither the demos'
        nor the evaluation's draws)."""
        from pretrain import PRETRAIN_SEED  # benchmarks/pretrain.py, imported after the kit's `distill` package

        from teleop.twin import record_scripted

        record_scripted(self.out / "pretrain_data", self.p.pretrain_episodes, seed=PRETRAIN_SEED,
                        size=self.p.frame_size)  # fmt: skip

    def pretrain(self) -> None:
        """The kit's encoder pretraining (the state objective) on those episodes: OUT/encoder/encoder.safetensors."""
        from pretrain import Protocol as Recipe  # benchmarks/pretrain.py's batch and rate, not a copy of them

        from fame.pretrain import PretrainConfig, pretrain_encoder

        recipe = Recipe()
        train = TrainConfig(epochs=self.p.pretrain_epochs, batch_size=recipe.pretrain_batch, lr=recipe.pretrain_lr,
                            lr_warmup_steps=100, checkpoint_every=5, device=self.device)  # fmt: skip
        cfg = PretrainConfig(objective="state", image_size=self.p.student_image, train=train,
                             feature_norm=recipe.pretrain_feature_norm)  # fmt: skip
        pretrain_encoder(self.out / "pretrain_data", self.out / "encoder", cfg)

    def resnet_dp(self) -> None:
        """ResNet-18 and a DP head trained end to end on the demos."""
        cfg = self.policy("resnet18", self.p.student_image, train_encoder=True, crop=self.p.baseline_crop)
        train = self.train_cfg(self.p.baseline_epochs, lr=self.p.baseline_lr)
        run_baseline(cfg, self.demo_dirs, self.out / "resnet_dp", train,
                     encoder_lr_scale=self.p.baseline_encoder_lr_scale)  # fmt: skip

    def dino_dp(self) -> None:
        """The frozen DINOv2 and a DP head on the demos."""
        cfg = self.policy(self.p.teacher_encoder, self.p.teacher_image)
        run_baseline(cfg, self.demo_dirs, self.out / "dino_dp", self.train_cfg(self.p.frozen_epochs, head=True))

    def phases(self) -> PhaseConfig:
        """The teachers' datasets and epochs."""
        w, a, m = self.p.teacher_epochs
        return PhaseConfig(episodes=self.p.teacher_episodes, epochs_warmup=w, epochs_adapter=a, epochs_moe=m)

    def metaworld_teacher(self) -> None:
        """A FAME teacher through the three phases in Meta-World (D0, D1..D5, Dmulti of the teacher task)."""
        from fame.sim.collect import collect
        from fame.sim.metaworld import FACTOR_NAMES

        run = self.out / "metaworld"
        cfg = self.policy(self.p.teacher_encoder, self.p.teacher_image, camera="corner")
        for name in dataset_names(FACTOR_NAMES):
            collect(self.p.teacher_task, name, self.p.teacher_episodes, run / "data" / name, workers=2,
                    seed=0, image_size=self.p.teacher_image, camera="corner")  # fmt: skip
        train = self.train_cfg(max(self.p.teacher_epochs), head=True)
        run_phases(cfg, run, FACTOR_NAMES, train, self.phases(), StepTimings(run))

    def twin_teacher(self) -> None:
        """A FAME teacher through the three phases on the twin (`fame-teleop twin` without its evaluation)."""
        from teleop.twin import TwinConfig, train_twin

        w, a, m = self.p.teacher_epochs
        twin = TwinConfig(
            episodes=self.p.teacher_episodes,
            epochs_warmup=w,
            epochs_adapter=a,
            epochs_moe=m,
            size=self.p.frame_size,
        )
        train = self.train_cfg(max(self.p.teacher_epochs), head=True)
        train_twin(self.policy(self.p.teacher_encoder, self.p.teacher_image), self.out / "twin", train, twin)

    def distill(self, teacher: str) -> None:
        """The teacher distilled into a ResNet-18 student on its sim datasets (D0, Dmulti) and the demos."""
        data = [self.out / teacher / "data" / "D0", self.out / teacher / "data" / "Dmulti", *self.demo_dirs]
        cfg = DistillConfig(
            student=StudentConfig(weights=self.weights, image_size=self.p.student_image),
            train=self.train_cfg(self.p.distill_epochs, lr=3e-4, lr_warmup_steps=50),
        )
        run_distill(self.out / teacher / "moe", data, self.out / f"{teacher}_student", cfg)

    def finetune(self, teacher: str) -> None:
        """The student fine-tuned on the demos: its head on the frozen encoder's features, or end to end."""
        frozen = self.p.finetune_frozen_encoder
        train = self.train_cfg(self.p.finetune_epochs, head=frozen, lr_warmup_steps=50)
        cfg = FinetuneConfig(freeze_encoder=frozen, train=train)
        run_finetune(self.out / f"{teacher}_student", self.demo_dirs, self.out / f"{teacher}_tuned", cfg)

    def evaluate(self, method: str) -> None:
        """Table II's protocol on the mock for one method."""
        from deploy.runner import RunnerConfig
        from teleop.twin import evaluate_twin

        cfg = DeployEvalConfig(
            out=str(self.out / EVALS[method]),
            episodes_id=self.p.episodes_id,
            episodes_ood=self.p.episodes_ood,
            max_seconds=self.p.max_seconds,
            runner=RunnerConfig(sim_latency=self.p.sim_latency, action_horizon=self.p.action_horizon),
        )
        evaluate_twin(self.out / CHECKPOINTS[method], cfg)

    def report(self) -> None:
        """The twin teacher's report: its gate weights per Table II cell and per twin dataset, t-SNE, curves."""
        from fame.report import make_report

        make_report(self.out / "twin")

    def steps(self) -> list[tuple[str, Callable[[], Any]]]:
        """The steps the protocol's methods need, in order: the encoder's pretraining, the demos, then each method
        trained and at once evaluated (the cheaper first, so an interrupted run has whole rows)."""
        todo: list[tuple[str, Callable[[], Any]]] = []
        if self.p.weights == "pretrain":
            todo += [("pretraining data", self.pretraining_data), ("pretrain encoder", self.pretrain)]
        todo.append(("demos", self.demos))
        want = self.p.methods

        def evaluation(method: str) -> list[tuple[str, Callable[[], Any]]]:
            return [(f"eval {method}", lambda: self.evaluate(method))] if method in want else []

        if "DINO-DP" in want:
            todo += [("DINO-DP", self.dino_dp), *evaluation("DINO-DP")]
        for method, teacher, name in (
            ("FAME (twin teacher)", "twin", "twin"),
            ("FAME (Meta-World teacher)", "metaworld", "Meta-World"),
        ):
            itself = "FAME teacher (twin)" if teacher == "twin" else None
            if method not in want and itself not in want:
                continue
            todo.append((f"{name} teacher", self.metaworld_teacher if teacher == "metaworld" else self.twin_teacher))
            if itself in want:  # the teacher itself on the mock, and its gate per Table II cell
                todo += [*evaluation(itself), ("report", self.report)]
            if method in want:
                todo += [
                    (f"{name} student", lambda t=teacher: self.distill(t)),
                    (f"{name} student fine-tuned", lambda t=teacher: self.finetune(t)),
                    *evaluation(method),
                ]
        if "ResNet-DP" in want:
            todo += [("ResNet-DP", self.resnet_dp), *evaluation("ResNet-DP")]
        return todo

    def run(self) -> dict[str, Any]:
        """Every step (those done before are skipped), then the table."""
        unknown = [m for m in self.p.methods if m not in METHODS]
        if unknown:
            raise ConfigError(f"unknown methods {unknown}: choose from {', '.join(METHODS)}")
        for name, fn in self.steps():
            self.step(name, fn)
        return self.table()

    # ------------------------------------------------------------------ the table
    def table(self) -> dict[str, Any]:
        """Table II from the evaluations: JSON and markdown in OUT."""
        rows, weights, evals = {}, {}, {}
        for method in (m for m in METHODS if m in self.p.methods):
            r = evals[method] = json.loads((self.out / EVALS[method] / "eval.json").read_text())
            rows[method] = {
                "cells": {
                    k: {x: c[x] for x in ("successes", "episodes", "success_rate")} for k, c in r["cells"].items()
                },
                "average": r["average"],
            }
            weights[method] = encoder_weights(self.out / CHECKPOINTS[method])
        result = {
            "protocol": asdict(self.p),
            "settings": self.p.settings(),
            "machine": machine(),
            "methods": rows,
            "contexts": context_record(TABLE_II_CONTEXTS),  # what each column's context varies
            "encoder_weights": weights,
            "paper": PAPER,
            "timings_s": self.timed.steps,
            "paired": paired(evals),
            # Each episode's outcome and draw: a later run of some methods alone pairs against these (same seeds).
            "episodes": {m: episode_outcomes(r) for m, r in evals.items()},
        }
        gates = self.out / "twin" / "report" / "gate_heatmap_eval.png"
        if gates.is_file():
            result["gate_heatmap"] = str(gates.relative_to(self.out))
        (self.out / "table2.json").write_text(json.dumps(result, indent=2))
        text = markdown(result)
        (self.out / "table2.md").write_text(text)
        return result


CHECKPOINTS = {
    "ResNet-DP": "resnet_dp",
    "DINO-DP": "dino_dp",
    "FAME (Meta-World teacher)": "metaworld_tuned",
    "FAME (twin teacher)": "twin_tuned",
    "FAME teacher (twin)": "twin/moe",
}
# Each method's evaluation folder (the teacher's inside its run, where `fame-train report` finds it).
EVALS = {m: ("twin/eval" if m == "FAME teacher (twin)" else f"eval/{c}") for m, c in CHECKPOINTS.items()}


def encoder_weights(checkpoint: Path) -> str:
    """Which encoder weights a method's policy was built on (a student's and its teacher's)."""
    c = read_config(checkpoint)
    words = f"{c.encoder}: {c.encoder_weights_source or c.encoder_weights}"
    if c.teacher:
        words += f"; teacher {c.teacher['encoder']}: {c.teacher['encoder_weights']}"
    return words


def episode_outcomes(result: dict[str, Any]) -> dict[str, list[list[Any]]]:
    """Per cell, each episode's [reset seed, success] (the episodes a stop left unrun are absent)."""
    cells = result["cells"].items()
    return {k: [[d.get("reset_seed"), bool(d["success"])] for d in c["episodes_detail"]] for k, c in cells}


def paired(evals: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """Every method against FAME's student (or the first row) on the same draws: per cell and pooled, each one's
    success and its paired difference (other - FAME) with its interval (`fame-deploy eval --compare`'s)."""
    if len(evals) < 2:
        return None
    names = sorted(evals, key=lambda m: m != "FAME (twin teacher)")  # the student first, the rest in table order
    return compare_results(names, [evals[n] for n in names])


def caption_weights(weights: dict[str, str]) -> str:
    """Each method's encoder weights for the caption; once for all when every role used the same (the quick
    protocol: one pretrained file as DINO-DP's, the teachers' and the students' encoder)."""
    sources = {w for ws in weights.values() for w in ws.split("; teacher ")}
    if len(sources) == 1:
        return f"every method's encoder (frozen, or the end-to-end start), {next(iter(sources))}"
    return "; ".join(f"{m}: {w}" for m, w in weights.items())


def markdown(result: dict[str, Any]) -> str:
    """Table II's layout: ID and OOD success (%) per context, then the average, the paper's rows beside."""
    contexts = list(TABLE_II_CONTEXTS)
    head = "| | " + " | ".join(f"{TITLES[c]} ID | {TITLES[c]} OOD" for c in contexts) + " | Average |"
    lines = [head, "|---" * (2 * len(contexts) + 2) + "|"]
    for method, row in result["methods"].items():
        cells = []
        for c in contexts:
            for layout in ("id", "ood"):
                cell = row["cells"].get(f"{c}/{layout}")
                cells.append("-" if cell is None else f"{100 * cell['success_rate']:.0f}")
        lines.append(f"| {method} (mock) | " + " | ".join(cells) + f" | {100 * row['average']:.0f} |")
    for method, row in result["paper"].items():
        cells = [str(v) for c in contexts for v in row[c]]
        lines.append(f"| {method} (paper, real xArm6) | " + " | ".join(cells) + f" | {row['avg']} |")
    weights = caption_weights(result["encoder_weights"])
    random = any("random" in w for w in result["encoder_weights"].values())
    caption = (
        f"\nSuccess rate (%) on the MuJoCo mock of the xArm6 cell (simulated clock), the paper's real-world protocol "
        f"in Table II's layout; the paper's rows are its real-robot results. {context_legend(contexts)} "
        f"{result['settings']}. Encoder weights: {weights}."
        + (
            " Encoders ran with random weights (no pretrained weights on this machine), so the mock's numbers show "
            "that the protocol runs end to end, not how the methods compare."
            if random
            else ""
        )
        + f" Machine: {machine_line(result['machine'])}.\n"
    )
    text = "\n".join(lines) + "\n" + caption
    if result.get("paired"):
        text += "\n## Paired on the same draws\n\n" + compare_table(result["paired"])
    if result.get("gate_heatmap"):
        text += f"\n![the twin teacher's gate weights per Table II cell]({result['gate_heatmap']})\n"
    return text


def results_name(protocol: Protocol, full: bool) -> str:
    """The results file's name: table2[_full].json, or with other head widths table2[_full]_dC1-C2-C3.json (a run of
    other widths does not overwrite the protocol's table)."""
    default = (FULL if full else QUICK).down_dims
    widths = "" if protocol.down_dims == default else "_d" + "-".join(map(str, protocol.down_dims))
    return f"table2{'_full' if full else ''}{widths}.json"


def main(argv: list[str] | None = None) -> int:
    """Run the protocol (or continue it) and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the paper's sizes (for a GPU); default: the quick protocol")
    ap.add_argument("--out", default=None, help="run directory (default runs/table2 or runs/table2_full)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--cache-dir", default=None, help="feature cache (default ~/.cache/fame-kit/features)")
    ap.add_argument("--weights", default=None, help="encoder weights in every role: pretrain (the kit's, pretrained "
                    "within the run; the quick default), auto, none, hub or PATH (e.g. a `fame-train pretrain-encoder` "
                    "file: the run then skips its own pretraining)")  # fmt: skip
    ap.add_argument("--methods", nargs="+", default=None, choices=METHODS, metavar="METHOD",
                    help=f"the rows to run (default: the protocol's): {', '.join(METHODS)}")  # fmt: skip
    ap.add_argument("--down-dims", type=int, nargs="+", default=None, metavar="C",
                    help="the U-Net head's widths in every role (default: the protocol's; the kit's default head is "
                    "128 256 512)")  # fmt: skip
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    protocol = FULL if a.full else QUICK
    if a.weights:
        protocol = replace(protocol, weights=a.weights)
    if a.down_dims:
        protocol = replace(protocol, down_dims=tuple(a.down_dims))
    if a.methods:
        protocol = replace(protocol, methods=tuple(m for m in METHODS if m in a.methods))
    out = Path(a.out or f"runs/table2{'_full' if a.full else ''}")
    result = Table2(out, protocol, a.device, a.cache_dir).run()
    print(markdown(result))
    results = Path(__file__).resolve().parent / "results"
    results.mkdir(exist_ok=True)
    target = results / results_name(protocol, a.full)
    shutil.copyfile(out / "table2.json", target)
    print(f"written: {out}/table2.md, {out}/table2.json, {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
