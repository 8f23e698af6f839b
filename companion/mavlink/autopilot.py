"""What the autopilot tells us, parsed into frozen snapshots.

:class:`AutopilotTracker` is fed only messages that already passed the adapter's source check
(the configured autopilot system *and* component id), with the adapter's clock time. It keeps
the latest ATTITUDE (the fallback heading source), depth (SCALED_PRESSURE2 through the water
density, and VFR_HUD's altitude), GLOBAL_POSITION_INT, EKF_STATUS_REPORT flags (does the EKF
use a horizontal position?), and STATUSTEXT (chunks joined).

:class:`BootWatch` decides whether the vehicle rebooted. One message is no evidence: behind
mavlink-router every endpoint shares the autopilot's address, so anyone can send an ATTITUDE
with ``time_boot_ms = 5`` (the issue's fake reboot). A reboot is believed only after a
heartbeat gap (the real autopilot went silent: a live one cannot be made to) *and* when the
boot clock after the gap is not where a clock that kept running would be, in the same way, over
``confirm`` messages in a row. A boot clock going back with no gap is counted
(:attr:`BootWatch.ignored`) and changes nothing.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

#: Standard gravity (m/s^2), as ArduSub uses for depth from pressure.
G0_MPS2 = 9.80665
#: EKF_STATUS_REPORT older than this (s) says nothing about acceptance.
EKF_STATUS_TIMEOUT_S = 5.0
#: How far (ms) a boot clock may be from a continuous one and still be the same boot; plus
#: this fraction of the time elapsed (crystal drift, message transport).
_BOOT_SLACK_MS = 1000
_BOOT_DRIFT = 1e-3
#: Messages in a row with a consistent new boot clock that confirm a reboot after a gap.
BOOT_CONFIRM_MESSAGES = 3


class BootVerdict(enum.Enum):
    """What one ``time_boot_ms`` told :class:`BootWatch`."""

    SAME_BOOT = "same_boot"  # consistent with the clock so far (or the first one seen)
    EVIDENCE = "evidence"  # after a gap, a new boot clock, not yet confirmed
    REBOOTED = "rebooted"  # confirmed: the vehicle restarted
    CONTINUED = "continued"  # after a gap, the same boot's clock: no reboot
    IGNORED = "ignored"  # the clock went back with no heartbeat gap: not believed


class BootWatch:
    """Reboot detection from ``time_boot_ms`` and heartbeat gaps (see the module doc).

    Pure: :meth:`link_lost` when the heartbeat timed out, :meth:`observe` for each
    ``time_boot_ms`` from the autopilot, both with the adapter's clock (seconds).
    """

    def __init__(self, *, confirm: int = BOOT_CONFIRM_MESSAGES) -> None:
        self._confirm = max(1, int(confirm))
        self._ref: tuple[int, float] | None = None  # (boot ms, host s) of this boot's clock
        self._gap_ref: tuple[int, float] | None = None  # the reference when a gap began
        self._gap = False
        self._evidence: list[tuple[int, float]] = []
        self.ignored = 0
        self.reboots = 0

    @property
    def after_gap(self) -> bool:
        """A heartbeat gap was seen and not yet resolved (reboot or same boot)."""
        return self._gap

    def link_lost(self, now: float) -> None:
        """No heartbeat for the timeout: the vehicle may be rebooting."""
        self._gap = True
        if self._ref is not None:
            self._gap_ref = self._ref
        self._evidence.clear()

    def observe(self, boot_ms: int, now: float) -> BootVerdict:
        """One ``time_boot_ms`` received at ``now``."""
        if not self._gap:
            ref = self._ref
            if ref is None:
                self._ref = (boot_ms, now)
                return BootVerdict.SAME_BOOT
            ahead = (now - ref[1]) * 1000.0 * (1.0 + _BOOT_DRIFT) + _BOOT_SLACK_MS
            if ref[0] <= boot_ms <= ref[0] + ahead:
                self._ref = (boot_ms, now)
                return BootVerdict.SAME_BOOT
            if ref[0] - _BOOT_SLACK_MS <= boot_ms < ref[0]:
                return BootVerdict.SAME_BOOT  # reordered by a few ms: not a clock going back
            self.ignored += 1  # back, or ahead of real time: not this boot's clock
            return BootVerdict.IGNORED
        ref = self._gap_ref
        if ref is None:  # nothing known from before the gap: nothing to compare
            self._end_gap(boot_ms, now)
            return BootVerdict.SAME_BOOT
        elapsed_ms = (now - ref[1]) * 1000.0
        slack = _BOOT_SLACK_MS + _BOOT_DRIFT * elapsed_ms
        if abs(boot_ms - (ref[0] + elapsed_ms)) <= slack:
            self._end_gap(boot_ms, now)
            return BootVerdict.CONTINUED
        ev = self._evidence
        if ev:
            b0, t0 = ev[0]
            if abs((boot_ms - b0) - (now - t0) * 1000.0) > slack:
                ev.clear()  # two clocks disagree: start over from this one
        ev.append((boot_ms, now))
        if len(ev) < self._confirm:
            return BootVerdict.EVIDENCE
        self.reboots += 1
        self._end_gap(boot_ms, now)
        return BootVerdict.REBOOTED

    def reboot_confirmed(self) -> None:
        """The reboot was shown otherwise (after a gap, the vehicle's origin reset): the gap
        is resolved and the new boot's clock is learnt from the next message."""
        if self._gap:
            self.reboots += 1
        self._gap = False
        self._gap_ref = None
        self._ref = None
        self._evidence.clear()

    def _end_gap(self, boot_ms: int, now: float) -> None:
        self._gap = False
        self._gap_ref = None
        self._evidence.clear()
        self._ref = (boot_ms, now)


class Acceptance(enum.Enum):
    """Does the vehicle's EKF use a horizontal position (ours, if we are its only source)?"""

    YES = "yes"
    NO = "no"
    UNKNOWN = "unknown"


@dataclass(frozen=True, slots=True)
class Attitude:
    """ATTITUDE: radians, received at ``t_s`` (adapter clock)."""

    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    time_boot_ms: int
    t_s: float


@dataclass(frozen=True, slots=True)
class GlobalPosition:
    """GLOBAL_POSITION_INT: the vehicle's own estimate of where it is."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    relative_alt_m: float
    heading_deg: float | None
    t_s: float


@dataclass(frozen=True, slots=True)
class StatusText:
    """One (reassembled) STATUSTEXT."""

    severity: int
    text: str
    t_s: float


@dataclass(frozen=True, slots=True)
class AutopilotState:
    """A snapshot of everything parsed from the autopilot (None = never received)."""

    last_heartbeat_s: float | None
    vehicle_type: int | None
    autopilot_type: int | None
    armed: bool | None
    system_status: int | None
    attitude: Attitude | None
    depth_from_pressure_m: float | None
    depth_from_vfr_hud_m: float | None
    global_position: GlobalPosition | None
    ekf_flags: int | None
    ekf_flags_t_s: float | None
    statustexts: tuple[StatusText, ...]
    reboots: int

    @property
    def depth_m(self) -> float | None:
        """The autopilot's depth: from pressure when known, else VFR_HUD's (-alt)."""
        if self.depth_from_pressure_m is not None:
            return self.depth_from_pressure_m
        return self.depth_from_vfr_hud_m


class AutopilotTracker:
    """Accumulates the autopilot's messages (see the module doc)."""

    def __init__(
        self,
        *,
        water_density_kg_m3: float,
        surface_pressure_hpa: float,
        keep_statustexts: int = 20,
    ) -> None:
        self._rho = water_density_kg_m3
        self._p0_hpa = surface_pressure_hpa
        self._texts: deque[StatusText] = deque(maxlen=keep_statustexts)
        self._chunks: dict[int, list[str]] = {}
        self._hb_s: float | None = None
        self._vehicle_type: int | None = None
        self._autopilot_type: int | None = None
        self._armed: bool | None = None
        self._system_status: int | None = None
        self._attitude: Attitude | None = None
        self._depth_p: float | None = None
        self._depth_vfr: float | None = None
        self._gpos: GlobalPosition | None = None
        self._ekf_flags: int | None = None
        self._ekf_t: float | None = None
        self._reboots = 0

    def handle(self, msg: Any, now: float) -> StatusText | None:
        """Take one message. Returns a completed STATUSTEXT or None."""
        kind = msg.get_type()
        text: StatusText | None = None
        if kind == "HEARTBEAT":
            self._hb_s = now
            self._vehicle_type = int(msg.type)
            self._autopilot_type = int(msg.autopilot)
            self._armed = bool(msg.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED)
            self._system_status = int(msg.system_status)
        elif kind == "ATTITUDE":
            if _all_finite(msg.roll, msg.pitch, msg.yaw):
                self._attitude = Attitude(
                    float(msg.roll), float(msg.pitch), float(msg.yaw), int(msg.time_boot_ms), now
                )
        elif kind == "SCALED_PRESSURE2":
            if _all_finite(msg.press_abs):
                self._depth_p = (
                    (float(msg.press_abs) - self._p0_hpa) * 100.0 / (self._rho * G0_MPS2)
                )
        elif kind == "VFR_HUD":
            if _all_finite(msg.alt):
                self._depth_vfr = -float(msg.alt)
        elif kind == "GLOBAL_POSITION_INT":
            hdg = None if msg.hdg == 65535 else msg.hdg / 100.0
            self._gpos = GlobalPosition(
                msg.lat * 1e-7,
                msg.lon * 1e-7,
                msg.alt / 1000.0,
                msg.relative_alt / 1000.0,
                hdg,
                now,
            )
        elif kind == "EKF_STATUS_REPORT":
            self._ekf_flags = int(msg.flags)
            self._ekf_t = now
        elif kind == "STATUSTEXT":
            text = self._statustext(msg, now)
        return text

    def heartbeat_again(self, now: float) -> None:
        """The same HEARTBEAT as the last one handled, again (the adapter's cheap path)."""
        self._hb_s = now

    def count_reboot(self) -> None:
        """A reboot confirmed by the adapter's :class:`BootWatch` (``state().reboots``)."""
        self._reboots += 1

    def _statustext(self, msg: Any, now: float) -> StatusText | None:
        severity = int(msg.severity)
        part = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        ident = int(getattr(msg, "id", 0) or 0)
        if ident == 0:
            st = StatusText(severity, part, now)
        else:
            chunks = self._chunks.setdefault(ident, [])
            chunks.append(part)
            if len(part.encode("utf-8")) >= 50 and len(chunks) < 8:
                while len(self._chunks) > 4:  # forget the oldest unfinished texts
                    del self._chunks[next(iter(self._chunks))]
                return None
            st = StatusText(severity, "".join(self._chunks.pop(ident)), now)
        self._texts.append(st)
        return st

    def state(self) -> AutopilotState:
        """A frozen snapshot."""
        return AutopilotState(
            last_heartbeat_s=self._hb_s,
            vehicle_type=self._vehicle_type,
            autopilot_type=self._autopilot_type,
            armed=self._armed,
            system_status=self._system_status,
            attitude=self._attitude,
            depth_from_pressure_m=self._depth_p,
            depth_from_vfr_hud_m=self._depth_vfr,
            global_position=self._gpos,
            ekf_flags=self._ekf_flags,
            ekf_flags_t_s=self._ekf_t,
            statustexts=tuple(self._texts),
            reboots=self._reboots,
        )

    def acceptance(self, now: float, sending: bool) -> Acceptance:
        """YES when a recent EKF_STATUS_REPORT has a horizontal position (absolute or relative)
        and is not in constant-position mode; NO when it has none while we are sending;
        UNKNOWN with no recent report or while we send nothing."""
        if not sending or self._ekf_flags is None or self._ekf_t is None:
            return Acceptance.UNKNOWN
        if now - self._ekf_t > EKF_STATUS_TIMEOUT_S:
            return Acceptance.UNKNOWN
        flags = self._ekf_flags
        has_pos = bool(flags & (mav2.EKF_POS_HORIZ_ABS | mav2.EKF_POS_HORIZ_REL))
        if has_pos and not flags & mav2.EKF_CONST_POS_MODE:
            return Acceptance.YES
        return Acceptance.NO


def _all_finite(*values: Any) -> bool:
    return all(isinstance(v, int | float) and math.isfinite(v) for v in values)
