"""benchmarks/pretrain.py's visual policy alone (for the realtime benchmark): its steps and its refusals."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import pretrain

from fame.errors import ConfigError


def test_a_policy_alone_pretrains_only_its_objective_and_skips_the_probe_curve_and_evaluation(tmp_path):
    p = pretrain.replace(pretrain.QUICK, objectives=("state",))
    run = pretrain.Pretrain(tmp_path / "a", p, policy_only=True)
    assert [n for n, _ in run.policy_steps()] == ["pretraining data", "demos", "pretrain state", "visual policy"]
    (run.demos / "episode_0000").mkdir(parents=True)  # a recording cut off: its step stays, to resume it
    assert "demos" in [n for n, _ in run.policy_steps()]
    demos = tmp_path / "demos"
    demos.mkdir()
    given = pretrain.Pretrain(tmp_path / "b", p, demos=demos, policy_only=True)
    assert [n for n, _ in given.policy_steps()] == ["pretraining data", "pretrain state", "visual policy"]
    with pytest.raises(ConfigError, match="one objective's encoder"):
        pretrain.Pretrain(tmp_path / "c", pretrain.QUICK, policy_only=True)
    with pytest.raises(ConfigError, match="no demonstrations at"):  # a mistyped folder is not recorded into
        pretrain.Pretrain(tmp_path / "d", p, demos=tmp_path / "typo", policy_only=True)
    assert not (tmp_path / "typo").exists() and not (tmp_path / "d").exists()


def test_an_unknown_objective_for_a_policy_alone_is_refused_by_the_cli(tmp_path, capsys):
    with pytest.raises(SystemExit):
        pretrain.main(["--policy-only", "pixels", "--out", str(tmp_path / "x")])
    assert "invalid choice: 'pixels'" in capsys.readouterr().err
