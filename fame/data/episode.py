"""One MCAP file per episode: a writer that a control loop logs into, and a reader that turns files into arrays."""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

import fame
from fame.contracts import CONTRACT_VERSION, POLICY_RATE_HZ, upgrade_proprio
from fame.data.frames import JPEG_QUALITY, decode_jpeg, encode_jpeg
from fame.errors import EpisodeError

__all__ = [
    "ACTION_TOPIC",
    "CHUNK_TOPIC",
    "GATE_TOPIC",
    "IMAGE_TOPIC",
    "JOINTS_TOPIC",
    "META_NAME",
    "PROPRIO_TOPIC",
    "STATE_TOPIC",
    "TCP_TOPIC",
    "Episode",
    "EpisodeMeta",
    "EpisodeWriter",
    "decode_jpeg",
    "episode_paths",
    "read_episode",
    "read_episodes",
]

IMAGE_TOPIC = "/camera/image"
JOINTS_TOPIC = "/robot/joint_states"
TCP_TOPIC = "/robot/tcp_pose"
ACTION_TOPIC = "/fame/action"
PROPRIO_TOPIC = "/fame/proprio"
GATE_TOPIC = "/fame/gate_weights"
STATE_TOPIC = "/fame/state"  # the simulator's privileged state (mock, Meta-World): what a state policy observes
CHUNK_TOPIC = "/fame/chunks"  # a policy run's chunks, stamped when each arrived: [latency ms, observation age ms]
META_NAME = "episode"
TCP_FRAME = "base"

# Small chunks bound what a crash or a cut file loses: at most one chunk (~256 KiB, a few dozen 128x128 frames).
DEFAULT_CHUNK_SIZE = 256 * 1024
# zstd: JPEG payloads barely shrink, but the numeric channels do (~3x), it is always present (mcap depends on it),
# its cost is small next to JPEG encoding, and Foxglove reads it.
COMPRESSION = CompressionType.ZSTD

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_PICKLE_PROTOCOL_BYTE = 0x80
_PROTOBUF_SCHEMAS = {IMAGE_TOPIC: CompressedImage, JOINTS_TOPIC: JointStates, TCP_TOPIC: PoseInFrame}
_JSON_SCHEMA_NAMES = {
    ACTION_TOPIC: "fame.Action",
    PROPRIO_TOPIC: "fame.Proprio",
    GATE_TOPIC: "fame.GateWeights",
    CHUNK_TOPIC: "fame.Chunk",
    STATE_TOPIC: "fame.State",
}
_JSON_DESCRIPTIONS = {
    ACTION_TOPIC: "Commanded action: end-effector [dx, dy, dz] in metres per policy step in the base frame, "
    "gripper in [-1, 1] (-1 open, +1 closed), optional yaw.",
    PROPRIO_TOPIC: "Proprioception: end-effector position (3, metres, base frame) and gripper opening (1).",
    GATE_TOPIC: "Mixture-of-experts gate weights over the factor adapters, one per expert.",
    CHUNK_TOPIC: "An action chunk's arrival: inference latency (ms), then the age of its newest observation (ms).",
    STATE_TOPIC: "The simulator's privileged state at the frame (object poses, drawer, ...); its layout is named in "
    "the episode record's extra.state.",
}


def _json_schema(topic: str) -> bytes:
    """The jsonschema of a kit channel, so Foxglove can plot its fields."""
    schema = {
        "title": _JSON_SCHEMA_NAMES[topic],
        "description": _JSON_DESCRIPTIONS[topic],
        "type": "object",
        "properties": {
            # Foxglove recognises {sec, nsec} objects as time; timestamp_ns is the same stamp for plain readers.
            "timestamp": {
                "type": "object",
                "title": "time",
                "properties": {
                    "sec": {"type": "integer", "minimum": 0},
                    "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
                },
            },
            "timestamp_ns": {"type": "integer", "minimum": 0, "description": "monotonic clock, nanoseconds"},
            "values": {"type": "array", "items": {"type": "number"}},
        },
        "required": ["timestamp_ns", "values"],
    }
    return json.dumps(schema).encode()


def _file_descriptor_set(message_class: Any) -> bytes:
    """The protobuf schema of a message class with all its dependencies, as mcap_protobuf registers it."""
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(file_descriptor: Any) -> None:
        for dep in file_descriptor.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        file_descriptor.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()


