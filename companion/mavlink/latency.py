"""Latency from a solution's time of validity to its message going out, per output, and the
ArduPilot delay parameters that follow from it.

ArduPilot does not take our timestamps as they are: it runs them through its offboard-timestamp
jitter correction (``AP_RTC/JitterCorrection.cpp``, used for VISION_POSITION_ESTIMATE /
VISION_SPEED_ESTIMATE's ``usec`` in GCS_Common's ``correct_offboard_timestamp_usec_to_ms`` and for
GPS_INPUT's ``time_week_ms`` in ``AP_GPS_MAV``). The correction keeps the *smallest* difference
"arrival - stamp" it has seen as the link offset and maps each stamp to ``stamp + offset``: the
arrival time the message would have had with the least latency. So the per-message excess
latency (jitter) is removed, and what is left between the time of validity and ArduPilot's
corrected time is the *minimum* latency. That is what ``VISO_DELAY_MS`` (AP_VisualOdom: the EKF
subtracts it from the corrected time) and ``GPS1_DELAY_MS`` (``AP_GPS::get_lag``; a MAVLink GPS
is otherwise assumed 200 ms late) must be set to, not the mean: a mean would shift every
measurement into the past by the mean jitter.

The latency measured here ends when the packet is written to the link. On a serial link the
packet then still needs ``bytes * 10 / baud`` seconds on the wire; that is added to the
recommendation (UDP/TCP on the companion's own network: nothing is added).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

#: Sends kept per output for the statistics (at 10 Hz: the last 100 s).
WINDOW = 1000
#: ArduPilot's range for VISO_DELAY_MS and GPS1_DELAY_MS (ms).
DELAY_PARAM_MAX_MS = 250


@dataclass(frozen=True, slots=True)
class LatencyStats:
    """Latency (s) of one output's fresh sends over the last :data:`WINDOW` sends: ``min_s``,
    ``median_s``, ``p95_s``, ``max_s``; ``n`` sends in the window; ``wire_s`` the time the
    output's packet takes on a serial link (0 otherwise); ``all_time_min_s`` since start."""

    n: int
    min_s: float
    median_s: float
    p95_s: float
    max_s: float
    wire_s: float
    all_time_min_s: float

    @property
    def recommended_delay_ms(self) -> int:
        """The delay parameter for this output: minimum latency + wire time, in whole ms
        (rounded up), at least 1 (GPS1_DELAY_MS = 0 means "use the 200 ms default"), at most
        ArduPilot's 250."""
        ms = math.ceil(1000.0 * (self.min_s + self.wire_s) - 1e-9)
        return max(1, min(DELAY_PARAM_MAX_MS, ms))


def _quantile(sorted_values: list[float], q: float) -> float:
    """Linear-interpolated quantile of an ascending list (numpy's default)."""
    n = len(sorted_values)
    pos = q * (n - 1)
    lo = math.floor(pos)
    hi = min(n - 1, lo + 1)
    return sorted_values[lo] + (sorted_values[hi] - sorted_values[lo]) * (pos - lo)


class LatencyTracker:
    """Latency samples of one output. ``baud``: the serial link's baud rate (None: not serial)."""

    def __init__(self, baud: int | None = None, window: int = WINDOW) -> None:
        self._samples: deque[float] = deque(maxlen=window)
        self._baud = baud
        self._wire_s = 0.0
        self._min = math.inf

    def add(self, latency_s: float, packet_bytes: int) -> None:
        """One fresh send: its latency (s, >= 0) and the packed packet's size."""
        lat = max(0.0, float(latency_s))
        self._samples.append(lat)
        self._min = min(self._min, lat)
        if self._baud:
            self._wire_s = packet_bytes * 10.0 / self._baud  # 8N1: 10 bits a byte

    def stats(self) -> LatencyStats | None:
        """The statistics, or None before the first send."""
        if not self._samples:
            return None
        v = sorted(self._samples)
        return LatencyStats(
            n=len(v),
            min_s=v[0],
            median_s=_quantile(v, 0.5),
            p95_s=_quantile(v, 0.95),
            max_s=v[-1],
            wire_s=self._wire_s,
            all_time_min_s=self._min,
        )
