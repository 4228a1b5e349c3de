"""Table II on the mock: the paper's real-world protocol (V-B) run on the MuJoCo twin of the xArm6 cell.

Demonstrations as in the paper ("For the standard environment ... we collect 50 demonstrations ... For each type of
variation, we collect 5 demonstrations"): 50 standard, 5 with the camera moved, 5 with the table texture changed,
5 with both, recorded by the scripted expert through the same path as `fame-teleop record` (it stands in for the
keyboard). Four methods learn from them:

- ResNet-DP: ResNet-18 trained end to end with the DP head on the demos;
- DINO-DP: the frozen DINOv2 ViT-S/14 with a DP head on the demos;
- FAME (Meta-World teacher), as the paper does it: a FAME teacher trained through the three phases in Meta-World,
  distilled into a ResNet-18 student, the student fine-tuned on the demos;
- FAME (twin teacher): the same distillation and fine-tuning from a teacher trained on the cell's twin
  (`fame-teleop twin`'s chain: D0, one D_k per scene factor and Dmulti recorded on the mock).

Each is evaluated with `fame-deploy eval`'s protocol: three contexts (camera position, table texture, both), ID and
OOD layouts (the paper: 15 and 5 episodes). The table prints beside the paper's numbers, with a caption naming the
encoder weights and the protocol's settings; OUT/table2.json and OUT/table2.md hold it, and the JSON is copied to
benchmarks/results/table2[_full].json.

    python benchmarks/table2.py [--full] [--out runs/table2] [--device auto]

Resumable: every finished step is in OUT/timings.json, and the same command continues after an interruption (a
half-trained model continues from its last checkpoint). --full is the paper's size, for a GPU.

The quick protocol (the default) is sized from step times measured on the 2-core development VM on a slow day
(ResNet-18 @96 took 21-27 ms per forward, against 8 ms in reference/measured.md) with a pilot run of this script:
a scripted demo 3.6 s (110 frames at 160x120); a Meta-World dataset ~40 s for 2 episodes (mostly worker start-up);
an evaluation episode that runs its whole 30 s of simulated time ~20 s. A first quick run then measured demos
231 s, ResNet-DP 638 s (about 240 s of it loading the 7150 frames, then ~100 s per epoch at 64 px) and DINO-DP
207 s, which puts the quick protocol at about 80-95 minutes there, under the 2 hours it may take: 65 demos (the
paper's counts), 5 episodes per teacher dataset, a few epochs per model, 3 ID + 1 OOD evaluation episodes per context.

The Meta-World teacher's task is handle-pull-v3: the paper does not say which task its real-world teacher was trained
on; handle-pull is the one it studies most (the data-scaling and gate analyses).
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
from deploy.evaluate import TABLE_II_CONTEXTS, TITLES, DeployEvalConfig, context_legend, context_record  # noqa: E402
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
METHODS = ("ResNet-DP", "DINO-DP", "FAME (Meta-World teacher)", "FAME (twin teacher)")
# The demonstrations: folder, episodes (the paper's counts), the scene factors drawn per episode.
DEMOS = (
    ("standard", 50, ()),
    ("camera_pose", 5, ("camera_pose",)),
    ("table_texture", 5, ("table_texture",)),
    ("camera_pose+table_texture", 5, ("camera_pose", "table_texture")),
)


@dataclass(frozen=True)
class Protocol:
    """One size of the protocol: demonstrations, models, training, evaluation (defaults: the quick protocol)."""

    name: str = "quick"
    demos: tuple[tuple[str, int, tuple[str, ...]], ...] = DEMOS
    frame_size: tuple[int, int] = (160, 120)  # recorded (W, H), demos and twin datasets alike
    student_image: tuple[int, int] = (64, 64)  # ResNet-18 (ResNet-DP and the students); the kit's default is 96
    teacher_image: tuple[int, int] = (70, 70)  # DINOv2 (DINO-DP and both teachers): 5 x 5 patches of 14 px
    down_dims: tuple[int, ...] = (64, 128, 256)
    inference_steps: int = 10
    batch_size: int = 64
    teacher_task: str = "handle-pull-v3"  # the Meta-World teacher's task: the paper names none (see below)
    teacher_episodes: int = 5  # per teacher dataset (D0, D_k, Dmulti), Meta-World and twin
    teacher_epochs: tuple[int, int, int] = (30, 15, 30)  # warm-up, each adapter, gate (heads on cached features)
    baseline_epochs: int = 3  # ResNet-DP and DINO-DP on the demos
    distill_epochs: int = 2
    finetune_epochs: int = 2
    episodes_id: int = 3  # per context (the paper: 15)
    episodes_ood: int = 1  # per context (the paper: 5)
    max_seconds: float = 20.0  # per evaluation episode; the expert needs about 11 s
    weights: str = "auto"  # encoder weights: auto (pretrained where cached, else random), none, hub, PATH
    teacher_encoder: str = "dinov2_vits14"  # the teachers' and DINO-DP's frozen encoder (the paper's DINOv2)
    methods: tuple[str, ...] = METHODS  # the rows to run (a subset skips the others' steps)

    def settings(self) -> str:
        """The protocol's settings in one line, for the caption."""
        n = sum(d[1] for d in self.demos)
        return (
            f"{self.name} protocol: {n} demos ({', '.join(f'{d[1]} {d[0]}' for d in self.demos)}) at "
            f"{self.frame_size[0]}x{self.frame_size[1]}; ResNet-18 @{self.student_image[0]}, {self.teacher_encoder} "
            f"@{self.teacher_image[0]}; U-Net {list(self.down_dims)}, {self.inference_steps} DDIM steps; teachers "
            f"{self.teacher_episodes} episodes per dataset, epochs {list(self.teacher_epochs)}; baselines "
            f"{self.baseline_epochs} epochs, distillation {self.distill_epochs}, fine-tuning {self.finetune_epochs}; "
            f"{self.episodes_id} ID + {self.episodes_ood} OOD episodes per context, {self.max_seconds:g} s each"
        )


