"""The paper's evaluation protocol: five Meta-World test environments with 1..5 varied factors, success rates."""

from __future__ import annotations

import atexit
import json
import logging
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from fame.checkpoint import load_policy, write_json_atomic
from fame.data.frames import ObservationWindow
from fame.errors import ConfigError, FameError
from fame.models.policy import DiffusionPolicy
from fame.stats import format_rate, rate_record

log = logging.getLogger(__name__)

# Test environment i varies the first i factors of FACTOR_NAMES (object size, colour, lighting, friction, camera
# pose): from one factor to all five at once, as the paper's five test environments ("ranging from single-factor
# variations to the most challenging scenario with all five factors simultaneously involved").
TEST_ENVS = (1, 2, 3, 4, 5)
SPLITS = ("eval", "train")


@dataclass
class EvalConfig:
    """The evaluation protocol. The paper gives neither the episodes per environment nor an episode length: the kit
    runs 50 episodes (a success rate's standard error is then at most 7 points) of at most 500 steps (Meta-World's own
    limit, max_path_length)."""

    task: str = "handle-pull-v3"
    episodes: int = 50  # per test environment
    envs: tuple[int, ...] = TEST_ENVS
    factors: tuple[str, ...] | None = None  # instead of envs: one environment varying exactly these (ablations)
    # Factor values from the ranges disjoint from training's ("eval", as the paper's "unseen environmental
    # variations") or from training's own ranges ("train": combinations of seen values only).
    split: str = "eval"
    seed: int = 100_000  # fixed, and apart from every collection seed, so test episodes are never training ones
    max_steps: int = 500
    num_inference_steps: int | None = None  # None: the checkpoint's own
    workers: int = 1
    device: str = "auto"  # auto | cpu | cuda | cuda:N: where each worker runs the policy
    progress: bool = True

    def __post_init__(self) -> None:
        from fame.sim.metaworld import FACTOR_NAMES

        self.envs = tuple(int(i) for i in self.envs)
        if not 1 <= self.episodes <= 1000 or self.workers < 1:
            raise ConfigError(
                "episodes must lie in 1..1000 (episode seeds are seed + 1000 * env + episode); workers >= 1"
            )
        if not set(self.envs) <= {0, *TEST_ENVS}:
            raise ConfigError(
                f"test environments are numbered {TEST_ENVS} (factors varied), 0 the standard scene; got {self.envs}"
            )
        if self.factors is not None:
            unknown = [f for f in self.factors if f not in FACTOR_NAMES]
            if unknown or not self.factors:
                raise ConfigError(f"--factors takes one or more of {', '.join(FACTOR_NAMES)}; got {self.factors}")
            self.factors = tuple(f for f in FACTOR_NAMES if f in self.factors)  # canonical order
        if self.split not in SPLITS:
            raise ConfigError(f"split is 'eval' (values unseen in training) or 'train', not {self.split!r}")

    def environments(self) -> list[tuple[str, int, tuple[str, ...]]]:
        """(name, seed index, factors varied) of each test environment: the numbered ones, or the one named subset."""
        from fame.sim.metaworld import FACTOR_NAMES

        if self.factors is not None:
            mask = sum(1 << FACTOR_NAMES.index(f) for f in self.factors)
            return [("+".join(self.factors), len(TEST_ENVS) + mask, self.factors)]
        return [(str(i), i, factors_of_env(i)) for i in self.envs]


@dataclass
class EpisodeResult:
    """One evaluation episode."""

    env: str
    episode: int
    success: bool
    steps: int
    factors: dict[str, Any] = field(default_factory=dict)
    gate_weights: list[float] | None = None  # mean over the episode, when the policy has a gate


def factors_of_env(i: int) -> tuple[str, ...]:
    """The factors test environment i varies: the first i of FACTOR_NAMES."""
    from fame.sim.metaworld import FACTOR_NAMES

    return tuple(FACTOR_NAMES[:i])


