"""Errors of the rig. Every message names the device (port URL) and says what to do."""
from __future__ import annotations


class RigError(RuntimeError):
    """A hardware or protocol problem the capture cannot recover from by itself."""


class LinkLost(RigError):
    """The serial link failed (cable pulled, device gone)."""


class ResponseTimeout(RigError):
    """The controller stopped answering, or one response was lost."""


class GarbledResponse(RigError):
    """A line from the controller could not be parsed."""


class ControllerReset(RigError):
    """The controller printed its start-up banner unasked (power glitch, watchdog)."""


class ControllerError(RigError):
    """The controller rejected a command with ``error:N``."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


class ControllerAlarm(RigError):
    """The controller raised ``ALARM:N`` (GRBL)."""

    def __init__(self, message: str, code: int):
        super().__init__(message)
        self.code = code


class PositionError(RigError):
    """The position the controller reports is not the one commanded."""


class LedFault(RigError):
    """An LED does not light (or does not go off) as commanded."""


class CameraError(RigError):
    """The camera backend failed to deliver an image."""


class CameraSpecError(ValueError):
    """The camera asked for cannot be built from the given ports (a usage error, found
    before anything is captured)."""
