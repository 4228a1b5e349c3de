"""The xArm's code tables: controller errors and warnings, SDK return codes, the gripper's; each with what to do."""

from __future__ import annotations

_MANUAL = "see the xArm user manual"
_SUPPORT = "power-cycle the control box; if it repeats, contact UFACTORY support"

# Controller error codes (C..): the titles follow the SDK's own table (xarm/core/config/x_code.py,
# ControllerErrorCodeMap, SDK 1.18.4); the advice is the kit's. code: (meaning, what to do)
CONTROLLER_ERRORS: dict[int, tuple[str, str]] = {
    1: ("the emergency stop button on the control box is pushed", "release it, then recover()"),
    2: ("the emergency IO of the control box is triggered", "ground both EI inputs of the control box, then recover()"),
    3: ("the emergency stop of the three-state switch is pressed", "release the switch, then recover()"),
    10: (
        "servo motor error",
        "recover(); if it repeats, power-cycle the arm and read the servo code in UFACTORY Studio",
    ),
    **{
        10 + j: (
            f"servo motor {j} error",
            f"joint {j}'s drive reported a fault: recover(); if it repeats, power-cycle the arm ({_MANUAL})",
        )
        for j in range(1, 8)
    },
    18: ("force torque sensor communication error", "check that the sensor is fitted and cabled, then recover()"),
    19: ("end effector communication error", "check the gripper's cable and its baud rate setting, then recover()"),
    21: ("kinematic error", "the target is unreachable or at a singularity: send a reachable target, then recover()"),
    22: ("self-collision error", "the target makes the arm hit itself: move it clear (manual mode), then recover()"),
    23: ("joint angle exceeds limit", "a target is beyond the controller's joint limits: check them, then recover()"),
    24: (
        "speed exceeds limit",
        "servo steps are too large for the rate (each runs at top speed): lower the trajectory speed or "
        "max_joint_step_rad, then recover()",
    ),
    25: ("planning error", f"recover(); if it repeats, send a smoother trajectory ({_MANUAL})"),
    26: ("Linux RT error", f"recover(); {_SUPPORT}"),
    27: ("command reply error", f"check the network link, then recover(); {_SUPPORT}"),
    28: ("end module communication error", f"check the end-effector cable, then recover(); {_SUPPORT}"),
    29: ("other error", f"recover(); {_MANUAL}"),
    30: ("feedback speed exceeds limit", f"slow the trajectory down, then recover(); {_SUPPORT}"),
    31: (
        "collision caused abnormal current",
        "the arm hit something, or its payload is set wrong: clear the obstacle, check the TCP load and the "
        "collision sensitivity, then recover()",
    ),
    32: ("three-point circle calculation error", "re-plan the arc command, then recover()"),
    33: ("controller GPIO error", f"check the controller's GPIO module; {_SUPPORT}"),
    34: ("recording timeout", "a trajectory recording passed 5 minutes: record again, shorter"),
    35: (
        "safety boundary limit",
        "the TCP reached the safety boundary: move it back inside (manual mode), then recover()",
    ),
    36: ("too many delay commands", f"at most 36 delayed or position-triggered IO commands may wait; {_MANUAL}"),
    37: ("abnormal movement in manual mode", "check the TCP payload and mounting settings, then recover()"),
    38: ("abnormal joint angle", f"press the emergency stop on the control box; {_SUPPORT}"),
    39: ("abnormal communication between master and slave IC of the power board", _SUPPORT),
    40: ("no error-free joint trajectory could be solved", "move the target elsewhere, then recover()"),
    41: ("the friction file's content is invalid", f"restart with the control box's emergency stop; {_SUPPORT}"),
    42: ("the calibration file's content is invalid", f"restart with the control box's emergency stop; {_SUPPORT}"),
    50: ("six-axis force torque sensor read error", f"check the sensor, then recover(); {_MANUAL}"),
    51: ("six-axis force torque sensor set-mode error", f"check the sensor, then recover(); {_MANUAL}"),
    52: ("six-axis force torque sensor set-zero error", f"check the sensor, then recover(); {_MANUAL}"),
    53: ("six-axis force torque sensor overloaded or reading beyond its limit", "unload the sensor, then recover()"),
    60: (
        "linear speed exceeds limit in servo mode",
        "the TCP moved faster than ~1.2 m/s: lower max_tcp_step_m x servo_rate_hz or the trajectory speed (fast "
        "joints near full extension), then recover()",
    ),
    110: ("robot arm base board communication error", _SUPPORT),
    111: ("control box external RS-485 device communication error", f"check the external RS-485 device; {_SUPPORT}"),
}
ESTOP_ERRORS = (1, 2, 3)  # a person or a circuit must act before recover() can help

