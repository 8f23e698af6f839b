"""Pure builders: a navigation solution in, MAVLink messages out. No I/O, no clock.

:class:`~companion.fusion.solution.NavSolution` (what every online estimator hands over) is
the adapter's input. The builders turn one into GPS_INPUT,
VISION_POSITION_ESTIMATE or VISION_SPEED_ESTIMATE exactly as ``docs/mavlink.md`` documents,
field by field; the caller passes the times and frames they need. Message objects are built
with the generated dialect's classes (``pymavlink.dialects.v20.ardupilotmega``), never through
mavutil, and packed by the link's own ``MAVLink`` object. The two sent every tick also come as
:class:`~companion.mavlink.packer.Packed` values (:func:`pack_gps_input`,
:func:`pack_vision_position_estimate`: the same fields, framed by :mod:`companion.mavlink.packer`
without message objects); ``build_*`` is ``pack_*(...).to_message()``, one copy of each rule.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.fusion.solution import Matrix3, NavSolution
from companion.mavlink.config import PosErrRule
from companion.mavlink.geo import VehicleFrame, to_e7
from companion.mavlink.packer import GPS_INPUT, VISION_POSITION_ESTIMATE, Packed
from drivers.geodesy import GeoPoint, LocalFrame

#: GPS_INPUT "unknown" value for hdop/vdop (MAVLink: UINT16_MAX).
DOP_UNKNOWN = 65535.0
#: Largest HDOP we report (ArduPilot stores hdop * 100 in a uint16).
HDOP_MAX = 99.99
#: Yaw variance (rad^2) sent when nothing at all is known about heading: ArduPilot clamps the
#: resulting angErr to 1.5 rad, i.e. "no information".
YAW_VARIANCE_UNKNOWN_RAD2 = math.pi**2


def inflate(solution: NavSolution, age_s: float, growth_mps: float) -> NavSolution:
    """The solution as an honest statement about *now*, ``age_s`` after it was valid.

    The horizontal variances grow by ``(growth_mps * age_s)**2`` (a random walk of that speed
    bound); depth (from a pressure sensor) and heading are kept; velocity is dropped, because an
    old velocity is not a measurement of the current one. ``reset`` is cleared (the jump was
    announced when the solution was first sent).
    """
    extra = (growth_mps * max(0.0, age_s)) ** 2
    c = solution.covariance_ned_m2
    cov: Matrix3 = (
        (c[0][0] + extra, c[0][1], c[0][2]),
        (c[1][0], c[1][1] + extra, c[1][2]),
        (c[2][0], c[2][1], c[2][2]),
    )
    return dataclasses.replace(
        solution,
        covariance_ned_m2=cov,
        velocity_ned_mps=None,
        velocity_variance_ned_m2s2=None,
        reset=False,
    )


@dataclass(frozen=True, slots=True)
class GpsQualityMap:
    """How our honest accuracy becomes GPS_INPUT's hdop and satellite count.

    ``hdop = sigma / hdop_uere_m`` (capped at 99.99), i.e. a user-equivalent range error of
    ``hdop_uere_m``; ``satellites = satellites_ok`` (>= 6) when ``sigma <= accuracy_ok_m``, else
    ``satellites_poor`` (< 6). With the defaults (2.5 m, 1 m, 10, 4) both of EKF3's GPS checks
    (HDOP <= 2.5, >= 6 satellites) pass exactly when sigma <= 2.5 m.
    """

    accuracy_ok_m: float = 2.5
    hdop_uere_m: float = 1.0
    satellites_ok: int = 10
    satellites_poor: int = 4

    def hdop(self, sigma_m: float) -> float:
        """HDOP for a horizontal standard deviation ``sigma_m``."""
        return min(HDOP_MAX, sigma_m / self.hdop_uere_m)

    def satellites(self, sigma_m: float) -> int:
        """Satellite count for a horizontal standard deviation ``sigma_m``."""
        return self.satellites_ok if sigma_m <= self.accuracy_ok_m else self.satellites_poor


def unix_us(unix_s: float) -> int:
    """Unix seconds -> integer microseconds (MAVLink ``time_usec``)."""
    return round(unix_s * 1e6)


def build_gps_input(
    solution: NavSolution,
    frame: LocalFrame,
    *,
    unix_valid_s: float,
    gps_week: int,
    gps_week_ms: int,
    quality: GpsQualityMap,
    gps_id: int = 0,
    send_yaw: bool = False,
) -> mav2.MAVLink_gps_input_message:
    """GPS_INPUT for ``solution`` as a pymavlink message: :func:`pack_gps_input`'s fields."""
    return pack_gps_input(
        solution,
        frame,
        unix_valid_s=unix_valid_s,
        gps_week=gps_week,
        gps_week_ms=gps_week_ms,
        quality=quality,
        gps_id=gps_id,
        send_yaw=send_yaw,
    ).to_message()


