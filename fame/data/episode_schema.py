"""The episode file's schemas: its channels' topics, their protobuf and JSON schemas, and the `episode` record."""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from google.protobuf.descriptor_pb2 import FileDescriptorSet

import fame
from fame.contracts import CONTRACT_VERSION, POLICY_RATE_HZ
from fame.errors import EpisodeError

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

# Foxglove's own schemas for the camera, the joints and the TCP pose; the kit's JSON schemas for the rest.
PROTOBUF_SCHEMAS = {IMAGE_TOPIC: CompressedImage, JOINTS_TOPIC: JointStates, TCP_TOPIC: PoseInFrame}
JSON_SCHEMA_NAMES = {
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
    CHUNK_TOPIC: (
        "An action chunk's arrival: inference latency (ms), then the age of its newest observation (ms); with the "
        "splice execution then the servo cycle that took it (ms after arrival), the TCP distance between its plan and "
        "the one before there (mm), and its slots frozen and late."
    ),
    STATE_TOPIC: "The simulator's privileged state at the frame (object poses, drawer, ...); its layout is named in "
    "the episode record's extra.state.",
}


def json_schema(topic: str) -> bytes:
    """The jsonschema of a kit channel, so Foxglove can plot its fields."""
    schema = {
        "title": JSON_SCHEMA_NAMES[topic],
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


def file_descriptor_set(message_class: Any) -> bytes:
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
