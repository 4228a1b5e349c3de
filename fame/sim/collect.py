"""Scripted-policy demonstrations from Meta-World with factors (D0, D1..D5, Dmulti): successes only, resumable."""

from __future__ import annotations

import atexit
import multiprocessing as mp
import queue
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from fame.errors import ConfigError, FameError
from fame.sim.metaworld import FACTOR_NAMES
from fame.sim.metaworld import STATE_SOURCE as METAWORLD_STATE_SOURCE

__all__ = [
    "DATASETS",
    "MULTI_SIZES",
    "ROBOT",
    "CollectStats",
    "attempt_seed",
    "collect",
    "dataset_factors",
    "episode_factors",
]

DATASETS = ("D0", *(f"D{k}" for k in range(1, len(FACTOR_NAMES) + 1)), "Dmulti")
MULTI_SIZES = (2, 3, 4, 5)  # Dmulti: each episode varies a random subset of i factors, i drawn from these
ROBOT = "metaworld-sawyer"


@dataclass
class CollectStats:
    """What one collect() call did; `frames` and `frames_per_second` count written (successful) frames."""

    episodes: int  # written by this call
    attempts: int  # episodes simulated, successful or not
    successes: int
    frames: int
    seconds: float
    frames_per_second: float
    existing: int = 0  # episodes already in the folder, kept

    def __str__(self) -> str:
        return (
            f"{self.episodes} episodes written ({self.existing} kept), {self.successes}/{self.attempts} attempts "
            f"succeeded, {self.frames} frames in {self.seconds:.1f} s ({self.frames_per_second:.1f} frames/s)"
        )


def dataset_factors(dataset: str) -> tuple[str, ...]:
    """The factors a dataset's environment can vary: () for D0, one for D_k, all five for Dmulti."""
    if dataset not in DATASETS:
        raise ConfigError(
            f"unknown dataset {dataset!r}: D0 (standard), D1..D{len(FACTOR_NAMES)} (one factor varies: "
            f"{', '.join(f'D{k + 1}={n}' for k, n in enumerate(FACTOR_NAMES))}) or Dmulti"
        )
    if dataset == "D0":
        return ()
    if dataset == "Dmulti":
        return FACTOR_NAMES
    return (FACTOR_NAMES[int(dataset[1:]) - 1],)


def _seed_words(seed: int, dataset: str, index: int) -> list[int]:
    return [int(seed), DATASETS.index(dataset), int(index)]


def episode_factors(seed: int, dataset: str, index: int) -> tuple[str, ...]:
    """The factors varied in episode `index`: fixed per index (a rejected attempt retries the same combination)."""
    names = dataset_factors(dataset)
    if dataset != "Dmulti":
        return names
    rng = np.random.default_rng(np.random.SeedSequence([*_seed_words(seed, dataset, index), 1]))
    size = int(rng.choice(MULTI_SIZES))
    chosen = set(rng.choice(len(FACTOR_NAMES), size=size, replace=False).tolist())
    return tuple(n for k, n in enumerate(FACTOR_NAMES) if k in chosen)


def attempt_seed(seed: int, dataset: str, index: int, attempt: int) -> int:
    """The environment seed of attempt `attempt` at episode `index`: a function of these four numbers only, so a
    resumed or parallel run produces the same episodes as an uninterrupted serial one."""
    return int(np.random.SeedSequence([*_seed_words(seed, dataset, index), 0, int(attempt)]).generate_state(1)[0])


# ----- worker processes: one environment each (environments rendering in one process corrupt each other's images)

_WORKER: dict[str, Any] = {}


def _worker_init(task: str, dataset: str, seed: int, image_size: tuple[int, int], camera: str, out: str) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it terminates the workers
    from fame.data.folder import EpisodeFolder
    from fame.sim.metaworld import MetaWorldConfig

    cfg = MetaWorldConfig(task=task, camera=camera, image_size=image_size, factors=dataset_factors(dataset), seed=seed)
    folder = EpisodeFolder(out, owner=False)  # the parent owns the folder and hands out the indices
    _WORKER.update(cfg=cfg, env=None, task=task, dataset=dataset, seed=seed, folder=folder)
    atexit.register(lambda: _WORKER["env"] is not None and _WORKER["env"].close())  # free GL before teardown


def _worker_env() -> Any:
    """The worker's environment, made at its first attempt: an error there reaches the parent as that attempt's
    error, where one in the pool's initializer would only make the pool respawn the worker forever."""
    if _WORKER["env"] is None:
        from fame.sim.metaworld import MetaWorldEnvFactor

        _WORKER["env"] = MetaWorldEnvFactor(_WORKER["cfg"])
    return _WORKER["env"]


