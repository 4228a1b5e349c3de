"""`--state-map` / `--action-map`: how a foreign dataset's columns become the kit's proprioception and action.

A map is a comma-separated list of TARGET=SOURCE entries (or the name of a preset):

    state:  position=SRC3, gripper=GRIP [, open=R]   (the kit's proprio: EE position in metres, opening in [0, 1];
                                                     R: the kit's reading when fully open, default 1.0 = 10 cm)
    action: delta=DELTA, gripper=GRIP [, yaw=SRC1]   (EE change per step in metres, gripper command in [-1, 1])

    SRC   COL[i:j] or COL[i], optionally *SCALE        e.g. observation.state[0:3]*0.001 (millimetres)
          fk(COL[i:j]) / fk_deg(COL[i:j])             six xArm6 joint angles (rad / deg) -> TCP position by the
                                                      kit's own xArm6 model (pinocchio, the URDF the kit ships)
    GRIP  COL[i]@OPEN:CLOSED                          the value read when fully open, and when fully closed
    DELTA SRC                                         already the EE change per step (metres, base frame)
          next                                        this frame's position to the next frame's (the last frame: 0)
          target(SRC)                                 SRC (an absolute EE target) minus this frame's position

A state or action column already in the kit's contract (named as the kit's export names it) needs no map.
Preset: ufactory-joint, for both maps, reads UFACTORY's LeRobot recordings in joint space (J1..J6 in rad, gripper
0 open .. 1 closed, the action the next joint target).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from fame.contracts import GRIPPER_CLOSED, GRIPPER_OPEN
from fame.errors import InteropError

STATE_TARGETS = ("position", "gripper", "open")
ACTION_TARGETS = ("delta", "gripper", "yaw")
REQUIRED = {"state": ("position", "gripper"), "action": ("delta", "gripper")}
EXAMPLES = {
    "state": "position=fk(observation.state[0:6]),gripper=observation.state[6]@0:1,open=0.8",
    "action": "delta=next,gripper=action[6]@0:1",
}
# Maps for datasets recorded with UFACTORY's LeRobot integration (xArm-Developer/lerobot_robot_ufactory,
# robots/uf_robot/uf_robot.py): in joint space the state is J1.pos..J6.pos in radians (get_joint_states(is_radian=True))
# then gripper.pos = (open_pos - pos) / (open_pos - close_pos), 0 open .. 1 closed, with the xArm Gripper's
# open_pos 800 and close_pos 0 in its 0.1 mm units: "open" is 80 mm, which the kit's proprio reads 0.80. The action
# is the same joint target.
PRESETS = {
    "ufactory-joint": (
        "position=fk(observation.state[0:6]),gripper=observation.state[6]@0:1,open=0.8",
        "delta=target(fk(action[0:6])),gripper=action[6]@0:1",
    ),
}


_SLICE = re.compile(r"^(?P<col>[A-Za-z0-9_.\-/]+)\[(?P<a>\d+)(?::(?P<b>\d+))?\](?:\*(?P<scale>[-+0-9.eE]+))?$")
_FK = re.compile(r"^(?P<fn>fk|fk_deg)\((?P<inner>.+)\)$")
_GRIP = re.compile(r"^(?P<src>.+)@(?P<open>[-+0-9.eE]+):(?P<closed>[-+0-9.eE]+)$")
_TARGET = re.compile(r"^target\((?P<inner>.+)\)$")


@dataclass(frozen=True)
class Columns:
    """A slice of one dataset column, scaled: (T, j - i) values."""

    column: str
    start: int
    stop: int
    scale: float = 1.0

    def read(self, table: Mapping[str, np.ndarray]) -> np.ndarray:
        """(T, stop - start) float64 from `table[column]` (T, D)."""
        if self.column not in table:
            raise InteropError(f"the map reads {self.column!r}, which the dataset does not have ({sorted(table)})")
        x = np.asarray(table[self.column], np.float64)
        x = x.reshape(len(x), -1)
        if self.stop > x.shape[1]:
            raise InteropError(f"the map reads {self.column}[{self.start}:{self.stop}] but it has {x.shape[1]} values")
        return x[:, self.start : self.stop] * self.scale


@dataclass(frozen=True)
class Position:
    """Three EE coordinates in metres, read directly or by forward kinematics of six xArm6 joint angles."""

    columns: Columns
    fk: str | None = None  # None, "rad" or "deg"

    @cached_property
    def _kinematics(self):  # the kit's own xArm6 model; only built when the map uses it
        from deploy.kinematics import Kinematics

        return Kinematics()

    def read(self, table: Mapping[str, np.ndarray]) -> np.ndarray:
        """(T, 3) metres in the base frame."""
        x = self.columns.read(table)
        if self.fk is None:
            if x.shape[1] != 3:
                raise InteropError(f"a position takes 3 values, {self.columns.column} gives {x.shape[1]}")
            return x
        if x.shape[1] != 6:
            raise InteropError(f"fk() takes the six xArm6 joint angles, {self.columns.column} gives {x.shape[1]}")
        q = np.deg2rad(x) if self.fk == "deg" else x
        return np.stack([self._kinematics.fk(row)[0] for row in q])


@dataclass(frozen=True)
class Gripper:
    """One column scaled so OPEN reads 0 and CLOSED reads 1; the kit's units follow from that. Not clipped here: a
    gripper opened past the recorder's "open" value reads below 0 (the contracts clip at the end)."""

    columns: Columns
    open_value: float
    closed_value: float

    def closure(self, table: Mapping[str, np.ndarray]) -> np.ndarray:
        """(T,) in [0, 1]: 0 fully open, 1 fully closed."""
        x = self.columns.read(table)[:, 0]
        return (x - self.open_value) / (self.closed_value - self.open_value)


