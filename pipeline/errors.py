"""The focusd exception tree.

Every error focusd raises on purpose derives from :class:`FocusdError`, and every leaf
is also a built-in (``ValueError``, ``TimeoutError``, ``OSError``...), so callers can catch
either the focusd meaning or the Python one. The command line turns these into one-line
messages and exit code 1 (2 for usage and configuration errors).
"""

from __future__ import annotations


class FocusdError(Exception):
    """Base of every error focusd raises deliberately."""


class StackError(FocusdError, ValueError):
    """A focal stack (recorded directory, folder of images or array) is unusable as given."""


class MissingOpticsError(StackError):
    """An operation needs optics (focal length, f-number, pixel pitch, lens positions) the
    stack does not carry. The message names the command-line flag that supplies it."""


class ImageIOError(FocusdError, OSError):
    """An image file could not be read or written."""
