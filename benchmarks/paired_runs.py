"""Paired success between the cells of two `benchmarks/realtime.py` runs: a setting changed between them (the kit's
code or defaults), the same policies, modes, latencies and seeded draws.

    python benchmarks/paired_runs.py BASE_DIR NEW_DIR [BASE_DIR2 NEW_DIR2 ...] --name NAME [--label "what changed"]

For every (policy, mode, latency) cell both runs have, over the episodes both ran (the shorter run's count; their
reset seeds and layouts checked equal): each side's successes with a 95 % Wilson interval, the paired difference
NEW - BASE with Newcombe's interval, and the mean successful episode of each. Writes
benchmarks/results/NAME.json and prints the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from machine_info import machine, machine_line

from deploy.evaluate import compare_results
from fame.errors import FameError
from fame.stats import format_rate

RESULTS = Path(__file__).resolve().parent / "results"


def cells(run: Path) -> dict[tuple[str, str, int], dict[str, Any]]:
    """A run's finished cells: (policy, mode, latency ms) -> its eval.json."""
    out = {}
    for f in sorted((run / "eval").glob("*/*/*ms/eval.json")):
        who, mode, ms = f.parts[-4], f.parts[-3], int(f.parts[-2].removesuffix("ms"))
        out[(who, mode, ms)] = json.loads(f.read_text())
    return out


def _cut(result: dict[str, Any], n: int) -> dict[str, Any]:
    """The evaluation's standard/id cell cut to its first n episodes."""
    cell = dict(result["cells"]["standard/id"])
    cell["episodes_detail"] = cell["episodes_detail"][:n]
    cell["episodes"] = n
    return {**result, "cells": {"standard/id": cell}}


def _seconds(result: dict[str, Any]) -> float | None:
    done = [e["seconds"] for e in result["cells"]["standard/id"]["episodes_detail"] if e["success"]]
    return float(np.mean(done)) if done else None


def compare(base: Path, new: Path) -> list[dict[str, Any]]:
    """The rows of every cell both runs finished."""
    a, b = cells(base), cells(new)
    rows = []
    for key in sorted(set(a) & set(b), key=lambda k: (k[0], k[1], k[2])):
        n = min(len(r["cells"]["standard/id"]["episodes_detail"]) for r in (a[key], b[key]))
        ra, rb = _cut(a[key], n), _cut(b[key], n)
        d = compare_results(["base", "new"], [ra, rb])["average"]
        diff = d["differences"][0]
        rows.append(
            {
                "policy": key[0],
                "mode": key[1],
                "latency_ms": key[2],
                "episodes": n,
                "base": {**d["policies"][0], "seconds_successful_mean": _seconds(ra), "run": str(base)},
                "new": {**d["policies"][1], "seconds_successful_mean": _seconds(rb), "run": str(new)},
                "difference": diff["difference"],
                "ci95": diff["ci95"],
                "pairs": diff["pairs"],
            }
        )
    return rows


def markdown(result: dict[str, Any]) -> str:
    """One line per cell."""
    lines = [
        f"{result['label']}: paired, NEW - BASE",
        "",
        "| policy | mode | latency | base | new | new - base | mean successful episode, base / new |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        b, n = r["base"], r["new"]
        s = [f"{x['seconds_successful_mean']:.2f} s" if x["seconds_successful_mean"] else "-" for x in (b, n)]
        lo, hi = r["ci95"]
        lines.append(
            f"| {r['policy']} | {r['mode']} | {r['latency_ms']} ms | {format_rate(b['successes'], r['episodes'])} | "
            f"{format_rate(n['successes'], r['episodes'])} | {100 * r['difference']:+.0f} ({100 * lo:+.0f} to "
            f"{100 * hi:+.0f}) | {s[0]} / {s[1]} |"
        )
    lines += ["", f"Compared on {machine_line(result['machine'])} (each run's own machine is in its JSON)."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Compare the run pairs, print and write the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="BASE NEW [BASE NEW ...]: realtime.py run directories, in pairs")
    ap.add_argument("--name", required=True, help="the results file: benchmarks/results/NAME.json")
    ap.add_argument("--label", default="", help="what changed between BASE and NEW (recorded)")
    a = ap.parse_args(argv)
    if len(a.runs) % 2:
        ap.error("give the run directories in pairs: BASE NEW [BASE NEW ...]")
    for r in a.runs:
        if not (Path(r) / "eval").is_dir():
            ap.error(f"{r} has no eval/ folder: give a benchmarks/realtime.py run directory")
    rows = []
    try:
        for base, new in zip(a.runs[::2], a.runs[1::2]):
            rows += compare(Path(base), Path(new))
    except FameError as e:
        print(f"paired_runs: {e}", file=sys.stderr)
        return 1
    if not rows:
        print("paired_runs: no cell finished in both runs of a pair", file=sys.stderr)
        return 1
    result = {"label": a.label or "BASE against NEW", "machine": machine(), "rows": rows}
    print(markdown(result))
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / f"{a.name}.json").write_text(json.dumps(result, indent=2))
    print(f"written to {RESULTS / (a.name + '.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
