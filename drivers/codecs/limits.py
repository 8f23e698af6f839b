"""Plausibility limits: the physical range of each decoded quantity, as data beside each layout.

A frame with a valid checksum can still be absurd: yaw 540 deg, pitch -7e6 deg, 1e6 m/s^2, a
USBL depth of 195 km, a DVL at 30 m/s. Each codec declares, next to its message layout, the
range its sensor can report (:class:`Limit`: bounds, unit, and where they come from) and a
frame holding a value outside it is an ``IMPLAUSIBLE`` rejection naming the field, the value
and the range (:class:`~drivers.errors.ImplausibleError`): never wrapped, never clipped, and
counted like every rejection, so a source sending them turns its health to ``degraded``.

The ranges are the sensor's, not the vehicle's: they catch corruption and misconfiguration
(a unit set to another output), not a vehicle that moves oddly. A unit with another range (a
+-8 g accelerometer, a DVL rated to 20 m/s) sets its own per source, as a codec option::

    codec_options = { limits = { accel_mps2 = [-78.5, 78.5] } }

Every codec's table and its sources are listed in ``docs/reliability.md``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from drivers.codecs.numbers import finite_number, show
from drivers.errors import ConfigError, ImplausibleError, ParseError


def _finite(value: Any) -> bool:
    try:
        finite_number(value, "limit")
    except ParseError:  # not a number, NaN, inf, or an integer beyond the float range
        return False
    return True


@dataclass(frozen=True, slots=True)
class Limit:
    """The inclusive range ``[lo, hi]`` of one quantity (in the unit its name says), and why."""

    lo: float
    hi: float
    source: str = ""


class Limits:
    """The limits of one codec: name -> :class:`Limit`. Immutable; :meth:`configured` returns a
    copy with a source's own ranges."""

    __slots__ = ("_table", "codec")

    def __init__(self, codec: str, table: Mapping[str, Limit]) -> None:
        for name, lim in table.items():
            if not (lim.lo < lim.hi):
                raise ValueError(f"{codec}: limit {name}: lo must be below hi")
        self.codec = codec
        self._table = dict(table)

    def __getitem__(self, name: str) -> Limit:
        return self._table[name]

    def __iter__(self) -> Any:
        return iter(self._table)

    def items(self) -> Any:
        return self._table.items()

    def bounds(self, name: str) -> tuple[float, float]:
        lim = self._table[name]
        return lim.lo, lim.hi

    def configured(self, value: Any) -> Limits:
        """These limits with a source's ``limits`` codec option applied (``None``: unchanged).

        ``value`` is a table ``name = [lo, hi]``; ConfigError naming ``limits.<name>`` for an
        unknown name, a value that is not two finite numbers, or ``lo >= hi``.
        """
        return self.parse(f"codec {self.codec!r}: limits", value)

    def parse(self, key: str, value: Any) -> Limits:
        """:meth:`configured`, with errors naming ``key`` (the option's place in its file): the
        reader of an ``Options`` dataclass's ``limits`` field (:func:`drivers.options.opt`).
        Limits already built (from this table or another) are returned as they are."""
        if value is None:
            return self
        if isinstance(value, Limits):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(
                f"{key}: must be a table of name = [lo, hi]; names: {', '.join(self._table)}"
            )
        table = dict(self._table)
        for name, pair in value.items():
            where = f"{key}.{name}"
            if name not in table:
                raise ConfigError(f"{where}: unknown; known: {', '.join(self._table)}")
            if (
                not isinstance(pair, list | tuple)
                or len(pair) != 2
                or not all(_finite(v) for v in pair)
            ):
                raise ConfigError(
                    f"{where}: must be [lo, hi], two finite numbers, got {show(pair)}"
                )
            lo, hi = float(pair[0]), float(pair[1])
            if not lo < hi:
                raise ConfigError(f"{where}: lo must be below hi, got [{lo:g}, {hi:g}]")
            table[name] = Limit(lo, hi, "configured")
        return Limits(self.codec, table)

    def check(self, name: str, value: float, raw: bytes = b"") -> None:
        """Raise :class:`ImplausibleError` when ``value`` is outside the range of ``name``."""
        lim = self._table[name]
        if not lim.lo <= value <= lim.hi:
            raise ImplausibleError(
                f"{name} = {value:g} outside [{lim.lo:g}, {lim.hi:g}]"
                + (f" ({lim.source})" if lim.source else ""),
                raw=raw,
            )

    def check_all(self, name: str, values: Any, raw: bytes = b"") -> None:
        """:meth:`check` for each component of a vector quantity."""
        lim = self._table[name]
        lo, hi = lim.lo, lim.hi
        for v in values:
            if not lo <= v <= hi:
                self.check(name, v, raw)
