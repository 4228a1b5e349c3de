"""The real UFACTORY xArm6 through the vendor's SDK: servo streaming under rate and step caps, errors with meanings."""

from __future__ import annotations

import ipaddress
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from deploy.kinematics import Kinematics
from deploy.model import GRIPPER_MAX, JOINTS, TCP_OFFSET
from deploy.robot import Clock, Robot, RobotState, WallClock
from deploy.xarm import protocol
from deploy.xarm.codes import ESTOP_ERRORS, describe_error, describe_gripper, describe_return, describe_warning
from fame.errors import ConfigError, RobotError
from fame.geometry import rpy_matrix

log = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'fame-kit[xarm]'"
UDS_IP = "127.0.0.1"  # the one address the SDK may reach through its Unix socket (see connect())
XARM6_TYPE = 6  # the SDK's device type of the xArm6 whose kinematics the kit models (X4); 8, 9, 11, 12 differ
MAX_SERVO_RATE = 250.0  # Hz: the controller drops servo commands beyond this
MAX_TCP_STEP = 0.010  # m per servo command: the vendor's ceiling (servo commands run at top speed)
SERVO_LINEAR_SPEED_LIMIT = 1.2  # m/s: the controller's servo-mode TCP speed check (C60), 1.2 x 1000 mm/s
GRIPPER_UNITS = 850  # SDK gripper position at GRIPPER_MAX, in 0.1 mm
SERVO_MODE, POSITION_MODE, MANUAL_MODE = 1, 0, 2
STATE_MOTION, STATE_STOP = 0, 4
_OK_WITH_FLAGS = (0, 1, 2)  # getter codes whose data is valid: 1/2 only flag an uncleared controller error/warning
_RPY_TOLERANCE = 0.01  # rad: the kit's TCP frame has no rotation relative to the flange
_CLEAN_OK = (0, 1, 2)  # clean_error/clean_warn/set_collision_sensitivity skip the SDK's _check_code: 1/2 flag the
# other kind of code still pending, so success is read back with get_err_warn_code instead
_LINK_DOWN = (-1, 3, 8)  # not connected, no reply in time, send failed
_GRIPPER_API_CODES = (20, 21, 22, 23, 100, 101, 102, 103)  # tool modbus and end-effector codes


@dataclass(frozen=True)
class XArmConfig:
    """A real xArm6 with the xArm Gripper. The caps are the last line of defence at the controller's own limits; the
    safety layer and the trajectory keep normal motion well inside them."""

    ip: str
    servo_rate_hz: float = 200.0  # at most 250 (the controller's ceiling)
    max_tcp_step_m: float = 0.005  # per command, at most 0.010 (vendor); 5 mm at 200 Hz is 1 m/s, under C60's 1.2
    max_joint_step_rad: float = 0.03  # per command: the arm's top speed (3.14 rad/s) at 100 Hz
    collision_sensitivity: int = 3  # 1 (least) .. 5 (most); 0 would disable collision detection
    tcp_offset_m: float = TCP_OFFSET  # what the controller's TCP offset (z, along the flange) should be
    tcp_offset_tolerance_m: float = 0.002
    gripper: bool = True  # an xArm Gripper is fitted
    gripper_speed: float = 5000.0  # SDK units (r/min), as in the vendor's gripper example
    settle_s: float = 0.1  # wait after entering servo mode, as the vendor's servo example does
    slow_call_s: float = 0.05  # an SDK call blocking longer is counted (a poor network blocks ~190 ms)
    log_every_s: float = 5.0  # repeated warnings of one kind are logged at most this often
    report_timeout_s: float = 1.0  # no report (port 30002) for this long stops the arm: its state is unknown

    def __post_init__(self) -> None:
        if not self.ip:
            raise ConfigError("xArm ip is empty: give the control box's address, e.g. 192.168.1.185")
        try:
            ipaddress.IPv4Address(self.ip)
        except ValueError:
            raise ConfigError(
                f"xArm ip {self.ip!r} is not a dotted IPv4 address (e.g. 192.168.1.208): the xArm SDK would take "
                "anything else for a serial port"
            ) from None
        if not 0 < self.servo_rate_hz <= MAX_SERVO_RATE:
            raise ConfigError(
                f"servo_rate_hz={self.servo_rate_hz} is outside 0..{MAX_SERVO_RATE:g} Hz the xArm accepts"
            )
        if not 0 < self.max_tcp_step_m <= MAX_TCP_STEP:
            raise ConfigError(
                f"max_tcp_step_m={self.max_tcp_step_m} is outside 0..{MAX_TCP_STEP} m: the vendor allows at most "
                "10 mm per servo command, which the arm executes at top speed"
            )
        if not 0 < self.max_joint_step_rad <= 0.1:
            raise ConfigError(f"max_joint_step_rad={self.max_joint_step_rad} is outside 0..0.1 rad per servo command")
        if self.collision_sensitivity == 0:
            raise ConfigError(
                "collision_sensitivity=0 disables the xArm's collision detection: use 1 (least sensitive) .. 5"
            )
        if self.collision_sensitivity not in range(1, 6):
            raise ConfigError(f"collision_sensitivity={self.collision_sensitivity} is outside 1..5")
        for name in ("tcp_offset_tolerance_m", "gripper_speed", "slow_call_s", "log_every_s", "report_timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive, got {getattr(self, name)}")
        if self.settle_s < 0:
            raise ConfigError(f"settle_s must not be negative, got {self.settle_s}")


