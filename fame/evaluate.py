"""The paper's evaluation protocol: five Meta-World test environments with 1..5 varied factors, success rates."""

from __future__ import annotations

import atexit
import json
import logging
import multiprocessing as mp
import time
from collections import deque
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from fame.checkpoint import load_policy, write_json_atomic
from fame.errors import ConfigError, FameError
from fame.models.policy import DiffusionPolicy

log = logging.getLogger(__name__)

# Test environment i varies the first i factors of the paper's order (object size, colour, lighting, friction,
# camera pose), drawn from the evaluation ranges: from one factor to all five at once.
TEST_ENVS = (1, 2, 3, 4, 5)


@dataclass
class EvalConfig:
    """The evaluation protocol (defaults: the paper's 50 episodes per environment)."""

    task: str = "handle-pull-v3"
    episodes: int = 50
    envs: tuple[int, ...] = TEST_ENVS
    seed: int = 100_000  # fixed, and apart from every collection seed, so test episodes are never training ones
    max_steps: int = 500
    num_inference_steps: int | None = None  # None: the checkpoint's own
    workers: int = 1
    progress: bool = True

    def __post_init__(self) -> None:
        self.envs = tuple(int(i) for i in self.envs)
        if not 1 <= self.episodes <= 1000 or self.workers < 1:
            raise ConfigError(
                "episodes must lie in 1..1000 (episode seeds are seed + 1000 * env + episode); workers >= 1"
            )
        if not set(self.envs) <= set(TEST_ENVS):
            raise ConfigError(f"test environments are numbered {TEST_ENVS} (factors varied); got {self.envs}")


@dataclass
class EpisodeResult:
    """One evaluation episode."""

    env: int
    episode: int
    success: bool
    steps: int
    factors: dict[str, Any] = field(default_factory=dict)
    gate_weights: list[float] | None = None  # mean over the episode, when the policy has a gate


def factors_of_env(i: int) -> tuple[str, ...]:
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
    c = policy.config
    obs, info = env.reset(seed=seed)
    factors = info.get("factors", {})
    images = deque([obs["image"]] * c.obs_horizon, maxlen=c.obs_horizon)
    proprio = deque([obs["proprio"]] * c.obs_horizon, maxlen=c.obs_horizon)
    gates, steps = [], 0
    while steps < max_steps:
        batch = {
            "image": torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2)[None],
            "proprio": torch.from_numpy(np.stack(proprio)).float()[None],
        }
        chunk = policy.predict_action(batch, num_inference_steps, generator)[0].cpu().numpy()
        if c.mode == "moe" and policy.moe.last_weights is not None:
            gates.append(policy.moe.last_weights[-1].cpu().numpy())
        for action in chunk:
            obs, _, _, truncated, info = env.step(np.clip(action, -1.0, 1.0))
            steps += 1
            images.append(obs["image"])
            proprio.append(obs["proprio"])
            if info.get("success"):
                return True, steps, _mean(gates), factors
            if truncated or steps >= max_steps:
                return False, steps, _mean(gates), factors
    return False, steps, _mean(gates), factors


def _mean(gates: list[np.ndarray]) -> list[float] | None:
    return np.mean(gates, axis=0).tolist() if gates else None


def _episode_seed(cfg: EvalConfig, env: int, episode: int) -> int:
    return cfg.seed + 1000 * env + episode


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


def _worker_run(job: tuple[int, int]) -> EpisodeResult:
    from fame.sim.metaworld import MetaWorldConfig, MetaWorldEnvFactor

    env_i, episode = job
    if "policy" not in _WORKER:  # loaded with the first job, so an error reaches the parent instead of a respawn loop
        _WORKER["policy"] = load_policy(_WORKER["checkpoint"])
    policy, cfg, envs = _WORKER["policy"], _WORKER["cfg"], _WORKER["envs"]
    if env_i not in envs:
        c = policy.config
        envs[env_i] = MetaWorldEnvFactor(
            MetaWorldConfig(
                task=cfg.task,
                camera=c.camera,
                image_size=c.image_size,
                max_steps=cfg.max_steps,
                factors=factors_of_env(env_i),
                split="eval",
                seed=cfg.seed + env_i,
            )
        )
    env = envs[env_i]
    seed = _episode_seed(cfg, env_i, episode)
    gen = torch.Generator().manual_seed(seed)
    success, steps, gates, factors = rollout(policy, env, seed, cfg.max_steps, cfg.num_inference_steps, gen)
    return EpisodeResult(env_i, episode, success, steps, factors, gates)


