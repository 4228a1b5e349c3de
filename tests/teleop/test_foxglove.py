"""The Foxglove layout reads channels and entries that the kit's episodes really have."""

import json

import numpy as np
from mcap.reader import make_reader

from fame.data.episode import EpisodeMeta, EpisodeWriter
from teleop.cli import main
from teleop.foxglove import LAYOUT_FILE, layout, shipped_layout

EXPERTS = 2


def _deployed_run_log(path):
    """A `fame-deploy run`-like episode: every stream the kit writes, gate weights and chunk arrivals included."""
    with EpisodeWriter(path, EpisodeMeta(task="pick-place", robot="mock-xarm6")) as w:
        for i in range(5):
            t = int(i * 1e8)
            w.add_step(t, np.full((8, 8, 3), 40, np.uint8), np.array([0.3, 0.0, 0.2, 1.0]),
                       np.array([0.01, 0.0, -0.01, -1.0]), joints=np.zeros(6),
                       tcp_pose=np.array([0.3, 0, 0.2, 0, 0, 0, 1.0]), gate_weights=np.array([0.25, 0.75]))  # fmt: skip
            w.write_chunk(t, 30.0, 45.0)
        w.close(success=True)


def _panels_in(tree):
    if isinstance(tree, str):
        return [tree]
    return _panels_in(tree["first"]) + _panels_in(tree["second"])


def test_every_panel_reads_a_channel_and_entry_the_episode_has(tmp_path, capsys):
    _deployed_run_log(tmp_path / "episode_0000.mcap")
    assert main(["info", str(tmp_path), "--foxglove"]) == 0
    out = capsys.readouterr().out
    assert "Import from file" in out and str(tmp_path / LAYOUT_FILE) in out and "episode_0000.mcap" in out
    lay = json.loads((tmp_path / LAYOUT_FILE).read_text())
    assert sorted(_panels_in(lay["layout"])) == sorted(lay["configById"])  # each panel placed once, none missing

    with open(tmp_path / "episode_0000.mcap", "rb") as f:
        reader = make_reader(f)
        schemas = {c.topic: reader.get_summary().schemas[c.schema_id].name
                   for c in reader.get_summary().channels.values()}  # fmt: skip
        first = {}
        for schema, channel, message in reader.iter_messages():
            first.setdefault(channel.topic, (schema, message))

    plotted = 0
    for pid, cfg in lay["configById"].items():
        kind = pid.split("!")[0]
        if kind == "Image":
            assert schemas[cfg["imageMode"]["imageTopic"]] == "foxglove.CompressedImage"
        elif kind == "3D":
            (topic,) = cfg["topics"]
            assert schemas[topic] == "foxglove.PoseInFrame"
            from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

            assert PoseInFrame.FromString(first[topic][1].data).frame_id == cfg["followTf"]
        else:
            assert kind == "Plot"
            for series in cfg["paths"]:
                # Foxglove plots a channel without a ROS header only by its log time.
                assert series["timestampMethod"] == "receiveTime"
                topic, rest = series["value"].split(".", 1)
                values = json.loads(first[topic][1].data)["values"]
                index = rest.removeprefix("values[").removesuffix("]")
                if index == ":":
                    assert cfg["xAxisVal"] == "index"
                elif series["enabled"]:
                    assert int(index) < len(values), series
                    plotted += 1
    gate = lay["configById"]["Plot!fame-gate"]["paths"]
    assert [s["label"] for s in gate] == ["w_1", "w_2"]  # matched to this run's two experts
    assert plotted == 4 + 4 + EXPERTS + 2  # action, proprio, gate weights, chunk latency/age


def test_the_shipped_layout_is_the_generated_one():
    assert json.loads(shipped_layout().read_text()) == layout()
    assert len(layout(5, 5)["configById"]["Plot!fame-gate"]["paths"]) == 5
