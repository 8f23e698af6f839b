"""Water Linked DVL A50 / A125 over TCP (port 16171): the JSON protocol (json_v3.x).

The DVL sends one JSON object per line. Decoded (``docs/wl_dvl.md`` has every field):

``{"type": "velocity", ...}`` (one per ping)
    ``vx``/``vy``/``vz`` m/s in the DVL's axes (x forward, y right, z down), ``fom`` (figure of
    merit, m/s: the DVL's own 1-sigma-like velocity uncertainty), ``covariance`` (3x3, m^2/s^2),
    ``altitude`` (m; negative = none), ``velocity_valid`` (bottom lock), ``status`` (0 ok),
    ``time_of_validity`` (microseconds, Unix epoch, the DVL's clock: the centre of the bottom
    echo) and ``transducers`` (4 beams: id, velocity, distance, rssi, nsd, beam_valid).
    -> one :class:`DvlFrame` (body axes, via ``body_from_instrument``) and one
    :class:`DvlBeams`.
``{"type": "position_local", ...}`` (dead reckoning)
    ``x``/``y``/``z`` m, ``std`` m, ``roll``/``pitch``/``yaw`` degrees, ``status`` (0 ok)
    -> :class:`DvlDeadReckoning` (logged, never fused).
``{"type": "response", "response_to": ..., "success": ..., "error_message": ...}``
    the answer to a command the driver wrote -> :class:`DeviceResponse`, or a ``refused``
    rejection when ``success`` is false.

Commands (:func:`encode_command`) are written by the transport at every (re)connect
(:meth:`WlDvlJsonCodec.startup_commands`): ``set_config`` with the configured parameters, then
``reset_dead_reckoning`` when asked. Only the velocity report carries ``t_sensor_s``: one
report stream feeds the clock estimator.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from drivers.codecs.base import parse_options
from drivers.codecs.dvl_common import (
    DVL_LIMITS,
    IDENTITY,
    Matrix3,
    NewlineFramer,
    check_dvl,
    decode_many,
    rotate,
    rotate_covariance,
    rotation_field,
)
from drivers.codecs.limits import Limit, Limits
from drivers.codecs.numbers import finite_int, finite_number, show
from drivers.errors import (
    ConfigError,
    InvalidMeasurementError,
    ParseError,
    TruncatedError,
    UnsupportedError,
)
from drivers.frames import (
    DeviceResponse,
    DvlBeam,
    DvlBeams,
    DvlDeadReckoning,
    DvlFrame,
    Frame,
    Rejection,
)
from drivers.options import opt

DEFAULT_PORT = 16171
MAX_LINE_BYTES = 16384
#: ``set_config`` parameters of json_v3.1 and the type each must have.
CONFIG_PARAMETERS: dict[str, type | tuple[type, ...]] = {
    "speed_of_sound": (int, float),
    "mounting_rotation_offset": (int, float),
    "acoustic_enabled": bool,
    "dark_mode_enabled": bool,
    "range_mode": str,
    "periodic_cycling_enabled": bool,
}
COMMANDS = ("reset_dead_reckoning", "calibrate_gyro", "trigger_ping", "get_config", "set_config")
VELOCITY_KEYS = (
    "vx",
    "vy",
    "vz",
    "fom",
    "covariance",
    "altitude",
    "velocity_valid",
    "status",
    "time_of_validity",
)
POSITION_KEYS = ("x", "y", "z", "std", "roll", "pitch", "yaw", "status")
#: What the DVL can report (``drivers/codecs/limits.py``): the common DVL ranges, plus the
#: dead-reckoning attitude (logged, never fused, but a 1e300 degree yaw is still corruption).
LIMITS = Limits(
    "wl_dvl_json",
    {
        **DVL_LIMITS,
        "attitude_deg": Limit(-360.0, 360.0, "roll, pitch, yaw in either sign convention"),
    },
)


def _reject_constant(name: str) -> Any:
    raise InvalidMeasurementError(f"JSON constant {name} is not a number", reason="not_finite")


def loads_strict(line: bytes) -> dict[str, Any]:
    """One JSON object from a line; ParseError (``not_finite`` for NaN/Infinity) otherwise."""
    try:
        obj = json.loads(line, parse_constant=_reject_constant)
    except InvalidMeasurementError as e:
        e.raw = line
        raise
    except (ValueError, RecursionError) as e:  # JSONDecodeError and bad UTF-8 are ValueErrors
        raise ParseError(f"not JSON: {e}", raw=line) from None
    if not isinstance(obj, dict):
        raise ParseError(f"a JSON {type(obj).__name__}, not an object", raw=line)
    return obj


def _number(obj: Mapping[str, Any], key: str, raw: bytes) -> float:
    return finite_number(obj.get(key), repr(key), raw)


def _flag(obj: Mapping[str, Any], key: str, raw: bytes) -> bool:
    v = obj.get(key)
    if not isinstance(v, bool):
        raise ParseError(f"{key!r} must be true or false, got {show(v)}", raw=raw)
    return v


def _int(obj: Mapping[str, Any], key: str, raw: bytes) -> int:
    return finite_int(obj.get(key), repr(key), raw)


def _printable(text: str) -> str:
    """A peer's text made safe for a log line: no control characters, no lone surrogates."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _require(obj: Mapping[str, Any], keys: Sequence[str], what: str, raw: bytes) -> None:
    missing = [k for k in keys if k not in obj]
    if missing:
        raise TruncatedError(f"{what} report without {', '.join(missing)}", raw=raw)