QUICK = Protocol()
FULL = Protocol(
    name="full",
    frame_size=(320, 240),
    student_image=(96, 96),
    teacher_image=(224, 224),
    down_dims=(256, 512, 1024),
    batch_size=64,
    teacher_episodes=50,  # "Each dataset contains 50 successful demonstrations" (IV-A)
    teacher_epochs=(100, 50, 100),
    baseline_epochs=100,
    distill_epochs=50,
    finetune_epochs=100,
    episodes_id=15,
    episodes_ood=5,
    max_seconds=60.0,
)


class Table2(ResumableRun):
    """The protocol's steps in order, each skipped when OUT/timings.json says it finished."""

    def __init__(self, out: str | Path, protocol: Protocol, device: str = "auto", cache_dir: str | None = None) -> None:
        super().__init__(out, protocol)
        self.device = device
        self.cache_dir = cache_dir  # the frozen encoders' features and the teachers' targets

    # ------------------------------------------------------------------ helpers
    def train_cfg(self, epochs: int, **kw: Any) -> TrainConfig:
        """The training settings of one step."""
        return TrainConfig(
            epochs=epochs,
            batch_size=self.p.batch_size,
            device=self.device,
            checkpoint_every=max(1, epochs // 4),
            cache_dir=self.cache_dir,
            **kw,
        )

    def policy(self, encoder: str, image: tuple[int, int], camera: str = "realsense", **kw: Any) -> PolicyConfig:
        """A policy of the protocol's size."""
        return PolicyConfig(
            encoder=encoder,
            encoder_weights=self.p.weights,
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

    def resnet_dp(self) -> None:
        """ResNet-18 and a DP head trained end to end on the demos."""
        cfg = self.policy("resnet18", self.p.student_image, group_norm=True, train_encoder=True)
        run_baseline(cfg, self.demo_dirs, self.out / "resnet_dp", self.train_cfg(self.p.baseline_epochs))

    def dino_dp(self) -> None:
        """The frozen DINOv2 and a DP head on the demos."""
        cfg = self.policy(self.p.teacher_encoder, self.p.teacher_image)
        run_baseline(cfg, self.demo_dirs, self.out / "dino_dp", self.train_cfg(self.p.baseline_epochs))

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
        train = self.train_cfg(max(self.p.teacher_epochs))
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
        train = self.train_cfg(max(self.p.teacher_epochs))
        train_twin(self.policy(self.p.teacher_encoder, self.p.teacher_image), self.out / "twin", train, twin)

    def distill(self, teacher: str) -> None:
        """The teacher distilled into a ResNet-18 student on its sim datasets (D0, Dmulti) and the demos."""
        data = [self.out / teacher / "data" / "D0", self.out / teacher / "data" / "Dmulti", *self.demo_dirs]
        cfg = DistillConfig(
            student=StudentConfig(weights=self.p.weights, image_size=self.p.student_image),
            train=self.train_cfg(self.p.distill_epochs, lr=3e-4, lr_warmup_steps=50),
        )
        run_distill(self.out / teacher / "moe", data, self.out / f"{teacher}_student", cfg)

    def finetune(self, teacher: str) -> None:
        """The student fine-tuned end to end on the demos."""
        cfg = FinetuneConfig(train=self.train_cfg(self.p.finetune_epochs, lr_warmup_steps=50))
        run_finetune(self.out / f"{teacher}_student", self.demo_dirs, self.out / f"{teacher}_tuned", cfg)

    def evaluate(self, method: str) -> None:
        """Table II's protocol on the mock for one method."""
        from teleop.twin import evaluate_twin

        cfg = DeployEvalConfig(
            out=str(self.out / "eval" / CHECKPOINTS[method]),
            episodes_id=self.p.episodes_id,
            episodes_ood=self.p.episodes_ood,
            max_seconds=self.p.max_seconds,
        )
        evaluate_twin(self.out / CHECKPOINTS[method], cfg)

    def steps(self) -> list[tuple[str, Callable[[], Any]]]:
        """The steps the protocol's methods need, in order: demos, training, then every evaluation."""
        todo: list[tuple[str, Callable[[], Any]]] = [("demos", self.demos)]
        if "ResNet-DP" in self.p.methods:
            todo.append(("ResNet-DP", self.resnet_dp))
        if "DINO-DP" in self.p.methods:
            todo.append(("DINO-DP", self.dino_dp))
        for method, teacher, name in (
            ("FAME (Meta-World teacher)", "metaworld", "Meta-World"),
            ("FAME (twin teacher)", "twin", "twin"),
        ):
            if method in self.p.methods:
                train = self.metaworld_teacher if teacher == "metaworld" else self.twin_teacher
                todo += [
                    (f"{name} teacher", train),
                    (f"{name} student", lambda t=teacher: self.distill(t)),
                    (f"{name} student fine-tuned", lambda t=teacher: self.finetune(t)),
                ]
        todo += [(f"eval {m}", lambda m=m: self.evaluate(m)) for m in METHODS if m in self.p.methods]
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
        rows, weights = {}, {}
        for method in (m for m in METHODS if m in self.p.methods):
            r = json.loads((self.out / "eval" / CHECKPOINTS[method] / "eval.json").read_text())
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
        }
        (self.out / "table2.json").write_text(json.dumps(result, indent=2))
        text = markdown(result)
        (self.out / "table2.md").write_text(text)
        return result


CHECKPOINTS = {
    "ResNet-DP": "resnet_dp",
    "DINO-DP": "dino_dp",
    "FAME (Meta-World teacher)": "metaworld_tuned",
    "FAME (twin teacher)": "twin_tuned",
}


def encoder_weights(checkpoint: Path) -> str:
    """Which encoder weights a method's policy was built on (a student's and its teacher's)."""
    c = read_config(checkpoint)
    words = f"{c.encoder}: {c.encoder_weights_source or c.encoder_weights}"
    if c.teacher:
        words += f"; teacher {c.teacher['encoder']}: {c.teacher['encoder_weights']}"
    return words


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
    weights = "; ".join(f"{m}: {w}" for m, w in result["encoder_weights"].items())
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
    return "\n".join(lines) + "\n" + caption


def main(argv: list[str] | None = None) -> int:
    """Run the protocol (or continue it) and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the paper's sizes (for a GPU); default: the quick protocol")
    ap.add_argument("--out", default=None, help="run directory (default runs/table2 or runs/table2_full)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--cache-dir", default=None, help="feature cache (default ~/.cache/fame-kit/features)")
    ap.add_argument("--weights", default=None, help="encoder weights: auto, none, hub or PATH (default auto)")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    protocol = FULL if a.full else QUICK
    if a.weights:
        protocol = replace(protocol, weights=a.weights)
    out = Path(a.out or f"runs/table2{'_full' if a.full else ''}")
    result = Table2(out, protocol, a.device, a.cache_dir).run()
    print(markdown(result))
    results = Path(__file__).resolve().parent / "results"
    results.mkdir(exist_ok=True)
    target = results / f"table2{'_full' if a.full else ''}.json"
    shutil.copyfile(out / "table2.json", target)
    print(f"written: {out}/table2.md, {out}/table2.json, {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
