"""The kit's exception types: each message says what went wrong and what to do about it."""


class FameError(Exception):
    """Base class of every error the kit raises on purpose."""


class EpisodeError(FameError):
    """An episode file is missing, truncated, corrupt or not in the kit's format."""


class CheckpointError(FameError):
    """A policy checkpoint is missing, unsafe (a pickle) or does not match what the caller needs."""


class ConfigError(FameError):
    """A configuration value is out of range or inconsistent with another."""


class EncoderError(FameError):
    """An encoder name is unknown, or its weights cannot be found or do not fit the architecture."""


class DatasetError(FameError):
    """A dataset is empty or its episodes disagree with each other (image size, action size)."""


class RobotError(FameError):
    """A robot (real or mock) refused a command, reported an error code, or the connection to it failed."""


class SafetyError(FameError):
    """The control loop's safety layer stopped the robot (emergency stop, repeated rejections, an unsafe jump)."""


class KinematicsError(FameError):
    """Inverse kinematics found no solution within the tolerances, or a model file is missing or inconsistent."""


class CameraError(FameError):
    """A camera could not be opened or stopped delivering frames within its timeout."""


class CalibrationError(FameError):
    """A camera or hand-eye calibration cannot be made or trusted: too few views, a board never seen, a high error."""


class InteropError(FameError):
    """A foreign dataset (LeRobot) cannot be written or read as the kit's episodes: its version, features or units."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C at a stage where the command knows better than its usual line what it kept: the message says it."""
