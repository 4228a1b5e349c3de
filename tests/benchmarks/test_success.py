"""benchmarks/success.py's bookkeeping: a run of some parts keeps the committed rows of the others, each row naming
the run that measured it; unknown parts are refused."""

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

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


TINY = success.Protocol(
    name="tiny",
    demos=8,
    frame_size=(32, 24),
    down_dims=(16, 32),
    batch_size=64,
    epochs=60,
    checkpoint_every=60,
    curve_id=2,
    final_id=4,
    final_ood=0,
    max_seconds=15.0,
    final_action_horizon=None,  # the policy's 8, as measured below
    # Fixed, not measured: beside a training test one chunk once took 1.6 s of wall time, past the runner's 1.5 s chunk
    # age, and the untrained cell stopped after 1 of 4 episodes. 50 ms leaves a chunk in the slot a measured chunk of
    # this head (a few ms) lands in; the measured charge has its own test (tests/deploy/test_runner.py).
    final_latency=0.05,
)


def _closest_approach(folder):
    """Per episode, the smallest TCP-to-target distance (m), from the state the policy saw (state v2)."""
    from deploy.task import STATE_NAMES
    from fame.data.episode import episode_paths, read_episode

    idx = [STATE_NAMES.index(f"target_from_tcp_{k}") for k in "xyz"]
    return [float(np.linalg.norm(read_episode(p, decode_images=False).state[:, idx], axis=1).min())
            for p in episode_paths(folder)]  # fmt: skip


def test_a_tiny_state_policy_trained_on_the_mock_beats_an_untrained_one_on_the_same_draws(tmp_path, request):
    # The whole road of the benchmark's mock part (scripted demos with the state, training, the learning curve,
    # the evaluation through the runner, a fixed latency charged) on a few demos and a tiny head. A run this
    # size does not yet grasp (0 of 4 measured): the claim is progress on the same draws, the arm's closest approach
    # to the target, nearer on every draw (measured at a joint jerk limit of 40 rad/s^3: 4-16 cm trained, 22-27 cm
    # untrained, which barely leaves its start; at 200: 10-19 cm against 19-24, the untrained head's wander reaching
    # further).
    from deploy.evaluate import evaluate_policy
    from fame.checkpoint import load_policy, save_policy

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the measured run's arithmetic (a tiny run's outcome moves with the reduction order)
    request.addfinalizer(lambda: torch.set_num_threads(threads))
    run = success.Success(tmp_path / "run", TINY, ("mock",))
    result = run.run()
    [trained] = [r for r in result["rows"] if r["layout"] == "ID"]
    untrained = load_policy(tmp_path / "run" / "state_policy")
    torch.manual_seed(0)
    untrained.reset_head()  # the same policy (normalisation, sizes) with a head as training starts it
    save_policy(untrained, tmp_path / "untrained")
    cfg = run.eval_cfg(tmp_path / "untrained_eval", TINY.final_id, 0, TINY.final_latency)
    base = evaluate_policy(str(tmp_path / "untrained"), cfg)["cells"]["standard/id"]
    assert result["curve"] and result["curve"][-1]["epochs"] == TINY.epochs
    assert base["successes"] == 0, "a head that has not learnt succeeded: the task's success check is too lax"
    assert trained["successes"] >= base["successes"]
    near = _closest_approach(tmp_path / "run" / "state_eval" / "standard-id")
    far = _closest_approach(tmp_path / "untrained_eval" / "standard-id")
    assert len(near) == len(far) == TINY.final_id
    assert all(a < b for a, b in zip(near, far)), f"closest approach trained {near} vs untrained {far} (m)"
    assert np.mean(near) < 0.7 * np.mean(far), f"closest approach trained {near} vs untrained {far} (m)"
