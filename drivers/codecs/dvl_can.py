"""DVL and depth over CAN: a codec driven by a DBC file (decoded with cantools).

No subsea DVL speaks CAN natively: a vehicle with a CAN backbone puts a gateway in front of a
serial/Ethernet DVL, and a DBC file describes the frames that gateway sends. This module turns
those frames into :class:`~drivers.frames.DvlFrame` / :class:`~drivers.frames.DepthFrame`
records and back (docs/dvl_can.md describes the default layout).

* :func:`load_dbc` reads a DBC (``None``: the packaged ``drivers/codecs/dbc/dvl_default.dbc``).
* A *mapping* ties our field names (:data:`FIELDS`) to ``"Message.Signal"`` names of that DBC,
  so another gateway's DBC works without code changes. Units come from the DBC's unit strings
  and are converted to SI here, once.
* :class:`DvlCanCodec` (a :class:`~drivers.codecs.base.CanCodec`) pairs the frames of one DVL sample
  by their rolling counter; :class:`DvlCanEncoder` writes frames for the simulator and tests.

``raw`` of every frame and rejection is the CAN frame as bytes (:func:`frame_bytes`): a 4-byte
big-endian identifier word in the SocketCAN ``can_id`` layout (bits 0-28 the identifier, bit 31
extended, bit 30 remote, bit 29 error frame) followed by the data bytes. A DVL sample's ``raw``
is the raws of its frames in the DBC's message order (by identifier), not in arrival order.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage
from cantools.database.can import Signal as DbcSignal
from cantools.database.errors import DecodeError, EncodeError

from drivers.codecs.base import CanMessageLike, check_options, rejection_from
from drivers.errors import ConfigError, InvalidMeasurementError, ParseError
from drivers.frames import (
    CanFrame,
    DepthFrame,
    DvlFrame,
    Frame,
    Rejection,
    RejectReason,
    frame_bytes,
)

__all__ = [
    "DEFAULT_DBC_NAME",
    "DEFAULT_MAPPING",
    "DEPTH_FIELDS",
    "DVL_FIELDS",
    "FIELDS",
    "STANDARD_GRAVITY_MPS2",
    "DvlCanCodec",
    "DvlCanEncoder",
    "DvlCanLayout",
    "default_dbc_path",
    "load_dbc",
]

DEFAULT_DBC_NAME = "dvl_default.dbc"
STANDARD_GRAVITY_MPS2 = 9.80665

DVL_FIELDS = (
    "velocity_x",
    "velocity_y",
    "velocity_z",
    "velocity_valid",
    "bottom_lock",
    "altitude",
    "figure_of_merit",
    "counter",
    "time_of_validity",
)
DEPTH_FIELDS = ("depth", "pressure", "temperature")
FIELDS = DVL_FIELDS + DEPTH_FIELDS

#: Our field -> ``"Message.Signal"`` in the default DBC. ``counter`` lists one signal per DVL
#: message, comma-separated, because every frame of a sample carries the sample's counter.
DEFAULT_MAPPING: Mapping[str, str] = MappingProxyType(
    {
        "velocity_x": "DVL_Velocity.VelocityX",
        "velocity_y": "DVL_Velocity.VelocityY",
        "velocity_z": "DVL_Velocity.VelocityZ",
        "velocity_valid": "DVL_Velocity.VelocityValid",
        "bottom_lock": "DVL_Velocity.BottomLock",
        "altitude": "DVL_Status.Altitude",
        "figure_of_merit": "DVL_Status.FigureOfMerit",
        "counter": "DVL_Velocity.Counter, DVL_Status.Counter, DVL_Time.Counter",
        "time_of_validity": "DVL_Time.TimeOfValidity",
        "depth": "Depth.Depth",
        "pressure": "Depth.Pressure",
        "temperature": "Depth.Temperature",
    }
)

#: Value-description names (case-insensitive) that mark a signal's "no value" raw value.
INVALID_CHOICE_NAMES = frozenset({"invalid", "notavailable", "not_available", "n/a", "na"})

_ID_MASK = 0x1FFF_FFFF
_FLOAT32_MAX = 3.4028234663852886e38

# DBC unit string -> (factor, offset) so that SI = physical * factor + offset.
_Units = Mapping[str, tuple[float, float]]
_VELOCITY_UNITS: _Units = {"m/s": (1.0, 0.0), "cm/s": (1e-2, 0.0), "mm/s": (1e-3, 0.0)}
_LENGTH_UNITS: _Units = {"m": (1.0, 0.0), "cm": (1e-2, 0.0), "mm": (1e-3, 0.0)}
_TIME_UNITS: _Units = {"s": (1.0, 0.0), "ms": (1e-3, 0.0), "us": (1e-6, 0.0), "µs": (1e-6, 0.0)}
_PRESSURE_UNITS: _Units = {
    "Pa": (1.0, 0.0),
    "hPa": (1e2, 0.0),
    "mbar": (1e2, 0.0),
    "kPa": (1e3, 0.0),
    "dbar": (1e4, 0.0),
    "bar": (1e5, 0.0),
    "MPa": (1e6, 0.0),
}
_TEMPERATURE_UNITS: _Units = {
    "degC": (1.0, 0.0),
    "°C": (1.0, 0.0),
    "C": (1.0, 0.0),
    "Cel": (1.0, 0.0),
    "K": (1.0, -273.15),
}
_FIELD_UNITS: Mapping[str, _Units] = {
    "velocity_x": _VELOCITY_UNITS,
    "velocity_y": _VELOCITY_UNITS,
    "velocity_z": _VELOCITY_UNITS,
    "figure_of_merit": _VELOCITY_UNITS,
    "altitude": _LENGTH_UNITS,
    "depth": _LENGTH_UNITS,
    "time_of_validity": _TIME_UNITS,
    "pressure": _PRESSURE_UNITS,
    "temperature": _TEMPERATURE_UNITS,
}
_FLAG_FIELDS = frozenset({"velocity_valid", "bottom_lock"})
_VELOCITY_FIELDS = ("velocity_x", "velocity_y", "velocity_z")

# One decoded message: our field -> SI value (None: the DBC's Invalid value was sent).
# Flags decode to 1.0 / 0.0 and the counter to its integer value.
_Decoded = dict[str, float | None]


def default_dbc_path() -> Path:
    """Path of the packaged default DBC (``drivers/codecs/dbc/dvl_default.dbc``)."""
    return Path(__file__).with_name("dbc") / DEFAULT_DBC_NAME


def load_dbc(path: str | Path | None = None) -> Database:
    """Load a CAN database (DBC; cantools also reads KCD/SYM/ARXML by suffix).

    ``None`` loads the packaged default. Raises :class:`ConfigError` naming the file when it
    cannot be read, does not parse, is not a CAN database or holds no message.
    """
    p = default_dbc_path() if path is None else Path(path)
    try:
        db = cantools.database.load_file(p, strict=True)
    except OSError as e:
        raise ConfigError(f"DBC file {p}: cannot read it: {e}") from e
    except Exception as e:  # cantools raises parser-specific errors of many types
        raise ConfigError(f"DBC file {p}: not a valid CAN database: {e}") from e
    if not isinstance(db, Database):
        raise ConfigError(f"DBC file {p}: is a diagnostics database, not a CAN database")
    if not db.messages:
        raise ConfigError(f"DBC file {p}: defines no message")
    return db


@dataclass(frozen=True, slots=True)
class _Field:
    """One of our fields bound to one DBC signal, with its unit conversion to SI."""

    name: str
    message: str
    signal: DbcSignal
    kind: Literal["value", "flag", "counter"]
    si_factor: float = 1.0
    si_offset: float = 0.0
    invalid_raw: tuple[float, ...] = ()
    wraps: bool = False

    @property
    def label(self) -> str:
        return f"{self.message}.{self.signal.name}"

    def _raw_limits(self) -> tuple[int, int]:
        n = self.signal.length
        if self.signal.is_signed:
            return -(1 << (n - 1)), (1 << (n - 1)) - 1
        return 0, (1 << n) - 1

    def _in_dbc_range(self, phys: float) -> bool:
        tol = 0.0 if self.signal.is_float else abs(self.signal.scale) / 2
        lo, hi = self.signal.minimum, self.signal.maximum
        return (lo is None or phys >= lo - tol) and (hi is None or phys <= hi + tol)

    def decode(self, raw: float, frame_raw: bytes) -> float | None:
        """Raw signal value -> SI value (``None`` for the Invalid value); ParseError otherwise."""
        if not math.isfinite(raw):
            raise ParseError(
                f"{self.label}: not finite ({raw})", raw=frame_raw, reason="not_finite"
            )
        if self.kind == "flag":
            return 1.0 if raw else 0.0
        if self.kind == "counter":
            return float(raw)
        if raw in self.invalid_raw:
            return None
        phys = raw * self.signal.scale + self.signal.offset
        if not self._in_dbc_range(phys):
            raise ParseError(
                f"{self.label}: {phys:g} {self.signal.unit or ''} outside the DBC range "
                f"[{self.signal.minimum}, {self.signal.maximum}]",
                raw=frame_raw,
            )
        si = phys * self.si_factor + self.si_offset
        if not math.isfinite(si):
            raise ParseError(f"{self.label}: not finite in SI", raw=frame_raw, reason="not_finite")
        return si

    def encode(self, value: float | None) -> float:
        """SI value -> raw signal value; ``None`` -> the DBC's Invalid value.

        Raises ValueError when the value has no raw representation (no Invalid value defined,
        outside the signal's bits or its DBC range, not finite).
        """
        if value is None:
            if not self.invalid_raw:
                raise ValueError(
                    f"{self.label}: no value given and the DBC defines no Invalid value"
                )
            return self.invalid_raw[0]
        if not math.isfinite(value):
            raise ValueError(f"{self.label}: cannot encode non-finite value {value}")
        if self.kind == "flag":
            return 1 if value else 0
        phys = (value - self.si_offset) / self.si_factor
        if self.signal.is_float:
            raw: float = (phys - self.signal.offset) / self.signal.scale
            if self.signal.length == 32 and abs(raw) > _FLOAT32_MAX:
                raise ValueError(f"{self.label}: {value} does not fit in a float32")
        else:
            raw = round((phys - self.signal.offset) / self.signal.scale)
            lo, hi = self._raw_limits()
            if self.wraps:
                raw = lo + (raw - lo) % (hi - lo + 1)
            if not lo <= raw <= hi:
                raise ValueError(f"{self.label}: {value} does not fit in {self.signal.length} bits")
            if raw in self.invalid_raw:
                raise ValueError(f"{self.label}: {value} encodes as the Invalid value")
            phys = raw * self.signal.scale + self.signal.offset
        if not self._in_dbc_range(phys):
            raise ValueError(
                f"{self.label}: {value} outside the DBC range "
                f"[{self.signal.minimum}, {self.signal.maximum}] {self.signal.unit or ''}"
            )
        return raw


@dataclass(frozen=True, slots=True)
class _MessageLayout:
    """A DBC message the codec uses and the fields it carries."""

    message: DbcMessage
    fields: tuple[_Field, ...]
    counter: _Field | None = None

    @property
    def name(self) -> str:
        return str(self.message.name)

    @property
    def key(self) -> tuple[int, bool]:
        return int(self.message.frame_id), bool(self.message.is_extended_frame)

    def decode(self, data: bytes, frame_raw: bytes) -> _Decoded:
        """Decode the data bytes into our fields (SI). Raises ParseError."""
        try:
            raws = self.message.decode(
                data, decode_choices=False, scaling=False, allow_truncated=False, allow_excess=False
            )
        except (DecodeError, ValueError, KeyError, IndexError) as e:
            raise ParseError(f"{self.name}: {e}", raw=frame_raw) from None
        if not isinstance(raws, dict):
            raise ParseError(f"{self.name}: not a plain message", raw=frame_raw)
        out: _Decoded = {}
        for f in (*self.fields, *((self.counter,) if self.counter else ())):
            value = raws.get(f.signal.name)
            if not isinstance(value, int | float):
                raise ParseError(f"{f.label}: missing from the decoded frame", raw=frame_raw)
            out[f.name] = f.decode(value, frame_raw)
        return out

    def encode(self, values: Mapping[str, float | None]) -> bytes:
        """Our fields (SI) -> data bytes; unmapped signals get their initial value or 0."""
        raws: dict[str, float] = {
            s.name: (s.raw_initial if s.raw_initial is not None else 0)
            for s in self.message.signals
        }
        for f in (*self.fields, *((self.counter,) if self.counter else ())):
            raws[f.signal.name] = f.encode(values[f.name])
        try:
            return bytes(self.message.encode(raws, scaling=False, padding=False, strict=False))
        except EncodeError as e:
            raise ValueError(f"{self.name}: {e}") from e


def _split_target(dbc_name: str, name: str, target: str) -> tuple[str, str]:
    msg, sep, sig = target.strip().partition(".")
    if not sep or not msg.strip() or not sig.strip():
        raise ConfigError(
            f"{dbc_name}: mapping {name!r}: {target!r} is not of the form 'Message.Signal'"
        )
    return msg.strip(), sig.strip()


class DvlCanLayout:
    """A DBC and a mapping, checked once and resolved into what decode and encode need.

    Raises :class:`ConfigError` (naming the DBC file) for an unknown field name, a message or
    signal the DBC lacks, an unknown unit, DVL fields spread over several messages without a
    counter in each, or depth fields spread over several messages.
    """

    def __init__(self, dbc: str | Path | None = None, mapping: Mapping[str, str] | None = None):
        self.dbc_name = str(default_dbc_path() if dbc is None else dbc)
        self.database = load_dbc(dbc)
        given = DEFAULT_MAPPING if mapping is None else mapping
        unknown = sorted(set(given) - set(FIELDS))
        if unknown:
            raise ConfigError(
                f"{self.dbc_name}: mapping has unknown field(s) {', '.join(unknown)}; "
                f"known: {', '.join(FIELDS)}"
            )
        self.fields: dict[str, _Field] = {}
        used: dict[tuple[str, str], str] = {}
        for name in FIELDS:
            if name == "counter" or name not in given:
                continue
            msg, sig = _split_target(self.dbc_name, name, given[name])
            self._claim(used, name, msg, sig)
            self.fields[name] = self._bind(name, msg, sig)

        dvl = [f for n, f in self.fields.items() if n in DVL_FIELDS]
        depth = [f for n, f in self.fields.items() if n in DEPTH_FIELDS]
        if not dvl and not depth:
            raise ConfigError(f"{self.dbc_name}: the mapping names no DVL and no depth signal")
        if dvl:
            missing = [n for n in _VELOCITY_FIELDS if n not in self.fields]
            if missing:
                raise ConfigError(f"{self.dbc_name}: mapping lacks {', '.join(missing)}")
        if depth and "depth" not in self.fields and "pressure" not in self.fields:
            raise ConfigError(f"{self.dbc_name}: mapping for depth needs 'depth' or 'pressure'")

        dvl_names = sorted({f.message for f in dvl}, key=self._order)
        counters = self._bind_counters(given.get("counter"), dvl_names, used)
        if len(dvl_names) > 1 and not counters:
            raise ConfigError(
                f"{self.dbc_name}: DVL fields span messages {', '.join(dvl_names)} but the "
                "mapping has no 'counter' to pair them"
            )
        self.dvl_messages: tuple[_MessageLayout, ...] = tuple(
            _MessageLayout(
                self.database.get_message_by_name(m),
                tuple(f for f in dvl if f.message == m),
                counters.get(m),
            )
            for m in dvl_names
        )
        self.counter_modulus: int | None = None
        if counters:
            lengths = {c.signal.length for c in counters.values()}
            if len(lengths) != 1:
                raise ConfigError(f"{self.dbc_name}: counter signals differ in length {lengths}")
            self.counter_modulus = 1 << lengths.pop()

        self.depth_message: _MessageLayout | None = None
        if depth:
            names = {f.message for f in depth}
            if len(names) != 1:
                raise ConfigError(
                    f"{self.dbc_name}: depth fields must be in one message, got {sorted(names)}"
                )
            name = names.pop()
            if name in dvl_names:
                raise ConfigError(f"{self.dbc_name}: message {name} holds both DVL and depth")
            self.depth_message = _MessageLayout(
                self.database.get_message_by_name(name), tuple(depth)
            )
        self.by_key: dict[tuple[int, bool], _MessageLayout] = {
            m.key: m
            for m in (*self.dvl_messages, *((self.depth_message,) if self.depth_message else ()))
        }

    def _order(self, message: str) -> tuple[bool, int]:
        m = self.database.get_message_by_name(message)
        return bool(m.is_extended_frame), int(m.frame_id)

    def _claim(self, used: dict[tuple[str, str], str], name: str, msg: str, sig: str) -> None:
        other = used.setdefault((msg, sig), name)
        if other != name:
            raise ConfigError(
                f"{self.dbc_name}: mapping {name!r} and {other!r} both use {msg}.{sig}"
            )

    def _lookup(self, name: str, msg: str, sig: str) -> tuple[DbcMessage, DbcSignal]:
        try:
            message = self.database.get_message_by_name(msg)
        except KeyError:
            known = ", ".join(sorted(m.name for m in self.database.messages))
            raise ConfigError(
                f"{self.dbc_name}: mapping {name!r}: no message {msg!r} in the DBC (it has {known})"
            ) from None
        try:
            signal = message.get_signal_by_name(sig)
        except KeyError:
            known = ", ".join(s.name for s in message.signals)
            raise ConfigError(
                f"{self.dbc_name}: mapping {name!r}: message {msg} has no signal {sig!r} "
                f"(it has {known})"
            ) from None
        if message.is_container or signal.multiplexer_ids or signal.is_multiplexer:
            raise ConfigError(
                f"{self.dbc_name}: mapping {name!r}: {msg}.{sig} is multiplexed or in a "
                "container message, which this codec does not support"
            )
        return message, signal

    def _bind(self, name: str, msg: str, sig: str) -> _Field:
        _, signal = self._lookup(name, msg, sig)
        if name in _FLAG_FIELDS:
            if signal.is_float:
                raise ConfigError(f"{self.dbc_name}: flag {name!r} ({msg}.{sig}) is a float")
            return _Field(name, msg, signal, "flag")
        units = _FIELD_UNITS[name]
        unit = (signal.unit or "").strip()
        if unit not in units:
            raise ConfigError(
                f"{self.dbc_name}: {msg}.{sig} (mapped to {name!r}) has unit {unit!r}; "
                f"expected one of {', '.join(units)}"
            )
        factor, offset = units[unit]
        if not signal.scale:
            raise ConfigError(f"{self.dbc_name}: {msg}.{sig} (mapped to {name!r}) has scale 0")
        invalid: list[float] = []
        if signal.raw_invalid is not None:
            invalid.append(signal.raw_invalid)
        for raw, label in (signal.choices or {}).items():
            if str(label).strip().lower() in INVALID_CHOICE_NAMES and raw not in invalid:
                invalid.append(raw)
        wraps = name == "time_of_validity" and not signal.is_float
        return _Field(name, msg, signal, "value", factor, offset, tuple(invalid), wraps)

    def _bind_counters(
        self, spec: str | None, dvl_names: list[str], used: dict[tuple[str, str], str]
    ) -> dict[str, _Field]:
        if spec is None or not spec.strip():
            return {}
        counters: dict[str, _Field] = {}
        for target in spec.split(","):
            msg, sig = _split_target(self.dbc_name, "counter", target)
            _, signal = self._lookup("counter", msg, sig)
            self._claim(used, "counter", msg, sig)
            if msg not in dvl_names:
                raise ConfigError(
                    f"{self.dbc_name}: counter {msg}.{sig} is in a message without DVL fields"
                )
            if msg in counters:
                raise ConfigError(f"{self.dbc_name}: message {msg} has two counters")
            if signal.is_float or signal.is_signed or signal.scale != 1 or signal.offset != 0:
                raise ConfigError(
                    f"{self.dbc_name}: counter {msg}.{sig} must be an unscaled unsigned integer"
                )
            counters[msg] = _Field("counter", msg, signal, "counter")
        lacking = [m for m in dvl_names if m not in counters]
        if lacking:
            raise ConfigError(
                f"{self.dbc_name}: mapping 'counter' has no signal in {', '.join(lacking)}"
            )
        return counters


_VALUE, _FLAG, _COUNTER = 0, 1, 2
_KIND_CODES = {"value": _VALUE, "flag": _FLAG, "counter": _COUNTER}

# Payloads the fast decoder must decode as cantools does before it is trusted.
_CHECK_PATTERNS = (
    b"\x00",
    b"\xff",
    b"\x55",
    b"\xaa",
    b"\x80",
    b"\x7f",
    bytes(range(0x5A, 0x5A + 64)),
    bytes(range(0xFF, 0xBF, -1)),
)


class _DecodePlan:
    """Everything :meth:`_MessageLayout.decode` looks up per frame, resolved once.

    :meth:`decode` reads the raw signal values straight from the payload as one integer when
    every mapped signal is a little-endian integer (else through the message's own compiled
    bitstruct formats, what cantools' decode runs) and converts them with precomputed
    constants, in the same float operations as :meth:`_Field.decode`. It returns None for
    anything that is not plainly good (a value out of its DBC range, a non-finite value, an
    unpacking problem): the caller then runs the full decode, which makes the exact error.
    The raw values are checked against cantools' own decode on fixed payloads when the plan
    is built; a message they differ on (multiplexed, container, another cantools) gets no
    fast path.
    """

    __slots__ = (
        "_bitstruct",
        "_counters",
        "_flags",
        "_formats",
        "_mode",
        "_values",
        "is_depth",
        "layout",
        "length",
        "name",
    )

    _NONE, _INT, _BITSTRUCT = 0, 1, 2

    def __init__(self, layout: _MessageLayout, is_depth: bool) -> None:
        self.layout = layout
        self.name = layout.name
        self.length = int(layout.message.length)
        self.is_depth = is_depth
        self._formats: tuple[Any, Any] | None = None
        # Integer mode, per kind: (our name, start bit, bit mask, sign bit (0: unsigned),
        # then for values: Invalid raws, scale, offset, lowest/highest accepted physical
        # value, SI factor, SI offset).
        values: list[tuple[Any, ...]] = []
        flags: list[tuple[str, int, int, int]] = []
        counters: list[tuple[str, int, int, int]] = []
        # Bitstruct mode: (our name, signal name, kind, the value constants as above).
        generic: list[tuple[Any, ...]] = []
        all_int = True
        for f in (*layout.fields, *((layout.counter,) if layout.counter else ())):
            sig = f.signal
            n = int(sig.length)
            start, mask, sign = int(sig.start), (1 << n) - 1, (1 << (n - 1)) if sig.is_signed else 0
            all_int = all_int and sig.byte_order == "little_endian" and not sig.is_float
            tol = 0.0 if sig.is_float else abs(sig.scale) / 2
            lo = -math.inf if sig.minimum is None else sig.minimum - tol
            hi = math.inf if sig.maximum is None else sig.maximum + tol
            conv = (f.invalid_raw, sig.scale, sig.offset, lo, hi, f.si_factor, f.si_offset)
            kind = _KIND_CODES[f.kind]
            if kind == _VALUE:
                values.append((f.name, start, mask, sign, *conv))
            elif kind == _FLAG:
                flags.append((f.name, start, mask, sign))
            else:
                counters.append((f.name, start, mask, sign))
            generic.append((f.name, sig.name, kind, *conv))
        self._values = tuple(values)
        self._flags = tuple(flags)
        self._counters = tuple(counters)
        self._bitstruct = tuple(generic)
        self._mode = self._NONE
        for mode in (self._INT, self._BITSTRUCT) if all_int else (self._BITSTRUCT,):
            self._mode = mode
            if mode == self._BITSTRUCT:
                self._formats = self._plain_formats(layout.message)
            if self._agrees_with_cantools():
                break
            self._mode = self._NONE

    @staticmethod
    def _plain_formats(message: DbcMessage) -> tuple[Any, Any] | None:
        codecs = getattr(message, "_codecs", None)
        try:
            if message.is_container or codecs is None or codecs["multiplexers"]:
                return None
            formats = codecs["formats"]
            return formats.big_endian.unpack, formats.little_endian.unpack
        except (AttributeError, KeyError, TypeError):
            return None

    def _raws(self, data: bytes) -> dict[str, Any] | None:
        """Raw values by our field name, as cantools' ``decode(scaling=False)`` gives them."""
        if self._mode == self._INT:
            word = int.from_bytes(data, "little")
            out: dict[str, Any] = {}
            for name, start, mask, sign, *_ in (*self._values, *self._flags, *self._counters):
                raw = (word >> start) & mask
                out[name] = raw - (sign << 1) if raw & sign else raw
            return out
        if self._formats is None:
            return None
        big, little = self._formats
        try:
            raws = {**big(data), **little(data[::-1])}
        except Exception:  # whatever bitstruct raises: the full decode reports it
            return None
        return {name: raws.get(sig_name) for name, sig_name, *_ in self._bitstruct}

    def _agrees_with_cantools(self) -> bool:
        message = self.layout.message
        signal_of = {name: sig_name for name, sig_name, *_ in self._bitstruct}
        for pattern in _CHECK_PATTERNS:
            data = (pattern * self.length)[: self.length]
            try:
                want = message.decode(
                    data, decode_choices=False, scaling=False, allow_truncated=False
                )
            except Exception:
                return False
            got = self._raws(data)
            if got is None or not isinstance(want, dict) or len(got) != len(signal_of):
                return False
            for name, sig_name in signal_of.items():
                a, b = got.get(name), want.get(sig_name)
                if type(a) is not type(b) or repr(a) != repr(b):
                    return False
        return True

    def decode(self, data: bytes) -> _Decoded | None:
        """Our fields (SI) of ``len(data) == length`` bytes, or None: use the full decode."""
        if self._mode != self._INT:
            return self._decode_bitstruct(data) if self._mode == self._BITSTRUCT else None
        word = int.from_bytes(data, "little")
        out: _Decoded = {}
        for name, start, mask, sign, invalid, scale, offset, lo, hi, factor, add in self._values:
            raw = (word >> start) & mask
            if raw & sign:
                raw -= sign << 1
            if raw in invalid:
                out[name] = None
                continue
            phys = raw * scale + offset
            if not lo <= phys <= hi:
                return None
            si = phys * factor + add
            if si - si != 0.0:  # inf or nan
                return None
            out[name] = si
        for name, start, mask, _ in self._flags:
            out[name] = 1.0 if (word >> start) & mask else 0.0
        for name, start, mask, sign in self._counters:
            raw = (word >> start) & mask
            out[name] = float(raw - (sign << 1) if raw & sign else raw)
        return out

    def _decode_bitstruct(self, data: bytes) -> _Decoded | None:
        raws = self._raws(data)
        if raws is None:
            return None
        isfinite = math.isfinite
        out: _Decoded = {}
        for name, _, kind, invalid, scale, offset, lo, hi, factor, add in self._bitstruct:
            raw = raws[name]
            t = type(raw)
            if t is not int and (t is not float or not isfinite(raw)):
                return None
            if kind == _VALUE:
                if raw in invalid:
                    out[name] = None
                    continue
                phys = raw * scale + offset
                if not lo <= phys <= hi:
                    return None
                si = phys * factor + add
                if not isfinite(si):
                    return None
                out[name] = si
            elif kind == _FLAG:
                out[name] = 1.0 if raw else 0.0
            else:
                out[name] = float(raw)
        return out


#: Frames received so far for one DVL sample: message name -> (decoded, raw). A plain dict
#: (not a small class around one) because one is made per sample.
_Pending = dict[str, tuple[_Decoded, bytes]]


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise ConfigError(f"codec 'dvl_can': {name} must be a positive number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"codec 'dvl_can': {name} must be finite, got {value!r}")
    return float(value)


class DvlCanCodec:
    """Decode DVL samples and depth readings from CAN frames described by a DBC.

    A DVL sample spread over several messages is complete when every one of them has arrived
    with the same counter value, in any order; it is then yielded as one :class:`DvlFrame`
    whose ``t_host_s`` is the timestamp of the frame that completed it. Up to
    ``max_pending`` consecutive samples (at most half the counter range) may be open at once,
    so frames of neighbouring samples may interleave. A sample is reported INCOMPLETE once a
    frame ``max_pending`` or more counter steps newer arrives, or at :meth:`flush`; counter
    values skipped altogether are reported the same way. A frame older than every open
    sample is a DUPLICATE when its sample was delivered, INCOMPLETE (late) otherwise.

    A velocity the DVL flags as not valid (or sends as the DBC's Invalid value, decoded as
    NaN) is still delivered, with ``velocity_valid`` False. ``bottom_lock`` follows
    ``velocity_valid`` when the mapping has no bottom-lock signal. Depth comes from the depth
    signal, or from pressure as ``(p - atmospheric_pa) / (rho * g)`` when there is no valid
    depth signal.
    """

    OPTIONS = frozenset({"dbc", "mapping", "depth_density_kgpm3", "atmospheric_pa", "max_pending"})

    def __init__(
        self,
        source: str,
        *,
        dbc: str | Path | None = None,
        mapping: Mapping[str, str] | None = None,
        depth_density_kgpm3: float = 1025.0,
        atmospheric_pa: float = 101325.0,
        max_pending: int = 8,
    ) -> None:
        self.source = source
        self.depth_density_kgpm3 = _positive("depth_density_kgpm3", depth_density_kgpm3)
        if isinstance(atmospheric_pa, bool) or not isinstance(atmospheric_pa, int | float):
            raise ConfigError(
                f"codec 'dvl_can': atmospheric_pa must be a number, got {atmospheric_pa!r}"
            )
        if not (math.isfinite(atmospheric_pa) and atmospheric_pa >= 0):
            raise ConfigError(
                f"codec 'dvl_can': atmospheric_pa must be >= 0, got {atmospheric_pa!r}"
            )
        self.atmospheric_pa = float(atmospheric_pa)
        if isinstance(max_pending, bool) or not isinstance(max_pending, int) or max_pending < 1:
            raise ConfigError(
                f"codec 'dvl_can': max_pending must be an integer >= 1, got {max_pending!r}"
            )
        self.layout = DvlCanLayout(dbc, mapping)
        modulus = self.layout.counter_modulus or 2
        self.window = max(1, min(max_pending, modulus // 2))
        depth_ml = self.layout.depth_message
        self._plans = {k: _DecodePlan(ml, ml is depth_ml) for k, ml in self.layout.by_key.items()}
        self._dvl_names = tuple(m.name for m in self.layout.dvl_messages)
        self._modulus = self.layout.counter_modulus
        # For each counter value c, the counters that stay "delivered" once c is the newest:
        # (c - k) % modulus in 1 .. modulus // 2 - 1 (a table for the usual short counters).
        m = self._modulus
        self._keep_done: tuple[frozenset[int], ...] | None = (
            tuple(frozenset((c - j) % m for j in range(1, m // 2)) for c in range(m))
            if m is not None and m <= 1024
            else None
        )
        self._pending: dict[int, _Pending] = {}
        self._done: set[int] = set()
        self._newest: int | None = None

    @classmethod
    def from_options(cls, source: str, options: Mapping[str, Any]) -> DvlCanCodec:
        """Build from a config table; ConfigError names an unknown or ill-typed option."""
        check_options("dvl_can", options, set(cls.OPTIONS))
        kwargs: dict[str, Any] = {}
        if "dbc" in options:
            if not isinstance(options["dbc"], str | Path):
                raise ConfigError(f"codec 'dvl_can': dbc must be a path, got {options['dbc']!r}")
            kwargs["dbc"] = options["dbc"]
        if "mapping" in options:
            raw_map = options["mapping"]
            if not isinstance(raw_map, Mapping):
                raise ConfigError("codec 'dvl_can': mapping must be a table of field = 'Msg.Sig'")
            mapping: dict[str, str] = {}
            for key, value in raw_map.items():
                if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
                    value = ", ".join(value)
                if not isinstance(value, str):
                    raise ConfigError(f"codec 'dvl_can': mapping {key!r} must be 'Message.Signal'")
                mapping[str(key)] = value
            kwargs["mapping"] = mapping
        for key in ("depth_density_kgpm3", "atmospheric_pa", "max_pending"):
            if key in options:
                kwargs[key] = options[key]
        return cls(source, **kwargs)

    @property
    def can_filters(self) -> list[dict[str, int | bool]]:
        """python-can ``can_filters`` that pass exactly the frames this codec decodes."""
        return [
            {"can_id": fid, "can_mask": _ID_MASK if ext else 0x7FF, "extended": ext}
            for fid, ext in self.layout.by_key
        ]

    @property
    def sensor_clock_wrap_s(self) -> float | None:
        """Period (s) after which the DBC's time-of-validity signal wraps; None if it has none.

        4294967.296 s (2**32 ms) with the default DBC; a user's DBC may differ.
        """
        f = self.layout.fields.get("time_of_validity")
        if f is None or f.signal.is_float or f.signal.is_signed:
            return None
        return float((1 << f.signal.length) * f.signal.scale * f.si_factor)

    def feed_message(self, msg: CanMessageLike) -> Iterator[Frame | Rejection]:
        """Decode one CAN message; yield the frames it completes and every rejection."""
        t = float(msg.timestamp)
        raw = frame_bytes(msg)
        if msg.is_error_frame or msg.is_remote_frame:
            yield self._special_frame(msg, t, raw)
            return
        plan = self._plans.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if plan is not None:
            data = raw[4:]
            n = len(data)
            if msg.dlc == n and n == plan.length:
                try:
                    values = plan.decode(data)
                    if values is None:
                        values = plan.layout.decode(data, raw)
                    if plan.is_depth:
                        yield self._depth_frame(values, raw, t)
                        return
                except ParseError as e:
                    yield rejection_from(e, self.source, t)
                    return
                yield from self._dvl_part(plan.name, values, raw, t)  # (a list)
                return
        yield self._rejected(msg, t, raw, plan)

    def _special_frame(self, msg: CanMessageLike, t: float, raw: bytes) -> Rejection:
        """The rejection of an error frame or a remote frame."""
        if msg.is_error_frame:
            return Rejection(self.source, t, RejectReason.ERROR_FRAME, "CAN error frame", raw)
        return Rejection(
            self.source,
            t,
            RejectReason.UNSUPPORTED,
            f"remote frame for ID 0x{msg.arbitration_id:X}",
            raw,
        )

    def _rejected(
        self, msg: CanMessageLike, t: float, raw: bytes, plan: _DecodePlan | None
    ) -> Rejection:
        """The rejection of a data frame of an unmapped ID, or of one with the wrong length."""
        if plan is None:
            kind = "extended" if msg.is_extended_id else "standard"
            return Rejection(
                self.source,
                t,
                RejectReason.UNKNOWN_ID,
                f"{kind} ID 0x{msg.arbitration_id:X} is not in the mapped DBC messages",
                raw,
            )
        return Rejection(
            self.source,
            t,
            RejectReason.BAD_DLC,
            f"{plan.name}: DLC {msg.dlc} with {len(raw) - 4} data bytes, expected {plan.length}",
            raw,
        )

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: report every open DVL sample as INCOMPLETE and forget the counter."""
        if self._newest is not None:
            newest, modulus = self._newest, self.layout.counter_modulus or 1
            for k in sorted(self._pending, key=lambda k: -((newest - k) % modulus)):
                yield self._incomplete(k, self._pending[k], t_host_s, "at end of stream")
        self._pending.clear()
        self._done.clear()
        self._newest = None

    # -- DVL sample pairing -------------------------------------------------------------

    def _dvl_part(
        self, name: str, values: _Decoded, raw: bytes, t: float
    ) -> list[Frame | Rejection]:
        """One decoded DVL message into its sample; what that completes or rejects, in order."""
        modulus = self._modulus
        if modulus is None:
            return [self._dvl_frame({name: (values, raw)}, t, None)]
        out: list[Frame | Rejection] = []
        counter = int(values["counter"] or 0)
        newest = self._newest
        if newest is None:
            self._newest = counter
            self._pending[counter] = {}
        elif counter != newest:
            ahead = (counter - newest) % modulus
            if 1 <= ahead <= modulus // 2:
                out += self._advance(newest, counter, modulus, t)
        pending = self._pending.get(counter)
        if pending is None:
            if counter in self._done:
                out.append(
                    Rejection(
                        self.source,
                        t,
                        RejectReason.DUPLICATE,
                        f"{name} for DVL sample {counter}, which was already delivered",
                        raw,
                    )
                )
            else:
                out.append(
                    Rejection(
                        self.source,
                        t,
                        RejectReason.INCOMPLETE,
                        f"late {name} for DVL sample {counter}, already given up",
                        raw,
                    )
                )
            return out
        parts = pending
        if name in parts:
            same = parts[name][1] == raw
            out.append(
                Rejection(
                    self.source,
                    t,
                    RejectReason.DUPLICATE,
                    f"second {name} for DVL sample {counter} "
                    f"({'same data' if same else 'different data'}; the first is kept)",
                    raw,
                )
            )
            return out
        parts[name] = (values, raw)
        if len(parts) == len(self._dvl_names):
            del self._pending[counter]
            self._done.add(counter)
            out.append(self._dvl_frame(parts, t, counter))
        return out

    def _advance(self, newest: int, counter: int, modulus: int, t: float) -> list[Rejection]:
        """Open sample ``counter``, newer than ``newest``; close the samples that fall out."""
        out: list[Rejection] = []
        window = self.window
        step = (counter - newest) % modulus
        skipped = [(newest + k) % modulus for k in range(1, step)] if step > 1 else []
        self._newest = counter
        lost = [k for k in skipped if (counter - k) % modulus >= window] if skipped else []
        if lost:
            out.append(
                Rejection(
                    self.source,
                    t,
                    RejectReason.INCOMPLETE,
                    f"counter gap: {len(lost)} DVL sample(s) never seen "
                    f"(counter {lost[0]}..{lost[-1]})",
                )
            )
        pending = self._pending
        for k in [k for k in pending if (counter - k) % modulus >= window]:
            out.append(self._incomplete(k, pending.pop(k), t, f"counter is now {counter}"))
        for k in skipped:
            if k not in lost:
                pending[k] = {}
        pending[counter] = {}
        keep = self._keep_done
        if keep is not None and 0 <= counter < modulus:
            self._done = self._done & keep[counter]  # done counters are in range(modulus)
        else:
            half = modulus // 2
            self._done = {k for k in self._done if 0 < (counter - k) % modulus < half}
        return out

    def _incomplete(self, counter: int, pending: _Pending, t: float, why: str) -> Rejection:
        names = [m.name for m in self.layout.dvl_messages]
        got = [n for n in names if n in pending]
        missing = [n for n in names if n not in pending]
        raw = b"".join(pending[n][1] for n in got)
        if not got:
            detail = f"counter gap: no frame of DVL sample {counter} arrived ({why})"
        else:
            detail = (
                f"DVL sample {counter} incomplete ({why}): got {', '.join(got)}, "
                f"missing {', '.join(missing)}"
            )
        return Rejection(self.source, t, RejectReason.INCOMPLETE, detail, raw)

    def _dvl_frame(
        self, parts: Mapping[str, tuple[_Decoded, bytes]], t: float, counter: int | None
    ) -> DvlFrame:
        values: _Decoded = {}
        raws = []
        for name in self._dvl_names:
            decoded, frame_raw = parts[name]
            values.update(decoded)
            raws.append(frame_raw)
        vx = values["velocity_x"]
        vy = values["velocity_y"]
        vz = values["velocity_z"]
        velocity = (
            math.nan if vx is None else vx,
            math.nan if vy is None else vy,
            math.nan if vz is None else vz,
        )
        isfinite = math.isfinite
        valid = (
            values.get("velocity_valid", 1.0) == 1.0
            and isfinite(velocity[0])
            and isfinite(velocity[1])
            and isfinite(velocity[2])
        )
        lock = values["bottom_lock"] == 1.0 if "bottom_lock" in values else valid
        return DvlFrame(
            self.source,
            t,
            velocity,
            valid,
            lock,
            values.get("altitude"),
            values.get("figure_of_merit"),
            counter,
            t_sensor_s=values.get("time_of_validity"),
            raw=b"".join(raws),
        )

    def _depth_frame(self, values: _Decoded, raw: bytes, t: float) -> DepthFrame:
        depth = values.get("depth")
        pressure = values.get("pressure")
        if depth is None:
            if pressure is None:
                raise InvalidMeasurementError(
                    "depth frame carries neither a valid depth nor a valid pressure", raw=raw
                )
            depth = (pressure - self.atmospheric_pa) / (
                self.depth_density_kgpm3 * STANDARD_GRAVITY_MPS2
            )
        return DepthFrame(
            source=self.source,
            t_host_s=t,
            depth_m=depth,
            pressure_pa=pressure,
            temperature_c=values.get("temperature"),
            raw=raw,
        )


class DvlCanEncoder:
    """Write DVL samples and depth readings as CAN frames (simulator, tests, gateways).

    The inverse of :class:`DvlCanCodec` for the same DBC and mapping. Message timestamps are
    the frame's ``t_host_s``; time of validity is ``t_sensor_s`` (wrapped into the signal's
    range, as the sensor clock wraps). Raises ValueError for a frame the DBC cannot carry
    (a value out of range, a missing value with no Invalid value defined, valid but NaN).
    """

    def __init__(
        self,
        dbc: str | Path | None = None,
        mapping: Mapping[str, str] | None = None,
        *,
        depth_density_kgpm3: float = 1025.0,
        atmospheric_pa: float = 101325.0,
    ) -> None:
        self.layout = DvlCanLayout(dbc, mapping)
        self.depth_density_kgpm3 = _positive("depth_density_kgpm3", depth_density_kgpm3)
        self.atmospheric_pa = float(atmospheric_pa)

    def encode_dvl(
        self, frame: DvlFrame, counter: int, channel: str | None = None
    ) -> list[CanFrame]:
        """One DVL sample -> its CAN frames in DBC message order (``counter`` mod the range)."""
        if not self.layout.dvl_messages:
            raise ConfigError(f"{self.layout.dbc_name}: the mapping has no DVL message")
        velocity = frame.velocity_body_mps
        if frame.velocity_valid and not all(map(math.isfinite, velocity)):
            raise ValueError(f"DVL frame is valid but its velocity is not finite: {velocity}")
        values: dict[str, float | None] = {
            n: (v if math.isfinite(v) else None)
            for n, v in zip(_VELOCITY_FIELDS, velocity, strict=True)
        }
        values.update(
            velocity_valid=float(frame.velocity_valid),
            bottom_lock=float(frame.bottom_lock),
            altitude=frame.altitude_m,
            figure_of_merit=frame.figure_of_merit_mps,
            time_of_validity=frame.t_sensor_s,
            counter=float(counter % (self.layout.counter_modulus or 1)),
        )
        if "time_of_validity" in self.layout.fields and frame.t_sensor_s is None:
            raise ValueError("DVL frame has no t_sensor_s but the DBC carries a time of validity")
        return [
            self._message(m, m.encode(values), frame.t_host_s, channel)
            for m in self.layout.dvl_messages
        ]

    def encode_depth(self, frame: DepthFrame, channel: str | None = None) -> CanFrame:
        """One depth reading -> its CAN frame. Pressure is derived from depth when absent."""
        ml = self.layout.depth_message
        if ml is None:
            raise ConfigError(f"{self.layout.dbc_name}: the mapping has no depth message")
        pressure = frame.pressure_pa
        if pressure is None and "depth" not in self.layout.fields:
            pressure = (
                frame.depth_m * self.depth_density_kgpm3 * STANDARD_GRAVITY_MPS2
                + self.atmospheric_pa
            )
        values = {"depth": frame.depth_m, "pressure": pressure, "temperature": frame.temperature_c}
        return self._message(ml, ml.encode(values), frame.t_host_s, channel)

    @staticmethod
    def _message(
        ml: _MessageLayout, data: bytes, t_host_s: float, channel: str | None
    ) -> CanFrame:
        frame_id, extended = ml.key
        return CanFrame(
            timestamp=t_host_s,
            arbitration_id=frame_id,
            is_extended_id=extended,
            dlc=len(data),
            data=bytes(data),
            channel=channel,
        )
