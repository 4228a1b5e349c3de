"""`fame-deploy eval` on the mock: intervals per cell, paired draws across policies, the comparison, per-cell resume."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from deploy.cli import main
from deploy.evaluate import (
    CELL_FILE,
    DeployEvalConfig,
    cell_dir,
    cell_seed,
    evaluate_policy,
    policy_folder,
)
from fame.checkpoint import save_policy
from fame.data.normalize import MinMaxNormalizer
from fame.errors import ConfigError
from fame.models.policy import DiffusionPolicy
from fame.stats import format_rate, wilson_interval
from tests.conftest import tiny_policy_config

CONTEXT = "camera_pose+table_texture"  # both scene factors drawn: the strictest pairing check


def _tiny(root, seed):
    """An untrained tiny policy (random ResNet-18, 28 px, 2 DDIM steps) seeing 32x24 frames, its steps <= 1 cm."""
    torch.manual_seed(seed)
    policy = DiffusionPolicy(tiny_policy_config(camera="realsense", frame_size=(24, 32), num_inference_steps=2))
    step = np.array([0.01, 0.01, 0.01, 1.0], np.float32)
    policy.set_normalizers(MinMaxNormalizer(-step, step), MinMaxNormalizer(np.zeros(4, np.float32), np.ones(4)))
    return save_policy(policy, root / f"tiny{seed}")


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    root = tmp_path_factory.mktemp("policies")
    return _tiny(root, 0), _tiny(root, 1)


def _cfg(out, **kw):
    base = dict(out=str(out), contexts=(CONTEXT,), episodes_id=2, episodes_ood=1, max_seconds=0.4, seed=3)
    base.update(kw)
    return DeployEvalConfig(**base)


def _draws(cell):
    return [(e["reset_seed"], e["layout"], e["factors"]) for e in cell["episodes_detail"]]


def test_a_cells_seed_is_its_own_whichever_cells_run_beside_it():
    assert (
        cell_seed(0, "table_texture", "id")
        != cell_seed(0, "table_texture", "ood")
        != cell_seed(1, "table_texture", "ood")
    )
    # Its place in the protocol's table, not among the contexts asked for (--vary table_texture alone draws the same).
    assert _cfg("x", contexts=("table_texture",)).cells() == [("table_texture", "id", 2), ("table_texture", "ood", 1)]
    assert (
        next(c for c, *_ in DeployEvalConfig(out="x", contexts=("table_texture", "camera_pose")).cells())
        == "camera_pose"
    )


def test_two_policies_meet_the_same_draws_and_are_compared_pairwise(policies, tmp_path, capsys):
    a, b = policies
    out = tmp_path / "cmp"
    # A stale, unfinished cell in B's folder (episodes of another run, no cell.json): it must be cleared, or B's
    # episode numbering, and with it its draws, would start after them.
    first = evaluate_policy(str(a), _cfg(tmp_path / "a_alone"))
    stale = cell_dir(out / policy_folder(str(b)), CONTEXT, "id")
    shutil.copytree(cell_dir(tmp_path / "a_alone", CONTEXT, "id"), stale)
    (stale / CELL_FILE).unlink()

    args = ["eval", "--policy", str(a), str(b), "--vary", CONTEXT, "--episodes", "2", "--episodes-ood", "1",
            "--max-seconds", "0.4", "--seed", "3", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr().out
    ra, rb = (json.loads((out / policy_folder(str(p)) / "eval.json").read_text()) for p in (a, b))
    for key in (f"{CONTEXT}/id", f"{CONTEXT}/ood"):
        ca, cb = ra["cells"][key], rb["cells"][key]
        assert len(_draws(ca)) == ca["episodes"] and _draws(ca) == _draws(cb)  # layouts, factor values, seeds
        assert _draws(ca) == _draws(first["cells"][key])  # the same seed, the same draws, whatever folder they go to
        assert set(ca["episodes_detail"][0]["factors"]) == {"camera_pose", "table_texture"}
        assert len({e["reset_seed"] for e in ca["episodes_detail"]}) == ca["episodes"]  # a fresh draw per episode
        assert [e["final_tcp"] for e in ca["episodes_detail"]] != [e["final_tcp"] for e in cb["episodes_detail"]]
    assert sorted(p.name for p in cell_dir(out / policy_folder(str(b)), CONTEXT, "id").glob("*.mcap")) == [
        "episode_0000.mcap",
        "episode_0001.mcap",
    ]  # the stale cell's episodes are gone, none mixed in

    cmp = json.loads((out / "compare.json").read_text())
    cell = cmp["cells"][f"{CONTEXT}/id"]
    assert [p["name"] for p in cell["policies"]] == [str(a), str(b)] and cell["episodes"] == 2
    d = cell["differences"][0]
    sa, sb = (p["successes"] for p in cell["policies"])
    assert d["difference"] == pytest.approx((sb - sa) / 2) and d["ci95"][0] <= d["difference"] <= d["ci95"][1]
    assert sum(d["pairs"].values()) == 2
    assert cmp["average"]["episodes"] == 3
    table = (out / "compare.md").read_text()
    assert f"| cell | {a.name} | {b.name} | {b.name} − {a.name} |" in table
    assert f"| Camera Pos & Table Texture ID | {format_rate(sa, 2)} | {format_rate(sb, 2)} |" in table
    assert "Newcombe" in table and table in printed


def test_cells_report_their_interval_and_resume_one_by_one(policies, tmp_path, monkeypatch):
    import deploy.evaluate as ev

    a, b = policies
    cfg = _cfg(tmp_path / "eval")
    # The run is interrupted during the OOD cell, after its episode was logged: the ID cell is finished.
    real = ev.run_episodes

    def interrupted(session, policy, run_cfg, record):
        results = real(session, policy, run_cfg, record)
        if run_cfg.ood:
            raise KeyboardInterrupt
        return results

    monkeypatch.setattr(ev, "run_episodes", interrupted)
    with pytest.raises(KeyboardInterrupt):
        evaluate_policy(str(a), cfg)
    monkeypatch.setattr(ev, "run_episodes", real)
    id_dir, ood_dir = (cell_dir(cfg.out, CONTEXT, lay) for lay in ("id", "ood"))
    assert (id_dir / CELL_FILE).is_file() and not (ood_dir / CELL_FILE).exists()
    assert len(list(ood_dir.glob("*.mcap"))) == 1  # the unfinished cell's episode
    stamps = {p.name: p.stat().st_mtime_ns for p in id_dir.iterdir()}

    r = evaluate_policy(str(a), cfg)
    assert r["kept_cells"] == [f"{CONTEXT}/id"]
    assert {p.name: p.stat().st_mtime_ns for p in id_dir.iterdir()} == stamps  # the finished cell was not rerun
    assert [p.name for p in ood_dir.glob("*.mcap")] == ["episode_0000.mcap"]  # rerun from scratch: one episode
    ood = r["cells"][f"{CONTEXT}/ood"]
    assert ood["episodes"] == 1 and ood["ci95"] == list(wilson_interval(ood["successes"], 1))
    assert r["average_ci95"] == list(wilson_interval(sum(c["successes"] for c in r["cells"].values()), 3))
    table = (tmp_path / "eval" / "eval.md").read_text()
    assert f"| {format_rate(ood['successes'], 1)} |" in table and "Wilson" in table
    assert evaluate_policy(str(a), cfg)["kept_cells"] == [f"{CONTEXT}/id", f"{CONTEXT}/ood"]

    # Another protocol or another policy in the same folder: refused before anything is touched, unless restart.
    with pytest.raises(ConfigError, match=r"max_seconds.*--restart"):
        evaluate_policy(str(a), replace(cfg, max_seconds=0.3))
    with pytest.raises(ConfigError, match=r"policy"):
        evaluate_policy(str(b), cfg)
    assert {p.name: p.stat().st_mtime_ns for p in id_dir.iterdir()} == stamps
    fresh = evaluate_policy(str(b), replace(cfg, episodes_ood=0), restart=True)
    assert fresh["kept_cells"] == [] and list(fresh["cells"]) == [f"{CONTEXT}/id"]
    assert json.loads((id_dir / CELL_FILE).read_text())["policy_record"]["path"] == str(b.resolve())


def test_table_ii_says_which_factors_each_context_varies():
    from deploy.evaluate import LAYOUTS, TABLE_II_CONTEXTS, context_record, table_ii

    cells = {f"{c}/{lay}": {"context": c, "layout": lay, "successes": 1, "episodes": 2}
             for c in TABLE_II_CONTEXTS for lay in LAYOUTS}  # fmt: skip
    text = table_ii({"cells": cells})
    assert "| Camera Pos ID | Camera Pos OOD |" in text  # the paper's column titles stay
    assert (
        "Factors varied per context (the gate's experts are named after them): Camera Pos: camera_pose; "
        "Table Texture: table_texture; Camera Pos & Table Texture: camera_pose + table_texture." in text
    )
    assert context_record(["standard"]) == {"standard": {"title": "Standard", "varies": []}}