def _covariance(value: Any, raw: bytes) -> tuple[float, ...]:
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(isinstance(r, list) and len(r) == 3 for r in value)
    ):
        raise ParseError("'covariance' must be a 3x3 list of lists", raw=raw)
    return tuple(finite_number(v, "covariance entry", raw) for r in value for v in r)


def _beams(value: Any, raw: bytes) -> tuple[DvlBeam, ...]:
    if not isinstance(value, list):
        raise ParseError("'transducers' must be a list", raw=raw)
    out = []
    for t in value:
        if not isinstance(t, dict):
            raise ParseError("a transducer entry is not an object", raw=raw)
        _require(t, ("id", "velocity", "distance", "rssi", "nsd", "beam_valid"), "transducer", raw)
        out.append(
            DvlBeam(
                beam=_int(t, "id", raw),
                velocity_mps=_number(t, "velocity", raw),
                distance_m=_number(t, "distance", raw),
                rssi_dbm=_number(t, "rssi", raw),
                nsd_dbm=_number(t, "nsd", raw),
                valid=_flag(t, "beam_valid", raw),
            )
        )
    return tuple(out)


def decode_report(
    line: bytes,
    source: str,
    t_host_s: float,
    mounting: Matrix3 = IDENTITY,
    limits: Limits = LIMITS,
) -> list[Frame]:
    """Frames of one JSON line (see the module docstring). ParseError subclasses on bad input:
    TruncatedError (a required key missing), InvalidMeasurementError (NaN/Infinity or a number
    beyond the float range, a status that marks the report unusable), ImplausibleError (a value
    outside ``limits``), UnsupportedError (another report type), ParseError."""
    obj = loads_strict(line)
    kind = obj.get("type")
    if kind == "velocity":
        _require(obj, VELOCITY_KEYS, "velocity", line)
        v = (_number(obj, "vx", line), _number(obj, "vy", line), _number(obj, "vz", line))
        valid = _flag(obj, "velocity_valid", line)
        fom = _number(obj, "fom", line)
        altitude = _number(obj, "altitude", line)
        tov_us = _int(obj, "time_of_validity", line)
        _int(obj, "status", line)
        if fom < 0:
            raise ParseError(f"negative figure of merit {fom!r}", raw=line)
        raw_cov = _covariance(obj["covariance"], line)
        check_dvl(limits, line, v, valid, altitude if altitude >= 0 else None, fom)
        cov = rotate_covariance(mounting, raw_cov)
        beams = _beams(obj.get("transducers", []), line)
        t_sensor = tov_us / 1e6
        return [
            DvlFrame(
                source,
                t_host_s,
                rotate(mounting, v),
                valid,
                valid,
                altitude if altitude >= 0 else None,
                fom,
                velocity_covariance_body_m2ps2=cov,
                t_sensor_s=t_sensor,
                raw=line,
            ),
            DvlBeams(source, t_host_s, beams, raw=line),
        ]
    if kind == "position_local":
        _require(obj, POSITION_KEYS, "position_local", line)
        pos = (_number(obj, "x", line), _number(obj, "y", line), _number(obj, "z", line))
        std = _number(obj, "std", line)
        att = (_number(obj, "roll", line), _number(obj, "pitch", line), _number(obj, "yaw", line))
        limits.check_all("attitude_deg", att, line)
        return [
            DvlDeadReckoning(
                source,
                t_host_s,
                pos,
                std if std >= 0 else None,
                math.radians(att[0]),
                math.radians(att[1]),
                math.radians(att[2]),
                _int(obj, "status", line) == 0,
                raw=line,
            )
        ]
    if kind == "response":
        to = obj.get("response_to")
        if not isinstance(to, str):
            raise ParseError("response without a 'response_to' command name", raw=line)
        success = _flag(obj, "success", line)
        message = obj.get("error_message") or ""
        if not success:
            text = _printable(message[:200]) if isinstance(message, str) else show(message)
            raise InvalidMeasurementError(
                f"the DVL refused {_printable(to[:80])}: {text or '(no message)'}",
                raw=line,
                reason="refused",
            )
        result = obj.get("result")
        try:
            detail = "" if result is None else json.dumps(result, sort_keys=True)
        except (ValueError, TypeError, RecursionError):  # nested too deep to write back
            raise ParseError("response result nested too deeply", raw=line) from None
        return [DeviceResponse(source, t_host_s, to, detail, raw=line)]
    raise UnsupportedError(f"report type {show(kind)} is not decoded", raw=line)


