"""`fame-deploy eval`: the paper's real-world protocol on the mock, success per context, in Table II's layout.

The paper (V-B, Evaluation): "we define both In-Distribution (ID) and Out-of-Distribution (OOD) scenarios within three
generalization contexts ... we create OOD conditions by randomly adjusting the initial positions of workpieces and
making slight modifications to the relative positions between workpieces and the drawer ... For each generalization
context, the ID scenarios are evaluated 15 times, and the OOD scenarios are evaluated 5 times." The contexts are
Table II's columns: camera position, table texture, and both. Its "Average" is the pooled success over all 60 episodes
(FAME: (15·87 + 5·60 + 15·80 + 5·40 + 15·67 + 5·40) / 60 = 70, as printed), so the kit pools the same way.

Numbers that can tell methods apart:
- every cell reports its successes, episodes and a 95 % Wilson interval;
- paired draws: a cell's episodes come from the protocol's seed and the cell alone (never from the other cells asked
  for, nor from what a folder held before), so every policy evaluated with one seed meets the same layouts, factor
  values and sampler noise; `compare_on_mock` then gives each cell's paired difference against the first policy with
  Newcombe's interval;
- per-cell resume: a finished cell (OUT/<cell>/cell.json) of the same policy under the same protocol is kept; an
  unfinished one is rerun from an empty folder, so a cell never mixes episodes of two runs. A finished cell of
  another policy or protocol is refused (ConfigError) unless `restart`, which evaluates it afresh.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import re
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from deploy.run import RunConfig, policy_record, run_episodes
from deploy.runner import RunnerConfig, RunStopped
from fame.checkpoint import write_json_atomic
from fame.errors import ConfigError, EpisodeError, FameError
from fame.stats import format_difference, format_rate, paired_counts, paired_difference_interval, rate_record

log = logging.getLogger(__name__)

CONTEXTS: dict[str, tuple[str, ...]] = {
    "camera_pose": ("camera_pose",),
    "table_texture": ("table_texture",),
    "camera_pose+table_texture": ("camera_pose", "table_texture"),
    "standard": (),  # the scene as the demonstrations' standard part saw it: the head's and the runner's own test
}
TABLE_II_CONTEXTS = ("camera_pose", "table_texture", "camera_pose+table_texture")  # the paper's columns
TITLES = {
    "camera_pose": "Camera Pos",
    "table_texture": "Table Texture",
    "camera_pose+table_texture": "Camera Pos & Table Texture",
    "standard": "Standard",
}
LAYOUTS = ("id", "ood")


def context_record(contexts: Sequence[str]) -> dict[str, dict[str, Any]]:
    """What each context is, as eval.json stores it for reports: its Table II title and the factors it varies."""
    return {c: {"title": TITLES[c], "varies": list(CONTEXTS[c])} for c in contexts}


def context_legend(contexts: Sequence[str]) -> str:
    """A caption's sentence: the factors each context varies, named as the gate's experts are."""
    parts = [f"{TITLES[c]}: {' + '.join(CONTEXTS[c]) or 'none (the standard scene)'}" for c in contexts]
    return "Factors varied per context (the gate's experts are named after them): " + "; ".join(parts) + "."


# An evaluation episode's limit on the mock: about twice the scripted expert's slowest success. Measured on the
# simulated clock at 64x48 (first frame to the task's first success, teleop.run.record with the scripted expert):
# 20 episodes in distribution (seed 0) 7.8-11.4 s, median 9.6; 10 with --ood (seed 1) 8.1-12.9 s, median 10.2;
# 10 with all three scene factors varied (eval split, seed 2) 7.6-11.5 s, median 9.4; no failed attempt.
EVAL_MAX_SECONDS = 30.0
CELL_FILE = "cell.json"  # written last, atomically: a cell folder without it is unfinished
LOCK_FILE = ".eval.lock"


@dataclass
class DeployEvalConfig:
    """The protocol: contexts, episodes per ID and OOD cell (the paper's 15 and 5), seed, episode length."""

    out: str
    contexts: tuple[str, ...] = TABLE_II_CONTEXTS
    episodes_id: int = 15
    episodes_ood: int = 5
    seed: int = 0
    max_seconds: float = EVAL_MAX_SECONDS
    split: str = "train"  # the factor values' range; the paper's ID/OOD axis is the task layout
    runner: RunnerConfig = field(default_factory=RunnerConfig)

    def __post_init__(self) -> None:
        unknown = [c for c in self.contexts if c not in CONTEXTS]
        if unknown:
            raise ConfigError(f"unknown contexts {unknown}: use {', '.join(CONTEXTS)}")
        if self.episodes_id < 0 or self.episodes_ood < 0 or self.episodes_id + self.episodes_ood == 0:
            raise ConfigError("episodes_id and episodes_ood must be >= 0, and not both 0")

    def record(self) -> dict[str, Any]:
        """The protocol as eval.json stores it (JSON types), to compare a finished evaluation with."""
        return _json(asdict(self))

    def cells(self) -> list[tuple[str, str, int]]:
        """(context, layout, episodes) of every cell to run, in Table II's order."""
        counts = {"id": self.episodes_id, "ood": self.episodes_ood}
        return [(c, lay, counts[lay]) for c in CONTEXTS if c in self.contexts for lay in LAYOUTS if counts[lay]]

    def cell_protocol(self, context: str, layout: str) -> dict[str, Any]:
        """What a cell's episodes depend on: resuming keeps a finished cell only when this is unchanged."""
        n = self.episodes_id if layout == "id" else self.episodes_ood
        runner = asdict(self.runner)
        if runner["execution"] != "splice":  # splice-only settings: slot cells recorded before them keep resuming
            for key in SPLICE_ONLY:
                runner.pop(key)
        return _json(
            {
                "context": context,
                "layout": layout,
                "episodes": n,
                "seed": self.seed,
                "max_seconds": self.max_seconds,
                "split": self.split,
                "runner": runner,
            }
        )


SPLICE_ONLY = ("fixed_horizon", "anchor")  # RunnerConfig fields that change nothing on the slot scheme


def _json(x: Any) -> Any:
    """JSON types only (tuples as lists, numpy scalars as numbers or text), as a file would give them back."""
    return json.loads(json.dumps(x, default=_plain))


def _plain(x: Any) -> Any:
    return x.tolist() if isinstance(x, np.ndarray | np.generic) else str(x)


def cell_seed(seed: int, context: str, layout: str) -> int:
    """A cell's seed, from the protocol's seed and the cell's place in CONTEXTS x LAYOUTS (not among the contexts
    asked for), so a cell draws the same layouts, factor values and sampler noise whichever cells run beside it."""
    words = [seed, list(CONTEXTS).index(context), LAYOUTS.index(layout)]
    return int(np.random.SeedSequence(words).generate_state(1)[0] % 2**31)


def policy_identity(name: str, record: dict[str, Any]) -> dict[str, Any]:
    """What makes two evaluations the same policy's: its weights' hash (or, without a weights file, its name as
    given) and the runtime; the folder it was loaded from may move."""
    sha, runtime = record.get("weights_sha256"), record.get("runtime")
    return {"weights_sha256": sha, "runtime": runtime} if sha else {"name": name, "runtime": runtime}


def load_eval_policy(name: str, runtime: str = "torch", device: str = "cpu", threads: int | None = None) -> Any:
    """The policy `--policy NAME` names, as `fame-deploy run` loads it: a checkpoint folder for `runtime`, or a
    pseudo-policy such as `expert:scripted` (the one place a name becomes a policy)."""
    from deploy.run import load_run_policy

    return load_run_policy(name, runtime, device=device, threads=threads)


# ------------------------------------------------------------------ one policy
def evaluate_policy(
    name: str,
    cfg: DeployEvalConfig,
    runtime: str = "torch",
    device: str = "cpu",
    threads: int | None = None,
    restart: bool = False,
) -> dict[str, Any]:
    """Load the policy `name` and evaluate it (evaluate_on_mock): the results, also OUT/eval.json and eval.md."""
    policy = load_eval_policy(name, runtime, device, threads)
    return evaluate_on_mock(policy, name, cfg, runtime, restart)


def evaluate_on_mock(
    policy: Any, policy_dir: str, cfg: DeployEvalConfig, runtime: str = "torch", restart: bool = False
) -> dict[str, Any]:
    """Every context x {ID, OOD} on a simulated-clock mock (inference pauses simulated time unless cfg.runner says
    otherwise); episodes are logged under cfg.out/<context>-<id|ood>/. Resumes cell by cell (see the module's
    docstring); `restart` evaluates afresh the cells finished by another policy or under another protocol instead of
    refusing. Returns the results (also eval.json, eval.md)."""
    from deploy.camera import make_camera
    from deploy.factory import make_robot

    out = Path(cfg.out)
    record = _json(policy_record(policy, policy_dir, runtime))
    identity = policy_identity(str(policy_dir), record)
    h, w = policy.config.frame_size or (240, 320)
    with _hold(out):
        kept = plan_cells(cfg, identity, restart)
        cells: dict[str, dict[str, Any]] = {}
        arm = make_robot("mock", realtime=False)
        with arm, make_camera("mock", robot=arm, width=w, height=h) as cam:
            for context, layout, _ in cfg.cells():
                key = f"{context}/{layout}"
                if key in kept:
                    cells[key] = kept[key]
                    log.info("%s %s: kept (finished before)", context, layout)
                    continue
                cells[key] = run_cell(arm, cam, policy, record, identity, cfg, context, layout)
            robot = arm.info()
        pooled = _pooled(cells)
        result = _json(
            {
                "policy": record,
                "protocol": cfg.record(),
                "cells": cells,
                "average": pooled["success_rate"],
                "average_ci95": pooled["ci95"],
                "kept_cells": sorted(kept),
                "factors": list(policy.config.factors),
                "contexts": context_record(cfg.contexts),
                "robot": robot,
            }
        )
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval.json").write_text(json.dumps(result, indent=2))
        (out / "eval.md").write_text(table_ii(result))
    return result


@contextlib.contextmanager
def _hold(out: Path) -> Iterator[None]:
    """One evaluation per folder at a time: cells are cleared and rerun, which another run must not see."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / LOCK_FILE, "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise EpisodeError(f"another evaluation is running in {out}: wait for it or choose another --out") from None
        yield


def cell_dir(out: str | Path, context: str, layout: str) -> Path:
    """Where a cell's episodes and its record live: OUT/<context>-<id|ood>/."""
    return Path(out) / f"{context}-{layout}"


def read_cell(folder: Path) -> dict[str, Any] | None:
    """A finished cell's record (protocol, policy, results), or None when the cell is unfinished or absent."""
    try:
        doc = json.loads((folder / CELL_FILE).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return doc if isinstance(doc, dict) and {"protocol", "policy", "cell"} <= set(doc) else None


def plan_cells(cfg: DeployEvalConfig, identity: dict[str, Any], restart: bool = False) -> dict[str, dict[str, Any]]:
    """The finished cells to keep ({key: results}); the rest will be rerun. A finished cell of another policy or
    protocol raises ConfigError before anything is touched, unless `restart`."""
    kept, foreign = {}, []
    for context, layout, _ in cfg.cells():
        doc = read_cell(cell_dir(cfg.out, context, layout))
        if doc is None:
            continue
        changes = _differences(doc["protocol"], cfg.cell_protocol(context, layout))
        if doc["policy"] != identity:
            changes.insert(0, "policy")
        if not changes:
            kept[f"{context}/{layout}"] = doc["cell"]
        elif not restart:
            foreign.append(f"{context}-{layout} ({', '.join(changes)})")
    if foreign:
        raise ConfigError(
            f"{cfg.out} holds finished cells of another policy or protocol: {'; '.join(foreign)} differ. Evaluate "
            "into another --out, or pass --restart to evaluate those cells afresh (their episodes are deleted)"
        )
    return kept


def _differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    keys = sorted(set(old) | set(new))
    out = []
    for k in keys:
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += [f"{k}.{d}" for d in _differences(a, b)]
        elif a != b:
            out.append(k)
    return out


def run_cell(
    arm: Any,
    cam: Any,
    policy: Any,
    record: dict[str, Any],
    identity: dict[str, Any],
    cfg: DeployEvalConfig,
    context: str,
    layout: str,
) -> dict[str, Any]:
    """One cell from an empty folder: its episodes, then its record (cell.json); returns the cell's results."""
    from deploy.session import Screen, Session

    folder = cell_dir(cfg.out, context, layout)
    if folder.exists():  # unfinished, or replaced (restart): the session numbers and seeds from an empty folder
        log.warning("%s: clearing an unfinished or replaced cell", folder)
        shutil.rmtree(folder)
    protocol = cfg.cell_protocol(context, layout)
    n, seed = protocol["episodes"], cell_seed(cfg.seed, context, layout)
    run_cfg = RunConfig(
        out=str(folder),
        episodes=n,
        max_seconds=cfg.max_seconds,
        vary=CONTEXTS[context],
        split=cfg.split,
        ood=layout == "ood",
        seed=seed,
        runner=replace(cfg.runner, seed=seed),  # the sampler's noise is paired too
    )
    stopped = None
    arm.recover()  # the previous cell's session stopped the mock as it closed
    session = Session(arm, cam, run_cfg.record, Screen(None, ""))
    try:
        results = run_episodes(session, policy, run_cfg, record)
    except RunStopped as e:  # the stopped episode and those not run count as failures
        log.error("%s %s: %s", context, layout, e)
        results, stopped = list(getattr(e, "results", [])), str(e)
    ok = sum(bool(r.success) for r in results)
    gates = [r.gate_weights for r in results if r.gate_weights is not None]
    cell = {
        "context": context,
        "layout": layout,
        **rate_record(ok, n),  # successes, episodes (planned: a stop ends the cell, the rest count as failures), ci95
        "episodes_run": len(results),
        "stopped": stopped,
        "seed": seed,
        "gate_weights": np.mean(gates, axis=0).tolist() if gates else None,  # MoE: mean over episodes
        "episodes_detail": [{**asdict(r), **_draw(r.path)} for r in results],
    }
    cell = _json(cell)
    doc = {"protocol": protocol, "policy": identity, "policy_record": record, "cell": cell}
    write_json_atomic(folder / CELL_FILE, doc)  # last: the cell is finished once this exists
    log.info("%s %s: %d/%d", context, layout, ok, n)
    return cell


def _draw(path: str) -> dict[str, Any]:
    """What an episode drew (its reset seed and task layout), from its metadata: the pairing's evidence."""
    from fame.data.episode import read_episode

    extra = read_episode(path, decode_images=False).meta.extra
    return {"reset_seed": extra.get("reset_seed"), "layout": extra.get("layout")}


def _pooled(cells: dict[str, dict[str, Any]]) -> dict[str, Any]:
    return rate_record(sum(c["successes"] for c in cells.values()), sum(c["episodes"] for c in cells.values()))


def table_ii(result: dict[str, Any], name: str = "policy") -> str:
    """The results as Table II: one row, ID and OOD success per context (%, successes/episodes, 95 % Wilson
    interval), then the pooled average."""
    contexts = [c for c in CONTEXTS if any(k.startswith(c + "/") for k in result["cells"])]
    head = "| | " + " | ".join(f"{TITLES[c]} ID | {TITLES[c]} OOD" for c in contexts) + " | Average |"
    sep = "|---" * (2 * len(contexts) + 2) + "|"
    cells = []
    for c in contexts:
        for layout in LAYOUTS:
            cell = result["cells"].get(f"{c}/{layout}")
            cells.append("-" if cell is None else format_rate(cell["successes"], cell["episodes"]))
    pooled = _pooled(result["cells"])
    row = f"| {name} | " + " | ".join(cells) + f" | {format_rate(pooled['successes'], pooled['episodes'])} |"
    note = (
        "\nSuccess rate (%), then successes/episodes and the 95 % Wilson interval, on the MuJoCo mock, simulated "
        "clock; ID: training-region layouts, OOD: workpieces outside it and the drawer shifted (the paper's Table II "
        f"layout; Average pools all episodes, as the paper's does). {context_legend(contexts)}\n"
    )
    return "\n".join([head, sep, row]) + "\n" + note


# ------------------------------------------------------------------ several policies on the same draws
def policy_folder(name: str) -> str:
    """A policy's own folder under a comparison's OUT: its name, and a hash of where it is (two `moe` folders of
    different runs stay apart; the same policy named twice shares one)."""
    where = str(Path(name).resolve()) if Path(name).exists() else name
    slug = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(name).name or name).strip("_") or "policy"
    return f"{slug}-{hashlib.sha256(where.encode()).hexdigest()[:8]}"


def compare_on_mock(
    names: Sequence[str],
    cfg: DeployEvalConfig,
    runtime: str = "torch",
    device: str = "cpu",
    threads: int | None = None,
    restart: bool = False,
) -> dict[str, Any]:
    """Each policy through the protocol on the same draws (OUT/<policy_folder>/, each resumable), then per cell
    every policy's success and its paired difference against the first: OUT/compare.json and compare.md."""
    if len(names) < 2:
        raise ConfigError("a comparison needs two policies or more: --policy A B [C ...]")
    results = []
    for name in names:
        sub = replace(cfg, out=str(Path(cfg.out) / policy_folder(name)))
        results.append(evaluate_policy(name, sub, runtime, device, threads, restart))
    comparison = compare_results(list(names), results)
    out = Path(cfg.out)
    (out / "compare.json").write_text(json.dumps(comparison, indent=2))
    (out / "compare.md").write_text(compare_table(comparison))
    return comparison


def _outcomes(cell: dict[str, Any]) -> list[bool]:
    """A cell's per-episode successes, the episodes a stop left unrun counted as failures."""
    run = [bool(e["success"]) for e in cell["episodes_detail"]]
    return run + [False] * (cell["episodes"] - len(run))


def _check_paired(key: str, names: Sequence[str], cells: Sequence[dict[str, Any]]) -> None:
    """The policies met the same draws: every episode both ran has the same reset seed, layout and factor values."""
    first = cells[0]["episodes_detail"]
    for name, cell in zip(names[1:], cells[1:]):
        for i, (a, b) in enumerate(zip(first, cell["episodes_detail"])):
            if [a.get(k) for k in ("reset_seed", "layout", "factors")] != [
                b.get(k) for k in ("reset_seed", "layout", "factors")
            ]:
                raise FameError(
                    f"{key}, episode {i}: {name} met another draw than {names[0]} (reset seed {b.get('reset_seed')} "
                    f"against {a.get('reset_seed')}): the comparison would not be paired; rerun both with --restart"
                )


def compare_results(names: list[str], results: list[dict[str, Any]]) -> dict[str, Any]:
    """Per cell and pooled: each policy's success with its Wilson interval, and each later policy's paired difference
    against the first with Newcombe's interval (fame.stats)."""
    cells: dict[str, Any] = {}
    pooled: list[list[bool]] = [[] for _ in names]
    for key in results[0]["cells"]:
        per = [r["cells"][key] for r in results]
        _check_paired(key, names, per)
        outcomes = [_outcomes(c) for c in per]
        for acc, o in zip(pooled, outcomes):
            acc += o
        cells[key] = {"context": per[0]["context"], "layout": per[0]["layout"], **_compare(names, outcomes)}
    return {
        "policies": [{"name": n, **r["policy"]} for n, r in zip(names, results)],
        "protocol": {k: v for k, v in results[0]["protocol"].items() if k != "out"},
        "cells": cells,
        "average": _compare(names, pooled),
    }


def _compare(names: list[str], outcomes: list[list[bool]]) -> dict[str, Any]:
    base = outcomes[0]
    diffs = []
    for name, o in zip(names[1:], outcomes[1:]):
        d, lo, hi = paired_difference_interval(base, o)
        diffs.append({"name": name, "difference": d, "ci95": [lo, hi], "pairs": paired_counts(base, o)})
    return {
        "episodes": len(base),
        "policies": [{"name": n, **rate_record(sum(o), len(o))} for n, o in zip(names, outcomes)],
        "differences": diffs,  # vs the first policy: other - first
    }


def _labels(names: Sequence[str]) -> list[str]:
    short = [Path(n).name or n for n in names]
    return short if len(set(short)) == len(short) else [chr(ord("A") + i) for i in range(len(names))]


def compare_table(comparison: dict[str, Any]) -> str:
    """The comparison side by side: a row per cell (and the pooled average), each policy's success with its Wilson
    interval, and after each later policy its paired difference against the first (points, Newcombe interval)."""
    names = [p["name"] for p in comparison["policies"]]
    labels = _labels(names)
    head = [labels[0]] + [x for lab in labels[1:] for x in (lab, f"{lab} − {labels[0]}")]
    lines = ["| cell | " + " | ".join(head) + " |", "|---" * (len(head) + 1) + "|"]
    rows = [(f"{TITLES[c['context']]} {c['layout'].upper()}", c) for c in comparison["cells"].values()]
    for title, c in [*rows, ("Average", comparison["average"])]:
        rates = [format_rate(p["successes"], p["episodes"]) for p in c["policies"]]
        diffs = [format_difference(d["difference"], *d["ci95"]) for d in c["differences"]]
        lines.append(f"| {title} | " + " | ".join([rates[0], *(x for r, d in zip(rates[1:], diffs) for x in (r, d))]))
        lines[-1] += " |"
    legend = "; ".join(f"{lab}: {n}" for lab, n in zip(labels, names) if lab != n)
    note = (
        "\nSuccess (%), successes/episodes and the 95 % Wilson interval, every policy on the same draws (layouts, "
        f"factor values, sampler noise); X − {labels[0]}: the paired difference in percentage points with its 95 % "
        "interval (Newcombe 1998, method 10). Average pools all episodes. "
        + context_legend(list(dict.fromkeys(c["context"] for c in comparison["cells"].values())))
        + (f" Policies: {legend}." if legend else "")
        + "\n"
    )
    return "\n".join(lines) + "\n" + note