def pack_gps_input(
    solution: NavSolution,
    frame: LocalFrame,
    *,
    unix_valid_s: float,
    gps_week: int,
    gps_week_ms: int,
    quality: GpsQualityMap,
    gps_id: int = 0,
    send_yaw: bool = False,
) -> Packed:
    """GPS_INPUT for ``solution`` (see docs/mavlink.md for every field), in wire order.

    ``frame`` is the bridge's local frame; the week/ms pair is the GPS time of ``unix_valid_s``
    (:func:`companion.mavlink.gpstime.gps_week_time`). Raises ValueError if the position cannot
    be converted (too far from the origin).
    """
    lat, lon = frame.to_geodetic(solution.north_m, solution.east_m)
    sigma = solution.horizontal_sigma_m
    flags = mav2.GPS_INPUT_IGNORE_FLAG_VDOP
    alt_m = 0.0
    vert_acc = 0.0
    if solution.down_m is None:
        flags |= mav2.GPS_INPUT_IGNORE_FLAG_ALT | mav2.GPS_INPUT_IGNORE_FLAG_VERTICAL_ACCURACY
    else:
        alt_m = frame.origin.altitude_m - solution.down_m
        vert_acc = math.sqrt(solution.covariance_ned_m2[2][2])
    vn = ve = vd = 0.0
    speed_acc = 0.0
    if solution.velocity_ned_mps is None or solution.velocity_variance_ned_m2s2 is None:
        flags |= (
            mav2.GPS_INPUT_IGNORE_FLAG_VEL_HORIZ
            | mav2.GPS_INPUT_IGNORE_FLAG_VEL_VERT
            | mav2.GPS_INPUT_IGNORE_FLAG_SPEED_ACCURACY
        )
    else:
        vn, ve, vd = solution.velocity_ned_mps
        var = solution.velocity_variance_ned_m2s2
        speed_acc = math.sqrt(max(var[0], var[1], var[2]))
    yaw_cdeg = 0
    if send_yaw and solution.heading_rad is not None:
        yaw_cdeg = round(math.degrees(solution.heading_rad) * 100.0) % 36000
        if yaw_cdeg == 0:
            yaw_cdeg = 36000  # 0 means "no yaw" in GPS_INPUT; north is 36000
    return Packed(
        GPS_INPUT,
        (
            unix_us(unix_valid_s),  # time_usec
            gps_week_ms,  # time_week_ms
            to_e7(lat),  # lat
            to_e7(lon),  # lon
            alt_m,  # alt
            quality.hdop(sigma),  # hdop
            DOP_UNKNOWN,  # vdop
            vn,
            ve,
            vd,
            speed_acc,  # speed_accuracy
            sigma,  # horiz_accuracy
            vert_acc,  # vert_accuracy
            flags,  # ignore_flags
            gps_week,  # time_week
            gps_id,
            mav2.GPS_FIX_TYPE_3D_FIX,  # fix_type
            quality.satellites(sigma),  # satellites_visible
            yaw_cdeg,  # yaw
        ),
    )


def ardupilot_errors(cov21: Sequence[float], rule: PosErrRule) -> tuple[float, float]:
    """(posErr, angErr) as ArduPilot derives them from a VISION_POSITION_ESTIMATE covariance,
    before its clamps (GCS_Common.cpp ``handle_common_vision_position_estimate_data``)."""
    c = cov21
    if rule is PosErrRule.CBRT:
        return (
            (c[0] ** 2 + c[6] ** 2 + c[11] ** 2) ** (1.0 / 3.0),
            (c[15] ** 2 + c[18] ** 2 + c[20] ** 2) ** (1.0 / 3.0),
        )
    return math.sqrt(c[0] + c[6] + c[11]), math.sqrt(c[15] + c[18] + c[20])


