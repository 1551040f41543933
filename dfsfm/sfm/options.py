"""The error a run ends with (`SfMError`) and the check of one configuration value, with one message
form: ``option=value must be what``."""

from __future__ import annotations


def require(value, option: str, ok, what: str, number: bool = True) -> None:
    """Raise `ValueError` naming `option` unless `ok(value)` holds; with `number` (default) the value
    must also be an int or a float (a bool is not a number here)."""
    if number and (isinstance(value, bool) or not isinstance(value, (int, float))):
        raise ValueError(f"{option}={value!r} must be {what}")
    try:
        good = ok(value)
    except TypeError:
        good = False
    if not good:
        raise ValueError(f"{option}={value!r} must be {what}")


class SfMError(RuntimeError):
    """A run that cannot go on; the message says why and names the input or option."""


class NoModelError(SfMError):
    """The coarse stage built no model of the images (the message says why)."""


def error_line(e: BaseException) -> str:
    """The last line of an exception's message (OpenCV's and COLMAP's carry a trace above it)."""
    text = str(e).strip()
    return text.splitlines()[-1] if text else "(no message)"
