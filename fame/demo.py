"""The demo: a tiny FAME policy through all three phases on a synthetic dataset, saying what each phase changed."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from fame.checkpoint import load_policy
from fame.data.dataset import EpisodeArrays
from fame.metrics import action_error, mean_gate_weights
from fame.models.encoders import build_encoder
from fame.models.policy import DiffusionPolicy, PolicyConfig
from fame.pipeline import run_adapters, run_moe, run_warmup
from fame.report import make_report
from fame.synthetic import SYNTHETIC_FACTORS, SyntheticConfig, make_datasets
from fame.train import TrainConfig, param_group


@dataclass
class DemoConfig:
    """Sizes of the demo: a few minutes on a 2-core machine."""

    out: Path = Path("demo_out")
    episodes: int = SyntheticConfig.episodes
    image_size: tuple[int, int] = SyntheticConfig.image_size
    encoder: str = "dinov2_vits14"
    weights: str = "auto"
    down_dims: tuple[int, ...] = (64, 128, 256)
    warmup_epochs: int = 150
    adapter_epochs: int = 50
    moe_epochs: int = 150
    batch_size: int = 64
    lr: float = 1e-3
    seed: int = 0
    device: str = "auto"


def _choose_encoder(cfg: DemoConfig) -> tuple[str, str]:
    """The encoder asked for when its pretrained weights load, else a random ResNet-18 (and say why).

    A randomly initialised ViT is useless here: timm starts DINOv2's LayerScale at 1e-5, so its CLS token hardly
    depends on the image, while a random CNN's features still do.
    """
    encoder = build_encoder(cfg.encoder, weights=cfg.weights)
    if encoder.pretrained or not cfg.encoder.startswith(("dinov2", "clip")):
        return cfg.encoder, cfg.weights
    print(
        f"NOTE: {cfg.encoder} has no pretrained weights on this machine, and a random ViT's features hardly depend\n"
        "      on the image, so this demo uses a randomly initialised ResNet-18 instead. For the paper's encoder\n"
        "      pass --weights PATH (the official dinov2_vits14_pretrain.pth, or timm's model.safetensors)."
    )
    return "resnet18", "none"


def _changes(
    before: dict[str, torch.Tensor], policy: DiffusionPolicy, replaced: tuple[str, ...] = ()
) -> dict[str, str]:
    """Per module group: how its weights moved since `before` (`replaced` groups were rebuilt by the phase)."""
    deltas: dict[str, list[float | None]] = {}
    for n, p in policy.named_parameters():
        old = before.get(n)
        d = None if old is None or old.shape != p.shape else float((p.detach() - old).abs().max())
        deltas.setdefault(param_group(n), []).append(d)
    out = {}
    for g, ds in deltas.items():
        if g in replaced or any(d is None for d in ds):
            out[g] = "new in this phase, trained"
        elif max(ds) == 0.0:
            out[g] = "frozen: bitwise unchanged"
        else:
            out[g] = f"trained (largest weight change {max(ds):.3g})"
    return out


def _snapshot(policy: DiffusionPolicy) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in policy.named_parameters()}


class _Report:
    """Prints the demo's findings and keeps them for report.json."""

    def __init__(self) -> None:
        self.data: dict = {"phases": []}

    def phase(self, title: str, seconds: float, losses: dict[str, tuple[float, float]], changes: dict[str, str]):
        """Print what a phase changed."""
        print(f"\n== {title}  ({seconds:.0f} s)")
        for name, (first, last) in losses.items():
            print(f"  training loss{name}: {first:.3f} -> {last:.3f}")
        for g, what in changes.items():
            print(f"  {g:<15} {what}")
        self.data["phases"].append({"phase": title, "seconds": seconds, "losses": losses, "changes": changes})

    def errors(self, title: str, errs: dict[str, float]) -> None:
        """Print the action errors of each checkpoint."""
        print(f"  {title}: " + ", ".join(f"{k} {1000 * v:.2f}" for k, v in errs.items()))
        self.data["phases"][-1].setdefault("action_error_mm", {}).update({k: 1000 * v for k, v in errs.items()})


