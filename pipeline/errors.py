"""The focusd exception tree.

Every error focusd raises on purpose derives from :class:`FocusdError`, and every leaf
is also a built-in (``ValueError``, ``TimeoutError``, ``OSError``...), so callers can catch
either the focusd meaning or the Python one. The command line turns these into one-line
messages and exit code 1 (2 for usage and configuration errors).

An error about a parameter carries its name (``parameter``, the pipeline's keyword, e.g.
``"focus_dpt"``, ``"k"``, ``"lens_positions_dpt"``), and its message names parameters by those
keywords only. Each front end words them its own way with :func:`worded`: the command line
as its flags, the web API as its JSON fields.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence


class FocusdError(Exception):
    """Base of every error focusd raises deliberately.

    Parameters
    ----------
    *args
        The message (and any further arguments of the built-in base).
    parameter : str or sequence of str, optional
        The keyword name of the parameter at fault, or several: every parameter the message
        names, the one at fault first.

    Attributes
    ----------
    parameter : str or None
        The parameter at fault (the first of ``parameters``).
    parameters : tuple of str
        Every parameter the message names.
    """

    def __init__(self, *args, parameter: str | Sequence[str] | None = None):
        super().__init__(*args)
        if parameter is None:
            names: tuple[str, ...] = ()
        elif isinstance(parameter, str):
            names = (parameter,)
        else:
            names = tuple(parameter)
        self.parameters = names
        self.parameter = names[0] if names else None


class StackError(FocusdError, ValueError):
    """A focal stack (recorded directory, folder of images or array) is unusable as given."""


class MissingOpticsError(StackError):
    """An operation needs optics (focal length, f-number, pixel pitch, lens positions) the
    stack does not carry. ``parameters`` names the missing ones."""


class ImageIOError(FocusdError, OSError):
    """An image file could not be read or written."""


def parameters_of(exc: BaseException) -> tuple[str, ...]:
    """The parameters ``exc`` names: its own ``parameters``, else those of the error it was
    raised from (``raise FrontEndError(str(exc)) from exc``: the same message, rewrapped). An
    error raised ``from None`` has worded its message itself and names none."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        names = getattr(exc, "parameters", ())
        if names:
            return tuple(names)
        exc = exc.__cause__
    return ()


def worded(exc: BaseException, names: Mapping[str, str]) -> str:
    """``str(exc)`` with every parameter it names (:func:`parameters_of`) written as
    ``names`` says (e.g. ``{"focus_dpt": "--focus-dpt"}``); parameters ``names`` lacks stay
    as they are. Whole words only, in one pass (a replacement is never replaced again)."""
    message = str(exc)
    table = {p: names[p] for p in parameters_of(exc) if p in names}
    if not table:
        return message
    pattern = re.compile(
        r"(?<![\w.\-])(" + "|".join(re.escape(p) for p in sorted(table, key=len, reverse=True))
        + r")(?![\w\-])"
    )
    return pattern.sub(lambda m: table[m.group(1)], message)
