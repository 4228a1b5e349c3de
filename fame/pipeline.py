"""The three FAME phases (and the baselines) from folders of episodes to checkpoints: what the CLI and the demo call."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from fame.checkpoint import load_policy, read_config, save_policy, write_json_atomic
from fame.data.dataset import EpisodeArrays
from fame.data.episode import episode_paths, read_episode
from fame.errors import ConfigError, DatasetError
from fame.models.policy import DiffusionPolicy, PolicyConfig
from fame.train import Normalization, TrainConfig, TrainResult, is_main_process, observed, train_phase
from fame.training.loop import TRAIN_LOG

if TYPE_CHECKING:
    from fame.evaluate import EvalConfig

log = logging.getLogger(__name__)


def _load(folders: Sequence[str | Path], policy: DiffusionPolicy | PolicyConfig, recover: bool) -> EpisodeArrays:
    """The episodes, resized to the policy's image size; refused when they were recorded by another camera (an
    image policy) or without the simulator's state (a state policy, whose state size they then set)."""
    c = policy.config if isinstance(policy, DiffusionPolicy) else policy
    data = EpisodeArrays.load(list(folders), image_size=c.image_size if c.uses_image else None, recover=recover)
    if c.uses_state:
        c.state_dim, c.state_source = int(data.require_state().shape[1]), data.state_source
    if not c.uses_image:
        return data
    cameras = sorted({m["camera"] for m in data.meta})
    if cameras != [c.camera]:
        raise ConfigError(
            f"the episodes in {[str(f) for f in folders]} were recorded with camera {cameras}, the policy is for "
            f"{c.camera!r}: pass --camera {cameras[0]} (the policy sees at deployment what it trained on)"
        )
    return data


def fit_normalization(folders: Sequence[str | Path], config: PolicyConfig, recover: bool = False) -> Normalization:
    """A head's normalisers fit on every episode in `folders` at once (their images are not decoded)."""
    paths = [p for folder in folders for p in episode_paths(folder)]
    if not paths:
        raise DatasetError(f"no episode files (*.mcap) in {[str(f) for f in folders]} to fit the normalisation on")
    episodes = [observed(read_episode(p, recover=recover, decode_images=False), config) for p in paths]
    return Normalization.fit(episodes, config.action_dim, [str(f) for f in folders])


def run_warmup(
    policy_cfg: PolicyConfig,
    data: Sequence[str | Path],
    out: str | Path,
    cfg: TrainConfig,
    recover: bool = False,
    hook: Callable[[int, Path], dict] | None = None,
    norm_data: Sequence[str | Path] = (),
) -> tuple[DiffusionPolicy, TrainResult]:
    """Phase 1: a DP head on the frozen encoder's features of the standard dataset D0.

    `norm_data`: the later phases' datasets (D1..DK, Dmulti), which the action and proprio normalisation then covers
    with `data`'s. The adapter phases keep this head frozen, normalisation included: fit on D0 alone it leaves their
    actions beyond [-1, 1], where the sampler clips, so adapter-mode policies could not produce them.
    """
    torch.manual_seed(cfg.seed)  # the head's (and a random encoder's) initialisation follows the seed
    episodes = _load(data, policy_cfg, recover)  # first: a state policy's head is sized by the data's state
    policy = DiffusionPolicy(policy_cfg)
    result = train_phase(
        policy,
        episodes,
        "warmup",
        cfg,
        out,
        data_sources=[str(d) for d in data],
        on_checkpoint=hook,
        normalization=fit_normalization([*data, *norm_data], policy_cfg, recover) if norm_data else None,
    )
    return policy, result


def run_adapters(
    start: str | Path | DiffusionPolicy,
    factor_data: dict[str, Sequence[str | Path]],
    out: str | Path,
    cfg: TrainConfig,
    recover: bool = False,
) -> tuple[DiffusionPolicy, list[TrainResult]]:
    """Phase 2: one adapter per factor, each on its own D_k, with encoder and head frozen.

    Each adapter's checkpoint goes to out/<factor>/; the policy with every adapter goes to out/.
    """
    if not factor_data:
        raise ConfigError("name at least one factor and its dataset (FACTOR=DIR)")
    policy = start if isinstance(start, DiffusionPolicy) else load_policy(start)
    results = []
    for factor, folders in factor_data.items():
        done = Path(out) / factor
        if (done / TRAIN_LOG).is_file() and factor in read_config(done).factors:
            policy = load_policy(done)  # finished before an interruption: it holds this and the earlier adapters
            log_ = json.loads((done / TRAIN_LOG).read_text())
            results.append(TrainResult("adapter", factor, log_["epoch_losses"], checkpoint=done))
            continue
        data = _load(folders, policy, recover)
        results.append(
            train_phase(
                policy, data, "adapter", cfg, Path(out) / factor, factor=factor, data_sources=[str(d) for d in folders]
            )
        )
    if is_main_process():
        save_policy(policy, out)
    return policy, results


