"""The xArm controller's TCP protocol as xarm-python-sdk speaks it: registers, status bits, frames, report packets.

Source: the SDK 1.18.4 itself (xarm/core/wrapper/uxbus_cmd.py and uxbus_cmd_tcp.py for frames and registers,
xarm/core/comm/base.py for the report framing, xarm/x3/base.py for the report layout). Integers are big-endian,
floats little-endian fp32.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

# Registers (function codes), XCONF.UxbusReg.
GET_VERSION, GET_ROBOT_SN = 1, 2
MOTION_EN, SET_STATE, GET_STATE, GET_CMDNUM, GET_ERROR, CLEAN_ERR, CLEAN_WAR = 11, 12, 13, 14, 15, 16, 17
SET_MODE = 19
MOVE_SERVOJ, MOVE_SERVO_CART = 29, 30
SET_TCP_OFFSET, SET_COLLIS_SENS = 35, 37
GET_TCP_POSE, GET_JOINT_POS = 41, 42
RS485_RTU, TGPIO_W16B, TGPIO_R16B = 124, 127, 128
FEEDBACK_CHECK, SET_FEEDBACK_TYPE = 253, 254

# Reply status byte (UxbusCmdTcp.check_private_protocol): error > warning; 0x10 = not ready to move.
STATUS_INVALID, STATUS_ERROR, STATUS_WARNING, STATUS_NOT_READY = 0x08, 0x40, 0x20, 0x10

# Report ports: the SDK matches the literal 30002 to pick the rich layout (xarm/x3/report.py), so it cannot move.
CONTROL_PORT, REPORT_PORT = 502, 30002
REPORT_SIZE = 245  # the rich handler reads up to byte 244; never 233 (the SDK then expects 245 bytes)
UDS_PATH = "/tmp/xarmcontroller_uds_{port}"  # the SDK on Linux tries this AF_UNIX socket first, whatever the ip

# The xArm Gripper on the tool RS-485: modbus slave 8 behind host 9; registers (XCONF.ServoConf).
TOOL_HOST, GRIPPER_ID = 9, 8
GRIP_ENABLE, GRIP_MODE, GRIP_SPEED, GRIP_TARGET, GRIP_POSITION, GRIP_ERROR = (
    0x0100,
    0x0101,
    0x0303,
    0x0700,
    0x0702,
    0x000F,
)
GRIP_STATUS, GRIP_RESET_ERROR = 0x0000, 0x0109
BAUD_REGISTER = 0x0A0B
BAUD_2M_INDEX = 11  # index of 2 000 000 in the SDK's BAUDRATES, the gripper's default


def u16(b: bytes, at: int = 0) -> int:
    """A big-endian u16 at `at`."""
    return struct.unpack_from(">H", b, at)[0]


def floats(b: bytes, n: int, at: int = 0) -> list[float]:
    """n little-endian fp32 from `at`."""
    return list(struct.unpack_from(f"<{n}f", b, at))


def pack_floats(values) -> bytes:
    """Little-endian fp32s."""
    values = [float(v) for v in values]
    return struct.pack(f"<{len(values)}f", *values)


@dataclass(frozen=True)
class Request:
    """One command frame on port 502."""

    tid: int
    protocol: int
    register: int
    payload: bytes


def split_frames(buffer: bytes) -> tuple[list[Request], bytes]:
    """Complete request frames in `buffer`, and what is left over (a frame is its length field + 6 bytes)."""
    out: list[Request] = []
    while len(buffer) >= 7:
        n = u16(buffer, 4) + 6
        if len(buffer) < n:
            break
        frame, buffer = buffer[:n], buffer[n:]
        out.append(Request(u16(frame, 0), u16(frame, 2), frame[6], bytes(frame[7:])))
    return out, buffer


def reply(req: Request, status: int, data: bytes = b"") -> bytes:
    """The reply frame: the request's header echoed, the register, the status byte, then the data."""
    return struct.pack(">HHHBB", req.tid, req.protocol, len(data) + 2, req.register, status) + data


@dataclass
class ReportFields:
    """What one rich report (port 30002) carries, in wire units (rad, mm)."""

    state: int
    mode: int
    cmd_count: int
    angles: np.ndarray  # (7,) rad
    pose: np.ndarray  # (6,) mm, rad
    torques: np.ndarray  # (7,)
    brakes: int
    enables: int
    error: int
    warning: int
    tcp_offset: np.ndarray  # (6,) mm, rad
    collision_sensitivity: int
    axis: int = 6
    robot_type: int = 6
    firmware: str = ""


def report_packet(f: ReportFields) -> bytes:
    """A 245-byte rich report (the layout of the reference's section 4)."""
    b = bytearray(REPORT_SIZE)
    struct.pack_into(">I", b, 0, REPORT_SIZE)
    b[4] = (f.state & 0x0F) | ((f.mode & 0x0F) << 4)
    struct.pack_into(">H", b, 5, f.cmd_count & 0xFFFF)
    b[7:35] = pack_floats(f.angles)
    b[35:59] = pack_floats(f.pose)
    b[59:87] = pack_floats(f.torques)
    b[87], b[88], b[89], b[90] = f.brakes, f.enables, f.error, f.warning
    b[91:115] = pack_floats(f.tcp_offset)
    b[115:131] = pack_floats([0.0, 0.0, 0.0, 0.0])  # load kg, centre of mass mm
    b[131], b[132] = f.collision_sensitivity, 0
    b[133:145] = pack_floats([0.0, 0.0, -1.0])  # gravity direction: floor mounted
    b[145], b[146] = f.robot_type, f.axis
    fw = f.firmware.encode()[:29]
    b[151 : 151 + len(fw)] = fw
    b[181:201] = pack_floats([10000.0, 0.0, 50000.0, 0.1, 1000.0])  # TCP jerk, acc min/max, speed min/max
    b[201:221] = pack_floats([20.0, 0.01, 20.0, 0.01, 3.14])  # joint jerk, acc min/max, speed min/max
    b[221:229] = pack_floats([0.0, 0.0])
    return bytes(b)


# The xArm6's joint limits (rad) as the SDK checks them before sending (XCONF.Robot.JOINT_LIMITS, SDK 1.18.4,
# xarm/core/config/x_config.py): type 6 (X4) for serial numbers below 1305, the narrower 61305 table for 1305..8499.
_TWO_PI = 2 * np.pi
JOINT_LIMITS_X4 = ((-_TWO_PI, _TWO_PI), (-2.059488, 2.094395), (-3.92699, 0.191986), (-_TWO_PI, _TWO_PI),
                   (-1.692969, np.pi), (-_TWO_PI, _TWO_PI))  # fmt: skip
JOINT_LIMITS_X1305 = ((-_TWO_PI, _TWO_PI), (-2.042035, 2.024581), (-3.822271, 0.174532), (-_TWO_PI, _TWO_PI),
                      (-1.692969, np.pi), (-_TWO_PI, _TWO_PI))  # fmt: skip


def joint_limits(serial: str | None) -> np.ndarray:
    """(6, 2) rad: the limits the SDK applies to an xArm6 with this robot serial (the SDK's rule: digits [2:6] in
    1305..8499 select the narrower table)."""
    digits = (serial or "")[2:6]
    narrow = digits.isdigit() and 1305 <= int(digits) < 8500
    return np.array(JOINT_LIMITS_X1305 if narrow else JOINT_LIMITS_X4, float)