def _load_sdk() -> Callable[..., Any]:
    try:
        from xarm.wrapper import XArmAPI
    except ImportError as e:
        raise RobotError(f"the xArm SDK (xarm-python-sdk) is not installed: {INSTALL_HINT}") from e
    return XArmAPI


class XArmRobot(Robot):
    """An xArm6 in servo mode (mode 1), angles in radians throughout.

    `servo()` never sends two commands closer than `min_interval_s`: 80% of the servo period (a loop at the same rate
    jitters by a fraction of a period, and waiting for the exact slot would delay nearly every command), and never
    closer than the controller's 250 Hz ceiling. A command that comes sooner waits (sleeps on `clock`) for its slot
    rather than being dropped, so no target is lost; each wait is counted as `rate_waits`. Each command is then capped
    against the last one *sent*: if the joint step exceeds `max_joint_step_rad` or the TCP (by FK) would move more than
    `max_tcp_step_m`, the command goes only part of the way along the joint-space line towards the target
    (`step_clips`), so repeating a far target approaches it at the cap. `servo()` is meant for one thread (the servo
    cycle); `stop()` may come from any.
    """

    name = "xarm"
    max_servo_rate = MAX_SERVO_RATE

    def __init__(
        self,
        cfg: XArmConfig,
        clock: Clock | None = None,
        kinematics: Kinematics | None = None,
    ) -> None:
        self.cfg = cfg
        self.clock: Clock = clock or WallClock()
        self.kin = kinematics or Kinematics()
        self._lower = np.array([j.lower for j in JOINTS])
        self._upper = np.array([j.upper for j in JOINTS])
        self.min_interval_s = max(0.8 / cfg.servo_rate_hz, 1.0 / MAX_SERVO_RATE)
        self._api: Any = None
        self._stopped = False  # the latch: servo() refuses until recover()
        self._halted = False  # the controller acknowledged state 4
        self._last_sent = np.zeros(6)
        self._last_sent_tcp = np.zeros(3)
        self._last_send_t = -math.inf
        self._last_gripper: int | None = None
        self._last_log: dict[str, float] = {}
        self._info: dict[str, Any] = {}
        self._report_lock = threading.Lock()
        self._report_t = -math.inf  # time.monotonic() of the latest report (reports come on the wall clock)
        self._report_codes = (0, 0)  # (error, warning) of the latest report
        self._warned = 0  # the warning code last counted
        self.interventions: dict[str, int] = {"rate_waits": 0, "step_clips": 0, "slow_calls": 0, "warnings": 0}
        if cfg.max_tcp_step_m * cfg.servo_rate_hz > SERVO_LINEAR_SPEED_LIMIT:
            log.warning(
                "xarm: a full TCP step (%.1f mm at %g Hz = %.2f m/s) exceeds the controller's servo speed check "
                "(%.1f m/s, C60)",
                1000 * cfg.max_tcp_step_m,
                cfg.servo_rate_hz,
                cfg.max_tcp_step_m * cfg.servo_rate_hz,
                SERVO_LINEAR_SPEED_LIMIT,
            )

    @property
    def servo_rate_hz(self) -> float:
        """The rate servo() paces itself to (XArmConfig.servo_rate_hz): the control loop runs at it."""
        return self.cfg.servo_rate_hz

    # ------------------------------------------------------------------ connection
    def connect(self) -> None:
        """Connect, clear old errors, enable motion, set collision sensitivity, enter servo mode, enable the gripper,
        and take the current joints as the reference for the step cap."""
        if self._api is not None:
            return
        factory = _load_sdk()
        try:
            # The SDK tries /tmp/xarmcontroller_uds_<port> before the network whatever the ip; only 127.0.0.1 (the
            # simulator's `fame-deploy xarm-sim`, or a script on the control box) may go there.
            api = factory(self.cfg.ip, is_radian=True, forbid_uds=self.cfg.ip != UDS_IP)
        except RobotError:
            raise
        except Exception as e:
            raise RobotError(f"could not connect to the xArm at {self.cfg.ip}: {e} (check the cable and the ip)") from e
        if not getattr(api, "connected", True):
            raise RobotError(f"could not connect to the xArm at {self.cfg.ip}: check the cable, the ip and ping it")
        self._api = api
        try:
            self._start()
        except BaseException:
            self._api = None
            for call in (lambda: api.set_state(STATE_STOP), api.disconnect):  # leave nothing half-enabled
                try:
                    call()
                except Exception as e:
                    log.warning("xarm: while giving up the connection: %s", e)
            raise

    def _start(self) -> None:
        api, cfg = self._api, self.cfg
        with self._report_lock:  # nothing of an earlier connection carries over
            self._report_t, self._report_codes, self._warned = -math.inf, (0, 0), 0
        self._watch_reports()
        self._check_model()
        err, warn = self._codes()
        if err in ESTOP_ERRORS:
            raise RobotError(f"the xArm reports {describe_error(err)}")
        if err or warn:
            log.warning("xarm: clearing old controller codes at connect: %s", self._describe_codes(err, warn))
            self._clean()
        self._check("motion_enable", api.motion_enable(enable=True))
        # It skips _check_code: 1/2 only flag a code still pending, which _clean() has ruled out or read back below.
        self._check("set_collision_sensitivity", api.set_collision_sensitivity(cfg.collision_sensitivity), _CLEAN_OK)
        self._enter_servo_mode()
        if cfg.gripper:
            self._enable_gripper()
        err, _ = self._codes()
        if err:
            raise RobotError(f"the xArm reports {describe_error(err)} right after connecting")
        self._limits_for(getattr(api, "sn", None))
        self._stopped = self._halted = False
        self._reset_reference()
        self._info = self._identify()

    def _check_model(self) -> None:
        """Refuse anything but the xArm6 the kit's kinematics, limits and simulator model: other 6-axis types have
        other joint ranges (joint 3 is reversed on type 8), and 5- or 7-axis arms other chains."""
        api = self._api
        axis, kind = getattr(api, "axis", None), getattr(api, "device_type", None)
        if (axis, kind) != (6, XARM6_TYPE):
            raise RobotError(
                f"the arm at {self.cfg.ip} is axis {axis}, type {kind} (firmware {getattr(api, 'version', None)}): "
                f"the kit drives only the xArm6 (axis 6, type {XARM6_TYPE}), whose kinematics it models"
            )

    def _watch_reports(self) -> None:
        """Stamp every report (the SDK's report callback) and wait for the first: without reports the SDK's state,
        mode and codes are stale, so the driver stops the arm when they stop coming."""
        api = self._api
        if not hasattr(api, "register_report_callback"):
            return
        api.register_report_callback(
            self._on_report, report_cartesian=False, report_joints=False, report_state=True,
            report_error_code=True, report_warn_code=True, report_mtable=False, report_mtbrake=False,
            report_cmd_num=False,
        )  # fmt: skip
        if not self._await_report(-math.inf, 2 * self.cfg.report_timeout_s + 1.0):
            raise RobotError(
                f"the xArm at {self.cfg.ip} sends no reports (port 30002): check that nothing else holds that port "
                "and that the controller's firmware is 1.9 or later"
            )

    def _await_report(self, since: float, seconds: float) -> bool:
        """Wait up to `seconds` for a report newer than `since` (monotonic s)."""
        deadline = time.monotonic() + seconds
        while self._report_t <= since and time.monotonic() < deadline:
            time.sleep(0.01)
        return self._report_t > since

    def _on_report(self, item: dict[str, Any]) -> None:
        with self._report_lock:
            self._report_t = time.monotonic()
            self._report_codes = (int(item.get("error_code", 0) or 0), int(item.get("warn_code", 0) or 0))

    def _clean(self) -> None:
        """Errors first, then warnings; each call's 1/2 only says the other kind is pending, so the result is read
        back with get_err_warn_code. An error that stays (an emergency stop still pressed) is raised with its
        meaning; a warning that stays is logged."""
        api = self._api
        self._check("clean_error", api.clean_error(), _CLEAN_OK)
        self._check("clean_warn", api.clean_warn(), _CLEAN_OK)
        err, warn = self._codes()
        if err:
            raise RobotError(f"the xArm still reports {describe_error(err)} after clean_error")
        if warn:
            self._warn_limited("warn_stays", f"the controller still warns {describe_warning(warn)} after clean_warn")

    def _enable_gripper(self) -> None:
        api = self._api
        self._check("set_gripper_enable", api.set_gripper_enable(True))
        self._check("set_gripper_mode", api.set_gripper_mode(0))  # 0: position (location) mode
        self._check("set_gripper_speed", api.set_gripper_speed(self.cfg.gripper_speed))

    def _limits_for(self, serial: str | None) -> None:
        """The kit's URDF limits narrowed to the SDK's table for this arm's serial (the SDK refuses beyond it with
        -8, and arms with serials 1305..8499 have narrower joints 2 and 3)."""
        sdk = protocol.joint_limits(serial)
        self._lower = np.maximum([j.lower for j in JOINTS], sdk[:, 0])
        self._upper = np.minimum([j.upper for j in JOINTS], sdk[:, 1])

    def _enter_servo_mode(self) -> None:
        """set_mode(1), set_state(0), and check that the arm left state 4: the SDK maps a refused set_state (status
        error or not ready) to 0, so only get_state tells."""
        self._check("set_mode", self._api.set_mode(SERVO_MODE))
        self._check("set_state", self._api.set_state(STATE_MOTION))  # a mode change takes effect only now
        code, state = self._api.get_state()
        if code in _OK_WITH_FLAGS and state in (STATE_STOP, 5):
            err, _ = self._codes()
            why = f"; the controller reports {describe_error(err)}" if err else " (is motion enabled?)"
            raise RobotError(f"the xArm stayed stopped (state {state}) after set_state(0){why}")
        self.clock.sleep_until(self.clock.now() + self.cfg.settle_s)

    def _reset_reference(self) -> None:
        q, _ = self._joints()
        self._last_sent = q
        self._last_sent_tcp = self.kin.fk(q)[0]
        self._last_send_t = -math.inf

    def _identify(self, quiet: bool = False) -> dict[str, Any]:
        api = self._api
        firmware = getattr(api, "version", None)
        if not firmware and hasattr(api, "get_version"):
            code, firmware = api.get_version()
            firmware = firmware if code == 0 else None
        offset = getattr(api, "tcp_offset", None)
        expected = [0.0, 0.0, 1000 * self.cfg.tcp_offset_m, 0.0, 0.0, 0.0]
        matches = None
        if offset is not None and len(offset) >= 6:
            offset = [float(v) for v in offset[:6]]
            dxyz = np.linalg.norm(np.subtract(offset[:3], expected[:3])) / 1000
            matches = bool(dxyz <= self.cfg.tcp_offset_tolerance_m and np.all(np.abs(offset[3:]) <= _RPY_TOLERANCE))
            if not matches and not quiet:
                log.warning(
                    "xarm: the controller's TCP offset %s (mm, rad) differs from the kit's %s: the TCP pose it reports "
                    "will not match the kit's FK; `fame-deploy doctor --set-tcp-offset` sets it, or fix tcp_offset_m",
                    np.round(offset, 3).tolist(),
                    expected,
                )
        else:
            log.warning("xarm: the controller did not report its TCP offset; FK comparison is unchecked")
        return {
            "firmware": firmware,
            "serial": getattr(api, "sn", None),
            "joint_limits_rad": np.round(np.stack([self._lower, self._upper], 1), 6).tolist(),
            "tcp_offset_mm_rad": offset,
            "expected_tcp_offset_mm_rad": expected,
            "tcp_offset_matches": matches,
        }

    def disconnect(self) -> None:
        """Stop (state 4) unless already stopped, choose position mode (0) for the next user (it takes effect at their
        set_state(0); the arm stays stopped), close the link. Each step is tried even if one before it fails."""
        api = self._api
        if api is None:
            return
        self._api = None
        steps = [] if self._halted else [("set_state(4)", lambda: api.set_state(STATE_STOP))]
        steps += [("set_mode(0)", lambda: api.set_mode(POSITION_MODE)), ("disconnect", lambda: api.disconnect())]
        self._stopped = self._halted = True
        for what, call in steps:
            try:
                code = call()
                if code not in (0, None):
                    log.warning("xarm: %s at shutdown gave %s", what, describe_return(code))
            except Exception as e:
                log.warning("xarm: %s at shutdown failed: %s", what, e)

    # ------------------------------------------------------------------ Robot
    def read_state(self) -> RobotState:
        """Joints, TCP pose and gripper as the controller reports them, stamped on the robot's clock."""
        api = self._connected()
        q, dq = self._joints()
        stamp = self.clock.now()
        code, pose = api.get_position(is_radian=True)
        if code not in _OK_WITH_FLAGS or pose is None:  # _failure names a dead link (it can drop between the reads)
            raise self._failure("get_position", code)
        return RobotState(
            q=q,
            dq=dq,
            gripper=self._read_gripper(),
            tcp_position=np.asarray(pose[:3], float) / 1000.0,
            tcp_rotation=rpy_matrix(*(float(a) for a in pose[3:6])),  # the xArm's rpy: extrinsic x, y, z
            stamp=stamp,
        )

    def _joints(self) -> tuple[np.ndarray, np.ndarray]:
        code, states = self._api.get_joint_states(is_radian=True)
        if code in _LINK_DOWN:
            raise self._failure("get_joint_states", code)
        if code not in _OK_WITH_FLAGS or not states:
            raise RobotError(
                f"get_joint_states failed: {describe_return(code)} (it needs controller firmware 1.9.0 or later)"
            )
        return np.asarray(states[0][:6], float), np.asarray(states[1][:6], float)

    def _read_gripper(self) -> float:
        """The opening (m). A faulted gripper raises: the SDK then returns a bare code (102), not (code, pos)."""
        if not self.cfg.gripper:
            return math.nan
        ret = self._api.get_gripper_position()
        code, pos = (ret, None) if isinstance(ret, int) else (ret[0], ret[1])
        if code in _LINK_DOWN:  # the link dropped after the arm's reads: a dead link, not a gripper to shrug off
            raise self._failure("get_gripper_position", code)
        if code in _GRIPPER_API_CODES:
            raise self._gripper_failure("get_gripper_position", code)
        if code not in _OK_WITH_FLAGS or pos is None:
            self._warn_limited("gripper_read", f"get_gripper_position failed: {describe_return(code)}")
            return math.nan
        return float(pos) * GRIPPER_MAX / GRIPPER_UNITS

    def _gripper_code(self) -> int:
        """The gripper's own error register (0: fine), 0 as well when it cannot be read."""
        ret = self._api.get_gripper_err_code()
        return int(ret[1]) if isinstance(ret, (list, tuple)) and ret[0] == 0 and ret[1] else 0

    def _gripper_failure(self, what: str, code: int) -> RobotError:
        msg = f"{what} failed: {describe_return(code)}"
        try:
            if err := self._gripper_code():
                msg += f"; the gripper reports {describe_gripper(err)}"
        except Exception:  # the link itself may be what failed
            pass
        return RobotError(msg + "; recover() cleans the gripper's error and enables it again")

    def servo(self, q: np.ndarray) -> None:
        """Send one joint target (6,) rad in servo mode, paced to the rate and capped per step."""
        api = self._connected()
        if self._stopped:
            raise RobotError("the xArm is stopped: call recover() before streaming servo commands again")
        q = np.asarray(q, float)
        if q.shape != (6,):
            raise RobotError(f"servo target must be 6 joint angles (rad), got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise RobotError(f"servo target {q} is not finite")
        if np.any(q < self._lower - 1e-9) or np.any(q > self._upper + 1e-9):
            raise RobotError(f"servo target {np.round(q, 4)} is outside the joint limits")
        self._check_reports()
        err, warn = self._report_codes if self._report_t > -math.inf else (int(api.error_code or 0), 0)
        if err:
            self.stop_quietly()
            raise RobotError(f"the xArm reports {describe_error(err)}")
        if warn and warn != self._warned:  # set_servo_angle_j never returns 2: warnings come in the reports
            self._intervene("warnings", f"the controller warns {describe_warning(warn)}")
        self._warned = warn
        earliest = self._last_send_t + self.min_interval_s
        wait = earliest - self.clock.now()
        if wait > 0:
            self._intervene(
                "rate_waits",
                f"servo commands come faster than {1 / self.min_interval_s:g} Hz: waited {1000 * wait:.2f} ms",
            )
            self.clock.sleep_until(earliest)
        cmd = self._cap_step(q)
        t0 = self.clock.now()
        code = api.set_servo_angle_j([*cmd.tolist(), 0.0], is_radian=True)  # 7 values: some SDK versions index 7
        took = self.clock.now() - t0
        self._last_send_t = t0
        if took > self.cfg.slow_call_s:
            self._intervene("slow_calls", f"set_servo_angle_j blocked {1000 * took:.0f} ms (a wired link should be <1)")
        if code != 0:  # 1: an error is pending (the reply's status); 9: stopped from outside (state 4)
            self.stop_quietly()
            raise self._failure("set_servo_angle_j", code)
        self._last_sent = cmd
        self._last_sent_tcp = self.kin.fk(cmd)[0]

    def _cap_step(self, q: np.ndarray) -> np.ndarray:
        """The point along the joint-space line from the last sent command to q that respects both step caps."""
        d = q - self._last_sent
        jmax = float(np.max(np.abs(d)))
        alpha = min(1.0, self.cfg.max_joint_step_rad / jmax) if jmax > 0 else 1.0
        cap = self.cfg.max_tcp_step_m
        if self._tcp_step(alpha, d) > cap:
            lo, hi = 0.0, alpha  # FK is smooth: bisect for the largest fraction within the cap
            for _ in range(30):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if self._tcp_step(mid, d) <= cap else (lo, mid)
            alpha = lo
        if alpha >= 1.0:
            return q
        cmd = self._last_sent + alpha * d
        self._intervene(
            "step_clips",
            f"servo step of {jmax:.3f} rad / {1000 * self._tcp_step(1.0, d):.1f} mm clipped to {alpha:.0%} of the way",
        )
        return cmd

    def _tcp_step(self, alpha: float, d: np.ndarray) -> float:
        return float(np.linalg.norm(self.kin.fk(self._last_sent + alpha * d)[0] - self._last_sent_tcp))

    def set_gripper(self, opening: float) -> None:
        """Opening (m, 0..0.085) as the SDK's 0..850 (0.1 mm); sent only when it changes, since every SDK gripper
        command also reads the gripper back (two round trips)."""
        api = self._connected()
        if not self.cfg.gripper:
            raise RobotError("no gripper configured (XArmConfig.gripper=False)")
        if not np.isfinite(opening):
            raise RobotError(f"gripper opening {opening} is not finite")
        pos = int(np.clip(round(opening * GRIPPER_UNITS / GRIPPER_MAX), 0, GRIPPER_UNITS))
        if pos == self._last_gripper:
            return
        code = api.set_gripper_position(pos, wait=False, wait_motion=False)  # no get_state round trip first
        if code in _GRIPPER_API_CODES:
            raise self._gripper_failure("set_gripper_position", code)
        if code != 0:
            raise self._failure("set_gripper_position", code)
        self._last_gripper = pos

    def stop(self) -> None:
        """Halt now (state 4) and latch: servo() refuses until recover(). On a link that is down nothing can be
        sent: the controller holds its last servo target (servo mode runs only the newest command), which is said."""
        self._stopped = True
        api = self._api
        if api is None:
            return
        if not getattr(api, "connected", True):
            self._warn_limited("stop_down", "the link is down, so no stop could be sent: the arm holds its last target")
            return
        self._check("set_state", api.set_state(STATE_STOP))
        self._halted = True

    def set_tcp_offset(self) -> None:
        """Set the controller's TCP offset to the kit's (tcp_offset_m along the flange's z), in the controller's
        memory until it restarts (UFACTORY Studio's end-effector setting makes it permanent); then servo mode again."""
        api = self._connected()
        offset = [0.0, 0.0, 1000 * self.cfg.tcp_offset_m, 0.0, 0.0, 0.0]
        self._check("set_tcp_offset", api.set_tcp_offset(offset, is_radian=True, wait=True), _CLEAN_OK)
        self._enter_servo_mode()
        self._reset_reference()
        deadline = time.monotonic() + 3 * self.cfg.report_timeout_s  # the reports carry the offset
        while time.monotonic() < deadline:
            self._info = self._identify(quiet=True)
            if self._info["tcp_offset_matches"]:
                return
            time.sleep(0.05)
        raise RobotError(f"the controller's TCP offset is still {self._info['tcp_offset_mm_rad']} after setting it")

    def stop_quietly(self) -> None:
        """stop(), but a failure to send it (the link may be what broke) is logged, not raised."""
        try:
            self.stop()
        except Exception as e:
            log.warning("xarm: could not send the stop: %s", e)

    def _check_reports(self) -> None:
        if self._report_t == -math.inf:
            return  # an SDK without report callbacks
        age = time.monotonic() - self._report_t
        if age > self.cfg.report_timeout_s:
            self.stop_quietly()
            raise RobotError(
                f"no report from the xArm for {age:.1f} s (port 30002): its state and error codes are unknown, so "
                "the arm was stopped; check the network link, then reconnect"
            )

    def emergency_stop(self) -> None:
        """The SDK's emergency stop (set_state(4), repeated until the reports show state 4), latched: servo()
        refuses until recover()."""
        self._stopped = True
        api = self._api
        if api is not None:
            code = api.emergency_stop()
            if code not in (0, None):
                raise self._failure("emergency_stop", code)

    def recover(self) -> None:
        """clean_error, clean_warn, motion_enable, servo mode (set_mode(1), set_state(0)); re-reads the joints as the
        step-cap reference (the arm stopped wherever it was)."""
        api = self._connected()
        if self._report_t > -math.inf and time.monotonic() - self._report_t > self.cfg.report_timeout_s:
            # Reports back after a stall? The SDK drops a report socket silent for 4 s and reconnects 2 s later.
            self._await_report(time.monotonic() - self.cfg.report_timeout_s, 2 * self.cfg.report_timeout_s + 7.0)
        self._check_reports()
        self._clean()
        self._check("motion_enable", api.motion_enable(enable=True))
        self._enter_servo_mode()
        if self.cfg.gripper:  # the SDK marks the gripper disabled after controller errors 1-17, 19 and 28
            if self._gripper_code():
                self._check("clean_gripper_error", api.clean_gripper_error())
            self._enable_gripper()
            if code := self._gripper_code():
                raise RobotError(f"the gripper still reports {describe_gripper(code)} after clean_gripper_error")
        err, _ = self._codes()
        if err:
            raise RobotError(f"the xArm still reports {describe_error(err)} after recover()")
        self._reset_reference()
        self._last_gripper = None
        self._stopped = self._halted = False

    def manual_mode(self, on: bool) -> None:
        """Manual (teach) mode on: the arm goes limp under gravity compensation for a person to move it by hand
        (set_mode(2), set_state(0)); servo commands are refused meanwhile. Off: recover() back into servo mode."""
        api = self._connected()
        if on:
            self._check("set_mode", api.set_mode(MANUAL_MODE))
            self._check("set_state", api.set_state(STATE_MOTION))
            self._stopped = True  # servo() refuses until recover(): no stale target may move the arm on the way out
            return
        self.recover()

    @property
    def stopped(self) -> bool:
        """Whether the stop latch is set (servo() refuses until recover())."""
        return self._stopped

    def info(self) -> dict[str, Any]:
        """What the arm says about itself, the driver's caps and its intervention counts."""
        return {
            "name": self.name,
            "model": "xArm6",
            "ip": self.cfg.ip,
            "connected": self._api is not None,
            "units": "radians, metres",
            "servo_rate_hz": self.cfg.servo_rate_hz,
            "max_tcp_step_m": self.cfg.max_tcp_step_m,
            "max_joint_step_rad": self.cfg.max_joint_step_rad,
            "collision_sensitivity": self.cfg.collision_sensitivity,
            **self._info,
            "interventions": dict(self.interventions),
        }

    # ------------------------------------------------------------------ helpers
    def _connected(self) -> Any:
        if self._api is None:
            raise RobotError("the xArm is not connected: use it as a context manager or call connect()")
        return self._api

    def _codes(self) -> tuple[int, int]:
        """(error_code, warn_code), asked of the controller when the SDK can, else the report's latest."""
        api = self._api
        if hasattr(api, "get_err_warn_code"):
            code, codes = api.get_err_warn_code()
            if code in _OK_WITH_FLAGS and codes:
                err, warn = int(codes[0]), int(codes[1])
                with self._report_lock:  # fresher than the latest report, which servo() reads
                    self._report_codes = (err, warn)
                return err, warn
        return int(api.error_code or 0), int(api.warn_code or 0)

    def _check(self, what: str, code: int | None, ok: tuple[int, ...] = (0,)) -> None:
        if code is not None and code not in ok:
            raise self._failure(what, code)

    @staticmethod
    def _describe_codes(err: int, warn: int) -> str:
        return "; ".join([describe_error(err)] * bool(err) + [describe_warning(warn)] * bool(warn))

    def _failure(self, what: str, code: int) -> RobotError:
        if code in _LINK_DOWN:
            return RobotError(
                f"the link to the xArm at {self.cfg.ip} is down: {what} gave {describe_return(code)}; the controller "
                "holds the last servo target. Check the cable, then connect again"
            )
        msg = f"{what} failed: {describe_return(code)}"
        try:
            err, warn = self._codes()
        except Exception:  # the link itself may be what failed
            err = warn = 0
        if err:
            msg += f"; the controller reports {describe_error(err)}"
        elif warn:
            msg += f"; the controller warns {describe_warning(warn)}"
        else:
            msg += "; check the connection, then recover()"
        return RobotError(msg)

    def _intervene(self, kind: str, message: str) -> None:
        self.interventions[kind] += 1
        self._warn_limited(kind, f"{message} ({self.interventions[kind]} so far)")

    def _warn_limited(self, kind: str, message: str) -> None:
        now = self.clock.now()
        if now - self._last_log.get(kind, -math.inf) >= self.cfg.log_every_s:
            self._last_log[kind] = now
            log.warning("xarm: %s", message)