@dataclass(frozen=True)
class StateMap:
    """Dataset columns -> the kit's proprioception (T, 4): EE position, gripper opening in [0, 1] (1 open)."""

    position: Position
    gripper: Gripper
    full_open: float = 1.0  # the kit's reading (finger distance / 0.1 m) when the source reads fully open

    def proprio(self, table: Mapping[str, np.ndarray]) -> np.ndarray:
        """(T, 4) float32."""
        opening = np.clip(self.full_open * (1.0 - self.gripper.closure(table)), 0.0, 1.0)
        return np.column_stack([self.position.read(table), opening]).astype(np.float32)


@dataclass(frozen=True)
class ActionMap:
    """Dataset columns -> the kit's action (T, 4|5): EE change per step, gripper command in [-1, 1] (+1 closed)."""

    delta: Position | None  # None: "next", the change to the next frame's position
    gripper: Gripper
    yaw: Columns | None = None
    absolute: bool = True  # delta is an absolute EE target (target(...)); False: already a change per step

    def actions(self, table: Mapping[str, np.ndarray], position: np.ndarray) -> np.ndarray:
        """(T, A) float32, given this episode's mapped EE positions (T, 3)."""
        if self.delta is None:
            delta = np.zeros_like(position)
            delta[:-1] = np.diff(position, axis=0)
        elif self.absolute:
            delta = self.delta.read(table) - position
        else:
            delta = self.delta.read(table)
        closure = np.clip(self.gripper.closure(table), 0.0, 1.0)
        grip = GRIPPER_OPEN + (GRIPPER_CLOSED - GRIPPER_OPEN) * closure
        cols = [delta, grip[:, None]]
        if self.yaw is not None:
            cols.append(self.yaw.read(table)[:, :1])
        return np.column_stack(cols).astype(np.float32)


def _number(text: str, where: str) -> float:
    try:
        return float(text)
    except ValueError as e:
        raise InteropError(f"{where}: {text!r} is not a number") from e


def _columns(text: str) -> Columns:
    m = _SLICE.match(text.strip())
    if m is None:
        raise InteropError(f"{text!r} is not COLUMN[i] or COLUMN[i:j] (optionally *SCALE)")
    a = int(m["a"])
    b = int(m["b"]) if m["b"] is not None else a + 1
    if b <= a:
        raise InteropError(f"{text!r}: the slice is empty")
    return Columns(m["col"], a, b, _number(m["scale"], text) if m["scale"] else 1.0)


def _position(text: str) -> Position:
    m = _FK.match(text.strip())
    if m:
        return Position(_columns(m["inner"]), "deg" if m["fn"] == "fk_deg" else "rad")
    return Position(_columns(text))


def _gripper(text: str) -> Gripper:
    m = _GRIP.match(text.strip())
    if m is None:
        raise InteropError(f"gripper={text!r}: write COLUMN[i]@OPEN:CLOSED, the values read fully open and closed")
    opened, closed = _number(m["open"], f"gripper={text}"), _number(m["closed"], f"gripper={text}")
    if opened == closed:
        raise InteropError(f"gripper={text!r}: the open and closed values must differ")
    return Gripper(_columns(m["src"]), opened, closed)


def _entries(kind: str, text: str, targets: tuple[str, ...]) -> dict[str, str]:
    entries: dict[str, str] = {}
    for part in filter(None, (p.strip() for p in re.split(r",(?![^()\[\]]*[)\]])", text))):
        if "=" not in part:
            raise InteropError(
                f"--{kind}-map entry {part!r} is not TARGET=SOURCE (e.g. {EXAMPLES[kind]}) "
                f"nor a preset ({', '.join(PRESETS)})"
            )
        target, source = (s.strip() for s in part.split("=", 1))
        if target not in targets:
            raise InteropError(f"--{kind}-map has no target {target!r}; its targets are {', '.join(targets)}")
        if target in entries:
            raise InteropError(f"--{kind}-map names {target} twice")
        entries[target] = source
    missing = [t for t in REQUIRED[kind] if t not in entries]
    if missing:
        raise InteropError(
            f"--{kind}-map lacks {' and '.join(missing)}: the kit's {kind} needs "
            f"{', '.join(REQUIRED[kind])} (e.g. --{kind}-map '{EXAMPLES[kind]}')"
        )
    return entries


def parse_state_map(text: str) -> StateMap:
    """A `--state-map` string -> StateMap (InteropError naming what is missing or malformed)."""
    e = _entries("state", text, STATE_TARGETS)
    full_open = _number(e["open"], "open=") if "open" in e else 1.0
    if not 0 < full_open <= 1:
        raise InteropError(f"open={full_open}: the kit's reading when fully open is in (0, 1] (0.85 for 85 mm)")
    return StateMap(_position(e["position"]), _gripper(e["gripper"]), full_open)


def parse_action_map(text: str) -> ActionMap:
    """An `--action-map` string -> ActionMap."""
    e = _entries("action", text, ACTION_TARGETS)
    delta, absolute = e["delta"].strip(), True
    if delta == "next":
        position = None
    elif (m := _TARGET.match(delta)) is not None:
        position = _position(m["inner"])
    else:
        position, absolute = _position(delta), False
        if position.fk is not None:
            raise InteropError(f"delta={delta!r}: FK gives a position, not a change; write target({delta})")
    yaw = _columns(e["yaw"]) if "yaw" in e else None
    if yaw is not None and yaw.stop - yaw.start != 1:
        raise InteropError(f"yaw={e['yaw']!r}: the yaw change is one column, COL[i]")
    return ActionMap(position, _gripper(e["gripper"]), yaw, absolute)
