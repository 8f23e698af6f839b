"""The EKF-origin handshake as a pure state machine (time passed in, actions handed out).

ArduPilot accepts SET_GPS_GLOBAL_ORIGIN once per boot (ArduPilot#20991), so:

1. REQUESTING: ask for GPS_GLOBAL_ORIGIN (MAV_CMD_REQUEST_MESSAGE, param1 = 49) up to
   ``retries`` times, ``timeout_s`` apart. If the vehicle answers, its origin is used.
2. SETTING: else (and only if we may set one and have one) send our origin, then ask for it
   back; resend the *same* origin up to ``retries`` times until GPS_GLOBAL_ORIGIN comes back.
3. ESTABLISHED: the vehicle's origin is known. If it differs from ours by more than
   ``tolerance_m`` that is a *mismatch*: reported, and positions are converted to the
   vehicle's origin (never a second SET).
4. FAILED: nothing came back yet. Not terminal: keep asking (and, where step 2 allows, sending
   the same origin again) with a back-off from ``2 * timeout_s`` doubling to
   :data:`RETRY_MAX_S`, for ever.

Once we sent an origin in a vehicle boot, no different origin is ever sent in that boot; a
detected reboot (:meth:`vehicle_rebooted`) clears that memory. Any heartbeat gap
(:meth:`link_lost`) restarts at 1 when the link is back (:meth:`start`), since the vehicle may
have rebooted unseen; the origin is then "not established" until it answers.

ArduPilot takes an EKF origin once per boot, so once the vehicle's origin is known a *different*
GPS_GLOBAL_ORIGIN is believed only after a heartbeat gap (a live autopilot cannot be made to
fall silent, and a vehicle that rebooted was silent): without one it is
:attr:`OriginUpdate.REJECTED`, reported and ignored. After a gap (or a detected reboot) a
different origin is the vehicle's own origin reset, i.e. a reboot, and is taken
(:attr:`OriginUpdate.CHANGED`), unless it would move the vehicle's position (the positions we
send are relative to it) by more than ``max_jump_m`` from the last vehicle origin: then it is
:attr:`OriginUpdate.REFUSED` (the issue's fake reboot moved positions by 100 km), unless
``trust_changes`` (a signed link: the message is the autopilot's) or it is the origin we sent.
"""

from __future__ import annotations

import enum
import math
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
    CHANGED = "changed"  # different from the last one, after a heartbeat gap / reboot: taken
    REJECTED = "rejected"  # different, with no heartbeat gap: not taken
    REFUSED = "refused"  # after a gap, but it would move positions by more than max_jump_m


class OriginAction(enum.Enum):
    """What the adapter must send now."""

    REQUEST = "request"  # MAV_CMD_REQUEST_MESSAGE(GPS_GLOBAL_ORIGIN)
    SET = "set"  # SET_GPS_GLOBAL_ORIGIN with our origin


#: Longest wait between two retries once the handshake is FAILED (seconds).
RETRY_MAX_S = 30.0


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
    """See the module doc. All times are the adapter's clock (seconds); ``tolerance_m`` and
    ``max_jump_m`` are metres (``math.inf``: no jump limit)."""

    def __init__(
        self,
        local_origin: GeoPoint | None,
        *,
        timeout_s: float,
        retries: int,
        may_set: bool,
        tolerance_m: float,
        max_jump_m: float = math.inf,
        trust_changes: bool = False,
    ) -> None:
        self._local = local_origin
        self._timeout_s = timeout_s
        self._retries = retries
        self._may_set = may_set
        self._tolerance_m = tolerance_m
        self._max_jump_m = max_jump_m
        self._trust = trust_changes
        self._gap = False  # a heartbeat gap since the vehicle last told its origin
        self._refused = 0
        self._sent_since_gap: GeoPoint | None = None
        self._backoff_s = timeout_s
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
        self._backoff_s = self._timeout_s
        self._requests += 1
        return [OriginAction.REQUEST]

    def link_lost(self) -> None:
        """No heartbeat: what the vehicle holds is unknown until it answers again (it may
        reboot meanwhile: its next origin may differ)."""
        self._phase = OriginPhase.IDLE
        self._gap = True
        self._sent_since_gap = None

    @property
    def rejected(self) -> int:
        """GPS_GLOBAL_ORIGINs not taken: different from the known one, no heartbeat gap."""
        return self._rejected

    @property
    def refused(self) -> int:
        """GPS_GLOBAL_ORIGINs not taken: they would have moved positions beyond max_jump_m."""
        return self._refused

    def vehicle_rebooted(self) -> None:
        """The vehicle restarted (confirmed after a heartbeat gap): it will accept an origin
        again. If it already told its origin since the gap, that one is the new boot's; else
        its origin is unknown until it answers (the phase is left to the caller)."""
        self._sent_this_boot = self._sent_since_gap
        if self._gap:
            if self._vehicle is not None:
                self._last_boot = self._vehicle
            self._vehicle = None

    def on_origin(self, now: float, origin: GeoPoint) -> OriginUpdate:
        """GPS_GLOBAL_ORIGIN from the autopilot (see the module doc). CHANGED means positions
        jump (the caller bumps reset_counter); REJECTED leaves everything as it was."""
        known = self._vehicle
        if known is not None and same_origin(known, origin, 0.0):
            self._phase = OriginPhase.ESTABLISHED
            self._gap = False
            return OriginUpdate.SAME
        if known is not None and not self._gap:
            self._rejected += 1
            return OriginUpdate.REJECTED
        before = known if known is not None else self._last_boot
        update = OriginUpdate.NEW
        if before is not None and not same_origin(before, origin, 0.0):
            if self._too_far(before, origin):
                self._refused += 1
                return OriginUpdate.REFUSED
            update = OriginUpdate.CHANGED
        if known is not None:  # its own origin reset after the gap: the vehicle rebooted
            self._sent_this_boot = self._sent_since_gap
        self._vehicle = origin
        self._last_boot = None
        self._phase = OriginPhase.ESTABLISHED
        self._gap = False
        return update

    def jump_m(self, origin: GeoPoint) -> float | None:
        """How far (m) ``origin`` is from the last vehicle origin (None: none known)."""
        before = self._vehicle if self._vehicle is not None else self._last_boot
        if before is None:
            return None
        h, v = origin_offset_m(before, origin)
        return math.hypot(h, v)

    def _too_far(self, before: GeoPoint, origin: GeoPoint) -> bool:
        if self._trust:
            return False
        for sent in (self._sent_since_gap, self._sent_this_boot):
            if sent is not None and same_origin(sent, origin, self._tolerance_m):
                return False  # the vehicle took the origin we sent
        h, v = origin_offset_m(before, origin)
        return math.hypot(h, v) > self._max_jump_m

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
        # FAILED, never for good: the vehicle may get an origin later (GPS at the surface),
        # an answer may have been lost (a flood), it may have rebooted unseen.
        self._backoff_s = min(RETRY_MAX_S, self._backoff_s * 2.0)
        self._deadline = now + self._backoff_s
        if self._can_set():
            self._sets += 1
            self._sent_this_boot = self._sent_since_gap = self._local
            self._requests += 1
            return [OriginAction.SET, OriginAction.REQUEST]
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
        self._sent_this_boot = self._sent_since_gap = self._local
        return [OriginAction.SET, OriginAction.REQUEST]

    def _fail(self, now: float) -> list[OriginAction]:
        self._phase = OriginPhase.FAILED
        self._backoff_s = 2.0 * self._timeout_s
        self._deadline = now + self._backoff_s
        return []