def run_moe(
    start: str | Path | DiffusionPolicy,
    data: Sequence[str | Path],
    out: str | Path,
    cfg: TrainConfig,
    recover: bool = False,
    hook: Callable[[int, Path], dict] | None = None,
) -> tuple[DiffusionPolicy, TrainResult]:
    """Phase 3: the gate and a new DP head on D_multi, with encoder and adapters frozen."""
    policy = start if isinstance(start, DiffusionPolicy) else load_policy(start)
    result = train_phase(
        policy, _load(data, policy, recover), "moe", cfg, out, data_sources=[str(d) for d in data], on_checkpoint=hook
    )
    return policy, result


def run_baseline(
    policy_cfg: PolicyConfig,
    data: Sequence[str | Path],
    out: str | Path,
    cfg: TrainConfig,
    recover: bool = False,
    hook: Callable[[int, Path], dict] | None = None,
    encoder_lr_scale: float = 1.0,
) -> tuple[DiffusionPolicy, TrainResult]:
    """A plain DP with any encoder (frozen, or trained end to end with policy_cfg.train_encoder); `hook` as
    train_phase's on_checkpoint (e.g. a learning curve's evaluation); `encoder_lr_scale` as train_phase's."""
    torch.manual_seed(cfg.seed)
    episodes = _load(data, policy_cfg, recover)
    policy = DiffusionPolicy(policy_cfg)
    if policy_cfg.train_encoder and cfg.feature_cache:
        log.info("the encoder trains end to end: features are not cached")
    result = train_phase(
        policy, episodes, "baseline", cfg, out, data_sources=[str(d) for d in data], on_checkpoint=hook,
        encoder_lr_scale=encoder_lr_scale,
    )  # fmt: skip
    return policy, result


CURVE_SEED = 200_000  # the training curves' episodes: apart from the final test episodes and from collection


def _eval_config() -> EvalConfig:
    from fame.evaluate import EvalConfig

    return EvalConfig()


@dataclass
class PhaseConfig:
    """The three phases of a chain: demonstrations per dataset and each phase's epochs (None: the TrainConfig's)."""

    episodes: int = 50  # demonstrations per dataset (the paper: "Each dataset contains 50 successful demonstrations")
    epochs_warmup: int | None = None
    epochs_adapter: int | None = None
    epochs_moe: int | None = None

    def epochs(self, cfg: TrainConfig, phase: str) -> TrainConfig:
        """`cfg` with this chain's epochs for `phase` (warmup, adapter or moe)."""
        epochs = getattr(self, f"epochs_{phase}")
        return cfg if epochs is None else replace(cfg, epochs=epochs)


@dataclass
class ChainConfig(PhaseConfig):
    """`fame-train all`: the paper's chain on one Meta-World task, collect -> warmup -> adapters -> moe -> eval."""

    curve_episodes: int = 0  # per test environment at each checkpoint, for the training curves (0: off)
    evaluation: EvalConfig = field(default_factory=_eval_config)  # task, protocol, workers (which also collect)


def _curve_hook(chain: ChainConfig) -> Callable[[int, Path], dict]:
    """Periodic evaluation for the training curves: a few episodes per test environment."""
    from fame.evaluate import evaluate

    cfg = replace(chain.evaluation, episodes=chain.curve_episodes, progress=False, seed=CURVE_SEED)

    def hook(epoch: int, checkpoint: Path) -> dict:
        r = evaluate(checkpoint, cfg)
        return {"average": r["average"], "per_env": {k: v["success_rate"] for k, v in r["per_env"].items()}}

    return hook


class StepTimings:
    """Seconds per step of a chain in OUT/timings.json, kept by the run that did the work (a rerun that finds a step
    done adds nothing)."""

    def __init__(self, out: Path) -> None:
        self.path = Path(out) / "timings.json"
        self.steps: dict[str, float] = json.loads(self.path.read_text()) if self.path.is_file() else {}

    @contextlib.contextmanager
    def __call__(self, step: str) -> Iterator[None]:
        """Time the block as `step`."""
        t0 = time.perf_counter()
        yield
        if step not in self.steps:
            self.steps[step] = round(time.perf_counter() - t0, 2)
            write_json_atomic(self.path, self.steps)


def dataset_names(factors: Sequence[str]) -> list[str]:
    """A chain's datasets: D0, then D1..DK (one factor each, in `factors`' order), then Dmulti."""
    return ["D0", *(f"D{k}" for k in range(1, len(factors) + 1)), "Dmulti"]


