"""Driver errors. Each message names the device and what to check."""

from __future__ import annotations

from focusd.pipeline.errors import FocusdError


class DriverError(FocusdError, RuntimeError):
    """A camera or focus actuator failed."""


class DriverTimeout(DriverError, TimeoutError):
    """A device did not answer (a frame, a status reply, a move) within its deadline."""


class FocusRangeError(DriverError, ValueError):
    """A requested lens position lies outside the device's focus range."""


class SweepAborted(DriverError):
    """A sweep stopped before its last frame (cancelled, shut down or failed).

    ``stack`` holds the frames captured so far (a partial :class:`FocalStack`), or None.
    """

    def __init__(self, message: str, *, stack=None):
        super().__init__(message)
        self.stack = stack
