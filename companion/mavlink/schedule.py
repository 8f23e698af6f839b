"""The output scheduler: navigation solutions and the time in, the messages due out.

Pure policy (no link, no parser): :class:`~companion.mavlink.adapter.MavlinkAdapter` hands it
each solution (:meth:`OutputScheduler.submit`), asks which outputs are due
(:meth:`~OutputScheduler.due`), has each one composed (:meth:`~OutputScheduler.compose`: the
message, or the reason it may not go out), sends it and tells the outcome
(:meth:`~OutputScheduler.sent` / :meth:`~OutputScheduler.not_sent`). The rules
(``docs/mavlink.md``):

* each output at most at its configured rate, the next one due a period after the last
  (never closer than half a period to now), and never the same solution twice as if new;
* the early-send window: a solution handed over by ``submit`` goes out up to
  :data:`EARLY_FRACTION` of a period early, or up to one solution interval early (the median of
  the recent intervals), at most :data:`EARLY_MAX_FRACTION` of a period: a fresh solution goes
  out when it arrives if the output falls due before the next one is expected. From ``poll``
  an output goes out only once it is due (an estimator slower than the output rate, a stale
  re-send): the newest solution then, never an older one early. So the latency is the
  solution's own age, not that plus a wait for the next poll;
* nothing while the autopilot's heartbeat is missing or the fix is invalid;
  VISION_POSITION_ESTIMATE only with the vehicle's origin;
* the stale policy: a solution older than ``stale_after_s`` is either not sent (``stop``) or
  sent as a statement about *now* with a grown uncertainty (``inflate``), until that exceeds
  ``stale_max_sigma_m``. A position is never fabricated.

It also keeps what follows from the sends: the latency of each fresh send (per output,
:class:`~companion.mavlink.latency.LatencyTracker`), the skipped counts
(``"<output>:<reason>"``, each solution counted once per reason) and whether positions are
going out (the heartbeat's MAV_STATE, the EKF acceptance check).
"""

from __future__ import annotations

import dataclasses
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavlink.autopilot import Attitude
from companion.mavlink.config import MavlinkConfig, Output, StalePolicy
from companion.mavlink.events import EventKind, MavlinkEvent
from companion.mavlink.geo import VehicleFrame
from companion.mavlink.gpstime import gps_week_time
from companion.mavlink.latency import LatencyStats, LatencyTracker
from companion.mavlink.messages import (
    GpsQualityMap,
    NavSolution,
    build_vision_speed_estimate,
    inflate,
    pack_gps_input,
    pack_vision_position_estimate,
)
from drivers.geodesy import LocalFrame

#: A solution handed over by ``submit`` is sent up to this fraction of a period early ...
EARLY_FRACTION = 0.2
#: ... or up to one solution interval early, at most this fraction of a period.
EARLY_MAX_FRACTION = 0.5
#: Solution intervals kept for the median the early-send window uses.
_INTERVALS_KEPT = 16
#: An ATTITUDE older than this (s) is not used as the fallback yaw.
ATTITUDE_MAX_AGE_S = 1.0
POSITION_OUTPUTS = (Output.GPS_INPUT, Output.VISION_POSITION_ESTIMATE)
#: "We are sending positions" means: one went out within this many seconds.
SENDING_WINDOW_S = 2.0


@dataclass(frozen=True, slots=True)
class OutputContext:
    """What composing a message needs from the rest of the adapter, at one moment.

    ``link_up``: the autopilot's heartbeat is there; ``frame``: the bridge's local frame (None
    until it has an origin); ``vehicle_frame``: positions relative to the vehicle's origin
    (None until the handshake knows it); ``autopilot_depth_m``: the autopilot's own depth
    (for a solution without down_m); ``attitude``: the autopilot's last ATTITUDE (the fallback
    yaw); ``reset_counter``: what the vision messages carry.
    """

    link_up: bool
    frame: LocalFrame | None
    vehicle_frame: VehicleFrame | None
    autopilot_depth_m: float | None
    attitude: Attitude | None
    reset_counter: int


