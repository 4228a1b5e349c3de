"""The chunk schedule: slots, dropped-action accounting, ensembling and the inference lead."""

import math

import numpy as np
import pytest

from deploy.schedule import Chunk, ChunkSchedule, lead_slots

P = 0.1


def chunk(stamp, ready, n=8, value=None):
    acts = np.arange(n, dtype=float)[:, None] * np.ones((1, 4)) if value is None else np.full((n, 4), value)
    return Chunk(actions=acts, stamp=stamp, ready=ready, latency=ready - stamp)


@pytest.mark.parametrize("latency", [0.0, 0.03, 0.1, 0.15, 0.2, 0.25, 0.31])
def test_a_chunk_computed_in_l_seconds_skips_ceil_l_over_the_period_actions(latency):
    s = ChunkSchedule(P)
    s.add(chunk(1.0, 1.0 + latency))
    ticks = [1.0 + k * P for k in range(20)]
    executed = []
    for t in ticks:
        if t + 1e-12 < 1.0 + latency:
            continue  # the chunk is not there yet
        got = s.due(t)
        if got:
            executed.append(got[2])
    skipped = math.ceil(latency / P - 1e-9)
    assert s.stats.dropped == skipped
    assert executed == list(range(skipped, 8))  # the rest follow the chunk's timing, one slot per tick
    assert s.stats.executed == 8 - skipped


def test_each_slot_is_commanded_once_and_late_ticks_count_as_drops():
    s = ChunkSchedule(P)
    s.add(chunk(0.0, 0.0))
    assert s.due(0.0)[2] == 0
    assert s.due(0.02)[2] == 1  # an early tick takes the next slot, not the same one again
    assert s.due(0.35)[2] == 3  # a late tick: slot 2 was skipped
    assert s.stats.dropped == 1


def test_a_newer_chunk_supersedes_the_older_ones_rest_and_running_out_is_starvation():
    s = ChunkSchedule(P)
    s.add(chunk(0.0, 0.0, value=1.0))
    for k in range(3):
        s.due(k * P)
    s.add(chunk(0.3, 0.3, value=2.0))
    assert s.stats.superseded == 5
    assert s.due(0.3)[0][0] == 2.0
    assert s.remaining(0.4) == 7
    for k in range(4, 11):
        s.due(k * P)
    assert s.due(1.1) is None and s.stats.starved == 1


def test_ensembling_averages_every_chunks_prediction_for_the_slot_with_acts_weights():
    s = ChunkSchedule(P, ensemble=0.5)
    s.add(chunk(0.0, 0.0, value=0.0))
    s.add(chunk(0.1, 0.1, value=1.0))
    s.add(chunk(0.2, 0.2, value=2.0))
    a, _, slot = s.due(0.2)
    w = np.exp(-0.5 * np.arange(3))  # oldest first, as ACT
    assert slot == 0
    assert a[0] == pytest.approx((w * [0.0, 1.0, 2.0]).sum() / w.sum())
    off = ChunkSchedule(P)
    for c in (chunk(0.0, 0.0, value=0.0), chunk(0.1, 0.1, value=1.0)):
        off.add(c)
    assert off.due(0.1)[0][0] == 1.0  # without ensembling the newest rules


def test_the_lead_starts_inference_ceil_latency_slots_early():
    assert lead_slots(0.0, P) == 0
    assert lead_slots(0.1, P) == 1
    assert lead_slots(0.101, P) == 2
    assert lead_slots(0.05, P, margin=1) == 2
