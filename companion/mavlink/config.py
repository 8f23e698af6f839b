"""The MAVLink adapter's settings: one frozen, validated dataclass.

Every bad value raises :class:`~drivers.errors.ConfigError` naming the key
(``mavlink.rates_hz.gps_input: ...``), so a typo in the field config is never silently ignored.
:meth:`MavlinkConfig.from_mapping` builds one from a TOML table and rejects unknown keys.
"""

from __future__ import annotations

import enum
import hashlib
import math
import string
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavlink.link import parse_connection
from drivers.errors import ConfigError


class Output(enum.Enum):
    """A message the adapter can send with the navigation solution."""

    GPS_INPUT = "gps_input"
    VISION_POSITION_ESTIMATE = "vision_position_estimate"
    VISION_SPEED_ESTIMATE = "vision_speed_estimate"


class StalePolicy(enum.Enum):
    """What to do when the newest solution is older than ``stale_after_s``.

    STOP sends nothing until a fresh solution arrives; INFLATE re-sends the last position with a
    horizontal standard deviation grown by ``stale_growth_mps`` per second of age, and stops too
    once that exceeds ``stale_max_sigma_m``. Neither ever invents a position.
    """

    STOP = "stop"
    INFLATE = "inflate"


def _default_rates() -> Mapping[Output, float]:
    return MappingProxyType(
        {
            Output.GPS_INPUT: 5.0,
            Output.VISION_POSITION_ESTIMATE: 10.0,
            Output.VISION_SPEED_ESTIMATE: 10.0,
        }
    )


def _default_requests() -> Mapping[str, float]:
    return MappingProxyType(
        {
            "ATTITUDE": 10.0,
            "SCALED_PRESSURE2": 5.0,
            "VFR_HUD": 2.0,
            "GLOBAL_POSITION_INT": 5.0,
            "EKF_STATUS_REPORT": 2.0,
        }
    )


#: Highest output rate accepted (EKF3 takes external navigation up to about 50 Hz).
MAX_OUTPUT_RATE_HZ = 50.0


def message_id(name: str) -> int:
    """The MAVLink message id of ``name`` (e.g. ``"ATTITUDE"`` -> 30); KeyError if unknown."""
    value = getattr(mav2, f"MAVLINK_MSG_ID_{name}", None)
    if not isinstance(value, int) or value < 0:
        raise KeyError(name)
    return value


