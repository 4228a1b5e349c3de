"""The real xArm6: the driver over the vendor's SDK, its code tables, and a controller simulator the SDK can drive."""

from deploy.xarm.codes import (
    API_CODES,
    CONTROLLER_ERRORS,
    CONTROLLER_WARNINGS,
    describe_error,
    describe_gripper,
    describe_return,
    describe_warning,
)
from deploy.xarm.driver import XArmConfig, XArmRobot

__all__ = [
    "API_CODES",
    "CONTROLLER_ERRORS",
    "CONTROLLER_WARNINGS",
    "XArmConfig",
    "XArmRobot",
    "describe_error",
    "describe_gripper",
    "describe_return",
    "describe_warning",
]