@torch.no_grad()
def rollout(
    policy: DiffusionPolicy,
    env: Any,
    seed: int,
    max_steps: int,
    num_inference_steps: int | None = None,
    generator: torch.Generator | None = None,
) -> tuple[bool, int, list[float] | None, dict[str, Any]]:
    """One episode with receding-horizon action chunks: (success, steps, mean gate weights, factor values)."""
    obs, info = env.reset(seed=seed)
    factors = info.get("factors", {})
    window = ObservationWindow(policy.config.image_size, policy.config.obs_horizon)
    window.add(obs["image"], obs["proprio"], obs.get("state"))
    gates, steps = [], 0
    while steps < max_steps:
        chunk = policy.predict_action(window.batch(), num_inference_steps, generator)[0].cpu().numpy()
        if policy.last_gate_weights is not None:
            gates.append(policy.last_gate_weights[-1].cpu().numpy())
        for action in chunk:
            obs, _, _, truncated, info = env.step(np.clip(action, -1.0, 1.0))
            steps += 1
            window.add(obs["image"], obs["proprio"], obs.get("state"))
            if info.get("success"):
                return True, steps, _mean(gates), factors
            if truncated or steps >= max_steps:
                return False, steps, _mean(gates), factors
    return False, steps, _mean(gates), factors


def _mean(gates: list[np.ndarray]) -> list[float] | None:
    return np.mean(gates, axis=0).tolist() if gates else None


def _episode_seed(cfg: EvalConfig, env: int, episode: int) -> int:
    return cfg.seed + 1000 * env + episode


def _device(name: str) -> str:
    return ("cuda" if torch.cuda.is_available() else "cpu") if name == "auto" else name


# ----- worker processes: each holds one policy and one environment per test environment ----------------------------
_WORKER: dict[str, Any] = {}


def _worker_init(checkpoint: str, cfg: EvalConfig) -> None:
    torch.set_num_threads(1)  # parallelism comes from the processes
    _WORKER.update(checkpoint=checkpoint, cfg=cfg, envs={})
    atexit.register(_close_envs)


def _close_envs() -> None:
    """Free the renderers while the GL library is still loaded (at interpreter teardown it is not: noisy errors)."""
    for env in _WORKER.get("envs", {}).values():
        env.close()


def _worker_run(job: tuple[str, int, tuple[str, ...], int]) -> EpisodeResult:
    from fame.sim.metaworld import MetaWorldConfig, MetaWorldEnvFactor

    name, index, factors, episode = job
    cfg = _WORKER["cfg"]
    if "policy" not in _WORKER:  # loaded with the first job, so an error reaches the parent instead of a respawn loop
        _WORKER["policy"] = load_policy(_WORKER["checkpoint"], device=_device(cfg.device))
    policy, envs = _WORKER["policy"], _WORKER["envs"]
    if name not in envs:
        c = policy.config
        envs[name] = MetaWorldEnvFactor(
            MetaWorldConfig(
                task=cfg.task,
                camera=c.camera,
                image_size=c.frame_size or c.image_size,  # rendered as the training frames were captured
                max_steps=cfg.max_steps,
                factors=factors,
                split=cfg.split,
                seed=cfg.seed + index,
            )
        )
    seed = _episode_seed(cfg, index, episode)
    gen = torch.Generator().manual_seed(seed)
    success, steps, gates, values = rollout(policy, envs[name], seed, cfg.max_steps, cfg.num_inference_steps, gen)
    return EpisodeResult(name, episode, success, steps, values, gates)


def _evaluate_inline(checkpoint: str, cfg: EvalConfig, jobs: list) -> list[EpisodeResult]:
    """One worker: the episodes in this process, as a worker would run them (one torch thread, the same seeds), which
    saves a spawned worker's seconds of imports."""
    saved, threads = dict(_WORKER), torch.get_num_threads()
    _WORKER.clear()
    _WORKER.update(checkpoint=checkpoint, cfg=cfg, envs={})
    torch.set_num_threads(1)
    bar = tqdm(total=len(jobs), desc=f"eval {cfg.task}", unit="episode", disable=None if cfg.progress else True)
    try:
        results = []
        for job in jobs:
            results.append(_worker_run(job))
            bar.update()
        return results
    finally:
        bar.close()
        _close_envs()
        torch.set_num_threads(threads)
        _WORKER.clear()
        _WORKER.update(saved)


