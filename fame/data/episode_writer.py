"""The episode writer: a control loop logs each stream into one MCAP file that opens in Foxglove as it is."""

from __future__ import annotations

import dataclasses
import json
import threading
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.writer import LIBRARY_IDENTIFIER as MCAP_LIBRARY
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

import fame
from fame.data.episode_schema import (
    ACTION_TOPIC,
    CHUNK_TOPIC,
    GATE_TOPIC,
    IMAGE_TOPIC,
    JOINTS_TOPIC,
    JSON_SCHEMA_NAMES,
    META_NAME,
    PROPRIO_TOPIC,
    PROTOBUF_SCHEMAS,
    STATE_TOPIC,
    TCP_FRAME,
    TCP_TOPIC,
    EpisodeMeta,
    file_descriptor_set,
    json_schema,
)
from fame.data.frames import JPEG_QUALITY, encode_jpeg
from fame.errors import EpisodeError

# Small chunks bound what a crash or a cut file loses: at most one chunk (~256 KiB, a few dozen 128x128 frames).
DEFAULT_CHUNK_SIZE = 256 * 1024
# zstd: JPEG payloads barely shrink, but the numeric channels do (~3x), it is always present (mcap depends on it),
# its cost is small next to JPEG encoding, and Foxglove reads it.
COMPRESSION = CompressionType.ZSTD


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

    def write_chunk(self, t_ns: int, latency_ms: float, age_ms: float, splice: tuple[float, ...] = ()) -> None:
        """Log a policy run's chunk as it arrived: inference latency and the age of its newest observation (ms); with
        the splice execution also when the loop took it (ms after arrival), how far its plan and the one before
        differed there (mm), and its slots frozen and late (-1 ms and mm where it never steered)."""
        self._write_vector(CHUNK_TOPIC, "chunk", t_ns, np.array([latency_ms, age_ms, *splice], float))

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
            if topic in PROTOBUF_SCHEMAS:
                cls = PROTOBUF_SCHEMAS[topic]
                schema_id = self._mcap.register_schema(cls.DESCRIPTOR.full_name, "protobuf", file_descriptor_set(cls))
                encoding = "protobuf"
            else:
                schema_id = self._mcap.register_schema(JSON_SCHEMA_NAMES[topic], "jsonschema", json_schema(topic))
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