def evaluate(checkpoint: str | Path, cfg: EvalConfig) -> dict[str, Any]:
    """Success rates of a checkpoint in the test environments: per environment, and their average.

    Episodes run in `cfg.workers` processes (environments that render must not share a process).
    """
    checkpoint = str(checkpoint)
    policy_cfg = load_policy(checkpoint).config  # fail here, in the parent, on a bad checkpoint
    jobs = [(i, e) for i in cfg.envs for e in range(cfg.episodes)]
    t0 = time.perf_counter()
    results: list[EpisodeResult] = []
    # A process pool that fails loudly (BrokenProcessPool) when a worker dies, e.g. in the renderer.
    with ProcessPoolExecutor(
        cfg.workers, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(checkpoint, cfg)
    ) as pool:
        bar = tqdm(total=len(jobs), desc=f"eval {cfg.task}", unit="episode", disable=None if cfg.progress else True)
        try:
            for future in as_completed([pool.submit(_worker_run, job) for job in jobs]):
                results.append(future.result())
                bar.update()
        except BrokenProcessPool as e:
            raise FameError(f"an evaluation worker died ({e}); rerun with workers=1 to see its error") from e
        finally:
            bar.close()
    per_env = {}
    for i in cfg.envs:
        rs = [r for r in results if r.env == i]
        gates = [r.gate_weights for r in rs if r.gate_weights is not None]
        per_env[str(i)] = {
            "factors": list(factors_of_env(i)),
            "success_rate": float(np.mean([r.success for r in rs])),
            "mean_steps": float(np.mean([r.steps for r in rs])),
            "gate_weights": np.mean(gates, axis=0).tolist() if gates else None,
        }
    return {
        "checkpoint": checkpoint,
        "task": cfg.task,
        "encoder": policy_cfg.encoder,
        "encoder_weights": policy_cfg.encoder_weights_source,
        "mode": policy_cfg.mode,
        "factors": policy_cfg.factors,
        "per_env": per_env,
        "average": float(np.mean([v["success_rate"] for v in per_env.values()])),
        "episodes_per_env": cfg.episodes,
        "seconds": time.perf_counter() - t0,
        "config": asdict(cfg),
        "episodes": [asdict(r) for r in sorted(results, key=lambda r: (r.env, r.episode))],
    }


def markdown_table(results: dict[str, Any]) -> str:
    envs = list(results["per_env"])
    head = "| checkpoint | " + " | ".join(f"env {i} ({len(results['per_env'][i]['factors'])} f.)" for i in envs)
    rows = [head + " | average |", "|---" * (len(envs) + 2) + "|"]
    rates = " | ".join(f"{100 * results['per_env'][i]['success_rate']:.0f}%" for i in envs)
    rows.append(f"| {Path(results['checkpoint']).name} | {rates} | {100 * results['average']:.1f}% |")
    if results["encoder_weights"] == "random":
        rows.append("\nEncoder without pretrained weights (random initialisation).")
    return "\n".join(rows) + "\n"


def write_results(results: dict[str, Any], out_dir: str | Path, name: str = "eval") -> tuple[Path, Path]:
    """`name`.json (everything, per episode) and `name`.md (the table) in out_dir."""
    out_dir = Path(out_dir)
    write_json_atomic(out_dir / f"{name}.json", results)
    md = out_dir / f"{name}.md"
    md.write_text(
        f"# {results['task']}: success rates, {results['episodes_per_env']} episodes per environment\n\n"
        + markdown_table(results)
    )
    return out_dir / f"{name}.json", md


def load_results(path: str | Path) -> dict[str, Any]:
    return json.loads(Path(path).read_text())
