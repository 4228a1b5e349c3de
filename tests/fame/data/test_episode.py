"""Tests of the episode file: round trip, Foxglove schemas, truncation recovery and input validation."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.reader import make_reader

import fame
from fame.data.episode import (
    Episode,
    EpisodeMeta,
    EpisodeWriter,
    episode_paths,
    read_episode,
    read_episodes,
)
from fame.errors import EpisodeError

H, W = 24, 32
T0 = 5_000_000_000  # a monotonic clock does not start at zero
DT = 100_000_000  # 10 Hz


def smooth_image(i: int) -> np.ndarray:
    """A gradient that moves with i: smooth, so JPEG error stays small, and distinct per frame."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    r = 40 + 5 * xx + 3 * i
    g = 60 + 6 * yy
    b = 120 + 2 * (xx + yy) - 4 * i
    return np.clip(np.stack([r, g, b], axis=-1), 0, 255).astype(np.uint8)


def make_meta(**kw) -> EpisodeMeta:
    base = dict(task="pick-place", robot="synthetic", factors={"light": 0.7, "table": "wood", "distractors": 2})
    return EpisodeMeta(**{**base, **kw})


def write_steps(path: Path, n: int, *, success: bool | None = True, chunk_size: int | None = None, **meta_kw) -> dict:
    """Write n steps with every stream; return what was written, as float32 arrays."""
    rng = np.random.default_rng(n)
    data = {
        "images": np.stack([smooth_image(i) for i in range(n)]),
        "proprio": rng.standard_normal((n, 4)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 4)).astype(np.float32),
        "joints": rng.standard_normal((n, 6)).astype(np.float32),
        "joint_velocities": rng.standard_normal((n, 6)).astype(np.float32),
        "gate_weights": rng.dirichlet(np.ones(3), n).astype(np.float32),
        "timestamps": T0 + DT * np.arange(n, dtype=np.int64),
    }
    quats = rng.standard_normal((n, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    data["tcp_pose"] = np.concatenate([rng.standard_normal((n, 3)), quats], axis=1).astype(np.float32)
    kw = {} if chunk_size is None else {"chunk_size": chunk_size}
    with EpisodeWriter(path, make_meta(**meta_kw), joint_names=[f"j{i}" for i in range(6)], **kw) as w:
        for i in range(n):
            w.add_step(
                int(data["timestamps"][i]),
                data["images"][i],
                data["proprio"][i],
                data["actions"][i],
                joints=data["joints"][i],
                joint_velocities=data["joint_velocities"][i],
                tcp_pose=data["tcp_pose"][i],
                gate_weights=data["gate_weights"][i],
            )
        assert w.num_steps == n
        w.close(success=success)
    return data


def assert_steps_equal(ep: Episode, data: dict, n: int) -> None:
    """The episode equals the first n written steps: exactly, except for JPEG tolerance on images."""
    assert len(ep) == n
    assert ep.images.shape == (n, H, W, 3) and ep.images.dtype == np.uint8
    err = np.abs(ep.images.astype(np.int16) - data["images"][:n].astype(np.int16)).mean()
    assert err < 3, f"JPEG round trip error {err:.2f} is too large"
    np.testing.assert_array_equal(ep.timestamps, data["timestamps"][:n])
    assert ep.timestamps.dtype == np.int64
    for name in ("proprio", "actions", "joints", "joint_velocities", "tcp_pose", "gate_weights"):
        got = getattr(ep, name)
        assert got is not None and got.dtype == np.float32, name
        np.testing.assert_array_equal(got, data[name][:n], err_msg=name)


def test_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    data = write_steps(path, 5, success=True, calibration={"fx": 600.0, "size": [W, H]})
    ep = read_episode(path)
    assert_steps_equal(ep, data, 5)
    assert ep.joint_names == [f"j{i}" for i in range(6)]
    assert ep.meta.task == "pick-place" and ep.meta.robot == "synthetic"
    assert ep.meta.factors == {"light": 0.7, "table": "wood", "distractors": 2}
    assert ep.meta.success is True and ep.meta.complete is True and ep.complete is True
    assert ep.meta.calibration == {"fx": 600.0, "size": [W, H]}
    assert ep.meta.kit_version == fame.__version__
    assert ep.problems == []


def test_optional_streams_absent_and_lazy_images(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    with EpisodeWriter(path, make_meta()) as w:
        for i in range(3):
            w.add_step(T0 + i * DT, smooth_image(i), np.zeros(4), np.ones(5))
    ep = read_episode(path, decode_images=False)
    assert ep.joints is None and ep.tcp_pose is None and ep.gate_weights is None
    assert ep.actions.shape == (3, 5)
    assert ep.images.shape == (3, 0, 0, 3) and ep.jpeg is not None and len(ep.jpeg) == 3
    assert ep.meta.success is None and ep.complete is True


def test_file_decodes_with_foxglove_schemas(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    data = write_steps(path, 3)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        by_topic = {ch.topic: (ch, summary.schemas[ch.schema_id]) for ch in summary.channels.values()}
        expected = {
            "/camera/image": ("foxglove.CompressedImage", "protobuf"),
            "/robot/joint_states": ("foxglove.JointStates", "protobuf"),
            "/robot/tcp_pose": ("foxglove.PoseInFrame", "protobuf"),
            "/fame/action": ("fame.Action", "json"),
            "/fame/proprio": ("fame.Proprio", "json"),
            "/fame/gate_weights": ("fame.GateWeights", "json"),
        }
        assert {t: (s.name, ch.message_encoding) for t, (ch, s) in by_topic.items()} == expected
        for topic in ("/fame/action", "/fame/proprio", "/fame/gate_weights"):
            schema = by_topic[topic][1]
            assert schema.encoding == "jsonschema"
            assert "values" in json.loads(schema.data)["properties"]

        seen: dict[str, int] = {}
        for _, channel, message in reader.iter_messages():
            i = seen.get(channel.topic, 0)
            seen[channel.topic] = i + 1
            t = int(data["timestamps"][i])
            assert message.log_time == message.publish_time == t
            if channel.topic == "/camera/image":
                img = CompressedImage()
                img.ParseFromString(message.data)
                assert img.format == "jpeg" and img.frame_id == "camera" and img.data[:2] == b"\xff\xd8"
                assert img.timestamp.ToNanoseconds() == t
            elif channel.topic == "/robot/joint_states":
                js = JointStates()
                js.ParseFromString(message.data)
                assert [j.name for j in js.joints] == [f"j{k}" for k in range(6)]
                np.testing.assert_array_equal(np.float32([j.position for j in js.joints]), data["joints"][i])
                assert js.timestamp.ToNanoseconds() == t
            elif channel.topic == "/robot/tcp_pose":
                pose = PoseInFrame()
                pose.ParseFromString(message.data)
                assert pose.frame_id == "base" and pose.timestamp.ToNanoseconds() == t
                o = pose.pose.orientation
                np.testing.assert_array_equal(np.float32([o.x, o.y, o.z, o.w]), data["tcp_pose"][i, 3:])
            elif channel.topic == "/fame/action":
                msg = json.loads(message.data)
                assert msg["timestamp_ns"] == t
                np.testing.assert_array_equal(np.float32(msg["values"]), data["actions"][i])
        assert seen == dict.fromkeys(expected, 3)

        records = [m for m in reader.iter_metadata() if m.name == "episode"]
        assert len(records) == 2  # one on open, the final one on close
        assert json.loads(records[0].metadata["complete"]) is False
        assert json.loads(records[-1].metadata["success"]) is True
        assert json.loads(records[-1].metadata["factors"])["table"] == "wood"


def test_truncated_file_needs_recover_and_keeps_a_prefix(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    n = 30
    data = write_steps(path, n, chunk_size=2048)  # small chunks so the cut keeps some whole ones
    raw = path.read_bytes()
    path.write_bytes(raw[: int(len(raw) * 0.6)])

    with pytest.raises(EpisodeError) as info:
        read_episode(path)
    assert str(path) in str(info.value) and "recover=True" in str(info.value)

    ep = read_episode(path, recover=True)
    assert 0 < len(ep) < n
    assert_steps_equal(ep, data, len(ep))
    assert ep.complete is False and ep.meta.complete is False
    assert ep.meta.task == "pick-place" and ep.meta.factors["light"] == 0.7
    assert any(p.startswith(f"truncated after {len(ep)} frames") for p in ep.problems), ep.problems


def test_every_cut_keeps_only_whole_steps(tmp_path: Path) -> None:
    # Cuts at many places land between a step's frame and its action: such a frame must be dropped.
    src, path = tmp_path / "full.mcap", tmp_path / "cut.mcap"
    data = write_steps(src, 30, chunk_size=1024)
    raw = src.read_bytes()
    kept = []
    for frac in np.linspace(0.2, 0.97, 40):
        path.write_bytes(raw[: int(len(raw) * frac)])
        try:
            ep = read_episode(path, recover=True, decode_images=False)
        except EpisodeError as e:
            assert "nothing to read" in str(e)
            kept.append(0)
            continue
        n = len(ep)
        kept.append(n)
        assert not ep.complete and ep.problems[0].startswith(f"truncated after {n} frames")
        np.testing.assert_array_equal(ep.actions, data["actions"][:n])
        np.testing.assert_array_equal(ep.gate_weights, data["gate_weights"][:n])
        np.testing.assert_array_equal(ep.tcp_pose, data["tcp_pose"][:n])
        np.testing.assert_array_equal(ep.timestamps, data["timestamps"][:n])
    assert kept == sorted(kept) and kept[0] < kept[-1] <= 30, kept


def test_crash_before_close_is_recoverable(tmp_path: Path) -> None:
    # What a killed process leaves: the chunks flushed so far and the opening metadata, no final record or footer.
    path, crashed = tmp_path / "ep.mcap", tmp_path / "crashed.mcap"
    with EpisodeWriter(path, make_meta(), chunk_size=2048) as w:
        for i in range(40):
            w.add_step(T0 + i * DT, smooth_image(i), np.full(4, i), np.full(4, -i))
        crashed.write_bytes(path.read_bytes())
    with pytest.raises(EpisodeError, match="recover"):
        read_episode(crashed)
    ep = read_episode(crashed, recover=True)
    assert 0 < len(ep) < 40 and not ep.complete
    assert ep.meta.task == "pick-place" and ep.meta.success is None
    np.testing.assert_array_equal(ep.proprio[:, 0], np.arange(len(ep)))


def test_cut_before_the_first_step_is_an_error_even_with_recover(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    write_steps(path, 4)  # one chunk only: any cut inside it loses every step
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 3])
    with pytest.raises(EpisodeError, match="nothing to read"):
        read_episode(path, recover=True)


def test_corrupt_byte_is_detected(tmp_path: Path) -> None:
    path = tmp_path / "flip.mcap"
    write_steps(path, 30, chunk_size=2048)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(EpisodeError, match="recover=True"):
        read_episode(path)
    assert 0 < len(read_episode(path, recover=True)) < 30


@pytest.mark.parametrize("content", [b"", bytes(range(256)) * 4, pickle.dumps({"images": [1, 2, 3]})])
def test_not_an_mcap_file(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    for recover in (False, True):
        with pytest.raises(EpisodeError, match=r"bad\.mcap"):
            read_episode(path, recover=recover)


def test_pickle_is_named_as_such(tmp_path: Path) -> None:
    path = tmp_path / "old.mcap"
    path.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(EpisodeError, match="pickle"):
        read_episode(path)


def test_folders(tmp_path: Path) -> None:
    with pytest.raises(EpisodeError, match="no episode files"):
        read_episodes(tmp_path)
    with pytest.raises(EpisodeError, match="does not exist"):
        episode_paths(tmp_path / "missing")
    write_steps(tmp_path / "ep_001.mcap", 2)
    write_steps(tmp_path / "ep_000.mcap", 3)
    (tmp_path / "notes.txt").write_text("not an episode")
    assert [p.name for p in episode_paths(tmp_path)] == ["ep_000.mcap", "ep_001.mcap"]
    assert [len(ep) for ep in read_episodes(tmp_path)] == [3, 2]


def test_exception_inside_with_leaves_a_readable_incomplete_file(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    with pytest.raises(RuntimeError, match="robot fault"), EpisodeWriter(path, make_meta()) as w:
        for i in range(3):
            w.add_step(T0 + i * DT, smooth_image(i), np.zeros(4), np.zeros(4))
        raise RuntimeError("robot fault")
    ep = read_episode(path)  # no recover needed: the file was closed cleanly
    assert len(ep) == 3 and ep.complete is False and ep.meta.success is None and ep.problems == []


def _bad_steps():
    ok = dict(image=smooth_image(0), proprio=np.zeros(4), action=np.zeros(4))
    yield "float image", [dict(ok, image=smooth_image(0).astype(np.float32))], "uint8"
    yield "grey image", [dict(ok, image=smooth_image(0)[..., 0])], r"\(H, W, 3\)"
    yield "size change", [ok, dict(ok, image=np.zeros((H + 2, W, 3), np.uint8))], "size changed"
    yield "NaN action", [dict(ok, action=np.array([0, np.nan, 0, 0]))], "NaN"
    yield "NaN proprio", [dict(ok, proprio=np.array([np.nan, 0, 0, 0]))], "NaN"
    yield "action size change", [ok, dict(ok, action=np.zeros(5))], "keep it fixed"
    yield "bad quaternion", [dict(ok, tcp_pose=np.zeros(7))], "unit quaternion"


@pytest.mark.parametrize(("steps", "match"), [s[1:] for s in _bad_steps()], ids=[s[0] for s in _bad_steps()])
def test_bad_input_is_refused_and_leaves_no_partial_step(tmp_path: Path, steps: list[dict], match: str) -> None:
    path = tmp_path / "ep.mcap"
    *good, bad = steps
    with EpisodeWriter(path, make_meta()) as w:
        for i, step in enumerate(good):
            w.add_step(T0 + i * DT, **step)
        with pytest.raises(EpisodeError, match=match):
            w.add_step(T0 + len(good) * DT, **bad)
        # The writer is still usable, and the refused step left nothing behind.
        w.add_step(T0 + (len(good) + 1) * DT, smooth_image(1), np.zeros(4), np.zeros(4))
    ep = read_episode(path)
    assert len(ep) == len(good) + 1 == w.num_steps
    assert ep.tcp_pose is None


def test_timestamps_must_not_decrease_and_be_int_ns(tmp_path: Path) -> None:
    with EpisodeWriter(tmp_path / "ep.mcap", make_meta()) as w:
        w.add_step(T0, smooth_image(0), np.zeros(4), np.zeros(4))
        with pytest.raises(EpisodeError, match="earlier than the previous"):
            w.add_step(T0 - 1, smooth_image(1), np.zeros(4), np.zeros(4))
        with pytest.raises(EpisodeError, match="seconds"):
            w.add_step(5.1, smooth_image(1), np.zeros(4), np.zeros(4))
        assert w.num_steps == 1


def test_writer_refuses_overwrite_and_writes_after_close(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    write_steps(path, 2)
    with pytest.raises(EpisodeError, match="already exists"):
        EpisodeWriter(path, make_meta())
    w = EpisodeWriter(path, make_meta(), overwrite=True)
    assert w.close() == path
    with pytest.raises(EpisodeError, match="closed"):
        w.write_action(T0, np.zeros(4))
    with pytest.raises(EpisodeError, match="no camera frames"):
        read_episode(path)


def test_rate_mismatch_is_flagged(tmp_path: Path) -> None:
    path = tmp_path / "slow.mcap"
    with EpisodeWriter(path, make_meta(rate_hz=10.0)) as w:
        for i in range(5):
            w.add_step(T0 + i * 1_000_000_000 // 6, smooth_image(i), np.zeros(4), np.zeros(4))
    ep = read_episode(path)
    assert "recorded at 6.0 Hz, declared 10 Hz" in ep.problems
    write_steps(tmp_path / "ok.mcap", 5)
    assert read_episode(tmp_path / "ok.mcap").problems == []


def test_multi_rate_streams_align_to_frames(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    with EpisodeWriter(path, make_meta()) as w:
        w.write_action(T0 + 10, [1, 0, 0, 0])  # after the first frame: used for it as there is none before
        w.write_proprio(T0 + 10, [1, 0, 0, 0])
        for i in range(3):
            w.write_image(T0 + i * DT, smooth_image(i))
            for k in range(10):  # joints at 100 Hz
                w.write_joints(T0 + i * DT + k * DT // 10, np.full(6, 10 * i + k, np.float32))
            w.write_action(T0 + i * DT + DT // 2, [2 + i, 0, 0, 0])
            w.write_proprio(T0 + i * DT + DT // 2, [2 + i, 0, 0, 0])
    ep = read_episode(path)
    # a command belongs to the frame it followed (the first one after it); measurements are the latest before
    np.testing.assert_array_equal(ep.actions[:, 0], [1, 3, 4])
    np.testing.assert_array_equal(ep.proprio[:, 0], [1, 2, 3])
    np.testing.assert_array_equal(ep.joints[:, 0], [0, 10, 20])  # the one stamped with the frame
    assert ep.joint_velocities is None


def test_meta_record_round_trip() -> None:
    meta = make_meta(factors={"light": np.float32(0.5), "pos": np.array([1, 2])}, success=False)
    rec = meta.to_record()
    assert all(isinstance(v, str) for v in rec.values())
    back = EpisodeMeta.from_record({**rec, "future_field": '"x"'})
    assert back.factors == {"light": 0.5, "pos": [1, 2]} and back.success is False
    assert back.extra == {"future_field": "x"}
    with pytest.raises(EpisodeError, match="factors"):
        make_meta(factors={"bad": float("nan")}).to_record()
    with pytest.raises(EpisodeError, match="lacks task"):
        EpisodeMeta.from_record({"robot": '"xarm6"'})


def test_the_split_modules_names_are_importable_from_fame_data_episode_as_before():
    import fame.data.episode as episode
    from fame.data import episode_reader, episode_schema, episode_writer

    for name in episode.__all__:
        assert hasattr(episode, name), name
    assert episode.EpisodeMeta is episode_schema.EpisodeMeta and episode.TCP_FRAME == episode_schema.TCP_FRAME
    assert episode.EpisodeWriter is episode_writer.EpisodeWriter
    assert episode.read_episode is episode_reader.read_episode and episode.Episode is episode_reader.Episode
