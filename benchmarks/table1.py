"""Table I on Meta-World: the paper's simulation protocol (IV), FAME against the DP baselines, beside its numbers.

Per task and seed, the scripted policies collect the paper's datasets ("Each dataset contains 50 successful
demonstrations", IV-A), `fame-train all`'s: D0 (the standard scene), D1..D5 (one factor varied each: object size,
colour, lighting, friction, camera pose) and Dmulti (2 to 5 at once), from the seed's own collection draws. The
methods learn from them:

- FAME: the frozen encoder through the three phases (warm-up on D0, one adapter per factor on its D_k, the gate and a
  fresh head on Dmulti);
- DINO-DP: the frozen encoder (the paper's DINOv2 ViT-S/14) and a DP head on the union of the seven datasets, the
  data FAME saw (the paper does not say what its baselines trained on);
- ResNet-DP: a ResNet-18 (GroupNorm) and the DP head trained end to end on that union, with Diffusion Policy's
  random crop (0.875), the head at lr 1e-3 and the encoder at 0.1 of it (benchmarks/pretrain.py's recipe: at 1e-4
  for both, 20 epochs left it at 0 of 10 on the mock; --full: Diffusion Policy's 1e-4 for both);
- --full adds R3M-DP and CLIP-DP (frozen, as DINO-DP).

Each method is evaluated right after its training in the paper's five test environments (environment i varies the
first i factors, values from the evaluation ranges: fame.evaluate.EvalConfig), every method on the same seeded draws:
per environment k/n with its 95 % Wilson interval, the average over the five with its interval, and each baseline's
paired difference against FAME on the same draws (Newcombe's interval, `fame-deploy eval --compare`'s comparison).
Table I prints beside the paper's (its means over 3 seeds), with a caption naming the encoder weights once per task
and the machine; OUT/table1.json and OUT/table1.md hold it, and benchmarks/results/table1[_full].{json,md} take it
(a run of the same protocol on other tasks adds its rows to the committed ones: `merge_tasks`).

    python benchmarks/table1.py [--full] [--out runs/table1] [--weights pretrain|auto|none|hub|FILE]
                                [--tasks TASK ...] [--methods METHOD ...] [--workers 2]

Resumable: every finished step is in OUT/timings.json, and the same command continues after an interruption (a
half-collected dataset from its episodes on disk, a half-trained model from its last checkpoint). --full is the
paper's protocol (9 tasks, 5 methods, 3 seeds, 50 demonstrations per dataset, 2000 epochs, 224x224, DINOv2), for a GPU.

The quick protocol (the default) runs on encoders that see, on a 2-core machine where no DINOv2 or ImageNet weights can
be fetched (a frozen random encoder carries nothing a policy can use). Per task, its first steps record 50 episodes of
the task's standard scene (benchmarks/pretrain.py's recording seed: neither the demonstrations' seeds, the run's
seeds 0, 1, 2, nor the evaluation's 100000) and pretrain a ResNet-18 (GroupNorm) on them with the kit's state objective
(fame.pretrain: it regresses Meta-World's 39-entry observation and the proprio); `--weights FILE` gives one made
before and skips both. That encoder stands in for DINOv2 as DINO-DP's and FAME's frozen encoder and is ResNet-DP's
initialisation, at 48x64 on frames rendered at 48x64 by the corner camera. The tasks: handle-pull-v3 (the paper's most
studied) and drawer-close-v3, whose scripted expert collected 50 of 50 standard episodes here (runs/mw, as
handle-pull's and button-press-topdown's) and whose state policy then succeeded 50/50 (benchmarks/results/
success.json); it is not one of the paper's nine tasks, so its paper column is empty (`--tasks` picks others).

Sizes, from figures measured on the 2-core AMD EPYC VM: Meta-World runs about 30 ms a step in one process (runs/mw:
handle-pull episodes of 107 steps in 3.2 s each while the machine was free) and about 47 ms in each of two
(success.json: drawer-close's 50 successful evaluation episodes, some 80-90 steps each, in 107 s with two workers), so
about 24 ms a step of wall time with two workers; a head on
cached features costs about 1.3 ms a sample at batch 256 (benchmarks/table2.py), ResNet-18 end to end 14 ms at 48x64
(benchmarks/pretrain.py: 75 s an epoch of 50 demonstrations), the state pretraining 9.5 ms a frame-epoch (818 s for 20
epochs of 4323 frames, benchmarks/results/pretrain.json). At about 95 frames an episode, per task: pretraining data
2 min, pretraining 5, the seven datasets of 20 episodes 6, FAME (100, 20, 100 epochs on 1900 frames) 12, DINO-DP (25
epochs on 13300 frames) 7, ResNet-DP (3 epochs) 9, and three evaluations of 40 episodes 13 at most (a failed episode
ends after 250 steps, 13 s in a worker): about 55 minutes, 1 h 50 min for the two tasks. Measured on handle-pull-v3
(2026-12-22, the same VM): 1 h 53 min for the task, the heads on cached features at 2.4-3.0 ms a sample and
ResNet-18 end to end at about 38 ms on the union; and at this budget (20 demonstrations, about 700 optimiser steps a
head) even a state policy fails handle-pull's standard scene (1 of 10, 95 % CI 2-40 %), so on handle-pull the quick
protocol checks the road, not the methods: a budget that learns it (50 demonstrations, about 3500 steps a head, as
benchmarks/success.py) is --full's, on a GPU. On drawer-close-v3 (2026-12-24, the same VM: 52 minutes of steps
besides the encoder's training) the same budget learns: FAME 17/40, DINO-DP 20/40, ResNet-DP 16/40, apart by less
than their paired intervals (README "Table I").
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from machine_info import machine, machine_line
from resumable import ResumableRun, differing_keys

from fame.errors import ConfigError
from fame.evaluate import EvalConfig
from fame.models.policy import PAPER_DOWN_DIMS, PolicyConfig
from fame.pipeline import PhaseConfig, StepTimings, dataset_names, evaluate_once, run_baseline, run_phases
from fame.pretrain import RESNETS, WEIGHTS_NAME
from fame.sim.collect import collect
from fame.sim.metaworld import FACTOR_NAMES, check_task
from fame.stats import format_difference, format_rate, rate_record
from fame.train import TrainConfig

# The paper's Table I (mean over 3 seeds, success rate in %).
PAPER = {
    "coffee-pull-v3": {"ResNet-DP": 22.67, "R3M-DP": 0.33, "CLIP-DP": 18.33, "DINO-DP": 20.00, "FAME": 28.00},
    "door-lock-v3": {"ResNet-DP": 32.33, "R3M-DP": 14.67, "CLIP-DP": 45.67, "DINO-DP": 29.67, "FAME": 59.33},
    "push-wall-v3": {"ResNet-DP": 17.67, "R3M-DP": 0.00, "CLIP-DP": 7.67, "DINO-DP": 19.00, "FAME": 42.00},
    "sweep-v3": {"ResNet-DP": 11.67, "R3M-DP": 0.33, "CLIP-DP": 14.67, "DINO-DP": 13.00, "FAME": 25.33},
    "lever-pull-v3": {"ResNet-DP": 26.33, "R3M-DP": 0.00, "CLIP-DP": 13.67, "DINO-DP": 23.00, "FAME": 84.00},
    "door-unlock-v3": {"ResNet-DP": 40.33, "R3M-DP": 29.33, "CLIP-DP": 54.67, "DINO-DP": 36.00, "FAME": 93.67},
    "handle-pull-v3": {"ResNet-DP": 12.33, "R3M-DP": 26.00, "CLIP-DP": 0.67, "DINO-DP": 20.00, "FAME": 57.00},
    "handle-pull-side-v3": {"ResNet-DP": 7.67, "R3M-DP": 0.00, "CLIP-DP": 1.00, "DINO-DP": 9.67, "FAME": 37.67},
    "peg-insert-side-v3": {"ResNet-DP": 10.00, "R3M-DP": 0.00, "CLIP-DP": 3.67, "DINO-DP": 6.67, "FAME": 60.33},
}
METHODS = ("ResNet-DP", "R3M-DP", "CLIP-DP", "DINO-DP", "FAME")  # the paper's columns
# The order they run in: FAME first (every comparison's reference), ResNet-DP, the dearest, last.
RUN_ORDER = ("FAME", "DINO-DP", "CLIP-DP", "R3M-DP", "ResNet-DP")
# The baselines' own encoders (FAME and DINO-DP share the protocol's frozen one); ResNet-DP's trains end to end.
ENCODERS = {"ResNet-DP": "resnet18", "R3M-DP": "r3m_resnet18", "CLIP-DP": "clip_vitb32"}
CHECKPOINTS = {"FAME": "moe", "DINO-DP": "dino_dp", "R3M-DP": "r3m_dp", "CLIP-DP": "clip_dp", "ResNet-DP": "resnet_dp"}
HUB = ("auto", "hub", "none")  # weights that are no file


@dataclass(frozen=True)
class Protocol:
    """One size of the protocol: tasks, methods, seeds, data, models, training, evaluation (defaults: the quick one).

    The quick protocol's encoder, in every role, is a ResNet-18 (GroupNorm) the kit pretrains on each task's standard
    scene with the state objective (no pretrained DINOv2 or ImageNet weights can be fetched here): DINO-DP's and
    FAME's frozen encoder in DINOv2's place, ResNet-DP's initialisation.
    """

    name: str = "quick"
    tasks: tuple[str, ...] = ("handle-pull-v3", "drawer-close-v3")
    methods: tuple[str, ...] = ("FAME", "DINO-DP", "ResNet-DP")
    seeds: int = 1  # the run's seeds 0..seeds-1: each collects its own datasets and trains every method
    episodes: int = 20  # demonstrations per dataset (D0, D1..D5, Dmulti)
    image_size: tuple[int, int] = (48, 64)  # (H, W) rendered and seen by every encoder (the pretraining's)
    camera: str = "corner"
    frozen_encoder: str = "resnet18"  # DINO-DP's and FAME's (the paper's: DINOv2 ViT-S/14)
    weights: str = "pretrain"  # pretrain (each task's own, within the run) | auto | none | hub | PATH, in every role
    down_dims: tuple[int, ...] = (32, 64, 128)
    inference_steps: int = 10
    head_batch_size: int = 256  # heads on cached frozen features (FAME's phases, DINO-DP)
    head_lr: float = 1e-3  # benchmarks/pretrain.py: 8/10 ID on the mock at this rate and batch
    fame_epochs: tuple[int, int, int] = (100, 20, 100)  # warm-up, each adapter, gate and its fresh head
    frozen_epochs: int = 25  # DINO-DP's (and R3M-DP's, CLIP-DP's) head on the union
    e2e_epochs: int = 3  # ResNet-DP end to end: about 3 min an epoch of the union here
    # ResNet-DP as benchmarks/pretrain.py's --e2e recipe (tests/benchmarks/test_table1.py holds them equal): DP's
    # random crop and batch, the head at the kit's head rate and the encoder at a tenth of it
    e2e_batch_size: int = 64
    e2e_crop: float = 0.875
    e2e_lr: float = 1e-3
    e2e_encoder_lr_scale: float = 0.1
    eval_episodes: int = 8  # per test environment
    max_steps: int = 250  # per evaluation episode: the expert needs 78 (drawer-close) to 107 (handle-pull)
    pretrain_episodes: int = 50  # standard-scene episodes per task for the encoder's pretraining (weights "pretrain")
    pretrain_epochs: int = 20  # benchmarks/pretrain.py's

    def settings(self) -> str:
        """The protocol's settings in one line, for the caption."""
        w, a, m = self.fame_epochs
        text = (
            f"{self.name} protocol: {len(self.tasks)} task(s), {self.seeds} seed(s); {self.episodes} demonstrations "
            f"per dataset (D0, D1..D5, Dmulti; the baselines train on their union) at {_hw(self.image_size)} from the "
            f"{self.camera} camera; U-Net {list(self.down_dims)}, {self.inference_steps} DDIM steps; FAME {w} epochs "
            f"warm-up, {a} per adapter, {m} gate and head, the frozen baselines {self.frozen_epochs}, both on cached "
            f"features at batch {self.head_batch_size} and lr {self.head_lr:g}; ResNet-DP {self.e2e_epochs} end to end "
            f"(batch {self.e2e_batch_size}, random crop {self.e2e_crop:g}, head lr {self.e2e_lr:g}, encoder "
            f"{self.e2e_lr * self.e2e_encoder_lr_scale:g}); {self.eval_episodes} episodes per test environment "
            f"(i = 1..5, evaluation ranges), at most {self.max_steps} steps"
        )
        if self.weights == "pretrain":
            text += (
                f"; the encoder pretrained per task on {self.pretrain_episodes} standard-scene episodes, "
                f"{self.pretrain_epochs} epochs (state objective)"
            )
        return text


