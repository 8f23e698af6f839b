"""Typed frames: one frozen, slotted dataclass per kind of measurement.

Conventions for every frame:

* SI units and the frame of reference are in the field names (``_rad``, ``_mps``, ``_body``).
  Vendor units are converted exactly once, inside the codec.
* ``t_host_s`` is the host monotonic time (seconds) at which the chunk holding the frame's last
  byte was received. ``t_valid_s`` is the host-clock time at which the measurement was *valid*:
  the codec sets it to ``t_host_s``; the clock stage (:mod:`drivers.clock`) moves it earlier when
  the sensor sends its own time (acoustic fixes: when the ping was heard, not when the sentence
  arrived). ``t_sensor_s`` is the sensor's own timestamp in its own clock, if it sends one.
* Local navigation frame: ``north_m`` / ``east_m`` from the configured origin
  (:mod:`drivers.geodesy`); ``None`` until the local-frame stage fills them.
* ``raw`` keeps the exact bytes the frame was decoded from, for logging and re-encoding tests.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import struct
from dataclasses import dataclass, field
from typing import Any

Vec3 = tuple[float, float, float]


class _ValidTimeDefault:
    """Mixin of every frame: the time of validity is the host time unless the codec gives one."""

    __slots__ = ()
    t_host_s: float
    t_valid_s: float

    def __post_init__(self) -> None:
        if math.isnan(self.t_valid_s):
            object.__setattr__(self, "t_valid_s", self.t_host_s)


@dataclass(frozen=True, slots=True)
class InsFrame(_ValidTimeDefault):
    """Attitude, body angular rate and body specific force from an INS/AHRS (e.g. $VNYMR).

    Heading is from true (or magnetic, per the unit's set-up) north, clockwise, in [0, 2*pi).
    Body axes are forward-right-down; specific force is what an accelerometer measures (gravity
    included, about -9.81 m/s^2 on z when level).
    """

    source: str
    t_host_s: float
    heading_rad: float
    pitch_rad: float
    roll_rad: float
    angular_rate_body_radps: Vec3
    specific_force_body_mps2: Vec3
    magnetic_body_gauss: Vec3 | None = None
    t_valid_s: float = math.nan
    t_sensor_s: float | None = None
    raw: bytes = field(default=b"", repr=False)


@dataclass(frozen=True, slots=True)
class DvlFrame(_ValidTimeDefault):
    """Velocity over the seabed in the DVL's body frame (forward-right-down), with its quality.

    ``velocity_valid`` is the instrument's own validity flag; ``bottom_lock`` says whether the
    beams see the seabed. A frame that is not valid is still delivered (so gaps are visible)
    but must never be used as a measurement. ``velocity_covariance_body_m2ps2`` is the 3x3
    covariance of the velocity (row-major, 9 values, body axes) when the instrument sends one.
    """

    source: str
    t_host_s: float
    velocity_body_mps: Vec3
    velocity_valid: bool
    bottom_lock: bool
    altitude_m: float | None
    figure_of_merit_mps: float | None
    counter: int | None = None
    velocity_covariance_body_m2ps2: tuple[float, ...] | None = None
    t_valid_s: float = math.nan
    t_sensor_s: float | None = None
    raw: bytes = field(default=b"", repr=False)


@dataclass(frozen=True, slots=True)
class DvlBeam:
    """One DVL transducer's own report: its along-beam velocity and range, and signal levels."""

    beam: int
    velocity_mps: float | None
    distance_m: float | None
    rssi_dbm: float | None
    nsd_dbm: float | None
    valid: bool


@dataclass(frozen=True, slots=True)
class DvlBeams(_ValidTimeDefault):
    """The transducer status of one DVL ping (per beam), for health and diagnostics only."""

    source: str
    t_host_s: float
    beams: tuple[DvlBeam, ...]
    t_valid_s: float = math.nan
    t_sensor_s: float | None = None
    raw: bytes = field(default=b"", repr=False)


@dataclass(frozen=True, slots=True)
class DvlDeadReckoning(_ValidTimeDefault):
    """The DVL's own dead-reckoned position, from where it was last reset (Water Linked
    ``position_local``): north/east/down metres in the DVL's start frame, its own 1-sigma
    figure, and the attitude it integrated with. Logged and shown, never fused (it is the
    DVL's integral of the very velocities the engine already uses)."""

    source: str
    t_host_s: float
    position_ned_m: Vec3
    position_std_m: float | None
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    valid: bool
    t_valid_s: float = math.nan
    t_sensor_s: float | None = None
    raw: bytes = field(default=b"", repr=False)


@dataclass(frozen=True, slots=True)
class DeviceResponse(_ValidTimeDefault):
    """A device's answer to a command the driver wrote (a configuration or a reset): what it
    answered to, whether it succeeded, and its message. Refusals are rejections instead."""

    source: str
    t_host_s: float
    command: str
    detail: str
    t_valid_s: float = math.nan
    t_sensor_s: float | None = None
    raw: bytes = field(default=b"", repr=False)


@dataclass(frozen=True, slots=True)
class DepthFrame(_ValidTimeDefault):
    """Vehicle depth below the surface (positive down) from a pressure sensor."""

    source: str
    t_host_s: float
    depth_m: float
    pressure_pa: float | None = None
    temperature_c: float | None = None
    t_valid_s: float = math.nan
    t_sensor_s: float | None = None
    raw: bytes = field(default=b"", repr=False)


@dataclass(frozen=True, slots=True)
class UsblFix(_ValidTimeDefault):
    """An acoustic (USBL) position fix of the vehicle's transponder.

    Geodetic position is always given (cartesian sentences are converted with the configured
    transceiver position). ``horizontal_accuracy_m`` is a 1-sigma radial figure derived from the
    sentence's own accuracy fields (see the codec for how). ``t_sensor_s`` is the fix time of
    validity in the USBL's clock (seconds of the UTC day for NMEA-style sentences).
    """

    source: str
    t_host_s: float
    latitude_deg: float
    longitude_deg: float
    depth_m: float | None
    horizontal_accuracy_m: float | None
    beacon: str
    north_m: float | None = None
    east_m: float | None = None
    t_valid_s: float = math.nan
    t_sensor_s: float | None = None
    raw: bytes = field(default=b"", repr=False)


@dataclass(frozen=True, slots=True)
class SonarPing(_ValidTimeDefault):
    """One raw scanning-sonar ping (Ping360 ``device_data``): echo intensities along one beam.

    ``angle_rad`` is the transducer angle relative to the vehicle's bow, clockwise seen from
    above. Sample ``i`` lies at range ``(i + 0.5) * sample_period_s * c / 2``.
    """

    source: str
    t_host_s: float
    angle_rad: float
    gain_setting: int
    mode: int
    transmit_duration_s: float
    sample_period_s: float
    transmit_frequency_hz: float
    intensities: bytes
    t_valid_s: float = math.nan
    t_sensor_s: float | None = None
    raw: bytes = field(default=b"", repr=False)


@dataclass(frozen=True, slots=True)
class SonarFix(_ValidTimeDefault):
    """Vehicle position in the local frame derived from a sonar echo of a surveyed landmark."""

    source: str
    t_host_s: float
    north_m: float
    east_m: float
    horizontal_accuracy_m: float
    landmark: str
    slant_range_m: float
    bearing_body_rad: float
    t_valid_s: float = math.nan
    t_sensor_s: float | None = None
    raw: bytes = field(default=b"", repr=False)


@dataclass(frozen=True, slots=True)
class ReferenceFix(_ValidTimeDefault):
    """Reference position (RTK GPS, NMEA GGA). For training labels and evaluation only."""

    source: str
    t_host_s: float
    latitude_deg: float
    longitude_deg: float
    altitude_m: float | None
    fix_quality: int
    satellites: int | None
    hdop: float | None
    north_m: float | None = None
    east_m: float | None = None
    t_valid_s: float = math.nan
    t_sensor_s: float | None = None
    raw: bytes = field(default=b"", repr=False)


Frame = (
    InsFrame
    | DvlFrame
    | DvlBeams
    | DvlDeadReckoning
    | DeviceResponse
    | DepthFrame
    | UsblFix
    | SonarPing
    | SonarFix
    | ReferenceFix
)

FRAME_KINDS: dict[type, str] = {
    InsFrame: "ins",
    DvlFrame: "dvl",
    DvlBeams: "dvl_beams",
    DvlDeadReckoning: "dvl_dead_reckoning",
    DeviceResponse: "response",
    DepthFrame: "depth",
    UsblFix: "usbl",
    SonarPing: "sonar_ping",
    SonarFix: "sonar_fix",
    ReferenceFix: "reference",
}


class RejectReason(enum.Enum):
    """Why an input was not turned into a frame. Values are stable: they appear in dumps."""

    CHECKSUM = "checksum"
    TRUNCATED = "truncated"
    GARBAGE = "garbage"
    MALFORMED = "malformed"
    UNSUPPORTED = "unsupported"
    INVALID = "invalid"
    NOT_FINITE = "not_finite"
    OVERSIZE = "oversize"
    UNKNOWN_ID = "unknown_id"
    ERROR_FRAME = "error_frame"
    BAD_DLC = "bad_dlc"
    INCOMPLETE = "incomplete"
    DUPLICATE = "duplicate"
    NO_FIX = "no_fix"
    TORN_LINE = "torn_line"
    REFUSED = "refused"
    IMPLAUSIBLE = "implausible"  # well-formed, but outside the sensor's physical range
    CODEC_ERROR = "codec_error"  # the codec raised (a plugin's bug): the input is kept as raw


@dataclass(frozen=True, slots=True)
class CanFrame:
    """One classic CAN frame as received or recorded (the fields of python-can's ``Message``
    that a codec reads, so codecs take either). ``timestamp`` is host monotonic seconds."""

    timestamp: float
    arbitration_id: int
    is_extended_id: bool = False
    is_remote_frame: bool = False
    is_error_frame: bool = False
    dlc: int = 0
    data: bytes = b""
    channel: str | None = None


@dataclass(frozen=True, slots=True)
class Received:
    """One record as a transport delivers it and a session stores it: a chunk of bytes (byte
    sources) or one CAN frame (``can``; ``data`` is then empty), stamped with the host
    monotonic time ``t_host_s`` at which the read returned."""

    source: str
    t_host_s: float
    data: bytes
    can: CanFrame | None = None


_ID_EXTENDED = 0x8000_0000
_ID_REMOTE = 0x4000_0000
_ID_ERROR = 0x2000_0000
_ID_MASK = 0x1FFF_FFFF
_ID_WORD = struct.Struct(">I").pack


def frame_bytes(msg: Any) -> bytes:
    """A CAN frame as bytes: 4-byte big-endian SocketCAN-style ``can_id`` word + data.

    Bits 0-28 the identifier, bit 31 extended, bit 30 remote, bit 29 error frame; this is the
    ``raw`` of every frame and rejection a CAN codec makes. ``msg`` is a :class:`CanFrame` or a
    python-can ``Message``.
    """
    word = msg.arbitration_id & _ID_MASK
    if msg.is_extended_id:
        word |= _ID_EXTENDED
    if msg.is_remote_frame:
        word |= _ID_REMOTE
    if msg.is_error_frame:
        word |= _ID_ERROR
    data = bytes(msg.data) if msg.data is not None else b""
    return _ID_WORD(word) + data


@dataclass(frozen=True, slots=True)
class Rejection:
    """An input that was counted and set aside, with its reason and the exact bytes."""

    source: str
    t_host_s: float
    reason: RejectReason
    detail: str
    raw: bytes = b""


def frame_kind(frame: Frame) -> str:
    """Short stable name of a frame's kind (used in dumps and reports)."""
    return FRAME_KINDS[type(frame)]


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, bytes):
        return value.hex()
    if isinstance(value, tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return value


def to_record(item: Frame | Rejection) -> dict[str, Any]:
    """A JSON-ready dict of a frame or rejection; bytes as hex, enums by value.

    Used by ``replay --dump``; key order is fixed by the dataclass so dumps are deterministic.
    """
    kind = "rejection" if isinstance(item, Rejection) else frame_kind(item)
    out: dict[str, Any] = {"kind": kind}
    for f in dataclasses.fields(item):
        out[f.name] = _jsonable(getattr(item, f.name))
    return out
