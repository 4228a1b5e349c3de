"""An encoder that sees, trained on this machine: pretraining objectives compared by a linear probe, then a visual
policy (the frozen pretrained encoder and the DP head on cached features) judged by task success on the mock.

Steps (resumable: OUT/timings.json holds the finished ones; the same command continues after an interruption):
- pretraining data: scripted episodes of the mock's standard scene (their own seeds: neither the demonstrations'
  nor the evaluation's draws), and small probe sets of the standard scene and of each scene factor;
- one pretraining per objective (`fame-train pretrain-encoder`), each timed;
- the linear probe (`fame-train probe-encoder`) of a random encoder and of each objective's, standard and per factor;
- the visual policy on the best-probing encoder: 50 standard demonstrations, its learning curve (success against
  training minutes) and a final ID and OOD evaluation with the measured latency charged.

    python benchmarks/pretrain.py [--out runs/pretrain] [--quick] [--demos DIR] [--e2e]
    python benchmarks/pretrain.py --policy-only state [--demos DIR] [--out DIR]   # the visual policy alone

Prints the tables, writes OUT/pretrain.{json,md} and copies the JSON to benchmarks/results/pretrain.json. With
--policy-only only OUT/policy is made (in runs/pretrain_<objective> unless --out), for benchmarks/realtime.py
--visual-policy; nothing is evaluated.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from machine_info import machine, machine_line
from resumable import ResumableRun
from success import _rate  # successes, episodes and the Wilson interval of a cell

from deploy.evaluate import DeployEvalConfig, evaluate_policy
from deploy.runner import RunnerConfig
from fame.errors import ConfigError
from fame.models.policy import PolicyConfig
from fame.pipeline import run_baseline
from fame.plots import success_curves
from fame.pretrain import PretrainConfig, pretrain_encoder
from fame.probe import probe_table
from fame.stats import format_rate
from fame.train import TrainConfig
from teleop.twin import DATASETS, FACTORS, collect_twin, record_scripted

log = logging.getLogger("pretrain")


@dataclass(frozen=True)
class Protocol:
    """The benchmark's sizes (defaults sized for a 2-core machine)."""

    name: str = "default"
    frame_size: tuple[int, int] = (64, 48)  # recorded (W, H)
    image_size: tuple[int, int] = (48, 64)  # (H, W) the encoder sees: the frames as recorded
    pretrain_episodes: int = 120
    probe_episodes: int = 6  # per probe set (the standard scene and each factor)
    objectives: tuple[str, ...] = ("state", "contrastive")
    pretrain_epochs: int = 20
    contrastive_epochs: int = 10  # two views a frame: the same encoder passes as the state objective's 20 epochs
    pretrain_batch: int = 64
    pretrain_lr: float = 3e-4
    # The heads' feature norm (PretrainConfig.feature_norm), off: every figure of this benchmark and of Tables I and II
    # was measured with plain heads; the kit's default (on) is not yet measured through the policies.
    pretrain_feature_norm: bool = False
    demos: int = 50
    down_dims: tuple[int, ...] = (32, 64, 128)
    batch_size: int = 256
    lr: float = 1e-3
    epochs: int = 200
    checkpoint_every: int = 50
    curve_id: int = 10
    final_id: int = 50
    final_ood: int = 20
    action_horizon: int | None = 4  # as the state policy's final evaluation (benchmarks/results/success.json)
    max_seconds: float = 25.0
    # ResNet-DP end to end (--e2e): DP's random crop, from scratch and from the pretrained weights, a learning curve
    e2e_epochs: int = 30  # from the pretrained weights; about 75 s an epoch here at batch 64 (two 42x56 crops)
    e2e_scratch_epochs: int = 20  # from random weights (the machine's minutes allow fewer)
    e2e_checkpoint_every: int = 10
    e2e_batch: int = 64
    # The head at the rate the kit's heads learn at here (1e-3), the encoder at Diffusion Policy's 1e-4 for an
    # end-to-end ResNet (the kit's fine-tuning split). At 1e-4 for everything, 20 epochs (25 min) left the loss at 0.16
    # and 0 of 10 successes, where the frozen-encoder policy reaches about 0.09 for half its episodes.
    e2e_lr: float = 1e-3
    e2e_encoder_lr_scale: float = 0.1
    e2e_crop: float = 0.875
    seed: int = 0