def _hw(size: tuple[int, int]) -> str:
    return f"{size[0]}" if size[0] == size[1] else f"{size[0]}x{size[1]}"


QUICK = Protocol()
FULL = Protocol(
    name="full",
    tasks=tuple(PAPER),
    methods=RUN_ORDER,
    seeds=3,  # "For each task, we run 3 random seeds"
    episodes=50,  # "Each dataset contains 50 successful demonstrations"
    image_size=(224, 224),
    frozen_encoder="dinov2_vits14",
    weights="auto",  # DINOv2, CLIP, R3M and ImageNet weights where they can be fetched
    down_dims=PAPER_DOWN_DIMS,
    head_batch_size=64,  # Diffusion Policy's batch and rate
    head_lr=1e-4,
    fame_epochs=(2000, 2000, 2000),  # "the 2000-epoch training run"
    frozen_epochs=2000,
    e2e_epochs=2000,
    e2e_lr=1e-4,  # Diffusion Policy's for an end-to-end ResNet, everything at one rate
    e2e_encoder_lr_scale=1.0,
    eval_episodes=EvalConfig.episodes,  # the kit's: the paper gives none
    max_steps=EvalConfig.max_steps,  # Meta-World's own limit
)


class Table1(ResumableRun):
    """The protocol's steps in order, each skipped when OUT/timings.json says it finished."""

    def __init__(
        self,
        out: str | Path,
        protocol: Protocol,
        device: str = "auto",
        cache_dir: str | None = None,
        workers: int = 2,
    ) -> None:
        super().__init__(out, protocol)
        self.device = device
        self.cache_dir = cache_dir  # the frozen encoders' features
        self.workers = workers  # collection and evaluation processes (not part of the protocol: same results)

    # ------------------------------------------------------------------ helpers
    def run_dir(self, task: str, seed: int) -> Path:
        """One task and seed's chain: data/ (its seven datasets), FAME's phases, the baselines, eval/."""
        return self.out / task / f"seed{seed}"

    def weights(self, task: str) -> str:
        """The encoder weights every role of `task` starts from: its own pretrained file, or the protocol's choice."""
        if self.p.weights == "pretrain":
            return str(self.out / task / "encoder" / WEIGHTS_NAME)
        return self.p.weights

    def policy(self, task: str, encoder: str, **kw: Any) -> PolicyConfig:
        """A policy of the protocol's size on `task`'s encoder weights."""
        weights = self.weights(task)
        # GroupNorm where the ResNet trains end to end (Diffusion Policy's) or starts from a kit file (the
        # pretraining's norm); a frozen hub ResNet (R3M) keeps the BatchNorm statistics it was trained with.
        kw.setdefault("group_norm", encoder in RESNETS and (kw.get("train_encoder", False) or weights not in HUB))
        return PolicyConfig(
            encoder=encoder,
            encoder_weights=weights,
            image_size=self.p.image_size,
            camera=self.p.camera,
            down_dims=self.p.down_dims,
            num_inference_steps=self.p.inference_steps,
            **kw,
        )

    def train_cfg(self, epochs: int, seed: int, head: bool = False, **kw: Any) -> TrainConfig:
        """The training settings of one step; `head`: a head on cached frozen features (its own batch and rate)."""
        if head:
            kw = {"batch_size": self.p.head_batch_size, "lr": self.p.head_lr, **kw}
        return TrainConfig(epochs=epochs, seed=seed, device=self.device, checkpoint_every=max(1, epochs // 4),
                           cache_dir=self.cache_dir, **kw)  # fmt: skip

    def eval_cfg(self, task: str) -> EvalConfig:
        """The paper's five test environments, the same seeded draws for every method and seed."""
        return EvalConfig(task=task, episodes=self.p.eval_episodes, max_steps=self.p.max_steps, workers=self.workers,
                          device=self.device)  # fmt: skip

    def encoder(self, method: str) -> str:
        """A method's encoder: its own, or the protocol's frozen one (FAME's and DINO-DP's)."""
        return ENCODERS.get(method, self.p.frozen_encoder)

    def data(self, task: str, seed: int) -> list[Path]:
        """The seven datasets of a task and seed: FAME's, and their union for the baselines."""
        return [self.run_dir(task, seed) / "data" / name for name in dataset_names(FACTOR_NAMES)]

    # ------------------------------------------------------------------ the steps
    def pretraining_data(self, task: str) -> None:
        """Standard-scene episodes of `task` for its encoder's pretraining, from a recording seed of their own."""
        from pretrain import PRETRAIN_SEED  # benchmarks/pretrain.py's: neither the demonstrations' nor the tests'

        collect(task, "D0", self.p.pretrain_episodes, self.out / task / "pretrain_data", workers=self.workers,
                seed=PRETRAIN_SEED, image_size=self.p.image_size, camera=self.p.camera)  # fmt: skip

    def pretrain(self, task: str) -> None:
        """The kit's encoder pretraining (the state objective) on them: OUT/<task>/encoder/encoder.safetensors."""
        from pretrain import Protocol as Recipe  # benchmarks/pretrain.py's batch and rate, not a copy of them

        from fame.pretrain import PretrainConfig, pretrain_encoder

        r = Recipe()
        train = TrainConfig(epochs=self.p.pretrain_epochs, batch_size=r.pretrain_batch, lr=r.pretrain_lr,
                            lr_warmup_steps=100, checkpoint_every=5, device=self.device)  # fmt: skip
        cfg = PretrainConfig(objective="state", image_size=self.p.image_size, train=train,
                             feature_norm=r.pretrain_feature_norm)  # fmt: skip
        pretrain_encoder(self.out / task / "pretrain_data", self.out / task / "encoder", cfg)

    def datasets(self, task: str, seed: int) -> None:
        """D0, D1..D5 and Dmulti of `task`, collected from the seed's draws (`fame-train all`'s)."""
        for name, folder in zip(dataset_names(FACTOR_NAMES), self.data(task, seed)):
            collect(task, name, self.p.episodes, folder, workers=self.workers, seed=seed, image_size=self.p.image_size,
                    camera=self.p.camera)  # fmt: skip

    def fame(self, task: str, seed: int) -> None:
        """FAME's three phases on the frozen encoder: RUN/warmup, RUN/adapters, RUN/moe."""
        run = self.run_dir(task, seed)
        w, a, m = self.p.fame_epochs
        phases = PhaseConfig(episodes=self.p.episodes, epochs_warmup=w, epochs_adapter=a, epochs_moe=m)
        cfg = self.policy(task, self.encoder("FAME"))
        run_phases(cfg, run, FACTOR_NAMES, self.train_cfg(max(w, m), seed, head=True), phases, StepTimings(run))

    def baseline(self, method: str, task: str, seed: int) -> None:
        """A DP baseline on the union of the seven datasets: its encoder frozen, or trained end to end (ResNet-DP)."""
        out = self.run_dir(task, seed) / CHECKPOINTS[method]
        if method != "ResNet-DP":
            cfg = self.policy(task, self.encoder(method))
            run_baseline(cfg, self.data(task, seed), out, self.train_cfg(self.p.frozen_epochs, seed, head=True))
            return
        cfg = self.policy(task, self.encoder(method), train_encoder=True, crop=self.p.e2e_crop)
        train = self.train_cfg(self.p.e2e_epochs, seed, batch_size=self.p.e2e_batch_size, lr=self.p.e2e_lr)
        run_baseline(cfg, self.data(task, seed), out, train, encoder_lr_scale=self.p.e2e_encoder_lr_scale)

    def train(self, method: str, task: str, seed: int) -> None:
        """One method's training on one task and seed."""
        if method == "FAME":
            self.fame(task, seed)
        else:
            self.baseline(method, task, seed)

    def evaluate(self, method: str, task: str, seed: int) -> None:
        """One method in the five test environments: RUN/eval/<method>/eval.json."""
        run = self.run_dir(task, seed)
        evaluate_once(run / CHECKPOINTS[method], self.eval_cfg(task), run / "eval" / CHECKPOINTS[method])

    def steps(self) -> list[tuple[str, Callable[[], Any]]]:
        """The steps in order: per task its encoder's pretraining, then per seed the datasets and each method trained
        and at once evaluated (FAME first), so an interrupted run has whole rows."""
        todo: list[tuple[str, Callable[[], Any]]] = []
        for task in self.p.tasks:
            if self.p.weights == "pretrain":
                todo += [(f"{task} pretraining data", partial(self.pretraining_data, task)),
                         (f"{task} pretrain encoder", partial(self.pretrain, task))]  # fmt: skip
            for seed in range(self.p.seeds):
                at = f"{task} seed{seed}"
                todo.append((f"{at} datasets", partial(self.datasets, task, seed)))
                for method in (m for m in RUN_ORDER if m in self.p.methods):
                    todo += [(f"{at} {method}", partial(self.train, method, task, seed)),
                             (f"{at} eval {method}", partial(self.evaluate, method, task, seed))]  # fmt: skip
        return todo

    def check(self) -> None:
        """Refuse, before any step, unknown methods or tasks and a weights file for an encoder it cannot fit."""
        unknown = [m for m in self.p.methods if m not in METHODS]
        if unknown:
            raise ConfigError(f"unknown methods {unknown}: choose from {', '.join(METHODS)}")
        for task in self.p.tasks:
            check_task(task)
        if self.p.weights not in HUB:
            wrong = sorted({self.encoder(m) for m in self.p.methods} - set(RESNETS))
            if wrong:
                raise ConfigError(
                    f"--weights {self.p.weights} is a ResNet-18 file (the kit's pretraining), which {wrong} cannot "
                    "load: use the quick protocol's ResNet-18 frozen encoder, or --weights auto"
                )

    def run(self) -> dict[str, Any]:
        """Every step (those done before are skipped), then the table."""
        self.check()
        for name, fn in self.steps():
            self.step(name, fn)
        return self.table()

    # ------------------------------------------------------------------ the table
    def results(self, method: str, task: str) -> list[dict[str, Any]]:
        """A method's evaluations on a task, one per seed."""
        folder = f"eval/{CHECKPOINTS[method]}/eval.json"
        return [json.loads((self.run_dir(task, s) / folder).read_text()) for s in range(self.p.seeds)]

    def table(self) -> dict[str, Any]:
        """Table I from the evaluations: JSON and markdown in OUT."""
        from table2 import encoder_weights  # benchmarks/table2.py's: which weights a checkpoint was built on

        methods = [m for m in METHODS if m in self.p.methods]
        tasks = {}
        for task in self.p.tasks:
            evals = {m: self.results(m, task) for m in methods}
            tasks[task] = {
                "methods": {m: summary(rs) for m, rs in evals.items()},
                "encoder_weights": {m: encoder_weights(self.run_dir(task, 0) / CHECKPOINTS[m]) for m in methods},
                "paired": paired(evals),
            }
        result = {
            "protocol": asdict(self.p),
            "settings": self.p.settings(),
            "machine": machine(),
            "tasks": tasks,
            "paper": PAPER,
            "timings_s": self.timed.steps,
        }
        (self.out / "table1.json").write_text(json.dumps(result, indent=2))
        (self.out / "table1.md").write_text(markdown(result))
        return result


def summary(results: list[dict[str, Any]]) -> dict[str, Any]:
    """One method on one task from its evaluation per seed: each seed's average, their mean and standard deviation
    (the paper's cell), and per test environment and over all five the episodes pooled over the seeds (Wilson)."""
    first = results[0]["per_env"]
    per_env = {}
    for env, cell in first.items():
        k, n = (sum(r["per_env"][env][x] for r in results) for x in ("successes", "episodes"))
        per_env[env] = {"factors": cell["factors"], **rate_record(k, n)}
    averages = [r["average"] for r in results]
    pooled = rate_record(sum(r["successes"] for r in results), sum(r["episodes_total"] for r in results))
    return {"seeds": averages, "mean": float(np.mean(averages)), "std": float(np.std(averages)), "per_env": per_env,
            "average": pooled}  # fmt: skip


def draws(results: list[dict[str, Any]]) -> dict[str, Any]:
    """A method's evaluations (one per seed) as deploy.evaluate.compare_results takes them: a cell per test
    environment holding its episodes of every seed, each with the draw it met (seed and episode, factor values)."""
    cells: dict[str, dict[str, Any]] = {}
    for seed, r in enumerate(results):
        for e in r["episodes"]:
            cell = cells.setdefault(e["env"], {"context": e["env"], "layout": "eval", "episodes": 0,
                                               "episodes_detail": []})  # fmt: skip
            cell["episodes"] += 1
            cell["episodes_detail"].append({"success": e["success"], "reset_seed": [seed, e["episode"]],
                                            "layout": None, "factors": e["factors"]})  # fmt: skip
    return {"cells": cells, "policy": {"checkpoints": [r["checkpoint"] for r in results]},
            "protocol": results[0]["config"]}  # fmt: skip


def paired(evals: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Every method against FAME (or the first) on the same draws, per test environment and over all five, the seeds
    pooled (each seed's evaluation meets the same draws): each one's success and its paired difference (other -
    FAME) with Newcombe's interval. A method that met other draws is refused (FameError)."""
    from deploy.evaluate import compare_results  # here: Meta-World's spawned workers import this file again

    names = sorted(evals, key=lambda m: m != "FAME")  # FAME first, the rest in table order
    return compare_results(names, [draws(evals[n]) for n in names])


def caption(result: dict[str, Any]) -> str:
    """What the table shows, with which encoder weights (once per task when every role shared them) and where."""
    from table2 import caption_weights  # benchmarks/table2.py's

    p = result["protocol"]
    weights = "; ".join(f"{t}: {caption_weights(r['encoder_weights'])}" for t, r in result["tasks"].items())
    pooled = " and seeds, then ± the standard deviation of the seeds' averages" if p["seeds"] > 1 else ""
    text = (
        "Success rate (%) averaged over the paper's five Meta-World test environments (environment i varies the first "
        f"i of {', '.join(FACTOR_NAMES)}, values from the evaluation ranges): ours as successes/episodes pooled over "
        f"the environments with the 95 % Wilson interval{pooled}; the paper's: its mean over 3 seeds at epoch 2000 "
        f"(- where it has no such cell). {result['settings']}. Encoder weights: {weights}."
    )
    if p["frozen_encoder"] != "dinov2_vits14":
        text += (
            f" DINO-DP and FAME run on the frozen {p['frozen_encoder']} named there, standing in for the paper's "
            "DINOv2 ViT-S/14, which cannot be downloaded on this machine."
        )
    if any("random" in w for r in result["tasks"].values() for w in r["encoder_weights"].values()):
        text += (
            " Some encoders ran with random weights (no pretrained weights on this machine): those numbers show that "
            "the protocol runs, not how the methods compare."
        )
    lines = {t: machine_line(r.get("machine", result["machine"])) for t, r in result["tasks"].items()}
    if len(set(lines.values())) > 1:  # tasks merged from runs on different machines
        return text + " Machines: " + "; ".join(f"{t}: {line}" for t, line in lines.items()) + "."
    return text + f" Machine: {machine_line(result['machine'])}."


def paired_table(comparison: dict[str, Any], per_env: dict[str, dict[str, Any]]) -> str:
    """Per test environment and over all five: each method's success (%, k/n, 95 % Wilson interval) and after each
    later one its paired difference against the first (points, Newcombe's interval)."""
    names = [p["name"] for p in comparison["policies"]]
    head = [names[0], *(x for n in names[1:] for x in (n, f"{n} − {names[0]}"))]
    lines = ["| test environment | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    rows = [(f"{env} ({' + '.join(per_env[env]['factors'])})", c) for env, c in comparison["cells"].items()]
    for title, c in [*rows, ("average", comparison["average"])]:
        rates = [format_rate(p["successes"], p["episodes"]) for p in c["policies"]]
        diffs = [format_difference(d["difference"], *d["ci95"]) for d in c["differences"]]
        cells = [rates[0], *(x for rate, diff in zip(rates[1:], diffs) for x in (rate, diff))]
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def ours(method: dict[str, Any], seeds: bool) -> str:
    """A Table I cell of ours (a method's `summary`): the success pooled over environments and seeds with its Wilson
    interval, then (with several seeds) the standard deviation of the seeds' averages, as the paper's cells have."""
    rate = format_rate(method["average"]["successes"], method["average"]["episodes"])
    return rate + (f" ± {100 * method['std']:.1f}" if seeds else "")


def markdown(result: dict[str, Any]) -> str:
    """Table I's layout (a row per task, ours beside the paper's per method), its caption, then per task each
    method per test environment paired against FAME on the same draws."""
    methods = [m for m in METHODS if m in result["protocol"]["methods"]]
    seeds = result["protocol"]["seeds"] > 1
    head = "| task | " + " | ".join(f"{m} | {m} (paper)" for m in methods) + " |"
    lines = [head, "|---" * (2 * len(methods) + 1) + "|"]
    for task, row in result["tasks"].items():
        paper = result["paper"].get(task, {})
        cells = [x for m in methods for x in (ours(row["methods"][m], seeds), f"{paper[m]:.2f}" if m in paper else "-")]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n\n" + caption(result) + "\n"
    for task, row in result["tasks"].items():
        per_env = next(iter(row["methods"].values()))["per_env"]
        text += f"\n## {task}: per test environment, paired on the same draws\n\n"
        text += paired_table(row["paired"], per_env)
    return text + (
        "\nSuccess (%), successes/episodes and the 95 % Wilson interval; X − FAME (or the first method): the paired "
        "difference in percentage points with its 95 % interval (Newcombe 1998, method 10), every method on the same "
        "draws (object positions, factor values, sampler noise).\n"
    )


def protocol_differences(committed: dict[str, Any], result: dict[str, Any]) -> list[str]:
    """The protocol settings, tasks aside, in which two results differ (either side's keys)."""
    ran = json.loads(json.dumps(result["protocol"]))  # tuples as the committed JSON holds them: lists
    return [k for k in differing_keys(committed["protocol"], ran) if k != "tasks"]


def merge_tasks(committed: dict[str, Any] | None, result: dict[str, Any]) -> dict[str, Any]:
    """The committed results with this run's tasks added (a task run again replaces its row), when both ran the same
    protocol on other tasks: a `--tasks` run adds to Table I instead of replacing it. Each task keeps the machine it
    ran on; another protocol's results are replaced whole."""
    if committed is None or protocol_differences(committed, result):
        return result
    tasks = {t: {"machine": committed["machine"], **r} for t, r in committed["tasks"].items()}
    tasks.update({t: {**r, "machine": result["machine"]} for t, r in result["tasks"].items()})
    protocol = {**result["protocol"], "tasks": list(tasks)}
    settings = Protocol(**{**protocol, "tasks": tuple(protocol["tasks"])}).settings()
    timings = {**committed.get("timings_s", {}), **result["timings_s"]}
    return {**result, "protocol": protocol, "settings": settings, "tasks": tasks, "timings_s": timings}


def main(argv: list[str] | None = None) -> int:
    """Run the protocol (or continue it) and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the paper's protocol (for a GPU); default: the quick one")
    ap.add_argument("--out", default=None, help="run directory (default runs/table1 or runs/table1_full)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--cache-dir", default=None, help="feature cache (default ~/.cache/fame-kit/features)")
    ap.add_argument("--workers", type=int, default=2, help="collection and evaluation processes")
    ap.add_argument("--weights", default=None, help="encoder weights in every role: pretrain (each task's own, "
                    "pretrained within the run; the quick default), auto, none, hub or PATH (a `fame-train "
                    "pretrain-encoder` file: the run then skips its own pretraining)")  # fmt: skip
    ap.add_argument("--tasks", nargs="+", default=None, metavar="TASK", help="Meta-World v3 tasks (default: the "
                    "protocol's)")  # fmt: skip
    ap.add_argument("--methods", nargs="+", default=None, choices=METHODS, metavar="METHOD",
                    help=f"the methods to run (default: the protocol's): {', '.join(METHODS)}")  # fmt: skip
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    protocol = FULL if a.full else QUICK
    if a.weights:
        protocol = replace(protocol, weights=a.weights)
    if a.tasks:
        protocol = replace(protocol, tasks=tuple(a.tasks))
    if a.methods:
        protocol = replace(protocol, methods=tuple(m for m in RUN_ORDER if m in a.methods))
    out = Path(a.out or f"runs/table1{'_full' if a.full else ''}")
    result = Table1(out, protocol, a.device, a.cache_dir, a.workers).run()
    print(markdown(result))
    results = Path(__file__).resolve().parent / "results"
    results.mkdir(exist_ok=True)
    target = results / f"table1{'_full' if a.full else ''}.json"
    committed = json.loads(target.read_text()) if target.exists() else None
    merged = merge_tasks(committed, result)
    if committed is not None and merged is result and set(committed["tasks"]) - set(result["tasks"]):
        print(
            f"{target} held another protocol's results ({', '.join(committed['tasks'])}; differing in "
            f"{', '.join(protocol_differences(committed, result))}): replaced by this run's"
        )
    target.write_text(json.dumps(merged, indent=2))
    target.with_suffix(".md").write_text(markdown(merged))
    kept = [t for t in merged["tasks"] if t not in result["tasks"]]
    also = f" (with the committed {', '.join(kept)})" if kept else ""
    print(f"written: {out}/table1.md, {out}/table1.json, {target} and .md{also}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