def _worker_attempt(index: int, attempt: int) -> dict[str, Any]:
    """Run one scripted episode; if it succeeds, write it (through the episode folder). Returns a summary."""
    from fame.data.episode import EpisodeMeta

    env, dataset, seed, folder = _worker_env(), _WORKER["dataset"], _WORKER["seed"], _WORKER["folder"]
    s = attempt_seed(seed, dataset, index, attempt)
    factors = episode_factors(seed, dataset, index)
    obs, info = env.reset(seed=s, options={"factors": factors})
    dt_ns = round(env.dt * 1e9)
    steps: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    success = False
    for t in range(env.cfg.max_steps):
        action = env.expert_action()
        steps.append((t * dt_ns, obs["image"], obs["proprio"], action, obs["state"]))  # the frame, the action from it
        obs, _, _, truncated, step_info = env.step(action)
        if step_info["success"]:
            success = True  # a demonstration ends at its first success
            break
        if truncated:
            break
    result = {"index": index, "attempt": attempt, "success": success, "frames": len(steps), "path": None}
    if not success:
        return result
    meta = EpisodeMeta(
        task=_WORKER["task"],
        robot=ROBOT,
        rate_hz=env.rate_hz,
        camera=env.cfg.camera,
        factors=info["factors"],
        extra={
            "dataset": dataset,
            "attempt_seed": s,
            "seed": seed,
            "episode_index": index,
            "attempt": attempt,
            "split": env.cfg.split,
            "varied": list(factors),
            "image_size": list(env.cfg.image_size),
            "state": {"source": METAWORLD_STATE_SOURCE, "size": int(steps[0][4].size)},
        },
    )
    writer, final = folder.open(meta, index)
    with writer:
        for t_ns, image, proprio, action, state in steps:
            writer.add_step(t_ns, image, proprio, action, state=state)
        result["path"] = str(folder.finish(writer, final, success=True))
    return result


# ----- the parent ---------------------------------------------------------------------------------------------------


def _existing(folder: Any, episodes: int, task: str, dataset: str, seed: int, camera: str, hw: tuple[int, int]) -> set:
    """Indices < episodes already in the folder, after checking that each file belongs to this collection."""
    from fame.data.episode import read_episode
    from fame.data.frames import decode_jpeg

    found = set()
    for index in folder.indices():
        if index >= episodes:
            continue
        p = folder.path(index)
        ep = read_episode(p, decode_images=False)
        have = (ep.meta.task, ep.meta.extra.get("dataset"), ep.meta.extra.get("seed"), ep.meta.camera)
        shape = decode_jpeg(ep.jpeg[0]).shape[:2] if ep.jpeg else None
        if have != (task, dataset, seed, camera) or shape != tuple(hw) or not ep.complete:
            raise ConfigError(
                f"{p} is not an episode of this collection: it holds task/dataset/seed/camera {have}, "
                f"{shape} images, complete={ep.complete}; this run asks for {(task, dataset, seed, camera)}, "
                f"{tuple(hw)} images. Collect into another folder, or rerun with that file's settings"
            )
        found.add(index)
    return found


def collect(
    task: str,
    dataset: str,
    episodes: int,
    out: str | Path,
    *,
    workers: int = 1,
    seed: int = 0,
    image_size: tuple[int, int] | None = None,
    camera: str | None = None,
    max_attempts_factor: int = 4,
    progress: bool = True,
) -> CollectStats:
    """Fill `out` with `episodes` successful scripted-policy episodes of `task`, `episode_0000.mcap` onward.

    dataset: "D0" (standard), "D1".."D5" (only FACTOR_NAMES[k - 1] varies, train ranges) or "Dmulti" (each
    episode varies a random subset of 2..5 factors). `image_size` (H, W) and `camera` default to MetaWorldConfig's.
    An attempt that does not succeed within 500 steps is dropped and its episode index retried with the next attempt
    seed; after episodes * max_attempts_factor attempts in all the call stops with an error (what it wrote stays).
    Existing episodes are kept, so rerunning resumes and a larger `episodes` adds to the folder; episode i is the
    same whichever run writes it.
    """
    from fame.data.folder import EpisodeFolder
    from fame.sim.metaworld import MetaWorldConfig, check_task

    dataset_factors(dataset)  # validates the name
    check_task(task)
    defaults = MetaWorldConfig()
    image_size = tuple(int(v) for v in (image_size or defaults.image_size))
    camera = camera or defaults.camera
    if episodes < 1 or workers < 1 or max_attempts_factor < 1:
        raise ConfigError(
            f"episodes, workers and max_attempts_factor must be at least 1, got {episodes}, {workers}, "
            f"{max_attempts_factor}"
        )
    t0 = time.perf_counter()
    with EpisodeFolder(out) as folder:
        done = _existing(folder, episodes, task, dataset, seed, camera, image_size)
        missing = [i for i in range(episodes) if i not in done]
        stats = CollectStats(0, 0, 0, 0, 0.0, 0.0, existing=len(done))
        if missing:
            initargs = (task, dataset, seed, image_size, camera, str(folder.out))
            bar = tqdm(total=episodes, initial=len(done), desc=f"{task} {dataset}", unit="ep", disable=not progress)
            try:
                n = min(workers, len(missing))
                run = _run_inline if n == 1 else _run_attempts
                run(missing, max_attempts_factor, n, initargs, stats, bar, t0)
            finally:
                bar.close()
    stats.seconds = time.perf_counter() - t0
    stats.frames_per_second = stats.frames / stats.seconds if stats.seconds > 0 else 0.0
    short = episodes - len(done) - stats.episodes
    if short:
        raise FameError(
            f"{task} {dataset}: {episodes - short}/{episodes} successful episodes after {stats.attempts} attempts "
            f"(the limit, {max_attempts_factor} per missing episode); the scripted policy rarely succeeds under "
            f"these factors. Rerun to add more (episodes written so far are kept), or raise max_attempts_factor"
        )
    return stats