# Controller warning codes (W..), from the SDK's ControllerWarnCodeMap.
CONTROLLER_WARNINGS: dict[int, str] = {
    11: "the controller's command cache is full",
    12: "a command's parameter is wrong",
    13: "the command's control code does not exist",
    14: "the command's parameters have no solution",
    15: "the modbus command queue is full",
}

# What an SDK call's return code means (the SDK's APIState, xarm/x3/code.py, and XCONF.UxbusState).
API_CODES: dict[int, str] = {
    -9: "emergency stop (the arm is in state 4)",
    -8: "out of range (a joint target beyond the SDK's joint limits for this arm)",
    -7: "joint angle limit",
    -6: "cartesian position limit",
    -4: "command does not exist",
    -3: "API exception (a parameter error)",
    -2: "the arm is not ready (motion not enabled or state not set)",
    -1: "the arm is not connected",
    1: "the controller has an uncleared error",
    2: "the controller has an uncleared warning",
    3: "response timeout",
    4: "TCP reply length error",
    5: "TCP reply number error",
    6: "TCP protocol flag error",
    7: "TCP reply does not match the command",
    8: "send error (network)",
    9: "state is not ready to move (the arm was stopped: set_state(0) again)",
    10: "the result is invalid",
    11: "other error",
    12: "parameter error",
    20: "host id error (tool RS-485)",
    21: "modbus baud rate not supported",
    22: "the tool's modbus baud rate is not correct",
    23: "modbus reply length error",
    100: "waiting for the operation to finish timed out",
    101: "too many failed checks while waiting for the operation",
    102: "the end effector (gripper) has a fault",
    103: "the end effector (gripper) is not enabled",
}

# What the kit does about a return code of an SDK call (the driver's recovery per code).
RECOVERY: dict[int, str] = {
    -9: "the arm was stopped from outside (emergency stop or set_state(4)): recover() re-enables it",
    -8: "the target is outside this arm's joint limits (narrower on arms with serial 1305 and later)",
    -2: "recover() enables motion and sets the state",
    -1: "reconnect: check the cable, power and ip",
    1: "read the controller's error above and recover()",
    3: "the controller did not answer in time: check the link, then reconnect",
    9: "the arm was stopped (state 4) from outside: recover() sets the state again",
    102: "clean the gripper's error (clean_gripper_error) or power-cycle the gripper, then recover()",
    103: "enable the gripper (recover() does)",
}

# The xArm Gripper's own error register (0x000F), as the SDK's GripperErrorCodeMap titles it. Every one is cleared by
# re-enabling the gripper (clean_gripper_error, then set_gripper_enable), as the SDK's advice says.
GRIPPER_ERRORS: dict[int, str] = {
    9: "current detection error",
    11: "current over the limit",
    12: "speed over the limit",
    14: "position command over the limit",
    15: "EEPROM read or write error",
    20: "driver IC hardware error",
    21: "driver IC initialisation error",
    23: "large motor position deviation (are the fingers blocked?)",
    25: "command over the software limit",
    26: "feedback position over the software limit",
    33: "drive overloaded",
    34: "motor overloaded",
    36: "driver type error",
}


def describe_error(code: int) -> str:
    """'C31 (collision caused abnormal current): what to do' for a controller error code."""
    meaning, todo = CONTROLLER_ERRORS.get(code, ("not known to the kit", _MANUAL))
    return f"C{code} ({meaning}): {todo}"


def describe_warning(code: int) -> str:
    """'W11 (meaning)' for a controller warning code."""
    return f"W{code} ({CONTROLLER_WARNINGS.get(code, f'not known to the kit: {_MANUAL}')})"


def describe_return(code: int) -> str:
    """'return code 9 (meaning; what to do)' for an SDK call's return code."""
    meaning = API_CODES.get(code, f"not known to the kit: {_MANUAL}")
    todo = RECOVERY.get(code)
    return f"return code {code} ({meaning}{'; ' + todo if todo else ''})"


def describe_gripper(code: int) -> str:
    """'gripper error 8 (meaning)' for the xArm Gripper's error register."""
    return f"gripper error {code} ({GRIPPER_ERRORS.get(code, 'not known to the kit: see the xArm Gripper manual')})"
