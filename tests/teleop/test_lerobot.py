"""LeRobot v3.0 export and import: the format as lerobot 0.4.4 writes and reads it, the round trip, the maps."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fame.data.episode import read_episodes
from fame.errors import InteropError
from teleop.cli import main
from teleop.lerobot import format as fmt
from teleop.lerobot.export import ExportConfig, export_lerobot
from teleop.lerobot.importer import ImportConfig, import_lerobot
from teleop.lerobot.video import decode, probe
from teleop.twin import record_scripted

KEY = "observation.images.realsense"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two scripted pick-and-place episodes on the mock at 64x48, the table texture varied (a factor to carry)."""
    out = tmp_path_factory.mktemp("lerobot") / "demos"
    record_scripted(out, 2, vary=("table_texture",), seed=3, size=(64, 48))
    return out, read_episodes(out)


@pytest.fixture(scope="module")
def exported(recorded, tmp_path_factory):
    root = tmp_path_factory.mktemp("lerobot") / "dataset"
    export_lerobot(recorded[0], root, ExportConfig(progress=False))
    return root


def test_the_export_is_lerobots_v3_layout_schema_and_statistics(recorded, exported):
    _, eps = recorded
    lengths = [len(e) for e in eps]
    info = json.loads((exported / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["robot_type"] == "mock-xarm6"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (2, sum(lengths), 1)
    assert info["splits"] == {"train": "0:2"} and info["chunks_size"] == 1000
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = info["features"]
    assert feats[KEY]["shape"] == [48, 64, 3] and feats[KEY]["names"] == ["height", "width", "channels"]
    assert (
        feats[KEY]["info"] | {"video.codec": "av1", "video.pix_fmt": "yuv420p", "video.fps": 10} == feats[KEY]["info"]
    )
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[k] == {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}

    # The data parquet: one column per non-video feature, typed as LeRobot's writer types them.
    data = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    assert data.column_names == [k for k, f in feats.items() if f["dtype"] != "video"]
    for k in ("observation.state", "action"):  # what lerobot's writer gives: fixed-size float32 lists
        typ = data.schema.field(k).type
        assert pa.types.is_fixed_size_list(typ) and typ.list_size == 4 and typ.value_type == pa.float32()
    assert str(data.schema.field("timestamp").type) == "float" and str(data.schema.field("index").type) == "int64"
    hf = json.loads(data.schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.state"] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 4, "_type": "List"}
    assert hf["timestamp"] == {"dtype": "float32", "_type": "Value"}
    cols = data.to_pydict()
    assert cols["index"] == list(range(sum(lengths)))
    assert np.allclose(cols["timestamp"], np.asarray(cols["frame_index"]) / 10.0)  # frame i at i / fps
    assert np.array_equal(np.asarray(cols["action"], np.float32), np.concatenate([e.actions for e in eps]))

    # The episodes table points each episode at its rows and its stretch of the video, and carries its factors.
    episodes = pq.read_table(exported / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    ends = np.cumsum(lengths)
    for ep, e, end, n in zip(episodes, eps, ends, lengths, strict=True):
        assert (ep["dataset_from_index"], ep["dataset_to_index"], ep["length"]) == (end - n, end, n)
        assert ep[f"videos/{KEY}/from_timestamp"] == pytest.approx((end - n) / 10)
        assert ep[f"videos/{KEY}/to_timestamp"] == pytest.approx(end / 10)
        assert ep["tasks"] == [e.meta.task] and json.loads(ep["fame/factors"]) == e.meta.factors
        assert "table_texture" in e.meta.factors
    tasks = pq.read_table(exported / "meta/tasks.parquet")  # pandas' layout: the text is the index
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert tasks.column("__index_level_0__").to_pylist() == [eps[0].meta.task]

    stats = json.loads((exported / "meta/stats.json").read_text())
    st = stats["observation.state"]
    assert set(st) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    proprio = np.concatenate([e.proprio for e in eps]).astype(np.float64)
    assert np.allclose(st["mean"], proprio.mean(0)) and st["count"] == [sum(lengths)]
    assert np.asarray(stats[KEY]["mean"]).shape == (3, 1, 1) and 0 < np.min(stats[KEY]["mean"]) < 1

    video = exported / f"videos/{KEY}/chunk-000/file-000.mp4"
    assert probe(video) | {"frames": sum(lengths), "codec": "av1", "fps": 10.0} == probe(video)
    images, times = decode(video, (ends[0]) / 10, ends[1] / 10)  # the second episode's stretch
    assert len(images) == lengths[1] and times[0] == pytest.approx(ends[0] / 10)


def test_importing_the_export_gives_back_the_episodes(recorded, exported, tmp_path):
    _, eps = recorded
    result = import_lerobot(exported, tmp_path / "back", ImportConfig(progress=False))
    assert result.mapping == "kit" and result.episodes == 2
    back = read_episodes(tmp_path / "back")
    for a, b in zip(eps, back, strict=True):
        assert a.images.shape == b.images.shape
        assert np.abs(a.images.astype(int) - b.images).mean() < 8  # AV1 at LeRobot's settings, then JPEG again
        for name in ("actions", "proprio", "timestamps", "joints", "tcp_pose"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert b.meta == a.meta  # task, robot, rate, camera, factors, success, calibration, contract, ...


def test_a_lower_fps_keeps_every_nth_frame_and_adds_up_the_actions(recorded, tmp_path, capsys):
    _, eps = recorded
    assert main(["export", "--format", "lerobot", str(recorded[0]), str(tmp_path / "5hz"), "--fps", "5",
                 "--codec", "libx264"]) == 0  # fmt: skip
    assert "at 5 fps" in capsys.readouterr().out
    data = pq.read_table(tmp_path / "5hz/data/chunk-000/file-000.parquet").to_pydict()
    first = np.asarray(data["action"], np.float32)[np.asarray(data["episode_index"]) == 0]
    a = eps[0].actions
    assert len(first) == (len(a) + 1) // 2
    assert np.allclose(first[0, :3], a[0, :3] + a[1, :3]) and first[0, 3] == a[1, 3]  # deltas add, gripper: last
    back = read_episodes(import_lerobot(tmp_path / "5hz", tmp_path / "5hz_back", ImportConfig(progress=False)).out)
    assert back[0].meta.rate_hz == 5.0 and back[0].meta.extra["recorded_rate_hz"] == 10.0  # replays at its rate
    assert np.array_equal(back[0].actions, first) and len(back[0]) == len(first)
    assert main(["export", "--format", "lerobot", str(recorded[0]), str(tmp_path / "3hz"), "--fps", "3"]) == 2
    assert "does not divide the recording rate 10 Hz" in capsys.readouterr().err
    assert not (tmp_path / "3hz").exists()


def _as_ufactory_joint_space(exported, out):
    """The export rewritten as UFACTORY's LeRobot plugin records an xArm6 in joint space: state and action are
    J1.pos..J6.pos (rad) and gripper.pos (0 open .. 1 closed); the action is the next frame's joints."""
    import shutil

    shutil.copytree(exported, out)
    path = out / "data/chunk-000/file-000.parquet"
    t = pq.read_table(path).to_pydict()
    q = np.asarray(t["observation.joints"], np.float32)
    # gripper.pos = (800 - pos) / 800 in the xArm Gripper's 0.1 mm units; the kit reads 80 mm as 0.80
    closure = 1.0 - np.asarray(t["observation.state"], np.float32)[:, 3:4] / 0.8
    state = np.hstack([q, closure])
    ep = np.asarray(t["episode_index"])
    nxt = np.minimum(np.arange(len(ep)) + 1, len(ep) - 1)
    nxt = np.where(ep[nxt] == ep, nxt, np.arange(len(ep)))  # an episode's last action holds its last pose
    grip = (np.asarray(t["action"], np.float32)[:, 3:4] + 1) / 2
    action = np.hstack([q[nxt], grip])
    names = [f"J{i}.pos" for i in range(1, 7)] + ["gripper.pos"]
    seven = pa.list_(pa.float32(), 7)
    cols = {"observation.state": pa.array(state.tolist(), seven), "action": pa.array(action.tolist(), seven)}
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        cols[k] = pa.array(t[k])
    pq.write_table(pa.table(cols), path)
    info = json.loads((out / "meta/info.json").read_text())
    feats = info["features"]
    for k in (fmt.JOINTS_KEY, fmt.TCP_KEY, fmt.STAMP_KEY):
        feats.pop(k)
    feats["observation.state"] = feats["action"] = {"dtype": "float32", "shape": [7], "names": names}
    info["robot_type"] = "UFACTORY Robot"
    (out / "meta/info.json").write_text(json.dumps(info))
    pq.write_table(pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").drop_columns(
        ["fame/episode", "fame/factors"]), out / "meta/episodes/chunk-000/file-000.parquet")  # fmt: skip
    return out


def test_a_joint_space_dataset_needs_a_map_and_is_read_through_the_kits_fk(recorded, exported, tmp_path, capsys):
    _, eps = recorded
    foreign = _as_ufactory_joint_space(exported, tmp_path / "ufactory")
    assert main(["import", "--format", "lerobot", str(foreign), str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err
    assert "--state-map" in err and "--action-map" in err and "J1.pos" in err
    assert not (tmp_path / "none").exists()
    with pytest.raises(InteropError, match="--state-map lacks gripper"):
        import_lerobot(foreign, tmp_path / "half", ImportConfig(state_map="position=fk(observation.state[0:6])",
                                                                action_map="ufactory-joint"))  # fmt: skip
    with pytest.raises(InteropError, match=r"fk\(\) takes the six xArm6 joint angles"):
        import_lerobot(foreign, tmp_path / "bad", ImportConfig(state_map="position=fk(observation.state[0:5]),"
                       "gripper=observation.state[6]@0:1", action_map="ufactory-joint", progress=False))  # fmt: skip

    cfg = ImportConfig(state_map="ufactory-joint", action_map="ufactory-joint", progress=False)
    import_lerobot(foreign, tmp_path / "mapped", cfg)
    back = read_episodes(tmp_path / "mapped")
    for a, b in zip(eps, back, strict=True):
        # The kit's xArm6 model gives the mock's TCP from the joints (to 1 mm: the two streams are sampled a
        # servo tick apart while the arm moves); the gripper's ends are the plugin's.
        assert np.abs(b.proprio[:, :3] - a.proprio[:, :3]).max() < 1e-3
        assert np.allclose(b.proprio[:, 3], a.proprio[:, 3], atol=1e-6)
        assert np.allclose(b.actions[:-1, :3], np.diff(b.proprio[:, :3], axis=0), atol=1e-5)
        assert np.allclose(b.actions[:, 3], a.actions[:, 3], atol=1e-6)
        assert b.meta.robot == "UFACTORY Robot" and b.meta.extra["source"]["format"] == "lerobot v3.0"
        assert np.allclose(b.joints, a.joints, atol=1e-6)  # the joints FK read are kept


def test_other_versions_are_refused_with_what_to_do(exported, tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(exported, old)
    info = json.loads((old / "meta/info.json").read_text())
    (old / "meta/info.json").write_text(json.dumps(info | {"codebase_version": "v2.1"}))
    with pytest.raises(InteropError, match="convert_dataset_v21_to_v30"):
        import_lerobot(old, tmp_path / "out")


def test_image_statistics_from_value_counts_equal_numpys_over_the_pixels():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (7, 5, 9, 3), dtype=np.uint8)
    images[..., 2] = np.clip(images[..., 2], 40, 200)
    stats = fmt.image_stats(fmt.image_histogram(images), len(images))
    flat = images.reshape(-1, 3).astype(np.float64) / 255
    for name, want in [("min", flat.min(0)), ("max", flat.max(0)), ("mean", flat.mean(0)), ("std", flat.std(0))] + [
        (f"q{round(q * 100):02d}", np.quantile(flat, q, axis=0)) for q in fmt.QUANTILES
    ]:
        assert stats[name].shape == (3, 1, 1) and np.allclose(stats[name].ravel(), want), name


def _synthetic_run_log(path, n=9, size=(32, 24), brightness=0):
    """A deployed-run-like episode the kit's writer makes: 5-D actions (yaw), gate weights, joints with
    velocities, every frame a different brightness so that a frame off by one shows."""
    from fame.data.episode import EpisodeMeta, EpisodeWriter

    meta = EpisodeMeta(task="reach", robot="mock-xarm6", factors={"lighting": {"intensity": 0.4}})
    with EpisodeWriter(path, meta) as w:
        for i in range(n):
            img = np.full((size[1], size[0], 3), brightness + 25 * i, np.uint8)
            proprio, action = np.array([0.3, 0.01 * i, 0.2, 0.5]), np.array([0.01, 0, -0.01, 1, 0.1 * i])
            gates = np.array([0.2, 0.8 - 0.01 * i, 0.01 * i])
            w.add_step(int(i * 1e8) + 7, img, proprio, action, joints=np.full(6, 0.1 * i),
                       joint_velocities=np.full(6, -0.2 * i), gate_weights=gates)  # fmt: skip
        w.close(success=False)


def test_every_stream_and_frame_comes_back_in_its_place(tmp_path):
    _synthetic_run_log(tmp_path / "eps/episode_0000.mcap")
    _synthetic_run_log(tmp_path / "eps/episode_0001.mcap", n=1)  # a one-frame episode
    export_lerobot(tmp_path / "eps", tmp_path / "ds", ExportConfig(progress=False))
    feats = json.loads((tmp_path / "ds/meta/info.json").read_text())["features"]
    assert feats["action"]["names"][-1] == "ee_dyaw_rad" and feats["fame.gate_weights"]["shape"] == [3]
    import_lerobot(tmp_path / "ds", tmp_path / "back", ImportConfig(progress=False))
    for a, b in zip(read_episodes(tmp_path / "eps"), read_episodes(tmp_path / "back"), strict=True):
        means = b.images.reshape(len(b), -1).mean(1)
        assert np.abs(means - 25 * np.arange(len(a))).max() < 3  # each frame where it was, none shifted
        for name in ("actions", "proprio", "timestamps", "joints", "joint_velocities", "gate_weights"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert b.meta == a.meta and b.meta.success is False


def test_an_export_never_replaces_its_input_or_a_foreign_folder_and_leaves_nothing_when_it_fails(recorded, tmp_path):
    import shutil

    src = tmp_path / "eps"
    shutil.copytree(recorded[0], src)
    for out in (src, src / "inner", tmp_path):
        with pytest.raises(InteropError, match="overlaps the input"):
            export_lerobot(src, out, ExportConfig(overwrite=True, progress=False))
    assert len(list(src.glob("*.mcap"))) == 2
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes/todo.txt").write_text("mine")
    with pytest.raises(InteropError, match="replaces only a LeRobot dataset"):
        export_lerobot(src, tmp_path / "notes", ExportConfig(overwrite=True, progress=False))
    assert (tmp_path / "notes/todo.txt").read_text() == "mine"
    # A second episode of another frame size stops the export after the first was encoded: nothing is left.
    from fame.data.episode import EpisodeMeta, EpisodeWriter

    with EpisodeWriter(src / "episode_0002.mcap", EpisodeMeta(task="t", robot="mock-xarm6", camera="realsense")) as w:
        w.add_step(0, np.zeros((24, 32, 3), np.uint8), np.zeros(4), np.zeros(4))
    with pytest.raises(InteropError, match="a LeRobot video key has one size"):
        export_lerobot(src, tmp_path / "ds", ExportConfig(progress=False))
    assert not (tmp_path / "ds").exists() and not (tmp_path / "ds.partial").exists()


@pytest.mark.parametrize(
    "state_map, message",
    [
        ("position=observation.state[0:3]*1.2.3,gripper=observation.state[6]@0:1", "is not a number"),
        ("position=observation.state[0:3],gripper=observation.state[6]@0:1e", "is not a number"),
        ("position=observation.state[0:3],position=observation.state[0:3],gripper=observation.state[6]@0:1", "twice"),
        ("ufactory", "nor a preset"),
        ("position=observation.state[0:3],gripper=observation.state[6]", "OPEN:CLOSED"),
    ],
)
def test_a_malformed_map_is_refused_with_what_is_wrong(state_map, message):
    from teleop.lerobot.mapping import parse_state_map

    with pytest.raises(InteropError, match=message):
        parse_state_map(state_map)


def test_past_the_size_limits_each_episode_opens_new_files_and_still_comes_back(tmp_path, monkeypatch):
    monkeypatch.setattr(fmt, "DATA_FILE_MB", 0)  # every episode passes the limits: a new data and video file each
    monkeypatch.setattr(fmt, "VIDEO_FILE_MB", 0)
    for i in range(3):
        _synthetic_run_log(tmp_path / f"eps/episode_{i:04d}.mcap", n=4 + i, brightness=10 * i)
    export_lerobot(tmp_path / "eps", tmp_path / "ds", ExportConfig(progress=False))
    assert len(list((tmp_path / "ds/data/chunk-000").glob("*.parquet"))) == 3
    episodes = pq.read_table(tmp_path / "ds/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [e["data/file_index"] for e in episodes] == [0, 1, 2]
    assert [e[f"videos/{KEY.replace('realsense', 'camera')}/from_timestamp"] for e in episodes] == [0.0, 0.0, 0.0]
    import_lerobot(tmp_path / "ds", tmp_path / "back", ImportConfig(progress=False))
    for a, b in zip(read_episodes(tmp_path / "eps"), read_episodes(tmp_path / "back"), strict=True):
        assert len(a) == len(b) and np.array_equal(a.actions, b.actions)
        assert np.abs(b.images.reshape(len(b), -1).mean(1) - a.images.reshape(len(a), -1).mean(1)).max() < 3


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A three-frame LeRobot dataset (the kit's export of one synthetic run log): what the refusals below garble."""
    root = tmp_path_factory.mktemp("tiny")
    _synthetic_run_log(root / "eps/episode_0000.mcap", n=3, size=(16, 12))
    export_lerobot(root / "eps", root / "ds", ExportConfig(progress=False, codec="libx264"))
    return root / "ds"


def _garbled(tiny, tmp_path, name, change):
    """A copy of `tiny` with meta/`name` (JSON) changed by `change`."""
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(tiny, ds)
    doc = json.loads((ds / "meta" / name).read_text())
    change(doc)
    (ds / "meta" / name).write_text(json.dumps(doc))
    return ds


def _refused(ds, tmp_path, capsys):
    """`fame-teleop import --format lerobot DS OUT`'s stderr, having checked it exits 2 and writes nothing."""
    out = tmp_path / "out"
    assert main(["import", "--format", "lerobot", str(ds), str(out)]) == 2
    assert not out.exists() and not out.with_name("out.partial").exists()
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.splitlines()[-1].startswith("fame-teleop: error: ")  # after a progress bar
    return err


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d.update(features=7), "meta/info.json: features is 7 (a number), not an object of feature name"),
        (lambda d: d.update(features=[]), "meta/info.json: features is a list of 0 items, not an object"),
        (lambda d: d["features"].update(action=[4]), 'features["action"] is a list of 1 items, not an object with'),
        (lambda d: d["features"]["action"].update(shape="4"), 'features["action"]["shape"] is "4" (a string), not a'),
        (lambda d: d["features"]["action"].pop("dtype"), 'features["action"]["dtype"] is missing'),
        (lambda d: d.update(fps="10"), 'meta/info.json: fps is "10" (a string), not the frame rate in Hz'),
    ],
)
def test_a_malformed_info_json_is_refused_naming_the_key(tiny, tmp_path, capsys, change, message):
    err = _refused(_garbled(tiny, tmp_path, "info.json", change), tmp_path, capsys)
    assert message in err and "LeRobot v3.0's layout" in err


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda d: d.update({"observation.state": 7}), "stats.json: observation.state is 7 (a number), not an object"),
        (lambda d: d["action"].update(mean="x"), 'stats.json: action["mean"] is "x" (a string), not a number or a'),
        (lambda d: d["action"].update(std=[[1.0], []]), 'stats.json: action["std"] is a list of 2 items, not a number'),
    ],
)
def test_malformed_statistics_are_refused_naming_the_key(tiny, tmp_path, capsys, change, message):
    assert message in _refused(_garbled(tiny, tmp_path, "stats.json", change), tmp_path, capsys)


def test_an_episodes_table_without_a_column_is_refused_naming_the_file_and_the_column(tiny, tmp_path, capsys):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(tiny, ds)
    path = ds / "meta/episodes/chunk-000/file-000.parquet"
    column = f"videos/{KEY.replace('realsense', 'camera')}/from_timestamp"
    table = pq.read_table(path)
    assert column in table.column_names
    pq.write_table(table.drop_columns([column]), path)
    err = _refused(ds, tmp_path, capsys)
    assert f"{path} has no column {column!r} (where in the video the episode starts)" in err


def _rewritten(tiny, tmp_path, name, change):
    """A copy of `tiny` with the parquet file `name` rewritten by `change` (a pyarrow Table -> Table)."""
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(tiny, ds)
    pq.write_table(change(pq.read_table(ds / name)), ds / name)
    return ds


def _column(name, values, kind=None):
    """`change` for _rewritten: column `name` replaced by `values`."""
    return lambda t: t.set_column(t.column_names.index(name), name, pa.array(values, kind))


DATA, EPISODES = "data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet"
START = f"videos/{KEY.replace('realsense', 'camera')}/from_timestamp"
SHAPE = 'meta/info.json\'s features["action"]["shape"]'


@pytest.mark.parametrize(
    "name, change, message",
    [
        (DATA, _column("action", [["a"] * 5] * 3), "column 'action' holds list<element: string>, not numbers"),
        (DATA, _column("action", [[0.0] * 3] * 3), "'action' holds 3 numbers per row, not the 5 of " + SHAPE),
        (DATA, _column("action", [[0.0] * 5, [0.0] * 4, [0.0] * 5]), "'action' holds 4 to 5 numbers per row, not"),
        (DATA, _column("frame_index", [0, None, 2], pa.int64()), "'frame_index' has empty (null) cells"),
        (EPISODES, _column(START, ["0"]), f"column {START!r} holds string, not numbers"),
        (EPISODES, _column("tasks", [7]), "column 'tasks' holds int64, not lists of text"),
        ("meta/tasks.parquet", _column("task_index", ["0"]), "tasks.parquet: column 'task_index' holds string"),
    ],
)
def test_a_column_of_another_kind_is_refused_naming_the_file_and_the_column(tiny, tmp_path, capsys, name, change,
                                                                             message):  # fmt: skip
    err = _refused(_rewritten(tiny, tmp_path, name, change), tmp_path, capsys)
    assert f"{tmp_path / 'ds' / name}: " in err and message in err and "LeRobot v3.0's layout" in err


def test_a_missing_video_is_refused_naming_it(tiny, tmp_path, capsys):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(tiny, ds)
    (video,) = ds.glob("videos/*/chunk-000/file-000.mp4")
    video.unlink()
    assert f"episode 0's frames: {video}: cannot read it as a video" in _refused(ds, tmp_path, capsys)
