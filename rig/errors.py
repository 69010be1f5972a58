"""Project exceptions: errors a person can cause, printed by the CLI as one line."""

from __future__ import annotations


class RigdError(Exception):
    """An error a person can fix: the message names the thing, what was expected, what was
    found and what to do. The CLI prints it on one line and exits non-zero, no traceback."""


class ConfigError(RigdError):
    """A rig file or command-line value that is malformed, mistyped or out of range."""


class DeviceError(RigdError):
    """A camera, rail or USB device that is missing, busy, refusing or misbehaving."""


class DataError(RigdError):
    """A scene, image, calibration or checkpoint file that is missing, truncated or does not fit."""


#: What a thread treats as a device fault — reconnect with back-off and carry on. Anything else
#: raised in a thread (a programming error, a ConfigError) is logged with its traceback and stops
#: the daemon with a non-zero exit. (pyserial's SerialException is an OSError.)
DEVICE_FAULTS: tuple[type[BaseException], ...] = (DeviceError, OSError)