# --- encoders (the simulator, the tests' DVL, commands) ----------------------------------------


def _dumps(obj: Mapping[str, Any]) -> bytes:
    return json.dumps(obj, allow_nan=False).encode() + b"\n"


def encode_velocity(
    frame: DvlFrame,
    beams: DvlBeams | None = None,
    *,
    time_of_transmission_us: int | None = None,
    time_ms: float = 0.0,
    status: int = 0,
    fmt: str = "json_v3.1",
) -> bytes:
    """A velocity report line for ``frame`` (identity mounting: body axes = DVL axes).

    ``t_sensor_s`` becomes ``time_of_validity`` (integer microseconds); a missing altitude is
    written as -1 as the DVL does; a missing covariance as zeros. ValueError on a frame that
    JSON cannot carry (NaN) or without ``t_sensor_s`` / figure of merit.
    """
    if frame.t_sensor_s is None or frame.figure_of_merit_mps is None:
        raise ValueError("a velocity report needs t_sensor_s and figure_of_merit_mps")
    cov = frame.velocity_covariance_body_m2ps2 or (0.0,) * 9
    tov = round(frame.t_sensor_s * 1e6)
    obj: dict[str, Any] = {
        "time": time_ms,
        "vx": frame.velocity_body_mps[0],
        "vy": frame.velocity_body_mps[1],
        "vz": frame.velocity_body_mps[2],
        "fom": frame.figure_of_merit_mps,
        "covariance": [list(cov[0:3]), list(cov[3:6]), list(cov[6:9])],
        "altitude": -1.0 if frame.altitude_m is None else frame.altitude_m,
        "transducers": [
            {
                "id": b.beam,
                "velocity": b.velocity_mps,
                "distance": b.distance_m,
                "rssi": b.rssi_dbm,
                "nsd": b.nsd_dbm,
                "beam_valid": b.valid,
            }
            for b in (beams.beams if beams is not None else ())
        ],
        "velocity_valid": frame.velocity_valid,
        "status": status,
        "format": fmt,
        "type": "velocity",
        "time_of_validity": tov,
        "time_of_transmission": tov if time_of_transmission_us is None else time_of_transmission_us,
    }
    return _dumps(obj)


def encode_position(frame: DvlDeadReckoning, *, ts_s: float = 0.0, fmt: str = "json_v3.1") -> bytes:
    """A ``position_local`` (dead-reckoning) report line for ``frame``."""
    return _dumps(
        {
            "ts": ts_s,
            "x": frame.position_ned_m[0],
            "y": frame.position_ned_m[1],
            "z": frame.position_ned_m[2],
            "std": -1.0 if frame.position_std_m is None else frame.position_std_m,
            "roll": math.degrees(frame.roll_rad),
            "pitch": math.degrees(frame.pitch_rad),
            "yaw": math.degrees(frame.yaw_rad),
            "type": "position_local",
            "status": 0 if frame.valid else 1,
            "format": fmt,
        }
    )


def encode_response(
    command: str, success: bool, error_message: str = "", result: Any = None
) -> bytes:
    """The DVL's answer to ``command`` (what a test DVL sends back)."""
    return _dumps(
        {
            "response_to": command,
            "success": success,
            "error_message": error_message,
            "result": result,
            "format": "json_v3.1",
            "type": "response",
        }
    )


def encode_command(command: str, parameters: Mapping[str, Any] | None = None) -> bytes:
    """A command line the driver writes: ``{"command": ...}`` (+ ``parameters`` for
    ``set_config``). ValueError on an unknown command or parameter, or a wrong type."""
    if command not in COMMANDS:
        raise ValueError(f"unknown DVL command {command!r}; known: {', '.join(COMMANDS)}")
    obj: dict[str, Any] = {"command": command}
    if parameters is not None:
        if command != "set_config":
            raise ValueError(f"{command} takes no parameters")
        for k, v in parameters.items():
            want = CONFIG_PARAMETERS.get(k)
            if want is None:
                raise ValueError(
                    f"unknown set_config parameter {k!r}; known: {', '.join(CONFIG_PARAMETERS)}"
                )
            if (want is not bool and isinstance(v, bool)) or not isinstance(v, want):
                raise ValueError(f"set_config parameter {k!r}: wrong type {v!r}")
        obj["parameters"] = dict(parameters)
    return _dumps(obj)