def vision_covariance(
    solution: NavSolution, yaw_variance_rad2: float, rule: PosErrRule = PosErrRule.CBRT
) -> list[float]:
    """VISION_POSITION_ESTIMATE's covariance[21]: row-major upper triangle of the 6x6 pose
    covariance (x, y, z, roll, pitch, yaw), chosen so that ArduPilot reads our uncertainty.

    ArduPilot reduces the message to two numbers (GCS_Common.cpp,
    ``handle_common_vision_position_estimate_data``) and uses posErr as the standard deviation
    of *each* horizontal axis (and angErr for yaw); ``rule`` says which firmware formula:

    * ``CBRT`` (ArduPilot 4.1 .. 4.6, PR #14516 of June 2020):
      ``posErr = cbrt(c0^2 + c6^2 + c11^2)``, ``angErr = cbrt(c15^2 + c18^2 + c20^2)``;
    * ``SQRT`` (ArduPilot master since PR #32084 of February 2026):
      ``posErr = sqrt(c0 + c6 + c11)``, ``angErr = sqrt(c15 + c18 + c20)``.

    The solution's position covariance ``C`` is sent as ``D C D`` with
    ``D = diag(sqrt(k), sqrt(k), sqrt(m))``: its shape (correlations) is kept and ``k`` is
    chosen so that posErr equals ``solution.horizontal_sigma_m``, the worst horizontal axis
    (never understating either axis). ``m`` is 1 (the honest depth variance in ``c11``) unless
    the depth variance alone would exceed what posErr allows (a horizontal sigma of a few cm:
    ``c11^2 > sigma^3 / 2`` resp. ``c11 > sigma^2 / 2``), then ``c11`` is cut to that share.
    Roll and pitch variances are 0 (ArduPilot uses only yaw); ``c20`` is chosen so that angErr
    equals ``sqrt(yaw_variance_rad2)`` (``sigma^1.5`` resp. ``sigma^2``). Position/attitude cross
    terms 0. Never NaN once c0 is finite: ArduPilot would raise an internal error (constraining
    NaN) and use the midpoint of its clamp range.
    """
    c = solution.covariance_ned_m2
    sigma = solution.horizontal_sigma_m
    a, d, v = c[0][0], c[1][1], max(0.0, c[2][2])
    if rule is PosErrRule.CBRT:
        v_sent = min(v, math.sqrt(sigma**3 / 2.0))
        hor = a * a + d * d
        k = math.sqrt(max(0.0, sigma**3 - v_sent**2) / hor) if hor > 0.0 else 0.0
        yaw_term = max(0.0, yaw_variance_rad2) ** 0.75
    else:
        v_sent = min(v, sigma**2 / 2.0)
        hor = a + d
        k = max(0.0, sigma**2 - v_sent) / hor if hor > 0.0 else 0.0
        yaw_term = max(0.0, yaw_variance_rad2)
    m = v_sent / v if v > 0.0 else 1.0
    sk, sm = math.sqrt(k), math.sqrt(m)
    cov = [0.0] * 21
    cov[0], cov[1], cov[2] = k * a, k * c[0][1], sk * sm * c[0][2]
    cov[6], cov[7] = k * d, sk * sm * c[1][2]
    cov[11] = v_sent
    cov[15] = 0.0
    cov[18] = 0.0
    cov[20] = yaw_term
    return cov


def build_vision_position_estimate(
    solution: NavSolution,
    frame: VehicleFrame,
    *,
    unix_valid_s: float,
    reset_counter: int,
    attitude_rad: tuple[float, float, float] | None = None,
    attitude_yaw_variance_rad2: float = 0.0,
    rule: PosErrRule = PosErrRule.CBRT,
) -> mav2.MAVLink_vision_position_estimate_message:
    """VISION_POSITION_ESTIMATE as a pymavlink message: :func:`pack_vision_position_estimate`."""
    return pack_vision_position_estimate(
        solution,
        frame,
        unix_valid_s=unix_valid_s,
        reset_counter=reset_counter,
        attitude_rad=attitude_rad,
        attitude_yaw_variance_rad2=attitude_yaw_variance_rad2,
        rule=rule,
    ).to_message()


