"""The episode reader: files into arrays aligned to the camera frames, and what a truncated file still holds."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from fame.contracts import CONTRACT_VERSION, upgrade_proprio
from fame.data.episode_schema import (
    ACTION_TOPIC,
    GATE_TOPIC,
    IMAGE_TOPIC,
    JOINTS_TOPIC,
    META_NAME,
    PROPRIO_TOPIC,
    PROTOBUF_SCHEMAS,
    STATE_TOPIC,
    TCP_TOPIC,
    EpisodeMeta,
)
from fame.data.frames import decode_jpeg
from fame.errors import EpisodeError

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_PICKLE_PROTOCOL_BYTE = 0x80


@dataclass
class Episode:
    """One episode as arrays, aligned to the camera frames (T of them)."""

    path: Path
    meta: EpisodeMeta
    images: np.ndarray  # (T, H, W, 3) uint8 RGB; (T, 0, 0, 3) when read with decode_images=False
    proprio: np.ndarray  # (T, 4) float32
    actions: np.ndarray  # (T, A) float32
    timestamps: np.ndarray  # (T,) int64 ns, the camera frames' stamps
    joints: np.ndarray | None  # (T, J) float32
    tcp_pose: np.ndarray | None  # (T, 7) float32, xyz + quaternion xyzw
    gate_weights: np.ndarray | None  # (T, K) float32
    complete: bool
    problems: list[str]  # what the reader noticed (truncation, rate gaps); empty for a clean file
    joint_velocities: np.ndarray | None = None  # (T, J) float32, when every joint message carried them
    joint_names: list[str] = field(default_factory=list)
    jpeg: list[bytes] | None = None  # the T encoded frames, only when read with decode_images=False
    state: np.ndarray | None = None  # (T, S) float32, the simulator's privileged state, when it was recorded

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])


def _recover_hint(path: Path) -> str:
    return f"pass recover=True to read_episode (or --recover on the CLI) to keep the intact prefix of {path}"


def _scan(
    path: Path, recover: bool
) -> tuple[dict[int, Schema], dict[int, Channel], list[Message], list[Metadata], str | None]:
    """Read records in streaming order until the footer or, with recover, the first broken record.

    Returns schemas, channels, messages, `episode` metadata records, and why reading stopped early (None if it did
    not). Streaming, not seeking, because a cut file has no summary to seek with.
    """
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(len(_MCAP_MAGIC))
        if head != _MCAP_MAGIC:
            if not head:
                raise EpisodeError(f"{path} is empty; it holds no episode")
            hint = " and looks like a pickle, which the kit never loads" if head[0] == _PICKLE_PROTOCOL_BYTE else ""
            raise EpisodeError(
                f"{path} is not an MCAP file (it starts with {head!r}{hint}); episodes are MCAP files written by "
                "fame.data.episode.EpisodeWriter"
            )
        f.seek(0)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        messages: list[Message] = []
        metas: list[Metadata] = []
        broken: str | None = None
        reader = StreamReader(f, validate_crcs=True, record_size_limit=size)
        try:
            for record in reader.records:
                if isinstance(record, Message):
                    messages.append(record)
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata) and record.name == META_NAME:
                    metas.append(record)
                elif isinstance(record, Footer):
                    break
        # Any failure while parsing untrusted bytes (short read, bad length, CRC, zstd, UTF-8) means "corrupt here".
        except Exception as e:
            reason = "the file ends mid-record" if isinstance(e, EndOfFile) else f"{type(e).__name__}: {e}"
            broken = f"{reason}, near byte {f.tell()} of {size}"
            if not recover:
                raise EpisodeError(f"{path} is truncated or corrupt ({broken}); {_recover_hint(path)}") from e
    return schemas, channels, messages, metas, broken


def _aligned(frame_t: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """For each frame, the latest value stamped <= the frame's stamp, else the first one after it."""
    idx = np.searchsorted(t, frame_t, side="right") - 1
    return values[np.clip(idx, 0, len(t) - 1)]


