"""benchmarks/success.py's bookkeeping: a run of some parts keeps the committed rows of the others, each row naming
the run that measured it; unknown parts are refused."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import success

from fame.errors import ConfigError


def _row(policy, where, k, part=None):
    row = {"policy": policy, "where": where, "layout": "ID", "successes": k, "episodes": 10, "train_minutes": None}
    return row if part is None else {**row, "part": part, "run": {"commit": "new", "date": "today"}}


def test_a_partial_run_keeps_the_other_parts_rows_and_replaces_its_own():
    older = {  # a results file from before rows carried their part
        "machine": {"cpu": "old"},
        "rows": [
            _row("expert:scripted, 0 ms charged", "mock, standard context", 10),
            _row("state policy, 50 demos", "mock, standard context", 0),
            _row("state policy, 50 demos", "Meta-World handle-pull-v3", 8),
        ],
        "curve": [{"epochs": 15, "train_minutes": 4.0, "successes": 0, "episodes": 10}],
    }
    new = {"parts": ["mock"], "rows": [_row("state policy, 50 demos", "mock, standard context", 9, "mock")],
           "curve": [{"epochs": 50, "train_minutes": 3.4, "successes": 9, "episodes": 10}]}  # fmt: skip
    merged = success.merge(older, new)
    assert [(r["part"], r["successes"]) for r in merged["rows"]] == [("expert", 10), ("metaworld", 8), ("mock", 9)]
    assert merged["curve"] == new["curve"]  # the mock part ran: its curve is the new one
    assert merged["rows"][0]["run"]["machine"] == {"cpu": "old"}  # a kept row says where it was measured
    table = success.markdown({**merged, "machine": {"cpu": "c", "cores": 2, "torch_threads": 2, "torch": "t"}})
    assert "| new today |" in table and "| unknown |" in table


def test_unknown_parts_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="unknown parts"):
        success.Success(tmp_path, success.QUICK, ("expert", "vision"))
