"""collect(): successful scripted episodes only, in the kit's episode format, resumable and parallel."""

import numpy as np
import pytest

from fame.data.episode import read_episodes
from fame.errors import ConfigError
from fame.sim.collect import attempt_seed, collect, dataset_factors, episode_factors
from fame.sim.metaworld import FACTOR_NAMES

HW = (32, 32)
TASK = "handle-pull-v3"


def test_dataset_names_and_seeds():
    assert dataset_factors("D0") == ()
    assert dataset_factors("D2") == ("object_colour",)
    assert dataset_factors("Dmulti") == FACTOR_NAMES
    with pytest.raises(ConfigError, match="Dmulti"):
        dataset_factors("D6")
    sizes = {len(episode_factors(0, "Dmulti", i)) for i in range(40)}
    assert sizes == {2, 3, 4, 5}
    assert episode_factors(0, "Dmulti", 7) == episode_factors(0, "Dmulti", 7)
    seeds = {attempt_seed(0, d, i, a) for d in ("D0", "D1") for i in range(3) for a in range(3)}
    assert len(seeds) == 18  # every (dataset, index, attempt) gets its own episode


def test_collect_resumes_and_parallel_runs_match(tmp_path):
    out = tmp_path / "D2"
    stats = collect(TASK, "D2", 2, out, image_size=HW, progress=False)
    assert (stats.episodes, stats.existing, stats.successes) == (2, 0, 2)
    assert stats.attempts >= 2 and stats.frames > 0 and stats.frames_per_second > 0
    files = sorted(out.glob("*.mcap"))
    assert [f.name for f in files] == ["episode_0000.mcap", "episode_0001.mcap"]
    episodes = read_episodes(out)
    for ep in episodes:
        assert ep.meta.success is True and ep.complete and ep.problems == []
        assert ep.meta.task == TASK and ep.meta.robot == "metaworld-sawyer" and ep.meta.camera == "corner"
        assert ep.meta.rate_hz == pytest.approx(80.0)  # 1 / (frame_skip 5 * timestep 2.5 ms)
        assert list(ep.meta.factors) == ["object_colour"]
        assert set(ep.meta.factors["object_colour"]) >= {"hue", "rgb"}
        assert ep.meta.extra["dataset"] == "D2" and isinstance(ep.meta.extra["attempt_seed"], int)
        assert ep.images.shape[1:] == (*HW, 3) and ep.actions.shape[1] == 4 and ep.proprio.shape[1] == 4
        np.testing.assert_array_equal(np.diff(ep.timestamps), 12_500_000)  # simulated time
        assert np.all(np.abs(ep.actions) <= 1)
    assert episodes[0].meta.factors != episodes[1].meta.factors
    assert stats.frames == sum(len(ep) for ep in episodes)

    mtimes = [f.stat().st_mtime_ns for f in files]
    (out / ".partial" / "episode_0002.mcap").write_bytes(b"cut short by a kill")
    more = collect(TASK, "D2", 3, out, image_size=HW, progress=False)
    assert (more.episodes, more.existing) == (1, 2)
    assert len(list(out.glob("*.mcap"))) == 3 and not list((out / ".partial").glob("*.mcap"))
    assert (out / "incomplete" / "episode_0002.mcap").read_bytes() == b"cut short by a kill"  # kept, out of the set
    assert [f.stat().st_mtime_ns for f in files] == mtimes  # the first two are untouched
    assert collect(TASK, "D2", 3, out, image_size=HW, progress=False).episodes == 0  # complete: nothing to do

    with pytest.raises(ConfigError, match="another folder"):
        collect(TASK, "D3", 3, out, image_size=HW, progress=False)

    # two workers write the same episodes as the serial runs above
    par = tmp_path / "D2_parallel"
    collect(TASK, "D2", 2, par, workers=2, image_size=HW, progress=False)
    for a, b in zip(read_episodes(par), episodes):
        assert a.meta.factors == b.meta.factors and a.meta.extra["attempt_seed"] == b.meta.extra["attempt_seed"]
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.proprio, b.proprio)