def dataset_label(name: str, factors: Sequence[str]) -> str:
    """A chain dataset's name with what it varies, as plots and tables show it: "D0 standard", "D2 lighting" (the
    factor of `factors` its adapter was trained for), "Dmulti combined"; any other name as it is."""
    if name == "D0":
        return "D0 standard"
    if name == "Dmulti":
        return "Dmulti combined"
    k = name[1:]
    if name.startswith("D") and k.isdigit() and 1 <= int(k) <= len(factors):
        return f"{name} {factors[int(k) - 1]}"
    return name


def run_phases(
    policy_cfg: PolicyConfig,
    out: Path,
    factors: Sequence[str],
    cfg: TrainConfig,
    phases: PhaseConfig,
    timed: StepTimings,
    hook: Callable[[int, Path], dict] | None = None,
) -> Path:
    """Warm-up on OUT/data/D0, one adapter per factor on OUT/data/D<k>, the gate on OUT/data/Dmulti; each phase
    skipped when its checkpoint is complete. Returns the phase-3 checkpoint (OUT/moe)."""
    if not policy_cfg.uses_image:  # refused before any training: the adapters and the gate act on image features
        raise ConfigError(
            "FAME's phases adapt image features: a state-only policy has none (train it with `fame-train baseline "
            "--obs state`, or use --obs image+state here)"
        )
    data = out / "data"
    factor_data = {f: [data / f"D{k + 1}"] for k, f in enumerate(factors)}
    if not (out / "warmup" / TRAIN_LOG).is_file():
        with timed("warmup"):
            # The adapters' D_k need it (they keep this head, frozen); Dmulti too, for evaluating the warm-up and
            # adapter checkpoints on any of the chain's environments (the MoE phase's fresh head fits its own).
            later = [*(d for folders in factor_data.values() for d in folders), data / "Dmulti"]
            run_warmup(
                policy_cfg, [data / "D0"], out / "warmup", phases.epochs(cfg, "warmup"), hook=hook, norm_data=later
            )
    if not (out / "adapters" / "config.json").is_file():
        with timed("adapters"):
            run_adapters(out / "warmup", factor_data, out / "adapters", phases.epochs(cfg, "adapter"))
    if not (out / "moe" / TRAIN_LOG).is_file():
        with timed("moe"):
            run_moe(out / "adapters", [data / "Dmulti"], out / "moe", phases.epochs(cfg, "moe"), hook=hook)
    return out / "moe"


def run_all(policy_cfg: PolicyConfig, out: str | Path, cfg: TrainConfig, chain: ChainConfig | None = None) -> dict:
    """The paper's chain on one task: collect D0, D1..D5, Dmulti -> warmup -> adapters -> moe -> evaluation.

    Every step is resumable: rerunning the same command skips what is done (complete datasets, finished phases).
    Returns the evaluation results (also written to OUT/eval.json and OUT/eval.md).
    """
    from fame.sim.collect import collect
    from fame.sim.metaworld import FACTOR_NAMES

    chain = chain or ChainConfig()
    task, workers = chain.evaluation.task, chain.evaluation.workers

    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise ConfigError("run the whole chain in one process; torchrun is for the training phases (warmup, moe, ...)")
    out = Path(out)
    timed = StepTimings(out)
    for name in dataset_names(FACTOR_NAMES):
        with timed(f"collect {name}"):
            collect(
                task,
                name,
                chain.episodes,
                out / "data" / name,
                workers=workers,
                seed=cfg.seed,
                image_size=policy_cfg.image_size,
                camera=policy_cfg.camera,
            )
    hook = _curve_hook(chain) if chain.curve_episodes else None
    moe = run_phases(policy_cfg, out, FACTOR_NAMES, cfg, chain, timed, hook)
    return evaluate_once(moe, chain.evaluation, out, timed)


def evaluate_once(checkpoint: Path, cfg: EvalConfig, out: Path, timed: Callable | None = None) -> dict:
    """Evaluate, unless out/eval.json already holds this checkpoint's results under the same protocol."""
    from fame.evaluate import evaluate, write_results

    previous = out / "eval.json"
    if previous.is_file():
        old = json.loads(previous.read_text())
        same = {k: v for k, v in asdict(cfg).items() if k not in ("workers", "progress", "device")}
        if {k: old["config"].get(k) for k in same} == json.loads(json.dumps(same)) and old["checkpoint"] == str(
            checkpoint
        ):
            return old
    with timed("eval") if timed else contextlib.nullcontext():
        results = evaluate(checkpoint, cfg)
    write_results(results, out)
    return results
