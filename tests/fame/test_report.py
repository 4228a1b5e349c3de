"""fame/report.py: the gate heatmaps name what each column varies (datasets, Table II cells, test environments)."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from fame import plots, report

TWIN_FACTORS = ("camera_pose", "table_texture", "lighting")


@pytest.fixture
def drawn(monkeypatch):
    """The tick labels of every figure the report saves, read from its axes: {file name: (columns, rows)}."""
    seen = {}
    save = plots._save

    def spy(fig, path):
        ax = fig.axes[0]
        seen[path.name] = ([t.get_text() for t in ax.get_xticklabels()], [t.get_text() for t in ax.get_yticklabels()])
        return save(fig, path)

    monkeypatch.setattr(plots, "_save", spy)
    return seen


def test_the_dataset_heatmap_names_each_datasets_factor(tmp_path, monkeypatch, drawn):
    for name in ("D0", "D1", "D2", "D3", "Dmulti"):
        (tmp_path / "data" / name).mkdir(parents=True)
        (tmp_path / "data" / name / "episode_0000.mcap").touch()
    # The gate's weights on a folder are not what is tested: a stand-in, so that no policy runs.
    monkeypatch.setattr(report.EpisodeArrays, "load", staticmethod(lambda folder, image_size: folder))
    monkeypatch.setattr(report, "mean_gate_weights", lambda policy, data: np.full(3, 1 / 3))
    policy = SimpleNamespace(config=SimpleNamespace(factors=TWIN_FACTORS, image_size=(8, 8)))
    report._dataset_gates(policy, tmp_path / "data", tmp_path / "out" / "g.png", "Gates", "title")
    columns, rows = drawn["g.png"]
    assert columns == ["D0 standard", "D1 camera_pose", "D2 table_texture", "D3 lighting", "Dmulti combined"]
    assert rows == list(TWIN_FACTORS)


def test_the_table_ii_heatmap_names_each_cells_context_and_its_factors(tmp_path, drawn):
    from deploy.evaluate import context_record

    contexts = ("camera_pose", "camera_pose+table_texture")
    cells = {f"{c}/{lay}": {"context": c, "layout": lay, "gate_weights": [0.5, 0.3, 0.2]}
             for c in contexts for lay in ("id", "ood")}  # fmt: skip
    doc = {"cells": cells, "average": 0.5, "factors": list(TWIN_FACTORS), "contexts": context_record(contexts)}
    path = tmp_path / "eval.json"
    path.write_text(json.dumps(doc))
    report._success_section(doc, path, tmp_path / "out")
    columns, rows = drawn["gate_heatmap_eval.png"]
    assert columns == [
        "Camera Pos ID\ncamera_pose",
        "Camera Pos OOD\ncamera_pose",
        "Camera Pos & Table Texture ID\ncamera_pose + table_texture",
        "Camera Pos & Table Texture OOD\ncamera_pose + table_texture",
    ]
    assert rows == list(TWIN_FACTORS)
    del doc["contexts"]  # an eval.json from before: the context's own name, which is its factors
    report._success_section(doc, path, tmp_path / "out")
    assert drawn["gate_heatmap_eval.png"][0][0] == "camera_pose ID"


def test_the_test_environment_heatmap_lists_each_environments_factors(tmp_path, drawn):
    per_env = {
        "0": {"factors": [], "gate_weights": [0.5, 0.5], "successes": 1, "episodes": 2, "success_rate": 0.5},
        "2": {"factors": ["object_size", "object_colour"], "gate_weights": [0.1, 0.9], "successes": 1, "episodes": 2,
              "success_rate": 0.5},
    }  # fmt: skip
    doc = {"per_env": per_env, "average": 0.5, "factors": ["object_size", "object_colour"], "task": "t"}
    report._success_section(doc, tmp_path / "eval.json", tmp_path / "out")
    assert drawn["gate_heatmap_eval.png"][0] == ["env 0\nstandard", "env 2\nobject_size\nobject_colour"]