def evaluate(checkpoint: str | Path, cfg: EvalConfig) -> dict[str, Any]:
    """Success rates of a checkpoint in the test environments: per environment, and their average.

    Episodes run in `cfg.workers` processes, or in this one when that is 1 (each process renders its own
    environments, one after the other).
    """
    checkpoint = str(checkpoint)
    policy_cfg = load_policy(checkpoint).config  # fail here, in the parent, on a bad checkpoint
    environments = cfg.environments()
    jobs = [(name, index, factors, e) for name, index, factors in environments for e in range(cfg.episodes)]
    t0 = time.perf_counter()
    results: list[EpisodeResult] = []
    if cfg.workers == 1:
        results = _evaluate_inline(checkpoint, cfg, jobs)
    else:  # a process pool that fails loudly (BrokenProcessPool) when a worker dies, e.g. in the renderer
        with ProcessPoolExecutor(
            cfg.workers, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(checkpoint, cfg)
        ) as pool:
            bar = tqdm(total=len(jobs), desc=f"eval {cfg.task}", unit="episode", disable=not cfg.progress or None)
            try:
                for future in as_completed([pool.submit(_worker_run, job) for job in jobs]):
                    results.append(future.result())
                    bar.update()
            except BrokenProcessPool as e:
                raise FameError(f"an evaluation worker died ({e}); rerun with workers=1 to see its error") from e
            finally:
                bar.close()
    per_env = {}
    for name, _, factors in environments:
        rs = [r for r in results if r.env == name]
        gates = [r.gate_weights for r in rs if r.gate_weights is not None]
        per_env[name] = {
            "factors": list(factors),
            **rate_record(sum(r.success for r in rs), len(rs)),  # successes, episodes, success_rate, ci95 (Wilson)
            "mean_steps": float(np.mean([r.steps for r in rs])),
            "gate_weights": np.mean(gates, axis=0).tolist() if gates else None,
        }
    order = {name: k for k, (name, _, _) in enumerate(environments)}
    pooled = rate_record(sum(r.success for r in results), len(results))  # every environment has cfg.episodes
    return {
        "checkpoint": checkpoint,
        "task": cfg.task,
        "encoder": policy_cfg.encoder,
        "encoder_weights": policy_cfg.encoder_weights_source,
        "mode": policy_cfg.mode,
        "factors": policy_cfg.factors,
        "per_env": per_env,
        "average": float(np.mean([v["success_rate"] for v in per_env.values()])),
        "average_ci95": pooled["ci95"],  # Wilson over all episodes (the average pools them: equal counts)
        "successes": pooled["successes"],
        "episodes_total": pooled["episodes"],
        "episodes_per_env": cfg.episodes,
        "split": cfg.split,
        "seconds": time.perf_counter() - t0,
        "config": asdict(cfg),
        "episodes": [asdict(r) for r in sorted(results, key=lambda r: (order[r.env], r.episode))],
    }


def markdown_table(results: dict[str, Any]) -> str:
    """The success rates as one markdown row per checkpoint, a column per test environment and the average; each
    cell "rate (successes/episodes, 95 % Wilson interval)" in percent."""
    envs = list(results["per_env"])

    def title(name: str) -> str:
        return f"env {name} ({len(results['per_env'][name]['factors'])} f.)" if name.isdigit() else name

    head = "| checkpoint | " + " | ".join(title(i) for i in envs)
    rows = [head + " | average |", "|---" * (len(envs) + 2) + "|"]
    rates = " | ".join(_cell(results["per_env"][i]) for i in envs)
    rows.append(f"| {Path(results['checkpoint']).name} | {rates} | {_average(results)} |")
    rows.append("\nSuccess (%), then successes/episodes and the 95 % Wilson interval.")
    if results["encoder_weights"] == "random":
        rows.append("\nEncoder without pretrained weights (random initialisation).")
    return "\n".join(rows) + "\n"


def _cell(env: dict[str, Any]) -> str:
    if "successes" not in env:  # results written before the intervals were: the rate alone
        return f"{100 * env['success_rate']:.0f}%"
    return format_rate(env["successes"], env["episodes"])


def _average(results: dict[str, Any]) -> str:
    if "successes" not in results:
        return f"{100 * results['average']:.1f}%"
    return format_rate(results["successes"], results["episodes_total"])


def write_results(results: dict[str, Any], out_dir: str | Path, name: str = "eval") -> tuple[Path, Path]:
    """`name`.json (everything, per episode) and `name`.md (the table) in out_dir."""
    out_dir = Path(out_dir)
    write_json_atomic(out_dir / f"{name}.json", results)
    md = out_dir / f"{name}.md"
    md.write_text(
        f"# {results['task']}: success rates, {results['episodes_per_env']} episodes per environment, factor values "
        f"from the {results.get('split', 'eval')} ranges\n\n" + markdown_table(results)
    )
    return out_dir / f"{name}.json", md


def load_results(path: str | Path) -> dict[str, Any]:
    """Results written by write_results."""
    return json.loads(Path(path).read_text())
