"""The synthetic reaching task used by the demo and the tests."""

import numpy as np

from fame.data.episode import read_episodes
from fame.synthetic import SYNTHETIC_FACTORS, SyntheticConfig, make_datasets, render, sample_factors


def test_each_factor_changes_the_picture_and_values_are_seeded():
    target, ee = np.array([0.05, -0.03]), np.array([-0.02, 0.04])
    standard = render(target, ee, {}, (32, 32))
    for name in SYNTHETIC_FACTORS:
        a = sample_factors(np.random.default_rng(1), (name,))
        assert a == sample_factors(np.random.default_rng(1), (name,))
        assert a != sample_factors(np.random.default_rng(2), (name,))
        assert np.abs(render(target, ee, a, (32, 32)).astype(int) - standard).mean() > 1.0, name


def test_datasets_have_the_papers_layout_and_reruns_fill_up(tmp_path):
    cfg = SyntheticConfig(image_size=(20, 20))
    folders = make_datasets(tmp_path, episodes=2, factors=("lighting", "camera"), cfg=cfg)
    assert sorted(folders) == ["D0", "D_camera", "D_lighting", "Dmulti"]
    d0 = read_episodes(folders["D0"])
    assert len(d0) == 2 and all(ep.meta.factors == {} and ep.meta.success for ep in d0)
    assert all(set(ep.meta.factors) == {"lighting"} for ep in read_episodes(folders["D_lighting"]))
    assert all(len(ep.meta.factors) >= 2 for ep in read_episodes(folders["Dmulti"]))
    ep = d0[0]
    # the expert moves the end effector by its commanded action each step
    np.testing.assert_allclose(ep.proprio[1:, :2] - ep.proprio[:-1, :2], ep.actions[:-1, :2], atol=1e-6)
    assert np.abs(ep.actions[:, :2]).max() <= cfg.step_cap + 1e-6
    before = (folders["D0"] / "episode_0000.mcap").stat().st_mtime_ns
    make_datasets(tmp_path, episodes=3, factors=("lighting", "camera"), cfg=cfg)
    assert len(read_episodes(folders["D0"])) == 3
    assert (folders["D0"] / "episode_0000.mcap").stat().st_mtime_ns == before  # kept, not rewritten