QUICK = Protocol(name="quick", pretrain_episodes=3, probe_episodes=1, pretrain_epochs=1, contrastive_epochs=1,
                 demos=3, epochs=2, checkpoint_every=1, curve_id=1, final_id=2, final_ood=1, e2e_epochs=2,
                 e2e_scratch_epochs=1, e2e_checkpoint_every=1)  # fmt: skip
PRETRAIN_SEED, PROBE_SEED = 3000, 3100  # recording seeds of their own (the demonstrations': 2000)


class Pretrain(ResumableRun):
    """The benchmark's steps."""

    def __init__(
        self,
        out: str | Path,
        protocol: Protocol,
        demos: str | Path | None = None,
        e2e: bool = False,
        policy_only: bool = False,
    ) -> None:
        """`policy_only`: only what the visual policy needs (its objective's pretraining and the policy, trained
        without the learning curve): no probe, no evaluation; the policy is for other benchmarks to judge."""
        if policy_only and len(protocol.objectives) != 1:
            raise ConfigError(f"a policy alone is trained on one objective's encoder, got {protocol.objectives}")
        if policy_only and e2e:
            raise ConfigError("--e2e trains ResNet-DP beside the benchmark's evaluation: not with --policy-only")
        if demos and not Path(demos).is_dir():  # a mistyped path would be recorded into, outside the run
            raise ConfigError(f"no demonstrations at {demos}: give success.py's folder, or leave --demos out")
        super().__init__(out, protocol)
        self.demos_given = demos is not None
        self.demos = Path(demos) if demos else self.out / "demos"
        self.e2e = e2e
        self.policy_only = policy_only

    def record_pretrain(self) -> None:
        """Standard-scene episodes for pretraining."""
        record_scripted(self.out / "data" / "pretrain", self.p.pretrain_episodes, seed=PRETRAIN_SEED,
                        size=self.p.frame_size)  # fmt: skip

    def record_probe(self) -> None:
        """A probe set of the standard scene and one per scene factor (D1..D3: that factor varies)."""
        for k, name in enumerate(("standard", *FACTORS)):
            collect_twin(DATASETS[k], self.p.probe_episodes, self.out / "data" / f"probe_{name}",
                         seed=PROBE_SEED, size=self.p.frame_size)  # fmt: skip

    def record_demos(self) -> None:
        """The demonstrations (benchmarks/success.py's: seed 2000), unless given."""
        record_scripted(self.demos, self.p.demos, seed=2000, size=self.p.frame_size)

    def pretrain(self, objective: str) -> None:
        """One objective's pretraining."""
        epochs = self.p.contrastive_epochs if objective == "contrastive" else self.p.pretrain_epochs
        train = TrainConfig(epochs=epochs, batch_size=self.p.pretrain_batch, lr=self.p.pretrain_lr,
                            lr_warmup_steps=100, checkpoint_every=5, seed=self.p.seed)  # fmt: skip
        cfg = PretrainConfig(objective=objective, image_size=self.p.image_size, train=train,
                             feature_norm=self.p.pretrain_feature_norm)  # fmt: skip
        pretrain_encoder(self.out / "data" / "pretrain", self.out / "encoders" / objective, cfg)

    def weights(self) -> dict[str, str]:
        """Every encoder the probe compares: random, then each objective's."""
        files = {o: str(self.out / "encoders" / o / "encoder.safetensors") for o in self.p.objectives}
        return {"random": "none", **files}

    def probe(self) -> None:
        """The linear probe of every encoder on the same frames."""
        tests = {n: [str(self.out / "data" / f"probe_{n}")] for n in ("standard", *FACTORS)}
        table = probe_table([f"{k}={v}" for k, v in self.weights().items()], [str(self.out / "data" / "pretrain")],
                            tests, image_size=self.p.image_size, json_path=str(self.out / "probe.json"))  # fmt: skip
        (self.out / "probe.md").write_text(table + "\n")

    def best(self) -> str:
        """The objective whose encoder locates the workpieces best in the standard scene (the only one, for a policy
        alone)."""
        if self.policy_only:
            return self.p.objectives[0]
        rows = json.loads((self.out / "probe.json").read_text())["rows"]
        rows = [r for r in rows if r["encoder"] != "random"]
        return min(rows, key=lambda r: r["scores"][0]["rmse_cm"])["encoder"]

    def eval_cfg(self, out: Path, n_id: int, n_ood: int, latency: str, action_horizon: int | None) -> DeployEvalConfig:
        """The standard context, ID and OOD layouts, one seed (benchmarks/success.py's draws)."""
        return DeployEvalConfig(out=str(out), contexts=("standard",), episodes_id=n_id, episodes_ood=n_ood,
                                seed=self.p.seed, max_seconds=self.p.max_seconds,
                                runner=RunnerConfig(sim_latency=latency, action_horizon=action_horizon))  # fmt: skip

    def curve_hook(self, folder: Path) -> Any:
        """A learning curve's hook: each checkpoint on the same ID draws, training minutes without evaluations."""
        spent = {"eval": 0.0}
        t0 = time.perf_counter()

        def curve(epochs: int, checkpoint: Path) -> dict[str, Any]:
            t = time.perf_counter()
            minutes = (t - t0 - spent["eval"]) / 60
            cfg = self.eval_cfg(folder / f"epoch_{epochs:04d}", self.p.curve_id, 0, "pause", None)
            cell = evaluate_policy(str(checkpoint), cfg)["cells"]["standard/id"]
            spent["eval"] += time.perf_counter() - t
            return {"epochs": epochs, "train_minutes": round(minutes, 2), **_rate(cell)}

        return curve

    def policy(self) -> None:
        """The visual policy: the best encoder frozen, the DP head on its cached features, a learning curve (none for
        a policy alone)."""
        weights = str(self.out / "encoders" / self.best() / "encoder.safetensors")
        cfg = PolicyConfig(obs="image", encoder="resnet18", encoder_weights=weights, group_norm=True,
                           image_size=self.p.image_size, down_dims=self.p.down_dims, camera="realsense")  # fmt: skip
        every = min(self.p.checkpoint_every, self.p.epochs)
        train = TrainConfig(epochs=self.p.epochs, batch_size=self.p.batch_size, lr=self.p.lr, checkpoint_every=every,
                            seed=self.p.seed, cache_dir=str(self.out / "cache"))  # fmt: skip
        hook = None if self.policy_only else self.curve_hook(self.out / "curve")
        run_baseline(cfg, [self.demos], self.out / "policy", train, hook=hook)

    def resnet_dp(self, start: str) -> None:
        """ResNet-DP: the ResNet-18 (GroupNorm) trained end to end with the head under DP's random crop, from
        random weights ("scratch") or the best pretrained ones ("pretrained"), with its learning curve."""
        weights = "none" if start == "scratch" else str(self.out / "encoders" / self.best() / "encoder.safetensors")
        cfg = PolicyConfig(obs="image", encoder="resnet18", encoder_weights=weights, group_norm=True,
                           train_encoder=True, crop=self.p.e2e_crop, image_size=self.p.image_size,
                           down_dims=self.p.down_dims, camera="realsense")  # fmt: skip
        epochs = self.p.e2e_scratch_epochs if start == "scratch" else self.p.e2e_epochs
        every = min(self.p.e2e_checkpoint_every, epochs)
        train = TrainConfig(epochs=epochs, batch_size=self.p.e2e_batch, lr=self.p.e2e_lr, checkpoint_every=every,
                            seed=self.p.seed)  # fmt: skip
        out = self.out / f"resnet_dp_{start}"
        run_baseline(cfg, [self.demos], out, train, hook=self.curve_hook(out / "curve"),
                     encoder_lr_scale=self.p.e2e_encoder_lr_scale)  # fmt: skip

    def policy_eval(self) -> None:
        """The trained visual policy, ID and OOD, with its measured inference time charged."""
        cfg = self.eval_cfg(self.out / "policy_eval", self.p.final_id, self.p.final_ood, "measured",
                            self.p.action_horizon)  # fmt: skip
        evaluate_policy(str(self.out / "policy"), cfg)

    def policy_steps(self) -> list[tuple[str, Any]]:
        """A policy alone's steps: its pretraining data, the demos unless given (an interrupted recording resumes),
        the objective's encoder, the policy."""
        steps = [("pretraining data", self.record_pretrain)]
        steps += [] if self.demos_given else [("demos", self.record_demos)]
        return [*steps, (f"pretrain {self.best()}", lambda: self.pretrain(self.best())), ("visual policy", self.policy)]

    def run(self) -> dict[str, Any]:
        """Every step (those done before are skipped), then the tables (a policy alone: its folder and timings)."""
        if self.policy_only:
            for name, fn in self.policy_steps():
                self.step(name, fn)
            return {"policy": str(self.out / "policy"), "timings_s": self.timed.steps}
        steps = [("pretraining data", self.record_pretrain), ("probe data", self.record_probe),
                 ("demos", self.record_demos)]  # fmt: skip
        steps += [(f"pretrain {o}", lambda o=o: self.pretrain(o)) for o in self.p.objectives]
        steps += [("probe", self.probe), ("visual policy", self.policy), ("visual policy eval", self.policy_eval)]
        if self.e2e:
            steps += [(f"resnet-dp {start}", lambda s=start: self.resnet_dp(s)) for start in ("pretrained", "scratch")]
        for name, fn in steps:
            self.step(name, fn)
        return self.table()

    def table(self) -> dict[str, Any]:
        """The results: pretraining costs, the probe, the policy's curve and final success."""
        pretrained = {}
        for o in self.p.objectives:
            rec = json.loads((self.out / "encoders" / o / "pretrain.json").read_text())
            pretrained[o] = {"minutes": rec["minutes"], "final_loss": rec["epoch_losses"][-1],
                             "provenance": rec["provenance"]}  # fmt: skip
        log_ = json.loads((self.out / "policy" / "train_log.json").read_text())
        r = json.loads((self.out / "policy_eval" / "eval.json").read_text())
        rows = []
        for layout in ("id", "ood"):
            cell = r["cells"].get(f"standard/{layout}")
            if cell is not None:
                rows.append({"layout": layout.upper(), **_rate(cell)})
        result = {
            "protocol": asdict(self.p),
            "machine": machine(),
            "date": time.strftime("%Y-%m-%d"),
            "pretraining": pretrained,
            "probe": json.loads((self.out / "probe.json").read_text()),
            "policy_encoder": self.best(),
            "policy_encoder_weights": r.get("encoder_weights") or "",
            "curve": log_.get("curve", []),
            "policy_train_minutes": round(log_.get("seconds", 0) / 60, 1),
            "rows": rows,
            "resnet_dp": {
                start: json.loads((self.out / f"resnet_dp_{start}" / "train_log.json").read_text()).get("curve", [])
                for start in ("pretrained", "scratch")
                if (self.out / f"resnet_dp_{start}" / "train_log.json").is_file()
            },
            "timings_s": self.timed.steps,
        }
        (self.out / "pretrain.json").write_text(json.dumps(result, indent=2))
        curves = {"frozen encoder, head on cached features": result["curve"]}
        curves.update({f"ResNet-DP end to end, from {start}": c for start, c in result["resnet_dp"].items()})
        points = {k: [(c["train_minutes"], c["successes"], c["episodes"]) for c in v] for k, v in curves.items()}
        success_curves(points, self.out / "curve.png", title=f"standard scene, ID\n{machine_line(result['machine'])}")
        (self.out / "pretrain.md").write_text(markdown(result, (self.out / "probe.md").read_text()))
        return result


