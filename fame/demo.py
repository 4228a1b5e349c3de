"""The demo: a tiny FAME policy through all three phases on a synthetic dataset, saying what each phase changed."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fame.checkpoint import load_policy
from fame.data.dataset import EpisodeArrays
from fame.metrics import action_error, mean_gate_weights
from fame.models.policy import PolicyConfig
from fame.pipeline import run_adapters, run_moe, run_warmup
from fame.synthetic import SYNTHETIC_FACTORS, SyntheticConfig, make_datasets
from fame.train import TrainConfig, TrainResult, param_group

log = logging.getLogger(__name__)


@dataclass
class DemoConfig:
    """Sizes of the demo: small enough for a 2-core laptop in a few minutes."""

    out: Path = Path("demo_out")
    episodes: int = 8
    image_size: tuple[int, int] = (56, 56)
    encoder: str = "dinov2_vits14"
    weights: str = "auto"
    down_dims: tuple[int, ...] = (64, 128, 256)
    warmup_epochs: int = 60
    adapter_epochs: int = 30
    moe_epochs: int = 60
    batch_size: int = 64
    lr: float = 3e-4
    seed: int = 0
    device: str = "auto"


def _snapshot(policy: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in policy.named_parameters()}


def _changes(before: dict[str, torch.Tensor], policy: torch.nn.Module) -> dict[str, str]:
    """Per module group: 'trained (max |dw| = ...)', 'unchanged (bitwise)' or 'new'."""
    groups: dict[str, list[float | None]] = {}
    for n, p in policy.named_parameters():
        old = before.get(n)
        delta = None if old is None or old.shape != p.shape else float((p.detach() - old).abs().max())
        groups.setdefault(param_group(n), []).append(delta)
    out = {}
    for g, deltas in groups.items():
        if any(d is None for d in deltas):
            out[g] = "new (built for this phase, trained)"
        elif max(deltas) == 0.0:
            out[g] = "unchanged (bitwise)"
        else:
            out[g] = f"trained (max |dw| = {max(deltas):.3g})"
    return out


def run_demo(cfg: DemoConfig) -> dict:
    """Run the demo and print its report; returns the figures it printed."""
    t_start = time.perf_counter()
    out = Path(cfg.out)
    print(f"fame-kit demo: synthetic reaching task, factors {', '.join(SYNTHETIC_FACTORS)}; outputs in {out}/")
    folders = make_datasets(
        out / "data", episodes=cfg.episodes, seed=cfg.seed, cfg=SyntheticConfig(image_size=cfg.image_size)
    )
    for name, folder in folders.items():
        print(f"  dataset {name:<12} {len(list(folder.glob('*.mcap')))} episodes in {folder}")
    train = TrainConfig(
        epochs=cfg.warmup_epochs,
        batch_size=cfg.batch_size,
        lr=cfg.lr,
        seed=cfg.seed,
        device=cfg.device,
        lr_warmup_steps=20,
        cache_dir=str(out / "feature_cache"),
        resume=False,
    )
    pcfg = PolicyConfig(
        encoder=cfg.encoder,
        encoder_weights=cfg.weights,
        image_size=cfg.image_size,
        down_dims=cfg.down_dims,
        step_embed_dim=64,
        adapter_hidden=96,
        gate_hidden=64,
        camera="top",
        num_inference_steps=8,
    )
    data = {name: EpisodeArrays.load(folder, image_size=cfg.image_size) for name, folder in folders.items()}
    report: dict = {"phases": []}

    def evaluate(policy, title: str, sets: list[str]) -> dict[str, float]:
        errs = {s: action_error(policy.eval(), data[s], max_windows=128) for s in sets}
        print(
            f"  position-action error (mean |dx - dx_expert|, mm per step) {title}: "
            + ", ".join(f"{s} {1000 * e:.2f}" for s, e in errs.items())
        )
        return errs

    def phase_report(title: str, result, changes: dict[str, str], errs: dict[str, float]) -> None:
        losses = result.epoch_losses
        print(f"\n== {title} ({result.seconds:.1f} s, {result.samples_per_second:.0f} samples/s)")
        print(f"  loss {losses[0]:.4f} -> {losses[-1]:.4f} over {len(losses)} epochs")
        for g, what in changes.items():
            print(f"  {g:<16} {what}")
        report["phases"].append(
            {"phase": title, "loss_first": losses[0], "loss_last": losses[-1], "changes": changes, "action_error": errs}
        )

    factor_sets = [f"D_{f}" for f in SYNTHETIC_FACTORS]
    # Phase 1
    policy, result = run_warmup(pcfg, [folders["D0"]], out / "warmup", train)
    print(
        f"\nencoder {pcfg.encoder}: weights {policy.config.encoder_weights_source}"
        + (
            "  (NO pretrained weights: features are random projections, results do not reflect the paper)"
            if policy.config.encoder_weights_source == "random"
            else ""
        )
    )
    phase_report(
        "phase 1: warm-up on D0", result, {"encoder": "frozen", "head": "new (built for this phase, trained)"}, {}
    )
    report["phases"][-1]["action_error"] = evaluate(policy, "after warm-up", ["D0", *factor_sets, "Dmulti"])

    # Phase 2
    train.epochs = cfg.adapter_epochs
    before = _snapshot(policy)
    policy, results = run_adapters(policy, {f: [folders[f"D_{f}"]] for f in SYNTHETIC_FACTORS}, out / "adapters", train)
    for f, res in zip(SYNTHETIC_FACTORS, results):
        print(
            f"\n== phase 2: adapter '{f}' on D_{f} ({res.seconds:.1f} s): loss {res.epoch_losses[0]:.4f} -> "
            f"{res.epoch_losses[-1]:.4f}"
        )
    changes = _changes(before, policy)
    phase_report("phase 2: adapters (all factors)", _merge(results), changes, {})
    policy.config.mode = "adapter:" + SYNTHETIC_FACTORS[0]
    errs = {}
    for f in SYNTHETIC_FACTORS:
        policy.config.mode = f"adapter:{f}"
        errs[f"D_{f} with its adapter"] = action_error(policy.eval(), data[f"D_{f}"], max_windows=128)
    print(
        "  position-action error (mm per step) with each factor's own adapter: "
        + ", ".join(f"{k} {1000 * v:.2f}" for k, v in errs.items())
    )
    report["phases"][-1]["action_error"] = errs

    # Phase 3
    train.epochs = cfg.moe_epochs
    before = _snapshot(policy)
    policy, result = run_moe(policy, [folders["Dmulti"]], out / "moe", train)
    phase_report("phase 3: gate + new head on Dmulti", result, _changes(before, policy), {})
    report["phases"][-1]["action_error"] = evaluate(policy, "after MoE", ["D0", *factor_sets, "Dmulti"])
    print("\n  mean gate weights per dataset (rows) over experts (columns):")
    print("  " + " " * 12 + "".join(f"{f:>10}" for f in policy.config.factors))
    gates = {}
    for s in ["D0", *factor_sets, "Dmulti"]:
        w = mean_gate_weights(policy, data[s])
        gates[s] = w.tolist()
        print(f"  {s:<12}" + "".join(f"{v:>10.3f}" for v in w))
    report["gate_weights"] = gates

    reloaded = load_policy(out / "moe", expect={"action_dim": 4, "image_size": cfg.image_size})
    same = _same_actions(policy, reloaded, data["Dmulti"])
    print(f"\ncheckpoint {out / 'moe'} (config.json + model.safetensors) reloads with identical actions: {same}")
    print(f"demo finished in {time.perf_counter() - t_start:.0f} s")
    report["reload_identical"] = same
    return report


def _merge(results: list[TrainResult]) -> TrainResult:
    merged = TrainResult(phase="adapter")
    merged.epoch_losses = [results[0].epoch_losses[0], results[-1].epoch_losses[-1]]
    merged.seconds = sum(r.seconds for r in results)
    merged.samples_per_second = float(np.mean([r.samples_per_second for r in results]))
    return merged


@torch.no_grad()
def _same_actions(a, b, data: EpisodeArrays) -> bool:
    t = a.config.obs_horizon
    images = torch.from_numpy(data.images[:t]).permute(0, 3, 1, 2)[None]
    proprio = torch.from_numpy(data.proprio[:t])[None]
    obs = {"image": images, "proprio": proprio}
    pa = a.eval().predict_action(obs, generator=torch.Generator().manual_seed(0))
    pb = b.eval().predict_action(obs, generator=torch.Generator().manual_seed(0))
    return bool(torch.equal(pa.cpu(), pb.cpu()))
