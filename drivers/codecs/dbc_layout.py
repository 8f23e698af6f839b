"""A DBC as the DVL codec sees it: our fields bound to a DBC's signals, with units to SI.

:class:`DvlCanLayout` reads a DBC (the packaged default or the user's, :func:`load_dbc`) and a
*mapping* of our field names (:data:`FIELDS`) to ``"Message.Signal"`` names, so another
gateway's DBC works without code changes. Units come from the DBC's unit strings and are
converted to SI here, once. Decoding goes through cantools' public ``Message.decode``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Literal

import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage
from cantools.database.can import Signal as DbcSignal
from cantools.database.errors import DecodeError, EncodeError

from drivers.errors import ConfigError, ParseError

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

ID_MASK = 0x1FFF_FFFF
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
FLAG_FIELDS = frozenset({"velocity_valid", "bottom_lock"})
VELOCITY_FIELDS = ("velocity_x", "velocity_y", "velocity_z")

# One decoded message: our field -> SI value (None: the DBC's Invalid value was sent).
# Flags decode to 1.0 / 0.0 and the counter to its integer value.
Decoded = dict[str, float | None]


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
class SignalField:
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
class MessageLayout:
    """A DBC message the codec uses and the fields it carries."""

    message: DbcMessage
    fields: tuple[SignalField, ...]
    counter: SignalField | None = None

    @property
    def name(self) -> str:
        return str(self.message.name)

    @property
    def all_fields(self) -> tuple[SignalField, ...]:
        """The mapped fields and the counter (when the message carries one)."""
        return (*self.fields, *((self.counter,) if self.counter else ()))

    @property
    def key(self) -> tuple[int, bool]:
        return int(self.message.frame_id), bool(self.message.is_extended_frame)

    def decode(self, data: bytes, frame_raw: bytes) -> Decoded:
        """Decode the data bytes into our fields (SI). Raises ParseError."""
        try:
            raws = self.message.decode(
                data, decode_choices=False, scaling=False, allow_truncated=False, allow_excess=False
            )
        except (DecodeError, ValueError, KeyError, IndexError) as e:
            raise ParseError(f"{self.name}: {e}", raw=frame_raw) from None
        if not isinstance(raws, dict):
            raise ParseError(f"{self.name}: not a plain message", raw=frame_raw)
        out: Decoded = {}
        for f in self.all_fields:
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
        for f in self.all_fields:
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
        self.fields: dict[str, SignalField] = {}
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
            missing = [n for n in VELOCITY_FIELDS if n not in self.fields]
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
        self.dvl_messages: tuple[MessageLayout, ...] = tuple(
            MessageLayout(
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

        self.depth_message: MessageLayout | None = None
        if depth:
            names = {f.message for f in depth}
            if len(names) != 1:
                raise ConfigError(
                    f"{self.dbc_name}: depth fields must be in one message, got {sorted(names)}"
                )
            name = names.pop()
            if name in dvl_names:
                raise ConfigError(f"{self.dbc_name}: message {name} holds both DVL and depth")
            self.depth_message = MessageLayout(
                self.database.get_message_by_name(name), tuple(depth)
            )
        self.by_key: dict[tuple[int, bool], MessageLayout] = {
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

    def _bind(self, name: str, msg: str, sig: str) -> SignalField:
        _, signal = self._lookup(name, msg, sig)
        if name in FLAG_FIELDS:
            if signal.is_float:
                raise ConfigError(f"{self.dbc_name}: flag {name!r} ({msg}.{sig}) is a float")
            return SignalField(name, msg, signal, "flag")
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
        return SignalField(name, msg, signal, "value", factor, offset, tuple(invalid), wraps)

    def _bind_counters(
        self, spec: str | None, dvl_names: list[str], used: dict[tuple[str, str], str]
    ) -> dict[str, SignalField]:
        if spec is None or not spec.strip():
            return {}
        counters: dict[str, SignalField] = {}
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
            counters[msg] = SignalField("counter", msg, signal, "counter")
        lacking = [m for m in dvl_names if m not in counters]
        if lacking:
            raise ConfigError(
                f"{self.dbc_name}: mapping 'counter' has no signal in {', '.join(lacking)}"
            )
        return counters