def markdown(result: dict[str, Any], probe_md: str) -> str:
    """The tables: pretraining, the probe, the visual policy."""
    lines = ["| objective | pretraining (min) | final loss |", "|---|---|---|"]
    for o, p in result["pretraining"].items():
        lines.append(f"| {o} | {p['minutes']:.1f} | {p['final_loss']:.4f} |")
    lines += ["", probe_md.strip(), "",
              f"Visual policy: ResNet-18 frozen ({result['policy_encoder']} pretraining), DP head on cached features, "
              f"{result['protocol']['demos']} demos, {result['policy_train_minutes']} min of training:", "",
              "| layout | success (k/n, 95 % CI) |", "|---|---|"]  # fmt: skip
    lines += [f"| {r['layout']} | {format_rate(r['successes'], r['episodes'])} |" for r in result["rows"]]
    lines += ["", "| epochs | training (min) | success ID (k/n, 95 % CI) |", "|---|---|---|"]
    lines += [f"| {c['epochs']} | {c['train_minutes']:.1f} | {format_rate(c['successes'], c['episodes'])} |"
              for c in result["curve"]]  # fmt: skip
    for start, curve in result.get("resnet_dp", {}).items():
        p = result["protocol"]
        lines += ["", f"ResNet-DP end to end (random crop {p['e2e_crop']}, head lr {p['e2e_lr']:g}, encoder "
                  f"{p['e2e_lr'] * p.get('e2e_encoder_lr_scale', 1.0):g}), from {start}:", "",
                  "| epochs | training (min) | success ID (k/n, 95 % CI) |", "|---|---|---|"]  # fmt: skip
        lines += [f"| {c['epochs']} | {c['train_minutes']:.1f} | {format_rate(c['successes'], c['episodes'])} |"
                  for c in curve]  # fmt: skip
    lines.append(f"\nSimulated clock, measured latency charged. Machine: {machine_line(result['machine'])}.\n")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark (or continue it) and print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="run directory (default runs/pretrain, runs/pretrain_quick)")
    ap.add_argument("--quick", action="store_true", help="a few episodes of everything (checks the road)")
    ap.add_argument("--demos", default=None, help="an existing folder of the 50 standard demos (success.py's)")
    ap.add_argument("--e2e", action="store_true", help="also ResNet-DP end to end, from scratch and pretrained")
    ap.add_argument("--policy-only", metavar="OBJECTIVE", choices=Protocol().objectives,
                    help="only the visual policy on this objective's encoder (no probe, curve or evaluation: "
                    "for benchmarks/realtime.py --visual-policy OUT/policy)")  # fmt: skip
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    protocol = QUICK if a.quick else Protocol()
    out = Path(a.out or ("runs/pretrain_quick" if a.quick else "runs/pretrain"))
    if a.policy_only:  # a folder of its own: its protocol (one objective) is not the full run's
        out = Path(a.out or f"runs/pretrain_{a.policy_only}{'_quick' if a.quick else ''}")
        protocol = replace(protocol, objectives=(a.policy_only,))
        try:
            done = Pretrain(out, protocol, a.demos, a.e2e, policy_only=True).run()
        except ConfigError as e:
            print(f"pretrain.py: {e}", file=sys.stderr)
            return 2
        print(f"visual policy: {done['policy']} (steps {done['timings_s']})")
        return 0
    Pretrain(out, protocol, a.demos, a.e2e).run()
    print((out / "pretrain.md").read_text())
    if not a.quick:
        results = Path(__file__).resolve().parent / "results"
        results.mkdir(exist_ok=True)
        shutil.copyfile(out / "pretrain.json", results / "pretrain.json")
        shutil.copyfile(out / "curve.png", results / "pretrain_curve.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