def _json_default(value: Any) -> Any:
    """Let numpy scalars and arrays into metadata; anything else is a caller error."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


@dataclass
class EpisodeMeta:
    """What an episode is: stored as the MCAP metadata record `episode`, each value JSON-encoded."""

    task: str
    robot: str  # e.g. "synthetic", "metaworld", "mock-xarm6", "xarm6"
    rate_hz: float = POLICY_RATE_HZ
    camera: str = "camera"
    factors: dict[str, Any] = field(default_factory=dict)
    success: bool | None = None
    complete: bool = False
    calibration: dict[str, Any] | None = None
    kit_version: str = fame.__version__
    contract: int = CONTRACT_VERSION  # of fame.contracts (the units of proprio and actions) the file was written under
    extra: dict[str, Any] = field(default_factory=dict)

    def to_record(self) -> dict[str, str]:
        """MCAP metadata values must be strings: JSON-encode each field."""
        rec = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            try:
                rec[f.name] = json.dumps(value, default=_json_default, allow_nan=False)
            except (TypeError, ValueError) as e:
                raise EpisodeError(
                    f"episode metadata field {f.name!r} cannot be stored as JSON ({e}); "
                    "use str/int/float/bool/None, lists and dicts of them (no NaN)"
                ) from e
        return rec

    @classmethod
    def from_record(cls, rec: dict[str, str]) -> EpisodeMeta:
        """Inverse of to_record; keys a newer kit added land in `extra` rather than being dropped."""
        known = {f.name for f in dataclasses.fields(cls)}
        values: dict[str, Any] = {}
        extra: dict[str, Any] = {}
        for key, text in rec.items():
            try:
                value = json.loads(text)
            except json.JSONDecodeError as e:
                raise EpisodeError(f"episode metadata field {key!r} is not valid JSON: {text[:80]!r}") from e
            if key in known:
                values[key] = value
            else:
                extra[key] = value
        missing = [k for k in ("task", "robot") if k not in values]
        if missing:
            raise EpisodeError(f"episode metadata lacks {', '.join(missing)}; it was not written by fame-kit")
        values.setdefault("contract", 1)  # files from before the contract was recorded
        if not isinstance(values["contract"], int) or not 1 <= values["contract"] <= CONTRACT_VERSION:
            raise EpisodeError(
                f"episode contract {values['contract']!r} is not one this fame-kit reads (1..{CONTRACT_VERSION}): "
                "it was written by a newer kit; upgrade fame-kit to read it"
            )
        values["extra"] = {**(values.get("extra") or {}), **extra}
        return cls(**values)

    def validate(self) -> None:
        """Refuse metadata that would make the episode unusable later."""
        if not isinstance(self.task, str) or not self.task:
            raise EpisodeError(f"EpisodeMeta.task must be a non-empty string, got {self.task!r}")
        if not isinstance(self.robot, str) or not self.robot:
            raise EpisodeError(f"EpisodeMeta.robot must be a non-empty string, got {self.robot!r}")
        if isinstance(self.rate_hz, bool) or not (
            isinstance(self.rate_hz, numbers.Real) and 0 < self.rate_hz < math.inf
        ):
            raise EpisodeError(f"EpisodeMeta.rate_hz must be a positive number of Hz, got {self.rate_hz!r}")
        if not isinstance(self.factors, dict):
            raise EpisodeError(f"EpisodeMeta.factors must be a dict, got {type(self.factors).__name__}")
        self.to_record()  # fails now, not at close, if something is not JSON-able


def _check_time(t_ns: Any) -> int:
    if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
        hint = " (did you pass seconds? use time.monotonic_ns())" if isinstance(t_ns, float) else ""
        raise EpisodeError(f"timestamps must be int nanoseconds, got {type(t_ns).__name__} {t_ns!r}{hint}")
    t = int(t_ns)
    if t < 0:
        raise EpisodeError(f"timestamps must be >= 0 nanoseconds, got {t}")
    return t


def _check_vector(name: str, x: Any, size: int | None = None) -> np.ndarray:
    """A finite 1-D float32 vector: NaN would silently poison training, so it is refused at the source."""
    try:
        arr = np.asarray(x, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise EpisodeError(f"{name} must be a 1-D array of numbers, got {type(x).__name__}") from e
    if arr.ndim != 1 or arr.size == 0:
        raise EpisodeError(f"{name} must be a non-empty 1-D array, got shape {arr.shape}")
    if size is not None and arr.size != size:
        raise EpisodeError(f"{name} has {arr.size} values but this episode's {name} has {size}; keep it fixed")
    if not np.all(np.isfinite(arr)):
        raise EpisodeError(f"{name} contains NaN or inf: {arr.tolist()}")
    return arr


class EpisodeWriter:
    """Write one episode to an MCAP file that opens in Foxglove as it is.

    Use as a context manager; if the block raises, the file is still closed cleanly with complete=False.
    All stamps come from the caller's monotonic clock in int nanoseconds. Thread-safe, so a control loop may
    log each stream from its own thread at its own rate with the write_* methods.
    """

    def __init__(
        self,
        path: str | Path,
        meta: EpisodeMeta,
        *,
        jpeg_quality: int = JPEG_QUALITY,
        joint_names: Sequence[str] | None = None,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        overwrite: bool = False,
    ) -> None:
        self.path = Path(path)
        if self.path.suffix != ".mcap":
            raise EpisodeError(f"episode file {self.path} must end in .mcap (episode_paths looks for *.mcap)")
        if not 1 <= int(jpeg_quality) <= 100:
            raise EpisodeError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
        meta.validate()
        self.meta = dataclasses.replace(meta, success=None, complete=False)
        self.jpeg_quality = int(jpeg_quality)
        self.joint_names = list(joint_names) if joint_names is not None else None
        self._lock = threading.Lock()
        self._image_shape: tuple[int, ...] | None = None
        self._sizes: dict[str, int] = {}
        self._last_t: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._num_frames = 0
        self._closed = False
        if self.path.exists() and not overwrite:
            raise EpisodeError(f"{self.path} already exists; pass overwrite=True or choose a new episode name")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO = open(self.path, "wb")  # closed in close()
        self._mcap = McapWriter(self._file, chunk_size=chunk_size, compression=COMPRESSION)
        self._mcap.start(profile="", library=f"fame-kit {fame.__version__}; {MCAP_LIBRARY}")
        # Written now so that a file cut short still knows its task and factors; close() writes the final one.
        self._write_meta()

    # -- context manager -------------------------------------------------------------------------------------------

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc_type is not None:
            self.close(success=None, complete=False)  # keep what was recorded readable, marked incomplete
        else:
            self.close()

    @property
    def closed(self) -> bool:
        """Whether close() has run (the file is final, or was abandoned)."""
        return self._closed

    @property
    def num_steps(self) -> int:
        """Camera frames written so far (one per add_step)."""
        return self._num_frames

    # -- per-step logging ------------------------------------------------------------------------------------------

    def add_step(
        self,
        t_ns: int,
        image: np.ndarray,
        proprio: np.ndarray,
        action: np.ndarray,
        *,
        joints: np.ndarray | None = None,
        joint_velocities: np.ndarray | None = None,
        tcp_pose: np.ndarray | None = None,
        gate_weights: np.ndarray | None = None,
        state: np.ndarray | None = None,
    ) -> None:
        """Log one policy step, every stream stamped t_ns.

        image (H, W, 3) uint8 RGB; proprio (4,); action (A,); joints, joint_velocities (J,) rad, rad/s;
        tcp_pose (7,) xyz metres + quaternion xyzw; gate_weights (K,); state (S,) the simulator's privileged state.
        """
        with self._lock:
            # Validate everything before writing anything, so a refused step leaves no half-step in the file.
            t = _check_time(t_ns)
            streams = [IMAGE_TOPIC, PROPRIO_TOPIC, ACTION_TOPIC]
            img = self._check_image(image)
            p = self._check_sized(PROPRIO_TOPIC, "proprio", proprio)
            a = self._check_sized(ACTION_TOPIC, "action", action)
            q = dq = pose = w = st = None
            if joints is not None:
                q, dq = self._check_joints(joints, joint_velocities)
                streams.append(JOINTS_TOPIC)
            elif joint_velocities is not None:
                raise EpisodeError("joint_velocities given without joints; pass both")
            if tcp_pose is not None:
                pose = self._check_pose(tcp_pose)
                streams.append(TCP_TOPIC)
            if gate_weights is not None:
                w = self._check_sized(GATE_TOPIC, "gate_weights", gate_weights)
                streams.append(GATE_TOPIC)
            if state is not None:
                st = self._check_sized(STATE_TOPIC, "state", state)
                streams.append(STATE_TOPIC)
            for topic in streams:
                self._check_order(topic, t)
            # Image first and action last: in a cut file, a surviving action means the whole step survived.
            self._emit_image(t, img)
            if q is not None:
                self._emit_joints(t, q, dq)
            if pose is not None:
                self._emit_pose(t, pose)
            if w is not None:
                self._emit_json(GATE_TOPIC, t, w)
            if st is not None:
                self._emit_json(STATE_TOPIC, t, st)
            self._emit_json(PROPRIO_TOPIC, t, p)
            self._emit_json(ACTION_TOPIC, t, a)

    # -- lower-level writers, one stream each ----------------------------------------------------------------------

    def write_image(self, t_ns: int, image: np.ndarray) -> None:
        """Log a camera frame, (H, W, 3) uint8 RGB; the frames are the episode's timeline."""
        with self._lock:
            t, img = _check_time(t_ns), self._check_image(image)
            self._check_order(IMAGE_TOPIC, t)
            self._emit_image(t, img)

    def write_joints(self, t_ns: int, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Log measured joint positions (J,) in rad and optionally velocities (J,) in rad/s."""
        with self._lock:
            t = _check_time(t_ns)
            q_, dq_ = self._check_joints(q, dq)
            self._check_order(JOINTS_TOPIC, t)
            self._emit_joints(t, q_, dq_)

    def write_tcp_pose(self, t_ns: int, pose7: np.ndarray) -> None:
        """Log the end-effector pose (7,): xyz in metres in the base frame + quaternion (x, y, z, w)."""
        with self._lock:
            t, pose = _check_time(t_ns), self._check_pose(pose7)
            self._check_order(TCP_TOPIC, t)
            self._emit_pose(t, pose)

    def write_action(self, t_ns: int, a: np.ndarray) -> None:
        """Log the commanded action (A,)."""
        self._write_vector(ACTION_TOPIC, "action", t_ns, a)

    def write_proprio(self, t_ns: int, p: np.ndarray) -> None:
        """Log proprioception (4,): end-effector xyz and gripper opening."""
        self._write_vector(PROPRIO_TOPIC, "proprio", t_ns, p)

    def write_gate_weights(self, t_ns: int, w: np.ndarray) -> None:
        """Log the gate's weights over experts (K,)."""
        self._write_vector(GATE_TOPIC, "gate_weights", t_ns, w)

    def write_chunk(self, t_ns: int, latency_ms: float, age_ms: float) -> None:
        """Log a policy run's chunk as it arrived: inference latency and the age of its newest observation (ms)."""
        self._write_vector(CHUNK_TOPIC, "chunk", t_ns, np.array([latency_ms, age_ms]))

    def close(self, success: bool | None = None, complete: bool = True) -> Path:
        """Write the final metadata and the MCAP summary; returns the file's path. A second call does nothing."""
        with self._lock:
            if self._closed:
                return self.path
            self._closed = True
            try:
                self.meta = dataclasses.replace(
                    self.meta, success=None if success is None else bool(success), complete=bool(complete)
                )
                self._write_meta()
                self._mcap.finish()
            finally:
                self._file.close()
        return self.path

    # -- validation ------------------------------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise EpisodeError(f"episode {self.path} is already closed; open a new EpisodeWriter")

    def _check_order(self, topic: str, t: int) -> None:
        last = self._last_t.get(topic)
        if last is not None and t < last:
            raise EpisodeError(
                f"timestamp {t} ns on {topic} is earlier than the previous one ({last} ns); "
                "stamps must come from one monotonic clock and never decrease"
            )

    def _check_image(self, image: Any) -> np.ndarray:
        self._check_open()
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            desc = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
            raise EpisodeError(f"image must be a (H, W, 3) uint8 RGB array, got {desc}")
        if self._image_shape is not None and image.shape != self._image_shape:
            raise EpisodeError(
                f"image size changed from {self._image_shape} to {image.shape}; keep one size for the whole episode"
            )
        return image

    def _check_sized(self, topic: str, name: str, x: Any) -> np.ndarray:
        self._check_open()
        return _check_vector(name, x, self._sizes.get(topic))

    def _check_joints(self, q: Any, dq: Any | None) -> tuple[np.ndarray, np.ndarray | None]:
        self._check_open()
        size = self._sizes.get(JOINTS_TOPIC, len(self.joint_names) if self.joint_names is not None else None)
        q_ = _check_vector("joints", q, size)
        dq_ = None if dq is None else _check_vector("joint_velocities", dq, q_.size)
        return q_, dq_

    def _check_pose(self, pose: Any) -> np.ndarray:
        self._check_open()
        p = _check_vector("tcp_pose", pose, 7)
        norm = float(np.linalg.norm(p[3:].astype(np.float64)))
        if abs(norm - 1.0) > 1e-2:
            raise EpisodeError(f"tcp_pose[3:] must be a unit quaternion (x, y, z, w), got norm {norm:.3g}")
        return p

    def _write_vector(self, topic: str, name: str, t_ns: int, x: Any) -> None:
        with self._lock:
            t, v = _check_time(t_ns), self._check_sized(topic, name, x)
            self._check_order(topic, t)
            self._emit_json(topic, t, v)

    # -- emitting --------------------------------------------------------------------------------------------------

    def _write_meta(self) -> None:
        self._mcap.add_metadata(META_NAME, self.meta.to_record())
        self._file.flush()  # small record: push it past Python's buffer so a crash keeps it

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            if topic in _PROTOBUF_SCHEMAS:
                cls = _PROTOBUF_SCHEMAS[topic]
                schema_id = self._mcap.register_schema(cls.DESCRIPTOR.full_name, "protobuf", _file_descriptor_set(cls))
                encoding = "protobuf"
            else:
                schema_id = self._mcap.register_schema(_JSON_SCHEMA_NAMES[topic], "jsonschema", _json_schema(topic))
                encoding = "json"
            self._channels[topic] = self._mcap.register_channel(topic, encoding, schema_id)
            self._sequence[topic] = 0
        return self._channels[topic]

    def _emit(self, topic: str, t: int, data: bytes) -> None:
        channel = self._channel(topic)
        self._mcap.add_message(channel, log_time=t, data=data, publish_time=t, sequence=self._sequence[topic])
        self._sequence[topic] += 1
        self._last_t[topic] = t

    def _emit_image(self, t: int, img: np.ndarray) -> None:
        msg = CompressedImage(frame_id=self.meta.camera, data=encode_jpeg(img, self.jpeg_quality), format="jpeg")
        msg.timestamp.FromNanoseconds(t)
        self._emit(IMAGE_TOPIC, t, msg.SerializeToString())
        self._image_shape = img.shape
        self._num_frames += 1

    def _emit_joints(self, t: int, q: np.ndarray, dq: np.ndarray | None) -> None:
        if self.joint_names is None:
            self.joint_names = [f"joint{i + 1}" for i in range(q.size)]  # xArm's naming
        self._sizes[JOINTS_TOPIC] = q.size
        msg = JointStates()
        msg.timestamp.FromNanoseconds(t)
        dq_list = dq.tolist() if dq is not None else None
        for i, (name, pos) in enumerate(zip(self.joint_names, q.tolist(), strict=True)):
            joint = msg.joints.add(name=name, position=pos)
            if dq_list is not None:
                joint.velocity = dq_list[i]
        self._emit(JOINTS_TOPIC, t, msg.SerializeToString())

    def _emit_pose(self, t: int, pose: np.ndarray) -> None:
        x, y, z, qx, qy, qz, qw = pose.tolist()
        msg = PoseInFrame(frame_id=TCP_FRAME)
        msg.timestamp.FromNanoseconds(t)
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = x, y, z
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = qx, qy, qz, qw
        self._emit(TCP_TOPIC, t, msg.SerializeToString())

    def _emit_json(self, topic: str, t: int, values: np.ndarray) -> None:
        self._sizes[topic] = values.size
        # float32 -> Python float is exact and json writes the shortest exact repr, so the round trip is exact.
        body = {
            "timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000},
            "timestamp_ns": t,
            "values": values.astype(np.float32).tolist(),
        }
        self._emit(topic, t, json.dumps(body, separators=(",", ":")).encode())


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
    for topic, cls in _PROTOBUF_SCHEMAS.items():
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