def _following(frame_t: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """For each frame, the first value stamped in [frame, next frame), else the latest before the frame.

    Commands (actions, gate weights) are computed from a frame and logged just after it: taking the latest one
    before the frame would pair each observation with the previous step's command.
    """
    idx = np.searchsorted(t, frame_t, side="left")
    upper = np.append(frame_t[1:], np.iinfo(np.int64).max)
    inside = (idx < len(t)) & (t[np.clip(idx, 0, len(t) - 1)] < upper)
    idx = np.where(inside, idx, idx - 1)
    return values[np.clip(idx, 0, len(t) - 1)]


def _stack(path: Path, topic: str, rows: list[list[float]]) -> np.ndarray:
    sizes = {len(r) for r in rows}
    if len(sizes) != 1:
        raise EpisodeError(f"{path}: {topic} messages have different sizes {sorted(sizes)}; the file is inconsistent")
    return np.asarray(rows, dtype=np.float32)


def _joint_arrays(
    path: Path, messages: list[Message], frame_t: np.ndarray
) -> tuple[np.ndarray | None, np.ndarray | None, list[str]]:
    """JointStates messages -> positions (T, J) and velocities (T, J) (when every message has them), per frame."""
    if not messages:
        return None, None, []
    q_rows, dq_rows, has_dq, names = [], [], True, []
    for m in messages:
        js = JointStates()
        js.ParseFromString(m.data)
        names = names or [j.name for j in js.joints]
        q_rows.append([j.position for j in js.joints])
        dq_rows.append([j.velocity for j in js.joints])
        has_dq = has_dq and all(j.HasField("velocity") for j in js.joints)
    t = np.asarray([m.log_time for m in messages], dtype=np.int64)
    joints = _aligned(frame_t, t, _stack(path, JOINTS_TOPIC, q_rows))
    return joints, (_aligned(frame_t, t, _stack(path, JOINTS_TOPIC, dq_rows)) if has_dq else None), names


def _tcp_array(messages: list[Message], frame_t: np.ndarray) -> np.ndarray | None:
    """PoseInFrame messages -> poses (T, 7) xyz + quaternion xyzw, per frame."""
    if not messages:
        return None
    rows = []
    for m in messages:
        pm = PoseInFrame()
        pm.ParseFromString(m.data)
        p, o = pm.pose.position, pm.pose.orientation
        rows.append([p.x, p.y, p.z, o.x, o.y, o.z, o.w])
    t = np.asarray([m.log_time for m in messages], dtype=np.int64)
    return _aligned(frame_t, t, np.asarray(rows, dtype=np.float32))


def read_episode(path: str | Path, *, recover: bool = False, decode_images: bool = True) -> Episode:
    """Read one episode file into arrays aligned to its camera frames.

    A truncated or corrupt file raises EpisodeError unless recover=True, which keeps the whole steps before the
    first broken record and says so in `problems`.
    """
    path = Path(path)
    if not path.is_file():
        what = "is a folder; use read_episodes" if path.is_dir() else "does not exist"
        raise EpisodeError(f"episode file {path} {what}")
    schemas, channels, messages, metas, broken = _scan(path, recover)
    if not metas:
        raise EpisodeError(f"{path} has no '{META_NAME}' metadata record; it was not written by fame-kit")
    meta = EpisodeMeta.from_record(dict(metas[-1].metadata))  # the last intact one is the final word

    by_topic: dict[str, list[Message]] = {}
    for m in messages:
        ch = channels.get(m.channel_id)
        if ch is not None:
            by_topic.setdefault(ch.topic, []).append(m)
    for topic in by_topic:
        by_topic[topic].sort(key=lambda m: m.log_time)  # stable: equal stamps keep file order
    for topic, cls in PROTOBUF_SCHEMAS.items():
        if topic in by_topic:
            ch = next(c for c in channels.values() if c.topic == topic)
            name = schemas[ch.schema_id].name if ch.schema_id in schemas else "(none)"
            if name != cls.DESCRIPTOR.full_name:
                raise EpisodeError(f"{path}: {topic} has schema {name}, expected {cls.DESCRIPTOR.full_name}")

    def stamps(topic: str) -> np.ndarray:
        return np.asarray([m.log_time for m in by_topic.get(topic, [])], dtype=np.int64)

    def json_rows(topic: str) -> list[list[float]]:
        try:
            return [json.loads(m.data)["values"] for m in by_topic[topic]]
        except (ValueError, KeyError, TypeError) as e:
            raise EpisodeError(f"{path}: a {topic} message is not the kit's JSON ({e})") from e

    frame_t = stamps(IMAGE_TOPIC)
    problems: list[str] = []
    if len(frame_t) == 0 and not broken:
        raise EpisodeError(f"{path} has no camera frames ({IMAGE_TOPIC}); there is nothing to read")
    for topic, name in ((ACTION_TOPIC, "actions"), (PROPRIO_TOPIC, "proprio")):
        if topic not in by_topic and not (recover and broken):
            raise EpisodeError(f"{path} has {len(frame_t)} camera frames but no {name} ({topic}); it is not an episode")
    if broken:
        # Whole steps only: a frame whose action or proprio may have been lost in the cut is dropped.
        last_ok = min(stamps(t)[-1] if t in by_topic else -1 for t in (ACTION_TOPIC, PROPRIO_TOPIC))
        keep = int(np.searchsorted(frame_t, last_ok, side="right"))
        problems.append(f"truncated after {keep} frames ({broken})")
        frame_t = frame_t[:keep]
    n = len(frame_t)
    if n == 0:
        why = "no intact camera frame with its action and proprio" if broken else "no camera frames"
        raise EpisodeError(f"{path} has {why} ({IMAGE_TOPIC}); there is nothing to read")

    # Images.
    frames = []
    for m in by_topic[IMAGE_TOPIC][:n]:
        msg = CompressedImage()
        msg.ParseFromString(m.data)
        frames.append(msg.data)
    if decode_images:
        try:
            decoded = [decode_jpeg(d) for d in frames]
        except EpisodeError as e:
            raise EpisodeError(f"{path}: {e}") from e
        shapes = {im.shape for im in decoded}
        if len(shapes) != 1:
            raise EpisodeError(f"{path}: camera frames have different sizes {sorted(shapes)}")
        images = np.stack(decoded)
    else:
        images = np.zeros((n, 0, 0, 3), dtype=np.uint8)

    def aligned_json(topic: str, command: bool) -> np.ndarray | None:
        if topic not in by_topic:
            return None
        align = _following if command else _aligned
        return align(frame_t, stamps(topic), _stack(path, topic, json_rows(topic)))

    actions, gate = aligned_json(ACTION_TOPIC, True), aligned_json(GATE_TOPIC, True)
    proprio = aligned_json(PROPRIO_TOPIC, False)
    state = aligned_json(STATE_TOPIC, False)
    proprio, converted = upgrade_proprio(proprio, meta.contract, meta.robot)
    if converted:
        problems.append(converted)
        meta = dataclasses.replace(meta, contract=CONTRACT_VERSION)

    joints, joint_vel, joint_names = _joint_arrays(path, by_topic.get(JOINTS_TOPIC, []), frame_t)
    tcp = _tcp_array(by_topic.get(TCP_TOPIC, []), frame_t)
    problems += _timing_problems(frame_t, meta.rate_hz)
    complete = bool(meta.complete) and broken is None
    return Episode(
        path=path,
        meta=dataclasses.replace(meta, complete=complete),
        images=images,
        proprio=proprio,
        actions=actions,
        timestamps=frame_t,
        joints=joints,
        tcp_pose=tcp,
        gate_weights=gate,
        complete=complete,
        problems=problems,
        joint_velocities=joint_vel,
        joint_names=joint_names,
        jpeg=None if decode_images else frames,
        state=state,
    )


def _timing_problems(frame_t: np.ndarray, rate_hz: float) -> list[str]:
    """Flag a recording rate that disagrees with the declared one, and long gaps between frames."""
    if len(frame_t) < 2:
        return []
    dt = np.diff(frame_t).astype(np.float64)
    median = float(np.median(dt))
    if median <= 0:
        return [f"frame stamps do not advance (median interval {median:.0f} ns)"]
    problems = []
    recorded_hz = 1e9 / median
    if abs(recorded_hz - rate_hz) > 0.2 * rate_hz:
        problems.append(f"recorded at {recorded_hz:.1f} Hz, declared {rate_hz:g} Hz")
    gaps = np.flatnonzero(dt > 3 * median)
    if gaps.size:
        worst = int(gaps[np.argmax(dt[gaps])])
        problems.append(
            f"{gaps.size} gap(s) longer than 3 frame intervals (longest {dt[worst] / 1e9:.3g} s, after frame {worst})"
        )
    return problems


def episode_paths(folder: str | Path) -> list[Path]:
    """The folder's *.mcap files, sorted by name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise EpisodeError(f"episode folder {folder} does not exist or is not a folder")
    return sorted(p for p in folder.glob("*.mcap") if p.is_file())


def read_episodes(folder: str | Path, *, recover: bool = False) -> list[Episode]:
    """Every episode in a folder, sorted by file name."""
    paths = episode_paths(folder)
    if not paths:
        raise EpisodeError(f"no episode files (*.mcap) in {folder}; record some or point at the right folder")
    return [read_episode(p, recover=recover) for p in paths]