def _tally(r: dict[str, Any], stats: CollectStats, bar: Any, t0: float) -> bool:
    """Count one attempt's result on the stats and the progress bar; True when it succeeded."""
    if r["success"]:
        stats.successes += 1
        stats.episodes += 1
        stats.frames += r["frames"]
        bar.update()
    bar.set_postfix(attempts=stats.attempts, fps=f"{stats.frames / (time.perf_counter() - t0):.0f}")
    return bool(r["success"])


def _run_inline(
    missing: list[int], attempts_factor: int, workers: int, initargs: tuple, stats: CollectStats, bar: Any, t0: float
) -> None:
    """One worker: the attempts in this process, in the order a pool would take them (a spawned worker costs seconds
    of imports on every call). An episode is complete on disk or not at all, as in a worker."""
    task, dataset, seed, image_size, camera, out = initargs
    from fame.data.folder import EpisodeFolder
    from fame.sim.metaworld import MetaWorldConfig

    saved = dict(_WORKER)
    cfg = MetaWorldConfig(task=task, camera=camera, image_size=image_size, factors=dataset_factors(dataset), seed=seed)
    _WORKER.clear()
    _WORKER.update(cfg=cfg, env=None, task=task, dataset=dataset, seed=seed, folder=EpisodeFolder(out, owner=False))
    budget = len(missing) * attempts_factor
    todo, next_attempt = list(missing), dict.fromkeys(missing, 0)
    try:
        while todo:
            index = todo.pop(0)
            stats.attempts += 1
            r = _worker_attempt(index, next_attempt[index])
            next_attempt[index] += 1
            if not _tally(r, stats, bar, t0) and stats.attempts < budget:
                todo.append(index)
    finally:
        if _WORKER.get("env") is not None:
            _WORKER["env"].close()
        _WORKER.clear()
        _WORKER.update(saved)


def _run_attempts(
    missing: list[int], attempts_factor: int, workers: int, initargs: tuple, stats: CollectStats, bar: Any, t0: float
) -> None:
    """Attempts at the missing episode indices in a pool of worker processes, retrying failures within the budget."""
    task, dataset = initargs[:2]
    budget = len(missing) * attempts_factor
    results: queue.Queue = queue.Queue()
    next_attempt = dict.fromkeys(missing, 0)
    in_flight = 0
    pool = mp.get_context("spawn").Pool(workers, initializer=_worker_init, initargs=initargs)
    workers_at_start = list(pool._pool)  # Pool replaces a dead worker silently, losing its task: watch them

    def submit(index: int) -> None:
        nonlocal in_flight
        pool.apply_async(
            _worker_attempt, (index, next_attempt[index]), callback=results.put, error_callback=results.put
        )
        next_attempt[index] += 1
        in_flight += 1
        stats.attempts += 1

    try:
        for i in missing:
            submit(i)
        while in_flight:
            try:
                r = results.get(timeout=0.5)  # a timeout, so Ctrl-C reaches this thread
            except queue.Empty:
                dead = [p for p in workers_at_start if p.exitcode not in (None, 0)]
                if dead:  # a hard crash (e.g. a segfault in the renderer) would otherwise leave us waiting forever
                    raise FameError(
                        f"a collection worker died (exit code {dead[0].exitcode}) while collecting {task} {dataset}; "
                        "episodes written so far are kept: rerun to continue, with --workers 1 to see its error"
                    ) from None
                continue
            in_flight -= 1
            if isinstance(r, BaseException):
                raise FameError(f"collecting {task} {dataset} failed in a worker: {type(r).__name__}: {r}") from r
            if not _tally(r, stats, bar, t0) and stats.attempts < budget:
                submit(r["index"])
        pool.close()
        pool.join()
    except BaseException:
        pool.terminate()  # Ctrl-C or a worker's error: stop at once; only renamed (complete) files remain
        pool.join()
        raise