def _set_config_field(key: str, value: Any) -> dict[str, Any]:
    """The reader of ``set_config``: a table of json_v3.1 parameters, each of its type."""
    if not isinstance(value, Mapping):
        raise ConfigError(f"{key}: must be a table")
    if value:
        try:
            encode_command("set_config", value)
        except ValueError as e:
            raise ConfigError(f"{key}: {e}") from None
    return dict(value)


def _startup_commands(set_config: Mapping[str, Any], reset: bool) -> bytes:
    out = b""
    if set_config:
        out += encode_command("set_config", set_config)
    if reset:
        out += encode_command("reset_dead_reckoning")
    return out


@dataclass(frozen=True)
class WlDvlJsonOptions:
    """``codec_options`` of a ``wl_dvl_json`` source: ``body_from_instrument`` (3x3
    rotation), ``set_config`` (a table of json_v3.1 parameters, written at every connect),
    ``reset_dead_reckoning_on_connect``, ``limits`` (``name = [lo, hi]`` over :data:`LIMITS`)."""

    body_from_instrument: Matrix3 = opt(IDENTITY, parse=rotation_field)  # noqa: RUF009 (a field)
    set_config: Mapping[str, Any] = opt(default_factory=dict, parse=_set_config_field)
    reset_dead_reckoning_on_connect: bool = False
    limits: Limits = opt(LIMITS, parse=LIMITS.parse)  # noqa: RUF009 (a field)

    def startup_commands(self) -> bytes:
        """What the transport writes after every (re)connect: configuration, then reset."""
        return _startup_commands(self.set_config, self.reset_dead_reckoning_on_connect)


class WlDvlJsonCodec:
    """Byte-stream codec of a Water Linked DVL's TCP JSON reports (implements ByteCodec).

    ``feed`` and ``flush`` never raise: every line is frames or one counted rejection.
    """

    def __init__(
        self,
        source: str,
        *,
        mounting: Matrix3 = IDENTITY,
        set_config: Mapping[str, Any] | None = None,
        reset_dead_reckoning_on_connect: bool = False,
        limits: Limits = LIMITS,
    ) -> None:
        self.source = source
        self.mounting = mounting
        self.limits = limits
        self.set_config = dict(set_config or {})
        self.reset_on_connect = reset_dead_reckoning_on_connect
        if self.set_config:
            try:
                encode_command("set_config", self.set_config)
            except ValueError as e:
                raise ConfigError(f"wl_dvl_json: set_config: {e}") from None
        self._framer = NewlineFramer(MAX_LINE_BYTES)

    kind: ClassVar[Literal["bytes"]] = "bytes"
    Options: ClassVar[type[WlDvlJsonOptions]] = WlDvlJsonOptions

    @classmethod
    def from_config(cls, source: str, options: WlDvlJsonOptions) -> WlDvlJsonCodec:
        """Build from parsed options."""
        return cls(
            source,
            mounting=options.body_from_instrument,
            set_config=options.set_config,
            reset_dead_reckoning_on_connect=options.reset_dead_reckoning_on_connect,
            limits=options.limits,
        )

    @classmethod
    def from_options(cls, source: str, options: Mapping[str, Any]) -> WlDvlJsonCodec:
        """Build from a config table (:class:`WlDvlJsonOptions`); ConfigError on a bad one."""
        return cls.from_config(source, parse_options("wl_dvl_json", WlDvlJsonOptions, options))

    def startup_commands(self) -> bytes:
        """What the transport writes after every (re)connect: configuration, then reset."""
        return _startup_commands(self.set_config, self.reset_on_connect)

    def _parse(self, line: bytes, t_host_s: float) -> list[Frame]:
        return decode_report(line, self.source, t_host_s, self.mounting, self.limits)

    def feed(self, data: bytes, t_host_s: float) -> Iterator[Frame | Rejection]:
        """Push bytes received at ``t_host_s``; yield the frames and rejections they complete."""
        yield from decode_many(self._framer.feed(data, t_host_s), self.source, self._parse)

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: an unfinished line becomes a ``truncated`` rejection."""
        yield from decode_many(self._framer.flush(t_host_s), self.source, self._parse)
