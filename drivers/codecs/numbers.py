"""Guarded number conversions: a peer's number becomes a finite float or a ParseError, nothing else.

Python's conversions fail in ways a codec must not let out: ``float(10**400)`` and
``math.isfinite(10**400)`` raise :class:`OverflowError` (not a ValueError), ``int("9" * 5000)``
raises ValueError past ``sys.int_max_str_digits``, ``float("9" * 400)`` and JSON's ``1e999`` are
``inf``, and ``repr`` of a huge integer raises too. A JSON integer of 401 digits from a DVL or a
UGPS ended ``companion run`` this way (issue 18). Every codec converts a peer's number through
these helpers, so the rule lives in one place:

* :func:`finite_number` -- a decoded JSON value (int or float, not bool) as a finite float;
* :func:`finite_int` -- a decoded JSON integer whose float image is finite (times in us);
* :func:`finite_text` -- the float of a text field already matched by a codec's grammar;
* :func:`show` -- a short, safe repr of a peer's value for an error message.
"""

from __future__ import annotations

import math
from typing import Any

from drivers.errors import InvalidMeasurementError, ParseError

#: Longest text of a peer's value an error message quotes (a log line stays a line).
SHOW_CHARS = 40


def show(value: Any) -> str:
    """``repr(value)`` cut to :data:`SHOW_CHARS` characters; a huge integer as its digit count
    (its repr would raise past ``sys.int_max_str_digits``, and is useless in a log anyway)."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 128:
        return f"<integer of ~{int(value.bit_length() * 0.30103) + 1} digits>"
    try:
        text = repr(value)
    except ValueError:  # a huge integer nested in a list or dict
        return f"<{type(value).__name__} holding a huge integer>"
    return text if len(text) <= SHOW_CHARS else text[: SHOW_CHARS - 3] + "..."


def _not_finite(name: str, value: Any, raw: bytes) -> InvalidMeasurementError:
    return InvalidMeasurementError(
        f"{name}: not finite: {show(value)}", raw=raw, reason="not_finite"
    )


def finite_number(value: Any, name: str, raw: bytes = b"") -> float:
    """A decoded number (int or float, never bool) as a finite float.

    Raises:
        ParseError: not a number (a string, null, a bool, a list).
        InvalidMeasurementError: reason ``not_finite`` for NaN, +-inf, or an integer beyond
            the float range (``float()`` would raise OverflowError).
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParseError(f"{name} must be a number, got {show(value)}", raw=raw)
    try:
        v = float(value)
    except OverflowError:
        raise _not_finite(name, value, raw) from None
    if not math.isfinite(v):
        raise _not_finite(name, value, raw)
    return v


def finite_int(value: Any, name: str, raw: bytes = b"") -> int:
    """A decoded integer (never bool) whose float image is finite: safe to divide or scale.

    Raises ParseError (not an integer) or InvalidMeasurementError ``not_finite`` (beyond the
    float range)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ParseError(f"{name} must be an integer, got {show(value)}", raw=raw)
    if value.bit_length() > 1023:  # float(value) would raise OverflowError
        raise _not_finite(name, value, raw)
    return value


def finite_text(text: str, name: str, raw: bytes = b"") -> float:
    """``float(text)`` of a field the caller's grammar has already matched as a decimal, or
    InvalidMeasurementError ``not_finite`` when it does not fit a float (a 400-digit run or
    an exponent of 999 give inf). ParseError for text float() does not take."""
    try:
        v = float(text)
    except (ValueError, OverflowError):
        raise ParseError(f"{name}: not a number: {show(text)}", raw=raw) from None
    if not math.isfinite(v):
        raise _not_finite(name, text, raw)
    return v
