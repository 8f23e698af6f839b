"""Vehicle position from a scanning-sonar echo of one surveyed landmark (Ping360 sweeps).

:class:`SonarFixer` is pure (no I/O, no clock): it is pushed one :class:`SonarPing` at a time,
with the vehicle's heading and depth *at that ping's time*, and returns a :class:`SonarFix`
(or a NO_FIX :class:`Rejection`) when a sweep ends. See ``docs/sonar.md`` for the derivation.

Per ping: the strongest sample that passes the detection rule (range in
[min_range, max_range], slant range above the landmark's vertical offset, intensity >=
``threshold_intensity`` and >= ``min_snr`` x the beam's median; if a predicted position is given,
implied vehicle position within ``gate_m`` of it). Per sweep: detections in consecutive pings at
ranges within ``cluster_range_tol_m`` form clusters; the landmark is the cluster with the
strongest peak seen in at least ``min_beams`` pings. Its range and bearing are refined by the
intensity-weighted centroid (weights = intensity above the beam's median) of the cells within
``centroid_cells`` of the peak range in the cluster's pings.

Geometry (navigation frame north-east, heading clockwise from north; body forward-right)::

    dz = landmark_depth - vehicle_depth            (reject if |dz| >= r)
    rh = sqrt(r^2 - dz^2)                          horizontal range
    b  = heading_k + beam_angle_k                  per ping k, refined by the centroid
    vehicle = landmark - rh [cos b, sin b] - R(heading) [forward, right]

Accuracy (DRMS, 1-sigma radial): ``sqrt(sigma_rh^2 + (rh sigma_b)^2 + landmark_sigma^2)`` with
``sigma_r^2 = res^2/12 + (r rel_c)^2``, ``res = c/2 max(sample_period, transmit_duration)``,
``sigma_rh^2 = (r/rh)^2 sigma_r^2 + (dz/rh)^2 sigma_depth^2`` and
``sigma_b^2 = beam_width^2/12 + heading_sigma^2``.

Each ping carries its own heading, so rotation during the sweep is handled. Not compensated:
vehicle translation between the pings of the echo's cluster (a few pings, so a blur of
speed x a fraction of a second), pitch and roll (the head is assumed level), and refraction (one
speed of sound). The fix is valid at ``t_valid_s`` = the time of the ping with the strongest
echo, up to one sweep (seconds) before it is returned: the consumer must apply it in the past.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from drivers.errors import ConfigError
from drivers.frames import Rejection, RejectReason, SonarFix, SonarPing

_TWO_PI = 2.0 * math.pi
_EPS_RAD = 1e-9

FloatArray = npt.NDArray[np.float64]


def _wrap_pi(a: float) -> float:
    """Angle wrapped into [-pi, pi)."""
    return (a + math.pi) % _TWO_PI - math.pi


@dataclass(frozen=True, slots=True)
class SonarFixConfig:
    """Landmark survey, sonar mounting, detection and sweep settings. SI units throughout.

    ``angle_offset_rad`` / ``angle_reversed`` map the head's angle to the body bearing
    (``offset + angle``, or ``offset - angle`` for a head mounted upside down). ``sweep_span_rad``
    closes a sector sweep once its span reaches it; a sweep also ends when the head reverses,
    jumps by more than ``max_step_rad``, would revisit the sweep's first angle (a full turn), or
    holds ``max_pings`` pings (a parked head). Raises ConfigError on an invalid value.
    """

    landmark: str
    landmark_north_m: float
    landmark_east_m: float
    landmark_depth_m: float
    speed_of_sound_mps: float = 1500.0
    lever_arm_forward_m: float = 0.0
    lever_arm_right_m: float = 0.0
    angle_offset_rad: float = 0.0
    angle_reversed: bool = False
    min_range_m: float = 0.75
    max_range_m: float | None = None
    threshold_intensity: float = 100.0
    min_snr: float = 3.0
    min_beams: int = 2
    cluster_range_tol_m: float = 0.5
    centroid_cells: int = 2
    gate_m: float | None = None
    sweep_span_rad: float | None = None
    max_step_rad: float = math.radians(20.0)
    max_pings: int = 500  # > one full turn at the finest step (400 pings)
    beam_width_rad: float = math.radians(2.0)
    heading_sigma_rad: float = math.radians(1.0)
    sound_speed_rel_sigma: float = 0.005
    depth_sigma_m: float = 0.1
    landmark_sigma_m: float = 0.0

    def __post_init__(self) -> None:
        finite = (
            self.landmark_north_m,
            self.landmark_east_m,
            self.landmark_depth_m,
            self.lever_arm_forward_m,
            self.lever_arm_right_m,
            self.angle_offset_rad,
        )
        if not all(math.isfinite(v) for v in finite):
            raise ConfigError("sonar fix: landmark, lever arm and angle offset must be finite")
        checks = [
            (self.speed_of_sound_mps > 0, "speed_of_sound_mps must be > 0"),
            (self.min_range_m >= 0, "min_range_m must be >= 0"),
            (
                self.max_range_m is None or self.max_range_m > self.min_range_m,
                "max_range_m must be > min_range_m",
            ),
            (self.threshold_intensity >= 0 and self.min_snr >= 0, "thresholds must be >= 0"),
            (self.min_beams >= 1, "min_beams must be >= 1"),
            (self.cluster_range_tol_m > 0, "cluster_range_tol_m must be > 0"),
            (self.centroid_cells >= 0, "centroid_cells must be >= 0"),
            (self.gate_m is None or self.gate_m > 0, "gate_m must be > 0"),
            (
                self.sweep_span_rad is None or 0 < self.sweep_span_rad <= _TWO_PI,
                "sweep_span_rad must be in (0, 2*pi]",
            ),
            (0 < self.max_step_rad < math.pi, "max_step_rad must be in (0, pi)"),
            (self.max_pings >= 1, "max_pings must be >= 1"),
            (
                min(
                    self.beam_width_rad,
                    self.heading_sigma_rad,
                    self.sound_speed_rel_sigma,
                    self.depth_sigma_m,
                    self.landmark_sigma_m,
                )
                >= 0,
                "beam width and sigmas must be >= 0",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(f"sonar fix: {message}")


@dataclass(frozen=True, slots=True)
class _Beam:
    """One ping of the current sweep, with what detection found in it."""

    ping: SonarPing
    bearing_nav_rad: float
    heading_rad: float
    depth_m: float
    predicted_ne: tuple[float, float] | None
    values: FloatArray
    ranges_m: FloatArray
    background: float
    peak: int | None

    @property
    def peak_range_m(self) -> float:
        assert self.peak is not None
        return float(self.ranges_m[self.peak])

    @property
    def peak_value(self) -> float:
        assert self.peak is not None
        return float(self.values[self.peak])


def median_u8(values: npt.NDArray[np.uint8]) -> float:
    """``np.median`` of 8-bit intensities (0.0 when empty) from a 256-bin histogram: linear
    time, no sort (the fixer takes one per ping, at tens of pings per second)."""
    n = int(values.size)
    if n == 0:
        return 0.0
    cum = np.cumsum(np.bincount(values, minlength=256))
    lo = int(np.searchsorted(cum, (n - 1) // 2, side="right"))
    hi = int(np.searchsorted(cum, n // 2, side="right"))
    return (lo + hi) / 2.0


class SonarFixer:
    """Turns sweeps of SonarPing frames into SonarFix frames (see the module docstring)."""

    def __init__(self, config: SonarFixConfig) -> None:
        self.cfg = config
        self._beams: list[_Beam] = []
        self._last_angle = 0.0
        self._direction = 0
        self._span = 0.0
        self._stats = {"pings": 0, "no_navigation": 0, "sweeps": 0, "fixes": 0, "no_fix": 0}
        self._cell_key: tuple[int, float] | None = None
        self._cell_arrays: tuple[FloatArray, npt.NDArray[np.bool_]] = (
            np.empty(0),
            np.empty(0, bool),
        )

    def reset(self) -> None:
        """Drop the sweep in progress (after a gap, or when the vehicle was repositioned)."""
        self._beams = []
        self._direction = 0
        self._span = 0.0

    def stats(self) -> dict[str, int]:
        """Counters: pings pushed, pings without finite heading/depth/angle, sweeps, outcomes."""
        return dict(self._stats)

    # -- public ------------------------------------------------------------------------------
    def push_ping(
        self,
        ping: SonarPing,
        heading_rad: float,
        depth_m: float,
        predicted_ne: tuple[float, float] | None = None,
    ) -> SonarFix | Rejection | None:
        """Add one ping; return the fix (or NO_FIX rejection) of a sweep that just ended, else None.

        ``heading_rad`` (clockwise from north) and ``depth_m`` (positive down) are the vehicle's
        at this ping's time; ``predicted_ne`` (north, east in metres), if given, gates echoes
        with ``gate_m`` (a non-finite prediction counts as none). A ping without a finite
        heading, depth or angle still counts for the sweep's extent (when its angle is finite)
        but gives no detection.
        """
        self._stats["pings"] += 1
        if predicted_ne is not None and not all(math.isfinite(v) for v in predicted_ne):
            predicted_ne = None
        if not math.isfinite(ping.angle_rad):
            self._stats["no_navigation"] += 1
            return None
        result: SonarFix | Rejection | None = None
        ends = self._ends_before(ping.angle_rad) if self._beams else None
        if ends is not None:
            result = self._finish(ping.t_host_s, ping.source, full_turn=ends == "full_turn")
        self._add(ping, heading_rad, depth_m, predicted_ne)
        span = self.cfg.sweep_span_rad
        full = span is not None and abs(self._span) >= span - _EPS_RAD
        if result is None and (full or len(self._beams) >= self.cfg.max_pings):
            result = self._finish(ping.t_host_s, ping.source, full_turn=False)
        return result

    # -- sweep bookkeeping -------------------------------------------------------------------
    def _ends_before(self, angle_rad: float) -> str | None:
        """Why the sweep ends before a ping at ``angle_rad`` (None: it goes on)."""
        d = _wrap_pi(angle_rad - self._last_angle)
        if abs(d) > self.cfg.max_step_rad:
            return "jump"
        if d != 0.0 and self._direction != 0 and (d > 0) != (self._direction > 0):
            return "reversal"
        if abs(self._span + d) >= _TWO_PI - _EPS_RAD:
            return "full_turn"
        return None

    def _body_angle(self, angle_rad: float) -> float:
        a = -angle_rad if self.cfg.angle_reversed else angle_rad
        return self.cfg.angle_offset_rad + a

    def _add(
        self,
        ping: SonarPing,
        heading_rad: float,
        depth_m: float,
        predicted_ne: tuple[float, float] | None,
    ) -> None:
        if self._beams:
            d = _wrap_pi(ping.angle_rad - self._last_angle)
            self._span += d
            if d != 0.0:
                self._direction = 1 if d > 0 else -1
        self._last_angle = ping.angle_rad

        cfg = self.cfg
        raw = np.frombuffer(ping.intensities, dtype=np.uint8)
        values = raw.astype(np.float64)
        cell_m = ping.sample_period_s * cfg.speed_of_sound_mps / 2.0
        ranges, in_range = self._cells(raw.size, cell_m)
        bearing = heading_rad + self._body_angle(ping.angle_rad)
        nav_ok = math.isfinite(heading_rad) and math.isfinite(depth_m)
        if not nav_ok:
            self._stats["no_navigation"] += 1
        background = median_u8(raw[in_range])
        peak: int | None = None
        if nav_ok and math.isfinite(cell_m) and cell_m > 0 and in_range.any():
            dz = cfg.landmark_depth_m - depth_m
            ok = (
                in_range
                & (ranges > abs(dz))
                & (values >= cfg.threshold_intensity)
                & (values >= cfg.min_snr * max(background, 1.0))
            )
            if predicted_ne is not None and cfg.gate_m is not None and ok.any():
                idx = np.flatnonzero(ok)
                rh = np.sqrt(ranges[idx] ** 2 - dz**2)
                n0, e0 = self._vehicle_at(0.0, bearing, heading_rad)
                north = n0 - rh * math.cos(bearing)
                east = e0 - rh * math.sin(bearing)
                far = np.hypot(north - predicted_ne[0], east - predicted_ne[1]) > cfg.gate_m
                ok[idx[far]] = False
            if ok.any():
                peak = int(np.argmax(np.where(ok, values, -1.0)))
        self._beams.append(
            _Beam(
                ping, bearing, heading_rad, depth_m, predicted_ne, values, ranges, background, peak
            )
        )

    def _cells(self, n: int, cell_m: float) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """Range of each of ``n`` cells of ``cell_m`` and the in-range mask; a sonar keeps its
        settings for many pings, so the last answer is reused (read-only arrays)."""
        key = (n, cell_m)
        if self._cell_key != key:
            ranges = (np.arange(n, dtype=np.float64) + 0.5) * cell_m
            in_range = ranges >= self.cfg.min_range_m
            if self.cfg.max_range_m is not None:
                in_range &= ranges <= self.cfg.max_range_m
            ranges.setflags(write=False)
            in_range.setflags(write=False)
            self._cell_key, self._cell_arrays = key, (ranges, in_range)
        return self._cell_arrays

    def _vehicle_at(self, rh: float, bearing: float, heading: float) -> tuple[float, float]:
        """Vehicle reference point given the landmark at horizontal range ``rh``, ``bearing``."""
        cfg = self.cfg
        f, r = cfg.lever_arm_forward_m, cfg.lever_arm_right_m
        ch, sh = math.cos(heading), math.sin(heading)
        north = cfg.landmark_north_m - rh * math.cos(bearing) - (f * ch - r * sh)
        east = cfg.landmark_east_m - rh * math.sin(bearing) - (f * sh + r * ch)
        return north, east

    # -- end of sweep ------------------------------------------------------------------------
    def _finish(self, t_host_s: float, source: str, full_turn: bool) -> SonarFix | Rejection:
        beams = self._beams
        self.reset()
        self._stats["sweeps"] += 1
        result = self._solve(beams, t_host_s, source, full_turn)
        self._stats["fixes" if isinstance(result, SonarFix) else "no_fix"] += 1
        return result

    def _clusters(self, beams: list[_Beam], full_turn: bool) -> list[list[int]]:
        """Runs of consecutive detections at matching ranges; on a full turn the last run and
        the first join when they meet across the sweep's start angle."""
        tol = self.cfg.cluster_range_tol_m

        def near(a: int, b: int) -> bool:
            return abs(beams[a].peak_range_m - beams[b].peak_range_m) <= tol

        clusters: list[list[int]] = []
        prev: int | None = None
        for k, beam in enumerate(beams):
            if beam.peak is None:
                prev = None
                continue
            if prev is not None and near(prev, k):
                clusters[-1].append(k)
            else:
                clusters.append([k])
            prev = k
        if (
            full_turn
            and len(clusters) > 1
            and clusters[0][0] == 0
            and clusters[-1][-1] == len(beams) - 1
            and near(len(beams) - 1, 0)
        ):
            clusters[0] = clusters.pop() + clusters[0]
        return clusters

    def _solve(
        self, beams: list[_Beam], t_host_s: float, source: str, full_turn: bool
    ) -> SonarFix | Rejection:
        cfg = self.cfg

        def no_fix(detail: str) -> Rejection:
            return Rejection(source, t_host_s, RejectReason.NO_FIX, f"{cfg.landmark}: {detail}")

        detections = sum(b.peak is not None for b in beams)
        if detections == 0:
            gated = cfg.gate_m is not None and any(b.predicted_ne is not None for b in beams)
            where = " within the gate" if gated else ""
            return no_fix(f"no echo above threshold{where} in {len(beams)} pings")
        usable = [c for c in self._clusters(beams, full_turn) if len(c) >= cfg.min_beams]
        if not usable:
            return no_fix(f"{detections} echoes, none seen in {cfg.min_beams} adjacent pings")
        best = max(usable, key=lambda c: (max(beams[k].peak_value for k in c), len(c)))
        kp = max(best, key=lambda k: beams[k].peak_value)
        top = beams[kp]

        # Intensity-weighted centroid over the cluster's cells around the peak range.
        r_peak = top.peak_range_m
        half = (cfg.centroid_cells + 0.5) * top.ping.sample_period_s * cfg.speed_of_sound_mps / 2
        w_sum = wr_sum = wb_sum = 0.0
        for k in best:
            b = beams[k]
            window = (np.abs(b.ranges_m - r_peak) <= half) & (b.ranges_m >= cfg.min_range_m)
            w = np.clip(b.values[window] - b.background, 0.0, None)
            wk = float(w.sum())
            w_sum += wk
            wr_sum += float((w * b.ranges_m[window]).sum())
            wb_sum += wk * _wrap_pi(b.bearing_nav_rad - top.bearing_nav_rad)
        r = wr_sum / w_sum if w_sum > 0 else r_peak
        bearing = top.bearing_nav_rad + (wb_sum / w_sum if w_sum > 0 else 0.0)

        dz = cfg.landmark_depth_m - top.depth_m
        if abs(dz) >= r:
            return no_fix(f"slant range {r:.2f} m does not exceed |dz| {abs(dz):.2f} m")
        rh = math.sqrt(r * r - dz * dz)
        north, east = self._vehicle_at(rh, bearing, top.heading_rad)
        if top.predicted_ne is not None and cfg.gate_m is not None:
            miss = math.hypot(north - top.predicted_ne[0], east - top.predicted_ne[1])
            if miss > cfg.gate_m:
                return no_fix(f"refined echo {miss:.2f} m from prediction, gate {cfg.gate_m} m")

        ping = top.ping
        resolution_m = (
            cfg.speed_of_sound_mps / 2 * max(ping.sample_period_s, ping.transmit_duration_s)
        )
        sigma_r2 = resolution_m**2 / 12 + (r * cfg.sound_speed_rel_sigma) ** 2
        sigma_rh2 = (r / rh) ** 2 * sigma_r2 + (dz / rh) ** 2 * cfg.depth_sigma_m**2
        sigma_b2 = cfg.beam_width_rad**2 / 12 + cfg.heading_sigma_rad**2
        accuracy = math.sqrt(sigma_rh2 + rh * rh * sigma_b2 + cfg.landmark_sigma_m**2)
        return SonarFix(
            source=ping.source,
            t_host_s=t_host_s,
            north_m=north,
            east_m=east,
            horizontal_accuracy_m=accuracy,
            landmark=cfg.landmark,
            slant_range_m=r,
            bearing_body_rad=(bearing - top.heading_rad) % _TWO_PI,
            t_valid_s=ping.t_valid_s,
        )