def run_demo(cfg: DemoConfig) -> dict:
    """Run the demo, print its report and write it to OUT/report.json; returns the report."""
    t_start = time.perf_counter()
    out = Path(cfg.out)
    print(f"fame-kit demo: a synthetic reaching task with factors {', '.join(SYNTHETIC_FACTORS)}; outputs in {out}/")
    folders = make_datasets(out / "data", cfg.episodes, seed=cfg.seed, cfg=SyntheticConfig(image_size=cfg.image_size))
    data = {name: EpisodeArrays.load(folder, image_size=cfg.image_size) for name, folder in folders.items()}
    for name, d in data.items():
        print(f"  {name:<11} {d.num_episodes} episodes, {d.num_frames} frames  ({folders[name]})")
    encoder, weights = _choose_encoder(cfg)
    pcfg = PolicyConfig(
        encoder=encoder,
        encoder_weights=weights,
        image_size=cfg.image_size,
        down_dims=cfg.down_dims,
        step_embed_dim=64,
        adapter_hidden=96,
        gate_hidden=64,
        camera="top",
        num_inference_steps=8,
    )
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
    report = _Report()
    all_sets = list(data)
    factor_sets = [f"D_{f}" for f in SYNTHETIC_FACTORS]
    zero = {s: float(np.abs(data[s].actions[:, :3]).mean()) for s in all_sets}
    print(
        "\nposition-action error = mean |dx - dx_expert| of the first predicted step, in mm; for scale, an all-zero "
        f"action scores {1000 * np.mean(list(zero.values())):.2f}"
    )

    def errors(policy: DiffusionPolicy, sets: list[str]) -> dict[str, float]:
        return {s: action_error(policy.eval(), data[s], max_windows=128) for s in sets}

    # Phase 1: the DP head on the frozen encoder, standard data only.
    later = [folders[s] for s in all_sets if s != "D0"]  # the adapters keep this head's normalisation: cover theirs
    policy, result = run_warmup(pcfg, [folders["D0"]], out / "warmup", train, norm_data=later)
    source = policy.config.encoder_weights_source
    print(
        f"encoder {encoder}: weights {source}"
        + ("  (random: the numbers do not reflect the paper)" if source == "random" else "")
    )
    report.phase(
        "phase 1: warm-up on D0",
        result.seconds,
        {"": (result.epoch_losses[0], result.epoch_losses[-1])},
        {"encoder": "frozen (features cached once)", "head": "new in this phase, trained"},
    )
    report.errors("position-action error", errors(policy, all_sets))

    # Phase 2: one adapter per factor, each on its own data, head and encoder frozen.
    train.epochs = cfg.adapter_epochs
    before = _snapshot(policy)
    policy, results = run_adapters(policy, {f: [folders[f"D_{f}"]] for f in SYNTHETIC_FACTORS}, out / "adapters", train)
    report.phase(
        "phase 2: one adapter per factor on its D_k",
        sum(r.seconds for r in results),
        {f" (adapter {f})": (r.epoch_losses[0], r.epoch_losses[-1]) for f, r in zip(SYNTHETIC_FACTORS, results)},
        _changes(before, policy),
    )
    own = {}
    for f in SYNTHETIC_FACTORS:
        policy.config.mode = f"adapter:{f}"
        own[f"D_{f}"] = action_error(policy.eval(), data[f"D_{f}"], max_windows=128)
    report.errors("position-action error, each D_k through its own adapter", own)

    # Phase 3: the gate and a new head on mixed data, encoder and adapters frozen.
    train.epochs = cfg.moe_epochs
    before = _snapshot(policy)
    policy, result = run_moe(policy, [folders["Dmulti"]], out / "moe", train)
    report.phase(
        "phase 3: gate + new head on Dmulti",
        result.seconds,
        {"": (result.epoch_losses[0], result.epoch_losses[-1])},
        _changes(before, policy, replaced=("head",)),
    )
    report.errors("position-action error", errors(policy, all_sets))
    print("\n  mean gate weights per dataset (rows) over the experts (columns):")
    print("  " + " " * 11 + "".join(f"{f:>10}" for f in policy.config.factors))
    gates = {}
    for s in ["D0", *factor_sets, "Dmulti"]:
        gates[s] = mean_gate_weights(policy, data[s]).tolist()
        print(f"  {s:<11}" + "".join(f"{v:>10.3f}" for v in gates[s]))
    report.data["gate_weights"] = gates

    device = policy.feature_mean.device
    reloaded = load_policy(out / "moe", expect={"action_dim": 4, "image_size": cfg.image_size}, device=device)
    same = _same_actions(policy, reloaded, data["Dmulti"])
    report.data.update(reload_identical=same, encoder=encoder, weights=source, seconds=time.perf_counter() - t_start)
    (out / "report.json").write_text(json.dumps(report.data, indent=2))
    summary = make_report(out)
    print(f"\npictures (gate weights per dataset, t-SNE of features): {summary.parent}/")
    print(f"\ncheckpoints: {out}/warmup, {out}/adapters, {out}/moe (config.json + model.safetensors)")
    print(f"the final checkpoint reloads and gives identical actions: {same}")
    print(f"report: {out}/report.json; demo finished in {report.data['seconds']:.0f} s")
    return report.data


@torch.no_grad()
def _same_actions(a: DiffusionPolicy, b: DiffusionPolicy, data: EpisodeArrays) -> bool:
    t = a.config.obs_horizon
    obs = {
        "image": torch.from_numpy(data.images[:t]).permute(0, 3, 1, 2)[None],
        "proprio": torch.from_numpy(data.proprio[:t])[None],
    }
    pa = a.eval().predict_action(obs, generator=torch.Generator().manual_seed(0))
    pb = b.eval().predict_action(obs, generator=torch.Generator().manual_seed(0))
    return bool(torch.equal(pa, pb))
