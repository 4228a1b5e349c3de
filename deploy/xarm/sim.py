"""A loopback xArm6 controller that the unmodified xarm-python-sdk drives, backed by the MuJoCo mock's physics.

The protocol is the one the SDK speaks (deploy/xarm/protocol.py, read from the SDK's source). What a
real controller decides that the SDK cannot show (how far one servo command may jump, the contact force that counts
as a collision per sensitivity, when replies say "not ready") are this simulator's choices, stated in XArmSimConfig.

Transports, so that nothing needs root (the SDK's command port 502 does):
- "uds" (default): the SDK on Linux connects to /tmp/xarmcontroller_uds_<port> when that socket exists, whatever the
  ip (xarm/core/comm/socket_port.py), so `XArmAPI("127.0.0.1")` reaches the simulator unchanged. One per machine.
- "tcp": a loopback address (127.x.y.z) with the command port moved; the client sets
  `XCONF.SocketConf.TCP_CONTROL_PORT` to it before connecting. The report port stays 30002 (the SDK matches that
  literal), so each simulator takes its own loopback address. Tests use this one.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from deploy.model import GRIPPER_MAX, TCP_OFFSET
from deploy.robot import MockConfig, MockRobot
from deploy.xarm import protocol as P
from fame.errors import ConfigError, RobotError
from fame.geometry import matrix_rpy, rpy_matrix

log = logging.getLogger(__name__)

GRIPPER_UNITS = 850  # the SDK's gripper position at GRIPPER_MAX (0.1 mm)
STATE_RUN, STATE_MOVING, STATE_IDLE, STATE_PAUSE, STATE_STOP = 0, 1, 2, 3, 4
_LINKS = ("link1", "link2", "link3", "link4", "link5", "link6")
_HAND = ("gripper", "left_finger", "right_finger")
_OWN_BODIES = ("world", "link_base", *_LINKS, *_HAND)

_current: XArmSim | None = None  # the simulator running in this process, if any (for the mock camera)


def current() -> XArmSim | None:
    """The simulator running in this process, if any: its MockRobot is the physics a mock camera renders."""
    return _current


@dataclass(frozen=True)
class XArmSimConfig:
    """The simulated controller: transport, identity, and the controller behaviour the SDK cannot show."""

    transport: str = "uds"  # "uds" or "tcp" (see the module's docstring)
    host: str = "127.0.0.1"  # tcp: a loopback address
    control_port: int = P.CONTROL_PORT  # tcp: the command port (the client's XCONF.SocketConf.TCP_CONTROL_PORT)
    report_hz: float = 10.0  # the SDK needs no particular rate; the vendor documents 5 Hz for 30002
    firmware: str = "1.12.0"  # below 2.0.102: the SDK then waits by polling, no feedback frames
    robot_type: int = 6  # the SDK's device type (6: the xArm6 the kit models; 8, 9, 11, 12 are other 6-axis arms)
    report_on_change: bool = True  # also report at once after a state or code change (False: only at report_hz)
    serial: str = "XI1304000001"  # digits [2:6] >= 1305 select the SDK's narrower joint limits
    box_serial: str = "AC1300000001"
    tcp_offset: tuple[float, ...] = (0.0, 0.0, 1000 * TCP_OFFSET, 0.0, 0.0, 0.0)  # mm, rad: set for the gripper
    max_servo_step_rad: float = 0.1  # one servo command jumping further is refused with C24 (the kit's choice)
    # N of outside force that raises C31, for collision sensitivity 1..5 (the kit's choice: 3 trips on the mock's
    # gripper pressed into the table, ~47 N at its actuators' limits)
    collision_force_n: tuple[float, ...] = (60.0, 45.0, 30.0, 20.0, 12.0)
    gripper: bool = True  # an xArm Gripper on the tool RS-485
    tick_hz: float = 100.0  # physics watch (collisions, motion) rate
    lifetime_s: float = 3600.0  # the server stops by itself after this
    mock: MockConfig = field(default_factory=MockConfig)

    def __post_init__(self) -> None:
        if self.transport not in ("uds", "tcp"):
            raise ConfigError(f"transport {self.transport!r}: use uds or tcp")
        if not self.host.startswith("127."):
            raise ConfigError(f"the simulator listens on loopback addresses only (127.x.y.z), not {self.host}")
        if self.transport == "tcp" and self.control_port < 1024 and os.geteuid() != 0:
            raise ConfigError(
                f"port {self.control_port} needs root: use transport uds, or a port >= 1024 and set "
                "xarm's XCONF.SocketConf.TCP_CONTROL_PORT to it in the client"
            )
        if len(self.collision_force_n) != 5 or min(self.collision_force_n) <= 0:
            raise ConfigError("collision_force_n needs 5 positive forces (sensitivity 1..5)")
        for name in ("report_hz", "tick_hz", "lifetime_s", "max_servo_step_rad"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        digits = self.serial[2:6]
        if not digits.isdigit():
            raise ConfigError(f"serial {self.serial!r} needs digits at [2:6] (the SDK parses them)")
        if len(self.version_string()) >= 40:
            raise ConfigError("the version string must stay under 40 bytes (the SDK cuts it)")

    def version_string(self) -> str:
        """What GET_VERSION answers: axis, type, robot SN, box SN, firmware (the SDK's regex, four commas)."""
        return f"6,{self.robot_type},{self.serial},{self.box_serial},v{self.firmware}"


@dataclass
class Faults:
    """What the simulator is made to do wrong (set through XArmSim's methods)."""

    reports_stalled: bool = False
    reply_delay_s: float = 0.0
    refuse_until: float = 0.0  # monotonic time: new command connections are refused until then
    estop_pressed: bool = False
    sticky_warning: bool = False  # clean_warn cannot clear the warning (the controller raises it again at once)
    gripper_error: int = 0


class XArmSim:
    """The controller: command and report servers on loopback, a physics watch thread, and fault injection.

    Use as a context manager; `stop()` ends every thread and removes the Unix sockets. `robot` is the MockRobot the
    servo commands drive (created from cfg.mock when not given, on the wall clock)."""

    def __init__(self, cfg: XArmSimConfig | None = None, robot: MockRobot | None = None) -> None:
        self.cfg = cfg or XArmSimConfig()
        if robot is None:
            from deploy.scene import load_scene

            robot = MockRobot(self.cfg.mock, model=load_scene())
        if not robot.cfg.realtime:
            raise ConfigError("the simulator runs on the wall clock: give it a real-time MockRobot")
        self.robot = robot
        self.faults = Faults()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._expired = False
        self._threads: list[threading.Thread] = []
        self._listeners: list[socket.socket] = []
        self._clients: list[socket.socket] = []
        self._paths: list[Path] = []
        self.started = 0.0
        # controller state (wire units)
        self.mode = 0
        self._mode_pending = 0
        self.state = STATE_STOP
        self.enabled = False
        self.error = 0
        self.warning = 0
        self.sensitivity = 3
        self.tcp_offset = np.array(self.cfg.tcp_offset, float)
        self.limits = P.joint_limits(self.cfg.serial)
        self._target: np.ndarray | None = None
        self._gripper_target = GRIPPER_UNITS
        self.gripper_enabled = False
        self.counts: dict[str, int] = {"requests": 0, "servo": 0, "refused": 0, "reports": 0, "connections": 0}
        self.calls: deque[int] = deque(maxlen=100_000)  # registers in arrival order (what the SDK sent)
        self.servo_log: deque[tuple[float, np.ndarray]] = deque(maxlen=100_000)  # (monotonic s, q) of taken commands
        m = robot.model
        self._link_ids = {m.body(n).id for n in _LINKS}
        self._hand_ids = {m.body(n).id for n in _HAND}
        own = {m.body(n).id for n in _OWN_BODIES if n != "world"}
        # Things the task moves (bodies with joints of their own): the hand may touch them, a link may not.
        self._task_ids = {b for b in range(m.nbody) if m.body_jntnum[b] > 0 and b not in own}
        self._flange = m.body("link6").id
        self._arm_act = np.array([m.actuator(f"act{i + 1}").id for i in range(6)])
        self.last_contact_n = 0.0
        self._changes = 0  # bumped when what the reports show changes, so they go out at once

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> XArmSim:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def address(self) -> str:
        """The ip a client passes to XArmAPI."""
        return self.cfg.host

    def start(self) -> None:
        """Listen, start the physics watch, and register as this process's simulator."""
        global _current
        self.robot.connect()
        self.robot.reset()
        q = self.robot.read_state().q
        if np.any(q < self.limits[:, 0]) or np.any(q > self.limits[:, 1]):
            raise ConfigError(f"the scene's start pose {np.round(q, 3)} is outside the controller's joint limits")
        self.started = time.monotonic()
        try:
            self._listen(self.cfg.control_port, self._serve_commands)
            self._listen(P.REPORT_PORT, self._serve_reports)
        except BaseException:
            self.stop()
            raise
        self._spawn(self._watch, "xarm-sim-watch")
        if _current is None:  # the first one started is the one a mock camera renders
            _current = self
        log.info("xarm-sim: listening (%s) as %s", self.cfg.transport, self.cfg.version_string())

    def stop(self) -> None:
        """Stop every thread, close every socket, remove the Unix sockets (idempotent)."""
        global _current
        self._stop.set()
        for s in self._listeners + self._clients:
            with contextlib.suppress(OSError):
                s.close()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        for p in self._paths:
            with contextlib.suppress(OSError):
                p.unlink()
        self._paths.clear()
        if _current is self:
            _current = None

    def wait(self, seconds: float | None = None) -> None:
        """Block until stopped, the lifetime ends, or `seconds` pass."""
        end = self.started + self.cfg.lifetime_s
        if seconds is not None:
            end = min(end, time.monotonic() + seconds)
        while not self._stop.is_set() and time.monotonic() < end:
            self._stop.wait(0.1)

    @property
    def running(self) -> bool:
        """Whether the servers are up."""
        return bool(self._listeners) and not self._stop.is_set()

    def _spawn(self, target, name: str, *args: Any) -> None:
        t = threading.Thread(target=target, args=args, name=name, daemon=True)
        self._threads.append(t)
        t.start()

    def _listen(self, port: int, handler) -> None:
        if self.cfg.transport == "uds":
            path = Path(P.UDS_PATH.format(port=port))
            if path.exists():
                probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                probe.settimeout(0.5)
                try:
                    probe.connect(str(path))
                except OSError:
                    path.unlink()  # stale: nobody listens
                else:
                    raise RobotError(
                        f"something already listens at {path} (another xarm-sim, or this is a control box): "
                        "stop it, or use --transport tcp"
                    )
                finally:
                    probe.close()
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.bind(str(path))
            self._paths.append(path)
        else:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((self.cfg.host, port))
            except OSError as e:
                s.close()
                raise RobotError(f"cannot listen on {self.cfg.host}:{port}: {e}") from e
        s.listen(4)
        s.settimeout(0.1)  # the SDK sets a process-wide default timeout of 1 s; the accept loop wants its own
        self._listeners.append(s)
        self._spawn(self._accept, f"xarm-sim-accept-{port}", s, handler)

    def _alive(self) -> bool:
        if self._stop.is_set():
            return False
        if time.monotonic() - self.started > self.cfg.lifetime_s:
            with self._lock:
                expired, self._expired = self._expired, True
            if not expired:
                log.warning("xarm-sim: lifetime of %.0f s reached, stopping", self.cfg.lifetime_s)
                threading.Thread(target=self.stop, daemon=True).start()
            return False
        return True

    def _accept(self, listener: socket.socket, handler) -> None:
        while self._alive():
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if handler == self._serve_commands and time.monotonic() < self.faults.refuse_until:
                conn.close()
                continue
            conn.settimeout(0.1)
            self._clients.append(conn)
            self.counts["connections"] += 1
            self._spawn(handler, "xarm-sim-client", conn)

    # ------------------------------------------------------------------ faults
    def drop_connections(self, refuse_s: float = 0.0) -> None:
        """Close every client connection (command and report), and refuse new command connections for refuse_s."""
        self.faults.refuse_until = time.monotonic() + refuse_s
        for c in list(self._clients):
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                c.close()

    def stall_reports(self, stalled: bool = True) -> None:
        """Stop (or resume) sending reports; the sockets stay open."""
        self.faults.reports_stalled = stalled

    def delay_replies(self, seconds: float) -> None:
        """Answer every command this much later (the SDK times out at 2 s)."""
        self.faults.reply_delay_s = max(0.0, float(seconds))

    def raise_error(self, code: int) -> None:
        """Raise a controller error: the arm stops (state 4) until it is cleaned and set running again."""
        with self._lock:
            self._fault_stop(int(code))

    def raise_warning(self, code: int) -> None:
        """Raise a controller warning (the arm keeps moving)."""
        with self._lock:
            self.warning = int(code)
            self._changes += 1

    def press_estop(self, pressed: bool = True) -> None:
        """Press (or release) the emergency stop: C1 latches while pressed, motion is disabled."""
        with self._lock:
            self.faults.estop_pressed = pressed
            if pressed:
                self._fault_stop(1)
                self.enabled = False

    def fault_gripper(self, code: int) -> None:
        """Set the gripper's error register (0 clears it)."""
        self.faults.gripper_error = int(code)

    def clear_faults(self) -> None:
        """Undo every injected fault except codes already latched in the controller."""
        self.faults = Faults()

    def reset(self) -> None:
        """A freshly powered controller: faults and codes cleared, motion disabled, stopped, the scene at its
        keyframe, the configured TCP offset; the logs emptied. Client connections stay."""
        with self._lock:
            self.faults = Faults()
            self.error = self.warning = 0
            self.mode = self._mode_pending = 0
            self.state, self.enabled, self.sensitivity = STATE_STOP, False, 3
            self.tcp_offset = np.array(self.cfg.tcp_offset, float)
            self._target, self._gripper_target, self.gripper_enabled = None, GRIPPER_UNITS, False
            self.robot.reset()
            self.robot.stop()
            self.calls.clear()
            self.servo_log.clear()

    def _fault_stop(self, code: int) -> None:
        self._changes += 1
        self.error = code
        self.state = STATE_STOP
        self.robot.stop()

    # ------------------------------------------------------------------ physics
    def _watch(self) -> None:
        period = 1.0 / self.cfg.tick_hz
        nxt = time.monotonic()
        while self._alive():
            with self._lock:
                self.robot.read_state()  # advances the physics to now
                force = self._contact_force()
                self.last_contact_n = force
                if force > self.cfg.collision_force_n[self.sensitivity - 1] and self.sensitivity > 0:
                    if self.error == 0:
                        log.info("xarm-sim: collision, %.0f N on the arm: C31", force)
                        self._fault_stop(31)
            nxt += period
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def _contact_force(self) -> float:
        """The largest normal force (N) the arm feels from outside, as its joint currents would: a link touching
        anything, or the hand touching anything but the task's objects (grasping is the gripper's own force)."""
        m, d = self.robot.model, self.robot.data
        worst = 0.0
        f = np.zeros(6)
        arm = self._link_ids | self._hand_ids
        with self.robot.lock:
            for i in range(d.ncon):
                c = d.contact[i]
                b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
                for mine, other in ((b1, b2), (b2, b1)):
                    if mine in arm and other not in arm:
                        if mine in self._hand_ids and other in self._task_ids:
                            continue
                        mujoco.mj_contactForce(m, d, i, f)
                        worst = max(worst, abs(float(f[0])))
        return worst

    def _snapshot(self) -> dict[str, Any]:
        r = self.robot
        with r.lock:
            st = r.read_state()
            d = r.data
            rot = d.xmat[self._flange].reshape(3, 3).copy()
            flange = d.xpos[self._flange].copy()
            torques = d.actuator_force[self._arm_act].copy()
        off = self.tcp_offset
        pos = 1000 * flange + rot @ off[:3]
        rpy = matrix_rpy(rot @ rpy_matrix(*off[3:]))
        return {"q": st.q, "dq": st.dq, "pose": np.concatenate([pos, rpy]), "torques": torques, "opening": st.gripper}

    def reported_state(self, dq: np.ndarray | None = None) -> int:
        """What GET_STATE and the reports say: 4 stopped, 3 paused, 1 moving, 2 idle."""
        if self.state in (STATE_STOP, STATE_PAUSE):
            return self.state
        if dq is None:
            dq = self.robot.read_state().dq
        return STATE_MOVING if float(np.max(np.abs(dq))) > 0.02 else STATE_IDLE

    # ------------------------------------------------------------------ command socket
    def _visible(self) -> tuple:
        return (self.state, self.mode, self.enabled, self.error, self.warning, self.sensitivity, *self.tcp_offset)

    def _status(self) -> int:
        s = P.STATUS_ERROR if self.error else P.STATUS_WARNING if self.warning else 0
        if self.state in (STATE_STOP, STATE_PAUSE) or not self.enabled or self.error:
            s |= P.STATUS_NOT_READY
        return s

    def _serve_commands(self, conn: socket.socket) -> None:
        buffer = b""
        try:
            while self._alive():
                try:
                    chunk = conn.recv(4096)
                except TimeoutError:
                    continue
                if not chunk:
                    return
                frames, buffer = P.split_frames(buffer + chunk)
                for req in frames:
                    if req.protocol == 1:
                        continue  # the SDK's optional heartbeat, 00 00 00 01 00 02 00 00: no answer expected
                    if self.faults.reply_delay_s:
                        self._stop.wait(self.faults.reply_delay_s)
                    with self._lock:
                        self.counts["requests"] += 1
                        self.calls.append(req.register)
                        before = self._visible()
                        try:
                            data, status = self._handle(req), self._status()
                        except Exception:  # a malformed request must not take the connection down
                            log.exception(
                                "xarm-sim: register %d with payload %s failed", req.register, req.payload.hex()
                            )
                            data, status = b"", P.STATUS_INVALID
                        out = P.reply(req, status, data)
                        if self._visible() != before:
                            self._changes += 1
                    conn.sendall(out)
        except OSError:
            return
        finally:
            with contextlib.suppress(OSError):
                conn.close()

    def _handle(self, req: P.Request) -> bytes:
        r, p = req.register, req.payload
        if r == P.GET_VERSION:
            return self.cfg.version_string().encode().ljust(40, b"\0")
        if r == P.GET_ROBOT_SN:
            return (self.cfg.serial.encode() + b"\0" + self.cfg.box_serial.encode()).ljust(40, b"\0")
        if r == P.GET_STATE:
            return bytes([self.reported_state()])
        if r == P.GET_CMDNUM:
            return struct.pack(">H", 0)
        if r == P.GET_ERROR:
            return bytes([self.error, self.warning])
        if r == P.CLEAN_ERR:
            if not self.faults.estop_pressed:
                self.error = 0
            return b""
        if r == P.CLEAN_WAR:
            if not self.faults.sticky_warning:
                self.warning = 0
            return b""
        if r == P.MOTION_EN:
            enable = bool(p[1]) if len(p) >= 2 else True
            if enable and self.faults.estop_pressed:
                return b""
            self.enabled = enable
            if not enable:
                self.state = STATE_STOP
                self.robot.stop()
            return b""
        if r == P.SET_MODE:
            self._mode_pending = p[0] if p else 0
            return b""
        if r == P.SET_STATE:
            self._set_state(p[0] if p else 0)
            return b""
        if r == P.SET_COLLIS_SENS:
            if p and 0 <= p[0] <= 5:
                self.sensitivity = p[0]
            return b""
        if r == P.SET_TCP_OFFSET:
            if len(p) >= 24:
                self.tcp_offset = np.array(P.floats(p, 6), float)
            return b""
        if r == P.GET_TCP_POSE:
            return P.pack_floats(self._snapshot()["pose"])
        if r == P.GET_JOINT_POS:
            snap = self._snapshot()
            groups = (p[0] & 0x0F) if p else 1
            vectors = [snap["q"], snap["dq"], snap["torques"]][: max(1, groups)]
            return b"".join(P.pack_floats([*v, 0.0]) for v in vectors)
        if r == P.MOVE_SERVOJ:
            self._servo(np.array(P.floats(p, 6), float) if len(p) >= 24 else None)
            return b""
        if r == P.RS485_RTU:
            return self._tool_modbus(p)
        if r == P.TGPIO_R16B:
            addr = P.u16(p, 1) if len(p) >= 3 else 0
            return struct.pack(">i", P.BAUD_2M_INDEX if addr == P.BAUD_REGISTER else 0)
        if r in (P.TGPIO_W16B, P.FEEDBACK_CHECK, P.SET_FEEDBACK_TYPE):
            return b""
        log.debug("xarm-sim: register %d is not simulated", r)
        return b""

    def _set_state(self, s: int) -> None:
        if s == STATE_RUN:
            if self.error or not self.enabled:
                return  # the reply's status byte says why (error, or not ready)
            self.mode = self._mode_pending
            self.state = STATE_RUN
            self.robot.recover()
            self._target = None
        elif s == STATE_PAUSE:
            self.state = STATE_PAUSE
            self.robot.stop()
        elif s == STATE_STOP:
            self.state = STATE_STOP
            self.robot.stop()

    def _servo(self, q: np.ndarray | None) -> None:
        """A servo joint command: moves the arm only in mode 1 / state 0, enabled, without an error."""
        if q is None or self.mode != 1 or self.state != STATE_RUN or not self.enabled or self.error:
            self.counts["refused"] += 1
            return  # the status byte carries error / not ready
        if np.any(q < self.limits[:, 0]) or np.any(q > self.limits[:, 1]) or not np.all(np.isfinite(q)):
            self._fault_stop(23)
            return
        ref = self._target if self._target is not None else self.robot.read_state().q
        if float(np.max(np.abs(q - ref))) > self.cfg.max_servo_step_rad:
            self._fault_stop(24)
            return
        self._target = q
        self.robot.servo(np.clip(q, self.robot._lower, self.robot._upper))  # the URDF's limits are 6e-6 rad inside
        self.counts["servo"] += 1
        self.servo_log.append((time.monotonic(), q.copy()))

    def _tool_modbus(self, p: bytes) -> bytes:
        """The xArm Gripper behind the tool RS-485: a Modbus-RTU frame (no CRC) in, its reply out."""
        if len(p) < 6 or p[1] != P.GRIPPER_ID or not self.cfg.gripper:
            return bytes([P.TOOL_HOST])  # no slave answers: the SDK reports a length error
        func, addr = p[2], P.u16(p, 3)
        head = bytes([P.TOOL_HOST, P.GRIPPER_ID, func])
        if func == 0x10:
            count = P.u16(p, 5)
            values = p[8 : 8 + 2 * count]
            if addr == P.GRIP_ENABLE and len(values) >= 2:
                self.gripper_enabled = bool(P.u16(values))
            elif addr == P.GRIP_TARGET and len(values) >= 4:
                self._gripper_target = int(np.clip(struct.unpack(">i", values[:4])[0], 0, GRIPPER_UNITS))
                if self.gripper_enabled and not self.faults.gripper_error:
                    self.robot.set_gripper(self._gripper_target * GRIPPER_MAX / GRIPPER_UNITS)
            elif addr == P.GRIP_RESET_ERROR:
                self.faults.gripper_error = 0
            return head + p[3:7]
        if func == 0x03:
            if addr == P.GRIP_POSITION:
                units = round(self._snapshot()["opening"] * GRIPPER_UNITS / GRIPPER_MAX)
                return head + bytes([4]) + struct.pack(">i", int(units))
            if addr == P.GRIP_ERROR:
                return head + bytes([2]) + struct.pack(">H", self.faults.gripper_error)
            count = P.u16(p, 5)
            return head + bytes([2 * count]) + bytes(2 * count)  # versions, status: zeros (idle)
        return head

    # ------------------------------------------------------------------ report socket
    def _serve_reports(self, conn: socket.socket) -> None:
        """Reports at report_hz, and at once after a state, mode or code change (the SDK reads state and mode from
        them, and warns about the mode while they lag)."""
        period = 1.0 / self.cfg.report_hz
        nxt, seen = time.monotonic(), -1
        try:
            while self._alive():
                now = time.monotonic()
                due = now >= nxt
                changed = self.cfg.report_on_change and seen != self._changes
                if not self.faults.reports_stalled and (due or changed):
                    seen = self._changes
                    conn.sendall(P.report_packet(self._report()))
                    self.counts["reports"] += 1
                if due:  # the schedule runs on while stalled (a stalled loop must not spin)
                    nxt = max(nxt + period, now)
                self._stop.wait(min(0.01, max(0.001, nxt - time.monotonic())))
        except OSError:
            return
        finally:
            with contextlib.suppress(OSError):
                conn.close()

    def _report(self) -> P.ReportFields:
        snap = self._snapshot()
        with self._lock:
            bits = 0xFF if self.enabled else 0
            return P.ReportFields(
                state=self.reported_state(snap["dq"]),
                mode=self.mode,
                cmd_count=0,
                angles=np.array([*snap["q"], 0.0]),
                pose=snap["pose"],
                torques=np.array([*snap["torques"], 0.0]),
                brakes=bits,
                enables=bits,
                error=self.error,
                warning=self.warning,
                tcp_offset=self.tcp_offset.copy(),
                collision_sensitivity=self.sensitivity,
                robot_type=self.cfg.robot_type,
                firmware=f"v{self.cfg.firmware}",
            )


@contextlib.contextmanager
def sdk_control_port(port: int) -> Iterator[None]:
    """Point the SDK's command port at `port` for the duration (the tcp transport's client side)."""
    from xarm.core.config.x_config import XCONF

    old = XCONF.SocketConf.TCP_CONTROL_PORT
    XCONF.SocketConf.TCP_CONTROL_PORT = port
    try:
        yield
    finally:
        XCONF.SocketConf.TCP_CONTROL_PORT = old
