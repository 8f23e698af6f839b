"""The EKF-origin handshake as a pure state machine (time passed in, actions handed out).

ArduPilot accepts SET_GPS_GLOBAL_ORIGIN once per boot (ArduPilot#20991), so:

1. REQUESTING: ask for GPS_GLOBAL_ORIGIN (MAV_CMD_REQUEST_MESSAGE, param1 = 49) up to
   ``retries`` times, ``timeout_s`` apart. If the vehicle answers, its origin is used.
2. SETTING: else (and only if we may set one and have one) send our origin, then ask for it
   back; resend the *same* origin up to ``retries`` times until GPS_GLOBAL_ORIGIN comes back.
3. ESTABLISHED: the vehicle's origin is known. If it differs from ours by more than
   ``tolerance_m`` that is a *mismatch*: reported, and positions are converted to the
   vehicle's origin (never a second SET).
4. FAILED: nothing came back; keep asking every ``5 * timeout_s`` and never set again.

Once we sent an origin in a vehicle boot, no different origin is ever sent in that boot; a
detected reboot (:meth:`vehicle_rebooted`) clears that memory. Link loss restarts at 1, since
the vehicle may have rebooted unseen; the origin is then "not established" until it answers.

ArduPilot takes an EKF origin once per boot, so once the vehicle's origin is known a *different*
GPS_GLOBAL_ORIGIN is only believed together with a detected reboot: without one it is
:attr:`OriginUpdate.REJECTED` (a spoofed or corrupt message would otherwise move every position
we send, by 100 km in the issue's test), reported and ignored.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from companion.mavlink.geo import origin_offset_m, to_e7
from drivers.geodesy import GeoPoint


class OriginPhase(enum.Enum):
    """Where the handshake stands."""

    IDLE = "idle"  # no link to the autopilot yet
    REQUESTING = "requesting"
    SETTING = "setting"
    ESTABLISHED = "established"
    FAILED = "failed"


class OriginUpdate(enum.Enum):
    """What a GPS_GLOBAL_ORIGIN from the autopilot did (:meth:`OriginHandshake.on_origin`)."""

    NEW = "new"  # the first origin known (in this boot)
    SAME = "same"  # the one already known
    CHANGED = "changed"  # different from the last boot's, after a detected reboot: taken
    REJECTED = "rejected"  # different, with no reboot seen: not taken


class OriginAction(enum.Enum):
    """What the adapter must send now."""

    REQUEST = "request"  # MAV_CMD_REQUEST_MESSAGE(GPS_GLOBAL_ORIGIN)
    SET = "set"  # SET_GPS_GLOBAL_ORIGIN with our origin


@dataclass(frozen=True, slots=True)
class OriginStatus:
    """The handshake's state for :class:`~companion.mavlink.adapter.MavlinkStatus`.

    ``source`` is "vehicle" (it had one) or "ours" (it took ours), None before; ``mismatch``
    is True when the vehicle's origin differs from ours by more than the tolerance, with the
    horizontal and vertical (vehicle minus ours) offsets in metres.
    """

    phase: OriginPhase
    vehicle_origin: GeoPoint | None
    local_origin: GeoPoint | None
    source: str | None
    mismatch: bool
    horizontal_offset_m: float | None
    vertical_offset_m: float | None
    requests_sent: int
    sets_sent: int


def same_origin(a: GeoPoint, b: GeoPoint, tolerance_m: float) -> bool:
    """True when two origins agree within ``tolerance_m`` (horizontal and vertical) or are the
    same degE7/mm values (MAVLink's resolution)."""
    if (to_e7(a.latitude_deg), to_e7(a.longitude_deg), round(a.altitude_m * 1000)) == (
        to_e7(b.latitude_deg),
        to_e7(b.longitude_deg),
        round(b.altitude_m * 1000),
    ):
        return True
    horizontal, vertical = origin_offset_m(a, b)
    return horizontal <= tolerance_m and abs(vertical) <= tolerance_m


class OriginHandshake:
    """See the module doc. All times are the adapter's clock (seconds)."""

    def __init__(
        self,
        local_origin: GeoPoint | None,
        *,
        timeout_s: float,
        retries: int,
        may_set: bool,
        tolerance_m: float,
    ) -> None:
        self._local = local_origin
        self._timeout_s = timeout_s
        self._retries = retries
        self._may_set = may_set
        self._tolerance_m = tolerance_m
        self._phase = OriginPhase.IDLE
        self._vehicle: GeoPoint | None = None
        self._last_boot: GeoPoint | None = None
        self._rejected = 0
        self._sent_this_boot: GeoPoint | None = None
        self._attempts = 0
        self._deadline = 0.0
        self._requests = 0
        self._sets = 0

    @property
    def phase(self) -> OriginPhase:
        return self._phase

    @property
    def vehicle_origin(self) -> GeoPoint | None:
        """The vehicle's origin, only while ESTABLISHED (else None: not to be relied on)."""
        return self._vehicle if self._phase is OriginPhase.ESTABLISHED else None

    @property
    def local_origin(self) -> GeoPoint | None:
        return self._local

    def status(self) -> OriginStatus:
        """A frozen snapshot."""
        h = v = None
        mismatch = False
        if self._vehicle is not None and self._local is not None:
            h, v = origin_offset_m(self._local, self._vehicle)
            mismatch = not same_origin(self._local, self._vehicle, self._tolerance_m)
        source = None
        if self._vehicle is not None:
            took_ours = self._sent_this_boot is not None and same_origin(
                self._sent_this_boot, self._vehicle, self._tolerance_m
            )
            source = "ours" if took_ours else "vehicle"
        return OriginStatus(
            phase=self._phase,
            vehicle_origin=self._vehicle,
            local_origin=self._local,
            source=source,
            mismatch=mismatch,
            horizontal_offset_m=h,
            vertical_offset_m=v,
            requests_sent=self._requests,
            sets_sent=self._sets,
        )

    def set_local_origin(self, origin: GeoPoint) -> None:
        """Our local origin (known only later when the first geodetic fix defines it)."""
        self._local = origin

    def start(self, now: float) -> list[OriginAction]:
        """The autopilot's link came up (first time or again): ask for its origin."""
        self._phase = OriginPhase.REQUESTING
        self._attempts = 1
        self._deadline = now + self._timeout_s
        self._requests += 1
        return [OriginAction.REQUEST]

    def link_lost(self) -> None:
        """No heartbeat: what the vehicle holds is unknown until it answers again."""
        self._phase = OriginPhase.IDLE

    @property
    def rejected(self) -> int:
        """GPS_GLOBAL_ORIGINs refused (different from the known one, no reboot seen)."""
        return self._rejected

    def vehicle_rebooted(self) -> None:
        """The vehicle restarted: it has no origin and will accept one again."""
        self._sent_this_boot = None
        if self._vehicle is not None:
            self._last_boot = self._vehicle
        self._vehicle = None
        if self._phase is not OriginPhase.IDLE:
            self._phase = OriginPhase.IDLE

    def on_origin(self, now: float, origin: GeoPoint) -> OriginUpdate:
        """GPS_GLOBAL_ORIGIN from the autopilot (see the module doc). CHANGED means positions
        jump (the caller bumps reset_counter); REJECTED leaves everything as it was."""
        known = self._vehicle
        if known is not None:
            if not same_origin(known, origin, 0.0):
                self._rejected += 1
                return OriginUpdate.REJECTED
            self._phase = OriginPhase.ESTABLISHED
            return OriginUpdate.SAME
        self._vehicle = origin
        self._phase = OriginPhase.ESTABLISHED
        before, self._last_boot = self._last_boot, None
        if before is not None and not same_origin(before, origin, 0.0):
            return OriginUpdate.CHANGED
        return OriginUpdate.NEW

    def tick(self, now: float) -> list[OriginAction]:
        """Actions due at ``now`` (retries, the SET fallback, slow re-asking when FAILED)."""
        if self._phase in (OriginPhase.IDLE, OriginPhase.ESTABLISHED) or now < self._deadline:
            return []
        if self._phase is OriginPhase.REQUESTING:
            if self._attempts < self._retries:
                return self._request(now)
            if self._can_set():
                self._phase = OriginPhase.SETTING
                self._attempts = 0
                return self._set(now)
            return self._fail(now)
        if self._phase is OriginPhase.SETTING:
            if self._attempts < self._retries:
                return self._set(now)
            return self._fail(now)
        # FAILED: keep listening for an origin the vehicle may get later (GPS at the surface).
        self._deadline = now + 5.0 * self._timeout_s
        self._requests += 1
        return [OriginAction.REQUEST]

    def _can_set(self) -> bool:
        if not self._may_set or self._local is None:
            return False
        sent = self._sent_this_boot
        return sent is None or same_origin(sent, self._local, 0.0)

    def _request(self, now: float) -> list[OriginAction]:
        self._attempts += 1
        self._deadline = now + self._timeout_s
        self._requests += 1
        return [OriginAction.REQUEST]

    def _set(self, now: float) -> list[OriginAction]:
        self._attempts += 1
        self._deadline = now + self._timeout_s
        self._sets += 1
        self._requests += 1
        self._sent_this_boot = self._local
        return [OriginAction.SET, OriginAction.REQUEST]

    def _fail(self, now: float) -> list[OriginAction]:
        self._phase = OriginPhase.FAILED
        self._deadline = now + 5.0 * self._timeout_s
        return []