def pack_vision_position_estimate(
    solution: NavSolution,
    frame: VehicleFrame,
    *,
    unix_valid_s: float,
    reset_counter: int,
    attitude_rad: tuple[float, float, float] | None = None,
    attitude_yaw_variance_rad2: float = 0.0,
    rule: PosErrRule = PosErrRule.CBRT,
) -> Packed:
    """VISION_POSITION_ESTIMATE for ``solution`` in the vehicle's EKF NED frame, wire order.

    The covariance follows :func:`vision_covariance` for the firmware's ``rule``.

    ``solution.down_m`` must be set (the adapter fills it from the autopilot's depth when the
    estimator has none). Yaw is the solution's heading; else the autopilot's own ATTITUDE yaw
    (``attitude_rad`` = roll, pitch, yaw) with ``attitude_yaw_variance_rad2``; else 0 with
    variance pi^2 ("unknown"). Roll and pitch are the autopilot's own when known, else 0.
    Raises ValueError when the depth is missing or the position cannot be converted.
    """
    if solution.down_m is None:
        raise ValueError("VISION_POSITION_ESTIMATE needs down_m (or the autopilot's depth)")
    x, y, z = frame.vehicle_ned(solution.north_m, solution.east_m, solution.down_m)
    roll = pitch = 0.0
    if attitude_rad is not None:
        roll, pitch = attitude_rad[0], attitude_rad[1]
    if solution.heading_rad is not None and solution.heading_variance_rad2 is not None:
        yaw, yaw_var = _wrap_pi(solution.heading_rad), solution.heading_variance_rad2
    elif attitude_rad is not None:
        yaw, yaw_var = attitude_rad[2], attitude_yaw_variance_rad2
    else:
        yaw, yaw_var = 0.0, YAW_VARIANCE_UNKNOWN_RAD2
    return Packed(
        VISION_POSITION_ESTIMATE,
        (
            unix_us(unix_valid_s),  # usec
            x,
            y,
            z,
            roll,
            pitch,
            yaw,
            *vision_covariance(solution, yaw_var, rule),  # covariance[21]
            reset_counter % 256,
        ),
    )


def build_vision_speed_estimate(
    solution: NavSolution, *, unix_valid_s: float, reset_counter: int
) -> mav2.MAVLink_vision_speed_estimate_message:
    """VISION_SPEED_ESTIMATE (NED m/s) with a diagonal row-major 3x3 covariance.

    Raises ValueError when the solution carries no velocity.
    """
    if solution.velocity_ned_mps is None or solution.velocity_variance_ned_m2s2 is None:
        raise ValueError("VISION_SPEED_ESTIMATE needs a velocity")
    vx, vy, vz = solution.velocity_ned_mps
    var = solution.velocity_variance_ned_m2s2
    cov = [var[0], 0.0, 0.0, 0.0, var[1], 0.0, 0.0, 0.0, var[2]]
    return mav2.MAVLink_vision_speed_estimate_message(
        usec=unix_us(unix_valid_s),
        x=vx,
        y=vy,
        z=vz,
        covariance=cov,
        reset_counter=reset_counter % 256,
    )


def build_heartbeat(system_status: int) -> mav2.MAVLink_heartbeat_message:
    """Our HEARTBEAT: an onboard controller, not an autopilot (MAV_AUTOPILOT_INVALID)."""
    return mav2.MAVLink_heartbeat_message(
        type=mav2.MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot=mav2.MAV_AUTOPILOT_INVALID,
        base_mode=0,
        custom_mode=0,
        system_status=system_status,
        mavlink_version=3,
    )


#: Bytes of text in one STATUSTEXT.
STATUSTEXT_CHUNK = 50
#: Longest text :func:`build_statustext` sends (longer text is cut).
STATUSTEXT_MAX = 4 * STATUSTEXT_CHUNK