@dataclass(frozen=True, slots=True)
class Composed:
    """One message to send for ``output``; ``fresh``: it states the solution's own time (not
    an inflated stale re-send), ``age_s``: the solution's age when composed."""

    output: Output
    message: Any
    fresh: bool
    age_s: float


class OutputScheduler:
    """See the module doc. ``config``: the ``[mavlink]`` settings (outputs, rates, stale
    policy, message options); ``wall_clock``: Unix seconds (a message's time of validity);
    ``baud``: the serial link's rate (for the latency's time on the wire), None otherwise."""

    def __init__(
        self,
        config: MavlinkConfig,
        *,
        wall_clock: Callable[[], float] = time.time,
        baud: int | None = None,
    ) -> None:
        self._cfg = config
        self._wall = wall_clock
        self._quality = GpsQualityMap(
            accuracy_ok_m=config.gps_accuracy_ok_m,
            hdop_uere_m=config.gps_hdop_uere_m,
            satellites_ok=config.gps_satellites_ok,
            satellites_poor=config.gps_satellites_poor,
        )
        self._latest: NavSolution | None = None
        self._intervals_s: deque[float] = deque(maxlen=_INTERVALS_KEPT)
        self._next_due: dict[Output, float | None] = dict.fromkeys(config.outputs)
        self._last_sent_t: dict[Output, float | None] = dict.fromkeys(config.outputs)
        self._last_skip: dict[Output, tuple[float, str]] = {}
        self._stale = False
        self._last_position_sent: float | None = None
        self._latency: float | None = None
        self._min_latency: float | None = None
        self._max_latency: float | None = None
        self._latencies = {out: LatencyTracker(baud) for out in config.outputs}
        self._skipped: Counter[str] = Counter()

    # ------------------------------------------------------------------ solutions in

    @property
    def latest(self) -> NavSolution | None:
        """The newest solution handed over."""
        return self._latest

    @property
    def stale(self) -> bool:
        """The newest solution was older than ``stale_after_s`` at the last :meth:`update`."""
        return self._stale

    def submit(self, solution: NavSolution) -> bool:
        """Take ``solution`` as the newest; False (counted as ``submit:not_newer``) when it is
        not newer than the last one."""
        latest = self._latest
        if latest is not None and solution.t_valid_s <= latest.t_valid_s:
            self._skipped["submit:not_newer"] += 1
            return False
        if latest is not None:
            self._intervals_s.append(solution.t_valid_s - latest.t_valid_s)
        self._latest = solution
        return True

    def update(self, now: float) -> MavlinkEvent | None:
        """Check the newest solution's age at ``now``; a STALE or FRESH event when it crossed
        ``stale_after_s`` (either way) since the last check."""
        sol = self._latest
        if sol is None:
            return None
        age = now - sol.t_valid_s
        stale = age > self._cfg.stale_after_s
        if stale == self._stale:
            return None
        self._stale = stale
        return MavlinkEvent(
            EventKind.STALE if stale else EventKind.FRESH,
            now,
            f"solution age {age:.2f} s (stale after {self._cfg.stale_after_s:g} s, "
            f"policy {self._cfg.stale_policy.value})",
        )

    # ------------------------------------------------------------------ messages out

    def due(self, now: float, *, submitted: bool = False) -> list[Output]:
        """The outputs due at ``now``, in the configured order; ``submitted``: a solution just
        arrived (the early-send window applies)."""
        if self._latest is None:
            return []
        intervals = self._intervals_s
        interval = sorted(intervals)[len(intervals) // 2] if intervals else 0.0
        out_due: list[Output] = []
        for out in self._cfg.outputs:
            due = self._next_due[out]
            if due is not None:
                period = self._cfg.period_s(out)
                early = (
                    min(EARLY_MAX_FRACTION * period, max(EARLY_FRACTION * period, interval))
                    if submitted
                    else 0.0
                )
                if now < due - early:
                    continue
            out_due.append(out)
        return out_due

    def compose(self, out: Output, now: float, ctx: OutputContext) -> Composed | str:
        """The message for ``out`` from the newest solution, or the reason it may not be sent
        (``fix_invalid``, ``link_down``, ``stale``, ``stale_too_uncertain``, ``not_new``,
        ``no_local_origin``, ``no_vehicle_origin``, ``no_depth``, ``no_velocity``,
        ``unconvertible``). Call :meth:`update` for ``now`` first."""
        sol = self._latest
        if sol is None:
            raise RuntimeError("compose() before any solution")
        cfg = self._cfg
        age = now - sol.t_valid_s
        stale = self._stale
        if not sol.fix_valid:
            return "fix_invalid"
        if not ctx.link_up:
            return "link_down"
        if stale:
            if cfg.stale_policy is StalePolicy.STOP or out is Output.VISION_SPEED_ESTIMATE:
                return "stale"
            s = inflate(sol, age, cfg.stale_growth_mps)
            if s.horizontal_sigma_m > cfg.stale_max_sigma_m:
                return "stale_too_uncertain"
            unix_valid = self._wall()  # an inflated solution is a statement about now
        else:
            if self._last_sent_t[out] == sol.t_valid_s:
                return "not_new"
            s = sol
            unix_valid = self._wall() - max(0.0, age)
        frame = ctx.frame
        if frame is None and out is not Output.VISION_SPEED_ESTIMATE:
            return "no_local_origin"
        try:
            if out is Output.GPS_INPUT:
                assert frame is not None
                week, week_ms = gps_week_time(unix_valid)
                msg: Any = pack_gps_input(
                    s,
                    frame,
                    unix_valid_s=unix_valid,
                    gps_week=week,
                    gps_week_ms=week_ms,
                    quality=self._quality,
                    gps_id=cfg.gps_id,
                    send_yaw=cfg.gps_send_yaw,
                )
            elif out is Output.VISION_POSITION_ESTIMATE:
                if ctx.vehicle_frame is None:
                    return "no_vehicle_origin"
                if s.down_m is None:
                    filled = self._with_autopilot_depth(s, ctx)
                    if filled is None:
                        return "no_depth"
                    s = filled
                msg = pack_vision_position_estimate(
                    s,
                    ctx.vehicle_frame,
                    unix_valid_s=unix_valid,
                    reset_counter=ctx.reset_counter,
                    attitude_rad=_fallback_attitude(ctx.attitude, now),
                    attitude_yaw_variance_rad2=cfg.attitude_yaw_variance_rad2,
                    rule=cfg.vision_pos_err_rule,
                )
            else:  # velocity is the same in every NED frame: no origin needed
                if s.velocity_ned_mps is None:
                    return "no_velocity"
                msg = build_vision_speed_estimate(
                    s, unix_valid_s=unix_valid, reset_counter=ctx.reset_counter
                )
        except ValueError:
            return "unconvertible"
        return Composed(out, msg, not stale, age)

    def sent(self, composed: Composed, now: float, packet_bytes: int) -> None:
        """``composed`` went out at ``now`` as a packet of ``packet_bytes``: the output's next
        time is set, a fresh send's latency recorded."""
        out = composed.output
        sol = self._latest
        assert sol is not None
        if composed.fresh:
            self._last_sent_t[out] = sol.t_valid_s
            latency = max(0.0, composed.age_s)
            self._latency = latency
            self._max_latency = max(self._max_latency or 0.0, latency)
            self._min_latency = (
                latency if self._min_latency is None else min(self._min_latency, latency)
            )
            self._latencies[out].add(latency, packet_bytes)
        due = self._next_due[out]
        period = self._cfg.period_s(out)
        base = now if due is None else due
        self._next_due[out] = max(base + period, now + 0.5 * period)
        if out in POSITION_OUTPUTS:
            self._last_position_sent = now

    def not_sent(self, out: Output, reason: str) -> None:
        """``out`` was due but not sent for ``reason`` (from :meth:`compose`, or
        ``send_failed``): counted once per solution and reason, not once per loop tick;
        ``not_new`` is not counted."""
        sol = self._latest
        assert sol is not None
        if reason != "not_new" and self._last_skip.get(out) != (sol.t_valid_s, reason):
            self._last_skip[out] = (sol.t_valid_s, reason)
            self._skipped[f"{out.value}:{reason}"] += 1

    def _with_autopilot_depth(self, s: NavSolution, ctx: OutputContext) -> NavSolution | None:
        """``s`` with the autopilot's own depth as down_m (our origin's altitude taken as the
        water surface), or None when the autopilot has not told us its depth."""
        depth = ctx.autopilot_depth_m
        if depth is None or ctx.frame is None:
            return None
        c = s.covariance_ned_m2
        var = self._cfg.autopilot_depth_variance_m2
        cov = ((c[0][0], c[0][1], 0.0), (c[1][0], c[1][1], 0.0), (0.0, 0.0, var))
        return dataclasses.replace(
            s, down_m=depth + ctx.frame.origin.altitude_m, covariance_ned_m2=cov
        )

    # ------------------------------------------------------------------ what follows

    def sending_positions(self, now: float) -> bool:
        """A position output went out within :data:`SENDING_WINDOW_S`."""
        last = self._last_position_sent
        return last is not None and now - last < SENDING_WINDOW_S

    def heartbeat_state(self, now: float) -> int:
        """Our HEARTBEAT's MAV_STATE: CRITICAL with a stale or invalid solution, ACTIVE while
        positions go out, else STANDBY."""
        latest = self._latest
        if latest is not None and (self._stale or not latest.fix_valid):
            return int(mav2.MAV_STATE_CRITICAL)
        if self.sending_positions(now):
            return int(mav2.MAV_STATE_ACTIVE)
        return int(mav2.MAV_STATE_STANDBY)

    @property
    def skipped(self) -> Counter[str]:
        """``"<output>:<reason>"`` (and ``submit:not_newer``) -> solutions not sent."""
        return self._skipped

    @property
    def latency_s(self) -> tuple[float | None, float | None, float | None]:
        """The last, minimum and maximum latency (s) of a fresh send, any output."""
        return self._latency, self._min_latency, self._max_latency

    def latency_stats(self) -> dict[str, LatencyStats]:
        """Per output (by its config name), the recent sends' latency statistics."""
        out: dict[str, LatencyStats] = {}
        for o, tracker in self._latencies.items():
            st = tracker.stats()
            if st is not None:
                out[o.value] = st
        return out

    def recommended_params(self) -> dict[str, int]:
        """ArduPilot's delay parameters from the minimum latency of the outputs they apply to
        (VISO_DELAY_MS: VISION_POSITION_ESTIMATE, else VISION_SPEED_ESTIMATE)."""
        stats = self.latency_stats()
        out: dict[str, int] = {}
        for param, outputs in (
            ("VISO_DELAY_MS", (Output.VISION_POSITION_ESTIMATE, Output.VISION_SPEED_ESTIMATE)),
            ("GPS1_DELAY_MS", (Output.GPS_INPUT,)),
        ):
            for o in outputs:
                if o.value in stats:
                    out[param] = stats[o.value].recommended_delay_ms
                    break
        return out


def _fallback_attitude(att: Attitude | None, now: float) -> tuple[float, float, float] | None:
    """The autopilot's attitude as (roll, pitch, yaw) rad, unless older than
    :data:`ATTITUDE_MAX_AGE_S`."""
    if att is None or now - att.t_s > ATTITUDE_MAX_AGE_S:
        return None
    return att.roll_rad, att.pitch_rad, att.yaw_rad