@dataclass(frozen=True)
class MavlinkConfig:
    """Settings of one MAVLink link to ArduSub (see ``docs/mavlink.md`` for each key).

    Units are in the names: ``*_s`` seconds, ``*_hz`` hertz, ``*_m`` metres, ``*_mps`` metres
    per second, ``*_hpa`` hectopascal. Raises ConfigError naming the offending key.
    """

    connection: str = "udpout:127.0.0.1:14550"
    outputs: tuple[Output, ...] = (Output.VISION_POSITION_ESTIMATE,)
    rates_hz: Mapping[Output, float] = field(default_factory=_default_rates)
    system_id: int = 1
    component_id: int = mav2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
    autopilot_system_id: int = 1
    autopilot_component_id: int = mav2.MAV_COMP_ID_AUTOPILOT1
    heartbeat_rate_hz: float = 1.0
    heartbeat_timeout_s: float = 3.0
    origin_timeout_s: float = 1.0
    origin_retries: int = 3
    origin_tolerance_m: float = 0.05
    set_origin: bool = True
    stale_after_s: float = 0.5
    stale_policy: StalePolicy = StalePolicy.STOP
    stale_growth_mps: float = 0.5
    stale_max_sigma_m: float = 100.0
    signing_key_file: str | None = None
    signing_link_id: int = 0
    signing_accept_unsigned: bool = False
    gps_id: int = 0
    gps_accuracy_ok_m: float = 2.5
    gps_hdop_uere_m: float = 1.0
    gps_satellites_ok: int = 10
    gps_satellites_poor: int = 4
    gps_send_yaw: bool = False
    attitude_yaw_variance_rad2: float = math.radians(3.0) ** 2
    autopilot_depth_variance_m2: float = 0.01
    request_rates_hz: Mapping[str, float] = field(default_factory=_default_requests)
    command_timeout_s: float = 1.0
    command_retries: int = 3
    water_density_kg_m3: float = 1025.0
    surface_pressure_hpa: float = 1013.25
    tlog_max_bytes: int = 64 * 1024 * 1024

    def __post_init__(self) -> None:
        parse_connection(self.connection)  # ConfigError naming 'connection'
        outs = tuple(self.outputs)
        for o in outs:
            if not isinstance(o, Output):
                raise ConfigError(f"mavlink.outputs: {o!r} is not an Output")
        if len(set(outs)) != len(outs):
            raise ConfigError("mavlink.outputs: an output is listed twice")
        object.__setattr__(self, "outputs", outs)
        rates = dict(_default_rates())
        for k, v in dict(self.rates_hz).items():
            if not isinstance(k, Output):
                raise ConfigError(f"mavlink.rates_hz: {k!r} is not an output")
            rates[k] = v
        for k, v in rates.items():
            _positive(f"rates_hz.{k.value}", v, upper=MAX_OUTPUT_RATE_HZ)
        object.__setattr__(self, "rates_hz", MappingProxyType(rates))
        for key in ("system_id", "component_id", "autopilot_system_id", "autopilot_component_id"):
            _int_range(key, getattr(self, key), 1, 255)
        if self.system_id == 255:
            raise ConfigError(
                "mavlink.system_id: 255 is the ground station's id; ArduPilot would take the "
                "bridge for the GCS (heartbeat-loss failsafe when it stops)"
            )
        if (self.system_id, self.component_id) == (
            self.autopilot_system_id,
            self.autopilot_component_id,
        ):
            raise ConfigError("mavlink.component_id: same system/component ids as the autopilot")
        _positive("heartbeat_rate_hz", self.heartbeat_rate_hz, upper=10.0)
        for key in (
            "heartbeat_timeout_s",
            "origin_timeout_s",
            "stale_after_s",
            "command_timeout_s",
            "gps_accuracy_ok_m",
            "gps_hdop_uere_m",
            "stale_max_sigma_m",
            "water_density_kg_m3",
            "surface_pressure_hpa",
        ):
            _positive(key, getattr(self, key))
        for key in (
            "origin_tolerance_m",
            "stale_growth_mps",
            "attitude_yaw_variance_rad2",
            "autopilot_depth_variance_m2",
        ):
            _non_negative(key, getattr(self, key))
        _int_range("origin_retries", self.origin_retries, 1, 100)
        _int_range("command_retries", self.command_retries, 1, 100)
        _int_range("signing_link_id", self.signing_link_id, 0, 255)
        _int_range("gps_id", self.gps_id, 0, 255)
        _int_range("gps_satellites_ok", self.gps_satellites_ok, 6, 255)
        _int_range("gps_satellites_poor", self.gps_satellites_poor, 0, 5)
        _int_range("tlog_max_bytes", self.tlog_max_bytes, 4096, 2**40)
        if not isinstance(self.stale_policy, StalePolicy):
            raise ConfigError(f"mavlink.stale_policy: {self.stale_policy!r} is not a StalePolicy")
        for key in ("set_origin", "signing_accept_unsigned", "gps_send_yaw"):
            if not isinstance(getattr(self, key), bool):
                raise ConfigError(f"mavlink.{key}: must be true or false")
        if self.signing_key_file is not None and not isinstance(self.signing_key_file, str):
            raise ConfigError("mavlink.signing_key_file: must be a path")
        requests: dict[str, float] = {}
        for name, rate in dict(self.request_rates_hz).items():
            try:
                message_id(str(name))
            except KeyError:
                raise ConfigError(
                    f"mavlink.request_rates_hz.{name}: not a MAVLink message name"
                ) from None
            _non_negative(f"request_rates_hz.{name}", rate)
            requests[str(name)] = float(rate)
        object.__setattr__(self, "request_rates_hz", MappingProxyType(requests))

    def period_s(self, output: Output) -> float:
        """Seconds between two sends of ``output`` at its configured rate."""
        return 1.0 / self.rates_hz[output]

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any], prefix: str = "mavlink") -> MavlinkConfig:
        """Build from a TOML-like table; unknown keys raise ConfigError naming them."""
        known = {f.name for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in table.items():
            if key not in known:
                raise ConfigError(f"{prefix}.{key}: unknown key; known: {', '.join(sorted(known))}")
            kwargs[key] = value
        if "outputs" in kwargs:
            kwargs["outputs"] = tuple(
                _enum(Output, v, f"{prefix}.outputs") for v in _list(kwargs["outputs"], prefix)
            )
        if "rates_hz" in kwargs:
            rates = _table(kwargs["rates_hz"], f"{prefix}.rates_hz")
            kwargs["rates_hz"] = {
                _enum(Output, k, f"{prefix}.rates_hz"): _number(v, f"{prefix}.rates_hz.{k}")
                for k, v in rates.items()
            }
        if "request_rates_hz" in kwargs:
            req = _table(kwargs["request_rates_hz"], f"{prefix}.request_rates_hz")
            kwargs["request_rates_hz"] = {
                str(k): _number(v, f"{prefix}.request_rates_hz.{k}") for k, v in req.items()
            }
        if "stale_policy" in kwargs:
            kwargs["stale_policy"] = _enum(
                StalePolicy, kwargs["stale_policy"], f"{prefix}.stale_policy"
            )
        return cls(**kwargs)


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte MAVLink 2 signing key stored in ``path``.

    The file holds either the 32 raw key bytes, or the key as 64 hexadecimal characters, or a
    passphrase whose SHA-256 is the key (MAVProxy's ``signing setup <passphrase>`` convention).
    Raises ConfigError naming ``signing_key_file`` when the file cannot be read or is empty.
    """
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(f"mavlink.signing_key_file: cannot read {path}: {e}") from e
    if len(raw) == 32 and not _is_text(raw):
        return raw
    text = raw.decode("utf-8", "replace").strip()
    if not text:
        raise ConfigError(f"mavlink.signing_key_file: {path} is empty")
    if len(text) == 64 and all(c in string.hexdigits for c in text):
        return bytes.fromhex(text)
    return hashlib.sha256(text.encode("utf-8")).digest()


def _is_text(raw: bytes) -> bool:
    try:
        raw.decode("ascii")
    except UnicodeDecodeError:
        return False
    return all(32 <= b < 127 or b in (9, 10, 13) for b in raw)


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{key}: must be a number, got {value!r}")
    return float(value)


def _positive(key: str, value: Any, *, upper: float | None = None) -> None:
    v = _number(value, f"mavlink.{key}")
    if not (math.isfinite(v) and v > 0.0):
        raise ConfigError(f"mavlink.{key}: must be > 0, got {value!r}")
    if upper is not None and v > upper:
        raise ConfigError(f"mavlink.{key}: must be <= {upper:g}, got {value!r}")


def _non_negative(key: str, value: Any) -> None:
    v = _number(value, f"mavlink.{key}")
    if not (math.isfinite(v) and v >= 0.0):
        raise ConfigError(f"mavlink.{key}: must be >= 0, got {value!r}")


def _int_range(key: str, value: Any, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ConfigError(f"mavlink.{key}: must be an integer in [{low}, {high}], got {value!r}")


def _enum(kind: type[enum.Enum], value: Any, key: str) -> Any:
    if isinstance(value, kind):
        return value
    try:
        return kind(value)
    except ValueError:
        choices = ", ".join(str(m.value) for m in kind)
        raise ConfigError(f"{key}: {value!r} is not one of {choices}") from None


def _list(value: Any, prefix: str) -> list[Any]:
    if isinstance(value, str) or not isinstance(value, list | tuple):
        raise ConfigError(f"{prefix}.outputs: must be a list, got {value!r}")
    return list(value)


def _table(value: Any, key: str) -> Mapping[Any, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{key}: must be a table, got {value!r}")
    return value
