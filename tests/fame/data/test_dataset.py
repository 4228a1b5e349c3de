"""Windowed training samples and min/max normalisation."""

import numpy as np
import pytest
import torch

from fame.data.dataset import EpisodeArrays, SequenceDataset
from fame.data.normalize import MinMaxNormalizer
from fame.errors import DatasetError


def _arrays(lengths=(5, 3)):
    n = sum(lengths)
    actions = np.zeros((n, 4), np.float32)
    actions[:, 0] = np.arange(n) + 1  # a position delta that names its frame
    actions[:, 3] = np.where(np.arange(n) % 2, 1.0, -1.0)  # the gripper
    proprio = np.tile(np.arange(n, dtype=np.float32)[:, None], (1, 4))
    images = np.repeat(np.arange(n, dtype=np.uint8)[:, None, None, None], 4, axis=1).repeat(4, 2).repeat(3, 3)
    return EpisodeArrays(images, proprio, actions, np.cumsum(lengths))


def _identity(dim):
    return MinMaxNormalizer(-np.ones(dim, np.float32), np.ones(dim, np.float32))


def test_windows_pad_at_episode_edges_as_diffusion_policy_does():
    data = _arrays()
    ds = SequenceDataset(
        data, obs_horizon=2, pred_horizon=4, action_horizon=2, action_norm=_identity(4), proprio_norm=_identity(4)
    )
    # episode 0 (length 5): starts -1..(5 - 4 + 1) = 2 -> 4 windows; episode 1 (length 3): starts -1..0 -> 2
    assert len(ds) == 6
    first = ds[0]
    assert first["image"].shape == (2, 3, 4, 4) and first["image"].dtype == torch.uint8
    # the observation before the start repeats frame 0
    assert first["proprio"][:, 0].tolist() == [0.0, 0.0]
    # the padded action before the start holds still (zero delta) and repeats the gripper of frame 0
    assert first["action"][:, 0].tolist() == [0.0, 1.0, 2.0, 3.0]
    assert first["action"][0, 3] == -1.0
    last = ds[3]  # episode 0, start 2: steps 2, 3, 4, 5 (5 is past the end)
    assert last["action"][:, 0].tolist() == [3.0, 4.0, 5.0, 0.0]
    assert last["action"][3, 3] == data.actions[4, 3]
    second = ds[4]  # episode 1 never reads episode 0's frames
    assert second["proprio"][:, 0].tolist() == [5.0, 5.0]


def test_features_replace_images():
    data = _arrays()
    feats = torch.arange(data.num_frames, dtype=torch.float32)[:, None].repeat(1, 6)
    ds = SequenceDataset(data, 2, 4, 2, _identity(4), _identity(4), features=feats)
    item = ds[1]
    assert "image" not in item and item["feature"].shape == (2, 6)
    assert item["feature"][:, 0].tolist() == [0.0, 1.0]
    with pytest.raises(DatasetError, match="stale"):
        SequenceDataset(data, 2, 4, 2, _identity(4), _identity(4), features=feats[:3])


def test_normaliser_maps_to_unit_range_and_back():
    x = np.array([[0.0, 5.0, 2.0], [10.0, 5.0, -2.0], [5.0, 5.0, 0.0]], np.float32)
    norm = MinMaxNormalizer.fit(x)
    y = norm.normalize(x)
    assert y[:, 0].tolist() == [-1.0, 1.0, 0.0]
    assert y[:, 1].tolist() == [0.0, 0.0, 0.0]  # a constant dimension normalises to 0 ...
    np.testing.assert_allclose(norm.unnormalize(y), x, atol=1e-6)
    # ... and any model output there unnormalises to the constant: no motion along an axis the data never used
    assert norm.unnormalize(np.array([[0.3, 0.9, -0.5]], np.float32))[0, 1] == 5.0
    t = torch.from_numpy(x)
    torch.testing.assert_close(norm.unnormalize(norm.normalize(t)), t)
    again = MinMaxNormalizer.from_dict(norm.to_dict())
    np.testing.assert_array_equal(again.normalize(x), y)
    with pytest.raises(DatasetError, match="NaN"):
        MinMaxNormalizer.fit(np.array([[np.nan]]))


def test_episode_arrays_resize_and_refuse_mixed_action_sizes(synthetic):
    from fame.data.episode import read_episodes

    episodes = read_episodes(synthetic["D0"])
    data = EpisodeArrays.from_episodes(episodes, image_size=(14, 20))
    assert data.images.shape[1:] == (14, 20, 3)
    assert data.num_episodes == len(episodes) and data.num_frames == sum(len(e) for e in episodes)
    assert data.content_hash() != EpisodeArrays.from_episodes(episodes).content_hash()
    episodes[0].actions = episodes[0].actions[:, :3]
    with pytest.raises(DatasetError, match="action size"):
        EpisodeArrays.from_episodes(episodes)


def test_hold_padding_stays_reachable_when_the_data_never_stands_still():
    data = _arrays()
    data.actions[:, 0] = 0.001 + 0.001 * np.arange(data.num_frames)  # dx always positive: 0 outside the range
    norm = MinMaxNormalizer.fit(data.actions, include_zero=[0, 1, 2])
    ds = SequenceDataset(data, 2, 4, 2, norm, _identity(4))
    padded = ds[3]["action"]  # its last step lies past the end of episode 0
    assert -1.0 <= float(padded[3, 0]) <= 1.0
    assert float(norm.unnormalize(padded)[3, 0]) == pytest.approx(0.0, abs=1e-7)
    assert ds.hold_dims == [0, 1, 2]  # every delta but the gripper (index 3)


def test_incomplete_episodes_are_refused_unless_recovering(tmp_path):
    from fame.data.episode import EpisodeMeta, EpisodeWriter

    for i, complete in enumerate((True, False)):
        with EpisodeWriter(tmp_path / f"ep{i}.mcap", EpisodeMeta(task="t", robot="synthetic")) as w:
            for t in range(3):
                w.add_step(t * 100_000_000, np.zeros((8, 8, 3), np.uint8), np.zeros(4), np.zeros(4))
            w.close(complete=complete)
    with pytest.raises(DatasetError, match="recover"):
        EpisodeArrays.load(tmp_path)
    data = EpisodeArrays.load(tmp_path, recover=True)
    assert data.num_episodes == 2 and data.num_incomplete == 1


def test_per_frame_extras_come_with_the_observed_frames():
    data = _arrays()
    targets = torch.arange(data.num_frames, dtype=torch.float32)[:, None].repeat(1, 3)
    ds = SequenceDataset(data, 2, 4, 2, _identity(4), _identity(4), frame_extras={"target": targets})
    item = ds[1]
    assert "image" in item and item["target"][:, 0].tolist() == [0.0, 1.0]  # the frames the window observes
    with pytest.raises(DatasetError, match="target"):
        SequenceDataset(data, 2, 4, 2, _identity(4), _identity(4), frame_extras={"target": targets[:2]})
