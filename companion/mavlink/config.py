"""The ``[mavlink]`` section: the MAVLink adapter's settings, one frozen, validated dataclass.

Checked in the style of every settings table (:mod:`drivers.options`; the loader is
:mod:`companion.config`): every bad value raises :class:`~drivers.errors.ConfigError` naming
the key (``mavlink.rates_hz.gps_input: ...``), so a typo in the field config is never silently
ignored. :meth:`MavlinkConfig.from_mapping` builds one from a TOML table.
"""

from __future__ import annotations

import enum
import hashlib
import math
import string
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavlink.link import parse_connection
from drivers.errors import ConfigError
from drivers.options import check_instance, opt, parse_table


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


class PosErrRule(enum.Enum):
    """How the autopilot's firmware turns VISION_POSITION_ESTIMATE's covariance into its one
    position error (GCS_Common.cpp ``handle_common_vision_position_estimate_data``).

    CBRT: ``cbrt(c0^2 + c6^2 + c11^2)``, ArduPilot 4.1 .. 4.6 (PR #14516, June 2020; ArduSub
    4.5 stable). SQRT: ``sqrt(c0 + c6 + c11)``, ArduPilot master since PR #32084 (February
    2026). The adapter sets the covariance so that either gives our horizontal sigma.
    """

    CBRT = "cbrt"
    SQRT = "sqrt"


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
    per second, ``*_hpa`` hectopascal. Each field's type and range is checked by
    :func:`drivers.options.parse_table` (:meth:`from_mapping`); the rules that tie fields
    together are in ``__post_init__``. Raises ConfigError naming the offending key.
    """

    connection: str = "udpout:127.0.0.1:14550"
    outputs: tuple[Output, ...] = (Output.VISION_POSITION_ESTIMATE,)
    rates_hz: Mapping[Output, float] = opt(
        lo=0.0, lo_open=True, hi=MAX_OUTPUT_RATE_HZ, default_factory=_default_rates
    )
    system_id: int = opt(1, lo=1, hi=255)
    component_id: int = opt(mav2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, lo=1, hi=255)
    autopilot_system_id: int = opt(1, lo=1, hi=255)
    autopilot_component_id: int = opt(mav2.MAV_COMP_ID_AUTOPILOT1, lo=1, hi=255)
    heartbeat_rate_hz: float = opt(1.0, lo=0.0, lo_open=True, hi=10.0)
    heartbeat_timeout_s: float = opt(3.0, lo=0.0, lo_open=True)
    origin_timeout_s: float = opt(1.0, lo=0.0, lo_open=True)
    origin_retries: int = opt(3, lo=1, hi=100)
    origin_tolerance_m: float = opt(0.05, lo=0.0)
    set_origin: bool = True
    stale_after_s: float = opt(0.5, lo=0.0, lo_open=True)
    stale_policy: StalePolicy = StalePolicy.STOP
    stale_growth_mps: float = opt(0.5, lo=0.0)
    stale_max_sigma_m: float = opt(100.0, lo=0.0, lo_open=True)
    signing_key_file: str | None = None
    signing_link_id: int = opt(0, lo=0, hi=255)
    signing_accept_unsigned: bool = False
    gps_id: int = opt(0, lo=0, hi=255)
    gps_accuracy_ok_m: float = opt(2.5, lo=0.0, lo_open=True)
    gps_hdop_uere_m: float = opt(1.0, lo=0.0, lo_open=True)
    gps_satellites_ok: int = opt(10, lo=6, hi=255)
    gps_satellites_poor: int = opt(4, lo=0, hi=5)
    gps_send_yaw: bool = False
    attitude_yaw_variance_rad2: float = opt(math.radians(3.0) ** 2, lo=0.0)
    vision_pos_err_rule: PosErrRule = PosErrRule.CBRT
    autopilot_depth_variance_m2: float = opt(0.01, lo=0.0)
    request_rates_hz: Mapping[str, float] = opt(lo=0.0, default_factory=_default_requests)
    command_timeout_s: float = opt(1.0, lo=0.0, lo_open=True)
    command_retries: int = opt(3, lo=1, hi=100)
    water_density_kg_m3: float = opt(1025.0, lo=0.0, lo_open=True)
    surface_pressure_hpa: float = opt(1013.25, lo=0.0, lo_open=True)
    tlog_max_bytes: int = opt(64 * 1024 * 1024, lo=4096, hi=2**40)
    origin_max_jump_m: float = opt(1000.0, lo=0.0)
    statustext_rate_hz: float = opt(2.0, lo=0.0, lo_open=True, hi=50.0)
    statustext_burst: int = opt(8, lo=4, hi=1000)
    statustext_repeat_s: float = opt(10.0, lo=0.0, hi=3600.0)

    def __post_init__(self) -> None:
        # Direct construction (tests, replay) gets the same checks as a config table.
        check_instance(self, "mavlink")
        parse_connection(self.connection)  # ConfigError naming 'connection'
        outs = tuple(self.outputs)
        if len(set(outs)) != len(outs):
            raise ConfigError("mavlink.outputs: an output is listed twice")
        if not outs:
            raise ConfigError("mavlink.outputs: name at least one output")
        object.__setattr__(self, "outputs", outs)
        # Built in code with the value ("cbrt"): the enum, as from a config table.
        object.__setattr__(self, "vision_pos_err_rule", PosErrRule(self.vision_pos_err_rule))
        rates = {**_default_rates(), **dict(self.rates_hz)}
        object.__setattr__(self, "rates_hz", MappingProxyType(rates))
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
        requests: dict[str, float] = {}
        for name, rate in dict(self.request_rates_hz).items():
            try:
                message_id(str(name))
            except KeyError:
                raise ConfigError(
                    f"mavlink.request_rates_hz.{name}: not a MAVLink message name"
                ) from None
            requests[str(name)] = float(rate)
        object.__setattr__(self, "request_rates_hz", MappingProxyType(requests))

    def period_s(self, output: Output) -> float:
        """Seconds between two sends of ``output`` at its configured rate."""
        return 1.0 / self.rates_hz[output]

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any], prefix: str = "mavlink") -> MavlinkConfig:
        """Build from a TOML-like table; unknown keys raise ConfigError naming them."""
        return parse_table(cls, table, prefix)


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