def build_statustext(
    severity: int, text: str, chunk_id: int
) -> list[mav2.MAVLink_statustext_message]:
    """STATUSTEXT message(s) for ``text`` (ASCII; other characters become '?').

    Up to 50 bytes go in one message with id 0; longer text (cut at 200 bytes) is split into
    chunks sharing ``chunk_id`` (1..65535) with chunk_seq 0, 1, ...; a last chunk shorter than 50
    bytes ends it, else an empty chunk does. Raises ValueError for a severity outside 0..7.
    """
    if not 0 <= severity <= mav2.MAV_SEVERITY_DEBUG:
        raise ValueError(f"STATUSTEXT severity {severity} is not in 0..7")
    raw = text.encode("ascii", "replace")[:STATUSTEXT_MAX]
    if len(raw) <= STATUSTEXT_CHUNK:
        return [mav2.MAVLink_statustext_message(severity=severity, text=raw, id=0, chunk_seq=0)]
    ident = 1 + (chunk_id - 1) % 65535
    parts = [raw[i : i + STATUSTEXT_CHUNK] for i in range(0, len(raw), STATUSTEXT_CHUNK)]
    if len(parts[-1]) == STATUSTEXT_CHUNK:
        parts.append(b"")
    return [
        mav2.MAVLink_statustext_message(severity=severity, text=p, id=ident, chunk_seq=k)
        for k, p in enumerate(parts)
    ]


def build_command_long(
    target_system: int,
    target_component: int,
    command: int,
    params: Sequence[float],
    confirmation: int = 0,
) -> mav2.MAVLink_command_long_message:
    """COMMAND_LONG with up to seven params (the rest 0); ``confirmation`` counts resends."""
    p = [float(v) for v in params] + [0.0] * (7 - len(params))
    if len(p) != 7:
        raise ValueError("COMMAND_LONG takes at most 7 params")
    return mav2.MAVLink_command_long_message(
        target_system=target_system,
        target_component=target_component,
        command=command,
        confirmation=min(255, confirmation),
        param1=p[0],
        param2=p[1],
        param3=p[2],
        param4=p[3],
        param5=p[4],
        param6=p[5],
        param7=p[6],
    )


def build_request_message(
    target_system: int, target_component: int, message_id: int, confirmation: int = 0
) -> mav2.MAVLink_command_long_message:
    """MAV_CMD_REQUEST_MESSAGE (512): ask once for ``message_id`` (param1)."""
    return build_command_long(
        target_system,
        target_component,
        mav2.MAV_CMD_REQUEST_MESSAGE,
        [float(message_id)],
        confirmation,
    )


def message_interval_us(rate_hz: float) -> int:
    """MAV_CMD_SET_MESSAGE_INTERVAL's param2: interval in MICROseconds; -1 (disable) for 0 Hz."""
    if rate_hz <= 0.0:
        return -1
    return round(1e6 / rate_hz)


def build_set_message_interval(
    target_system: int,
    target_component: int,
    message_id: int,
    rate_hz: float,
    confirmation: int = 0,
) -> mav2.MAVLink_command_long_message:
    """MAV_CMD_SET_MESSAGE_INTERVAL (511): param1 message id, param2 interval in microseconds."""
    return build_command_long(
        target_system,
        target_component,
        mav2.MAV_CMD_SET_MESSAGE_INTERVAL,
        [float(message_id), float(message_interval_us(rate_hz))],
        confirmation,
    )


def build_set_gps_global_origin(
    target_system: int, origin: GeoPoint, unix_now_s: float
) -> mav2.MAVLink_set_gps_global_origin_message:
    """SET_GPS_GLOBAL_ORIGIN: degE7 latitude/longitude, altitude in MILLImetres."""
    return mav2.MAVLink_set_gps_global_origin_message(
        target_system=target_system,
        latitude=to_e7(origin.latitude_deg),
        longitude=to_e7(origin.longitude_deg),
        altitude=round(origin.altitude_m * 1000.0),
        time_usec=unix_us(unix_now_s),
    )


def origin_from_message(msg: mav2.MAVLink_gps_global_origin_message) -> GeoPoint:
    """The GeoPoint of a GPS_GLOBAL_ORIGIN (degE7, mm); ValueError if out of range."""
    return GeoPoint(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude / 1000.0)


def _wrap_pi(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))
