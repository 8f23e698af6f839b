"""Sensor error models: what each instrument reports, when, and with which errors.

Each ``simulate_*`` function takes the exact :class:`~companion.sim.vehicle.Trajectory`, its
config and its own random generator, and returns arrays: the time of validity (host clock), the
time the message is ready to leave the sensor, the reported values, and the injected error
terms (kept so tests and evaluations can compare against them). Encoding to bytes and host
receive times on the wire are :mod:`companion.sim.session_out`'s job.

Default figures and where they come from are listed in ``docs/simulator.md``; in short:

* INS/AHRS (VectorNav VN-100 class, datasheet order of magnitude): gyro noise density
  0.0035 deg/s/sqrt(Hz), bias instability 10 deg/h, accel noise density 0.14 mg/sqrt(Hz), bias
  instability 0.04 mg; heading error of a magnetic AHRS (about 1-2 deg, slowly varying,
  heading-dependent), pitch/roll 0.2-0.5 deg.
* DVL (small bottom-tracking DVL, e.g. Water Linked A50 class): white noise 0.4 % of speed +
  3 mm/s per axis, 0.3 % scale factor error, 0.8/0.3/0.2 deg mounting misalignment, lever arm,
  bottom lock 0.05-50 m altitude, short random gaps, rare spikes.
* Pressure depth (Bar30 / MS5837 class): 3 mm noise, a per-session offset of about 1 cm.
* USBL (small-vehicle class): 1 deg bearing / elevation, 0.1 m + 0.2 % range, processing
  0.15 s, dropouts 5 % growing linearly to 30 % at 200 m, 3 % multipath outliers of 2-30 m.
* RTK reference: 1 cm horizontal / 2 cm vertical white noise + 5 mm slow wander.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.signal import lfilter

from companion.sim.environment import Seabed
from companion.sim.processes import BoolArray, gauss_markov, poisson_gaps
from companion.sim.timing import TimeBase, sample_times
from companion.sim.vehicle import GRAVITY_MPS2, Trajectory, rotation_nb

FloatArray = npt.NDArray[np.floating[Any]]
IntArray = npt.NDArray[np.int64]

_DEG = math.pi / 180.0
_MG = 1e-3 * GRAVITY_MPS2


def _rot_small(yaw: float, pitch: float, roll: float) -> FloatArray:
    """Rotation matrix ZYX of (yaw, pitch, roll) in rad (used for mounting misalignment)."""
    r: FloatArray = rotation_nb(np.array([[yaw, pitch, roll]]))[0]
    return r


# -- INS / AHRS -----------------------------------------------------------------------------
@dataclass(frozen=True)
class InsConfig:
    """INS/AHRS error model (defaults: VectorNav VN-100 class). Units in the names."""

    rate_hz: float = 20.0
    clock_ppm: float = 20.0
    gyro_noise_density_dps_rthz: float = 0.0035
    gyro_bias_instability_dph: float = 10.0
    gyro_bias_tau_s: float = 300.0
    gyro_turn_on_bias_dps: float = 0.02
    accel_noise_density_mg_rthz: float = 0.14
    accel_bias_instability_mg: float = 0.04
    accel_bias_tau_s: float = 300.0
    accel_turn_on_bias_mg: float = 2.0
    heading_turn_on_deg: float = 1.0
    heading_drift_deg: float = 1.0
    heading_drift_tau_s: float = 120.0
    heading_deviation_deg: float = 0.8
    heading_deviation_phase_deg: float = 40.0
    heading_deviation_jitter_deg: float = 10.0
    heading_noise_deg: float = 0.05
    tilt_turn_on_deg: float = 0.1
    tilt_drift_deg: float = 0.2
    tilt_drift_tau_s: float = 60.0
    tilt_noise_deg: float = 0.02
    dynamic_tilt_gain: float = 0.5
    dynamic_tilt_tau_s: float = 1.0
    mag_field_gauss: float = 0.5
    mag_dip_deg: float = 50.0
    mag_noise_gauss: float = 0.001
    output_latency_s: float = 0.002
    baudrate: int = 115200
    checksum: str = "xor"

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.baudrate <= 0:
            raise ValueError("ins: rate_hz and baudrate must be > 0")
        if self.checksum not in ("xor", "crc16", "none"):
            raise ValueError(f"ins: checksum must be xor, crc16 or none, got {self.checksum!r}")
        need = self.rate_hz * VNYMR_LINE_BYTES * 10 / SERIAL_MAX_LOAD
        if need > self.baudrate:
            # A real unit set like this queues its output: the frames arrive later and later.
            raise ValueError(
                f"ins: {self.rate_hz:g} Hz of $VNYMR (~{VNYMR_LINE_BYTES} bytes each) needs at "
                f"least {need:.0f} Bd on the serial link, {self.baudrate} is set: give "
                "ins.baudrate (230400, 460800 or 921600, as the unit is configured)"
            )

    def gyro_white_sigma_radps(self) -> float:
        """Per-sample white-noise std: noise density x sqrt(output rate)."""
        return self.gyro_noise_density_dps_rthz * _DEG * math.sqrt(self.rate_hz)

    def accel_white_sigma_mps2(self) -> float:
        """Per-sample white-noise std of the accelerometer."""
        return self.accel_noise_density_mg_rthz * _MG * math.sqrt(self.rate_hz)


#: Grid (s) of a sensor's slow error processes (correlation times of minutes): drawn on it and
#: interpolated to the samples, so they do not depend on the output rate.
SLOW_GRID_S = 0.1


def slow_process(
    rng: np.random.Generator,
    t_s: FloatArray,
    t_end_s: float,
    sigma: float,
    tau_s: float,
    dims: int = 1,
) -> FloatArray:
    """A Gauss-Markov process (``(len(t_s), dims)``) drawn on the :data:`SLOW_GRID_S` grid over
    [0, ``t_end_s``] and interpolated at ``t_s``: the same realisation whatever the sample
    times (the number of draws depends on the span only)."""
    grid = np.arange(0.0, t_end_s + 2 * SLOW_GRID_S, SLOW_GRID_S)
    g = gauss_markov(rng, grid.size, SLOW_GRID_S, sigma, tau_s, dims)
    return np.stack([np.interp(t_s, grid, g[:, d]) for d in range(dims)], axis=1)


#: Bytes of one simulated ``$VNYMR`` line (with a CRC-16) and the share of a serial link's
#: capacity it may use (start + 8 data + stop bits: 10 bits a byte).
VNYMR_LINE_BYTES = 126
SERIAL_MAX_LOAD = 0.9


@dataclass(frozen=True)
class InsSamples:
    """Reported INS values per sample (host clock); errors are ``reported - true``."""

    t_valid_s: FloatArray
    t_ready_s: FloatArray
    heading_rad: FloatArray
    pitch_rad: FloatArray
    roll_rad: FloatArray
    rate_radps: FloatArray
    force_mps2: FloatArray
    mag_gauss: FloatArray
    gyro_white_radps: FloatArray
    gyro_bias_radps: FloatArray
    accel_bias_mps2: FloatArray
    heading_error_rad: FloatArray
    clock_ppm: float


def simulate_ins(
    traj: Trajectory, cfg: InsConfig, rng: np.random.Generator, host_start_s: float
) -> InsSamples:
    """VN-100-class AHRS at ``cfg.rate_hz``: rates, specific force, attitude, magnetic field.

    The sensor's slow errors (turn-on biases, bias instabilities, heading drift and deviation,
    tilt drift) are the unit's, not the output rate's: they come from their own generator on a
    fixed :data:`SLOW_GRID_S` grid, interpolated to the sample times, so one seed is the same
    dive at every INS rate (only the white noise, whose per-sample size follows the rate,
    differs).
    """
    slow = np.random.default_rng(int(rng.integers(0, 2**63)))  # first draw, whatever the rate
    t_end = float(traj.t_s[-1])
    t, ppm = sample_times(rng, cfg.rate_hz, 0.0, t_end, cfg.clock_ppm)
    n = t.size
    dt = 1.0 / cfg.rate_hz
    att = traj.sample("att_rad", t)
    rate = traj.sample("rate_body_radps", t)
    force = traj.sample("force_body_mps2", t)
    acc_ned = traj.sample("acc_ned_mps2", t)
    rot = rotation_nb(att)

    # Fixed draw order (adding a term must append, not insert). Slow terms, rate-independent:
    g_on = slow.normal(0.0, cfg.gyro_turn_on_bias_dps * _DEG, 3)
    a_on = slow.normal(0.0, cfg.accel_turn_on_bias_mg * _MG, 3)
    h_on = slow.normal(0.0, cfg.heading_turn_on_deg * _DEG)
    # The residual hard iron is the vehicle's (amplitude and phase set per preset); each
    # session perturbs its phase uniformly by up to +-heading_deviation_jitter_deg.
    h_dev_u = slow.uniform(0.0, 1.0)
    h_dev_phase = _DEG * (
        cfg.heading_deviation_phase_deg + (2.0 * h_dev_u - 1.0) * cfg.heading_deviation_jitter_deg
    )
    tilt_on = slow.normal(0.0, cfg.tilt_turn_on_deg * _DEG, 2)
    g_gm = slow_process(
        slow, t, t_end, cfg.gyro_bias_instability_dph * _DEG / 3600.0, cfg.gyro_bias_tau_s, 3
    )
    a_gm = slow_process(
        slow, t, t_end, cfg.accel_bias_instability_mg * _MG, cfg.accel_bias_tau_s, 3
    )
    h_gm = slow_process(slow, t, t_end, cfg.heading_drift_deg * _DEG, cfg.heading_drift_tau_s)
    tilt_gm = slow_process(slow, t, t_end, cfg.tilt_drift_deg * _DEG, cfg.tilt_drift_tau_s, 2)
    # White noise, per sample:
    g_w = rng.standard_normal((n, 3)) * cfg.gyro_white_sigma_radps()
    a_w = rng.standard_normal((n, 3)) * cfg.accel_white_sigma_mps2()
    h_w = rng.standard_normal(n) * cfg.heading_noise_deg * _DEG
    tilt_w = rng.standard_normal((n, 2)) * cfg.tilt_noise_deg * _DEG
    mag_w = rng.standard_normal((n, 3)) * cfg.mag_noise_gauss
    h_gm = h_gm[:, 0]

    gyro_bias = g_on[None, :] + g_gm
    accel_bias = a_on[None, :] + a_gm
    rate_m = rate + gyro_bias + g_w
    force_m = force + accel_bias + a_w

    # Dynamic tilt error: the filter's gravity reference is pulled by linear acceleration
    # (low-passed with the filter's accelerometer time constant).
    a_body = np.einsum("nji,nj->ni", rot, acc_ned)
    alpha = math.exp(-dt / cfg.dynamic_tilt_tau_s)
    lp = np.empty((n, 2))
    for j in range(2):
        x = a_body[:, j] / GRAVITY_MPS2
        lp[:, j], _ = lfilter([1 - alpha], [1, -alpha], x, zi=[alpha * (x[0] if n else 0.0)])
    d_pitch = cfg.dynamic_tilt_gain * lp[:, 0]
    d_roll = -cfg.dynamic_tilt_gain * lp[:, 1]
    psi = att[:, 0]
    tan_dip = math.tan(cfg.mag_dip_deg * _DEG)
    heading_err = (
        h_on
        + h_gm
        + cfg.heading_deviation_deg * _DEG * np.sin(psi + h_dev_phase)
        + tan_dip * (d_pitch * np.sin(psi) - d_roll * np.cos(psi))
        + h_w
    )
    pitch_m = att[:, 1] + tilt_on[0] + tilt_gm[:, 0] + d_pitch + tilt_w[:, 0]
    roll_m = att[:, 2] + tilt_on[1] + tilt_gm[:, 1] + d_roll + tilt_w[:, 1]
    heading_m = np.mod(psi + heading_err, 2.0 * math.pi)

    dip = cfg.mag_dip_deg * _DEG
    m_ned = cfg.mag_field_gauss * np.array([math.cos(dip), 0.0, math.sin(dip)])
    mag = np.einsum("nji,j->ni", rot, m_ned) + mag_w
    t_valid = t + host_start_s
    return InsSamples(
        t_valid_s=t_valid,
        t_ready_s=t_valid + cfg.output_latency_s,
        heading_rad=heading_m,
        pitch_rad=pitch_m,
        roll_rad=roll_m,
        rate_radps=rate_m,
        force_mps2=force_m,
        mag_gauss=mag,
        gyro_white_radps=g_w,
        gyro_bias_radps=gyro_bias,
        accel_bias_mps2=accel_bias,
        heading_error_rad=np.asarray(heading_err),
        clock_ppm=ppm,
    )


# -- DVL ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DvlConfig:
    """Bottom-tracking DVL error model (defaults: small DVL, Water Linked A50 class)."""

    rate_hz: float = 20.0
    scale_factor_error: float = 0.003
    misalignment_deg: tuple[float, float, float] = (0.8, 0.3, -0.2)  # yaw, pitch, roll
    lever_arm_m: tuple[float, float, float] = (0.15, 0.0, 0.12)  # forward, right, down
    noise_rel: float = 0.004
    noise_abs_mps: float = 0.003
    surface_noise_gain: float = 1.0
    surface_decay_m: float = 0.3
    min_altitude_m: float = 0.05
    max_altitude_m: float = 50.0
    gap_rate_per_s: float = 1.0 / 90.0
    gap_mean_s: float = 0.6
    outage_per_h: float = 0.0
    outage_mean_s: float = 40.0
    surface_gap_gain: float = 1.0
    spike_prob: float = 0.002
    spike_sigma_mps: float = 0.3
    altitude_noise_m: float = 0.01
    altitude_noise_rel: float = 0.005
    clock_skew_ppm: float = 5.0
    processing_latency_s: float = 0.03
    processing_jitter_s: float = 0.002
    can_bitrate: int = 500_000
    frame_shuffle_prob: float = 0.05

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.can_bitrate <= 0:
            raise ValueError("dvl: rate_hz and can_bitrate must be > 0")
        if not (0 <= self.spike_prob <= 1 and 0 <= self.frame_shuffle_prob <= 1):
            raise ValueError("dvl: probabilities must be in [0, 1]")
        if self.gap_rate_per_s < 0 or self.gap_mean_s < 0 or self.surface_decay_m <= 0:
            raise ValueError("dvl: gap rate/length must be >= 0 and surface_decay_m > 0")
        if not (math.isfinite(self.outage_per_h) and self.outage_per_h >= 0):
            raise ValueError("dvl: outage_per_h must be finite and >= 0")
        if not (math.isfinite(self.outage_mean_s) and self.outage_mean_s > 0):
            raise ValueError("dvl: outage_mean_s must be finite and > 0")
        if not 0 <= self.min_altitude_m < self.max_altitude_m:
            raise ValueError("dvl: need 0 <= min_altitude_m < max_altitude_m")

    def noise_sigma_mps(self, speed_mps: FloatArray, depth_m: FloatArray | float) -> FloatArray:
        """Per-axis white-noise std at a speed and depth (near-surface degradation included)."""
        near = 1.0 + self.surface_noise_gain * np.exp(-np.asarray(depth_m) / self.surface_decay_m)
        return np.asarray((self.noise_rel * speed_mps + self.noise_abs_mps) * near)


@dataclass(frozen=True)
class DvlSamples:
    """Reported DVL samples; velocity in the DVL frame (forward-right-down), NaN when invalid."""

    t_valid_s: FloatArray
    t_ready_s: FloatArray
    t_sensor_ms: IntArray
    velocity_mps: FloatArray
    true_velocity_mps: FloatArray
    noise_mps: FloatArray
    noise_sigma_mps: FloatArray
    valid: BoolArray
    bottom_lock: BoolArray
    altitude_m: FloatArray
    true_altitude_m: FloatArray
    fom_mps: FloatArray
    spike: BoolArray
    gap: BoolArray
    above_max_altitude: BoolArray
    clock_offset_ms: int
    clock_skew_ppm: float
    #: The long outages drawn (start, end) in s of the session (``dvl.outage_per_h``).
    outages_s: tuple[tuple[float, float], ...] = ()


def dvl_true_velocity(cfg: DvlConfig, vel_body: FloatArray, rate_body: FloatArray) -> FloatArray:
    """Velocity over ground of the DVL head in the DVL frame, before any noise.

    ``(1 + scale) C_mis (v_body + omega x lever_arm)``; ``C_mis`` rotates body axes into the
    misaligned DVL axes.
    """
    lever = np.asarray(cfg.lever_arm_m)
    v = vel_body + np.cross(rate_body, lever[None, :])
    y, p, r = (a * _DEG for a in cfg.misalignment_deg)
    c_mis = _rot_small(y, p, r).T
    return np.asarray((1.0 + cfg.scale_factor_error) * (v @ c_mis.T))


def outage_intervals(
    rng: np.random.Generator, t_end_s: float, per_h: float, mean_s: float
) -> list[tuple[float, float]]:
    """Long bottom-lock losses over ``[0, t_end_s]``: starts a Poisson process of ``per_h``
    per hour, lengths uniform in ``[0.5, 1.5] * mean_s`` (a 40 s mean: 20-60 s, the outages
    of a DVL losing the bottom over soft mud or a steep slope), never overlapping (the next
    start is drawn after the previous end). The draws depend on the span only, so one seed
    has the same outages at every DVL rate."""
    out: list[tuple[float, float]] = []
    if per_h <= 0:
        return out
    rate_per_s = per_h / 3600.0
    t = float(rng.exponential(1.0 / rate_per_s))
    while t < t_end_s:
        d = float(rng.uniform(0.5, 1.5)) * mean_s
        out.append((t, t + d))
        t += d + float(rng.exponential(1.0 / rate_per_s))
    return out


def simulate_dvl(
    traj: Trajectory,
    cfg: DvlConfig,
    rng: np.random.Generator,
    seabed: Seabed,
    host_start_s: float,
    outage_rng: np.random.Generator | None = None,
) -> DvlSamples:
    """DVL samples on its own ms clock (offset + skew), with bottom lock, gaps and spikes;
    long outages (:func:`outage_intervals`, kept in ``outages_s``) from ``outage_rng`` when
    ``cfg.outage_per_h`` > 0."""
    t_end = float(traj.t_s[-1])
    skew = float(rng.normal(0.0, cfg.clock_skew_ppm))
    offset_ms = int(rng.integers(1_000_000, 1_000_000_000))
    phase = float(rng.uniform(0.0, 1.0 / cfg.rate_hz))
    period_ms = round(1000.0 / cfg.rate_hz)
    n = int((t_end - phase) / (period_ms * 1e-3 / (1 + skew * 1e-6))) + 1
    k = np.arange(n)
    t = phase + k * period_ms * 1e-3 / (1.0 + skew * 1e-6)
    t = t[t <= t_end]
    n = t.size
    k = k[:n]
    # DVL clock: u = offset + (1 + skew) * t (ms); sampled at whole ms steps.
    t_sensor_ms = (offset_ms + k * period_ms).astype(np.int64)

    vel_b = traj.sample("vel_body_mps", t)
    rate_b = traj.sample("rate_body_radps", t)
    att = traj.sample("att_rad", t)
    pos = traj.sample("pos_ned_m", t)
    v_true = dvl_true_velocity(cfg, vel_b, rate_b)
    rot = rotation_nb(att)
    head = pos + np.einsum("nij,j->ni", rot, np.asarray(cfg.lever_arm_m))
    alt_true = seabed.depth_m(head[:, 0], head[:, 1]) - head[:, 2]

    sigma = cfg.noise_sigma_mps(np.linalg.norm(v_true, axis=1), traj.commanded_depth_m)
    # Gaps (bottom lock lost) first: their draws depend on the span only, so one seed loses
    # lock at the same times at every DVL rate; the per-sample noise follows.
    near = 1.0 + cfg.surface_gap_gain * math.exp(-traj.commanded_depth_m / cfg.surface_decay_m)
    gap = poisson_gaps(rng, t, cfg.gap_rate_per_s * near, cfg.gap_mean_s)
    outages: list[tuple[float, float]] = []
    if cfg.outage_per_h > 0 and outage_rng is not None and t.size:
        outages = outage_intervals(outage_rng, float(t[-1]), cfg.outage_per_h, cfg.outage_mean_s)
        for a, b in outages:
            gap |= (t >= a) & (t < b)
    white = rng.standard_normal((n, 3)) * sigma[:, None]
    spike_u = rng.random(n)
    spike_axis = rng.integers(0, 3, n)
    spike_val = rng.standard_normal(n) * cfg.spike_sigma_mps
    alt_noise = rng.standard_normal(n) * (cfg.altitude_noise_m + cfg.altitude_noise_rel * alt_true)
    fom_factor = rng.uniform(0.8, 1.25, n)
    jitter = np.abs(rng.standard_normal(n)) * cfg.processing_jitter_s

    above = alt_true > cfg.max_altitude_m
    lock = (~gap) & (~above) & (alt_true >= cfg.min_altitude_m)
    spike = lock & (spike_u < cfg.spike_prob)
    noise = white.copy()
    noise[np.flatnonzero(spike), spike_axis[spike]] += spike_val[spike]
    vel = v_true + noise
    vel[~lock] = np.nan
    alt = np.where(lock, np.maximum(alt_true + alt_noise, 0.0), np.nan)
    fom = np.where(lock, sigma * fom_factor, np.nan)
    t_valid = t + host_start_s
    return DvlSamples(
        t_valid_s=t_valid,
        t_ready_s=t_valid + cfg.processing_latency_s + jitter,
        t_sensor_ms=t_sensor_ms,
        velocity_mps=vel,
        true_velocity_mps=v_true,
        noise_mps=noise,
        noise_sigma_mps=sigma,
        valid=lock,
        bottom_lock=lock,
        altitude_m=alt,
        true_altitude_m=alt_true,
        fom_mps=fom,
        spike=spike,
        gap=gap,
        above_max_altitude=above,
        clock_offset_ms=offset_ms,
        clock_skew_ppm=skew,
        outages_s=tuple((float(a), float(min(b, t_end))) for a, b in outages),
    )


# -- depth (pressure) -----------------------------------------------------------------------
@dataclass(frozen=True)
class DepthConfig:
    """Pressure-depth sensor (Bar30 / MS5837 class) on the DVL's CAN bus."""

    rate_hz: float = 20.0
    clock_ppm: float = 50.0
    noise_m: float = 0.003
    offset_sigma_m: float = 0.01
    water_density_kgpm3: float = 1000.0
    atmosphere_pa: float = 101_325.0
    temperature_c: float = 18.0
    conversion_latency_s: float = 0.02
    jitter_s: float = 0.001

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.water_density_kgpm3 <= 0:
            raise ValueError("pressure: rate_hz and water_density_kgpm3 must be > 0")


@dataclass(frozen=True)
class DepthSamples:
    """Reported depth (m, as computed by the sensor), pressure (Pa) and temperature."""

    t_valid_s: FloatArray
    t_ready_s: FloatArray
    depth_m: FloatArray
    true_depth_m: FloatArray
    pressure_pa: FloatArray
    temperature_c: FloatArray
    offset_m: float


def simulate_depth(
    traj: Trajectory, cfg: DepthConfig, rng: np.random.Generator, host_start_s: float
) -> DepthSamples:
    """Depth from pressure: true depth + wave dynamic head + offset + noise.

    A vehicle riding the orbital motion reads (nearly) its *mean* depth: the dynamic pressure
    head of the wave cancels the part of the heave that follows the water particles.
    """
    t, _ = sample_times(rng, cfg.rate_hz, 0.0, float(traj.t_s[-1]), cfg.clock_ppm)
    n = t.size
    z = traj.sample("pos_ned_m", t)[:, 2]
    head = traj.sample("head_m", t)
    offset = float(rng.normal(0.0, cfg.offset_sigma_m))
    noise = rng.standard_normal(n) * cfg.noise_m
    temp_noise = rng.standard_normal(n) * 0.01
    jitter = np.abs(rng.standard_normal(n)) * cfg.jitter_s
    meas = z + head + offset + noise
    pressure = cfg.atmosphere_pa + cfg.water_density_kgpm3 * GRAVITY_MPS2 * (z + head + noise)
    t_valid = t + host_start_s
    return DepthSamples(
        t_valid_s=t_valid,
        t_ready_s=t_valid + cfg.conversion_latency_s + jitter,
        depth_m=meas,
        true_depth_m=z,
        pressure_pa=pressure,
        temperature_c=cfg.temperature_c + temp_noise,
        offset_m=offset,
    )


# -- USBL -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class UsblConfig:
    """USBL transceiver (on a pier or boat) tracking the vehicle's transponder."""

    interval_s: float = 1.0
    interval_jitter_s: float = 0.02
    transceiver_offset_m: tuple[float, float, float] = (-12.0, -8.0, 0.5)  # from the start, NED
    transponder_lever_arm_m: tuple[float, float, float] = (-0.2, 0.0, -0.1)
    sound_speed_mps: float = 1500.0
    range_sigma_m: float = 0.1
    range_sigma_rel: float = 0.002
    bearing_sigma_deg: float = 1.0
    elevation_sigma_deg: float = 1.0
    bearing_bias_deg: float = 0.3
    processing_latency_s: float = 0.15
    processing_jitter_s: float = 0.01
    dropout_prob: float = 0.05
    dropout_prob_at_ref: float = 0.30
    dropout_ref_range_m: float = 200.0
    max_range_m: float = 1000.0
    outlier_prob: float = 0.03
    outlier_min_m: float = 2.0
    outlier_max_m: float = 30.0
    outlier_bearing_sigma_deg: float = 5.0
    clock_offset_sigma_s: float = 0.002
    sentence: str = "psonlld"
    beacon: str = "1"
    baudrate: int = 115200

    def __post_init__(self) -> None:
        if self.interval_s <= 0 or self.sound_speed_mps <= 0 or self.dropout_ref_range_m <= 0:
            raise ValueError("usbl: interval, sound speed and reference range must be > 0")
        if self.interval_jitter_s < 0 or 3 * self.interval_jitter_s >= self.interval_s:
            raise ValueError("usbl: need 0 <= interval_jitter_s < interval_s / 3")
        probs = (self.dropout_prob, self.dropout_prob_at_ref, self.outlier_prob)
        if not all(0 <= p <= 1 for p in probs):
            raise ValueError("usbl: probabilities must be in [0, 1]")
        if not 0 <= self.outlier_min_m <= self.outlier_max_m:
            raise ValueError("usbl: need 0 <= outlier_min_m <= outlier_max_m")
        if self.sentence not in ("psonlld", "psimssb"):
            raise ValueError(f"usbl: sentence must be psonlld or psimssb, got {self.sentence!r}")

    def dropout_probability(self, slant_range_m: FloatArray) -> FloatArray:
        """Probability that a ping gives no fix: linear in range (``dropout_prob`` at 0,
        ``dropout_prob_at_ref`` at ``dropout_ref_range_m``), 1 beyond ``max_range_m``."""
        r = np.asarray(slant_range_m, dtype=np.float64)
        slope = (self.dropout_prob_at_ref - self.dropout_prob) / self.dropout_ref_range_m
        p = self.dropout_prob + slope * r
        return np.asarray(np.where(r > self.max_range_m, 1.0, np.clip(p, 0.0, 1.0)))

    def accuracy_m(self, slant_range_m: FloatArray) -> FloatArray:
        """The USBL's own 1-sigma horizontal accuracy figure (it cannot know about outliers)."""
        r = np.asarray(slant_range_m, dtype=np.float64)
        sr = self.range_sigma_m + self.range_sigma_rel * r
        return np.asarray(np.sqrt(sr**2 + (r * self.bearing_sigma_deg * _DEG) ** 2))


@dataclass(frozen=True)
class UsblSamples:
    """Every ping (dropped ones included, ``sent`` false); positions in the local NED frame."""

    t_valid_s: FloatArray
    t_ready_s: FloatArray
    utc_sod_valid: FloatArray
    true_ned_m: FloatArray
    meas_ned_m: FloatArray
    slant_range_m: FloatArray
    accuracy_m: FloatArray
    sent: BoolArray
    outlier: BoolArray
    transceiver_ned_m: FloatArray
    clock_offset_s: float


def simulate_usbl(
    traj: Trajectory,
    cfg: UsblConfig,
    rng: np.random.Generator,
    timebase: TimeBase,
    start_ne_m: FloatArray,
) -> UsblSamples:
    """USBL fixes: polar errors growing with range, dropouts, multipath, acoustic latency.

    The fix is valid when the transponder replied (``t_valid``); the reply needs
    ``slant_range / c`` to reach the transceiver, then ``processing_latency_s`` (+ jitter)
    before the sentence is ready: ``t_ready = t_valid + range / c + processing``.
    """
    t_end = float(traj.t_s[-1])
    first = float(rng.uniform(0.0, cfg.interval_s))
    k_max = int(t_end / max(cfg.interval_s - 3 * cfg.interval_jitter_s, 1e-3)) + 2
    steps = cfg.interval_s + rng.standard_normal(k_max) * cfg.interval_jitter_s
    t = first + np.concatenate([[0.0], np.cumsum(steps[:-1])])
    t = t[t <= t_end]
    n = t.size
    x = np.array(
        [
            start_ne_m[0] + cfg.transceiver_offset_m[0],
            start_ne_m[1] + cfg.transceiver_offset_m[1],
            cfg.transceiver_offset_m[2],
        ]
    )
    pos = traj.sample("pos_ned_m", t)
    rot = rotation_nb(traj.sample("att_rad", t))
    p_t = pos + np.einsum("nij,j->ni", rot, np.asarray(cfg.transponder_lever_arm_m))
    d = p_t - x[None, :]
    rng_true = np.linalg.norm(d, axis=1)
    az = np.arctan2(d[:, 1], d[:, 0])
    el = np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))

    u_drop = rng.random(n)
    e_r = rng.standard_normal(n) * (cfg.range_sigma_m + cfg.range_sigma_rel * rng_true)
    e_b = rng.standard_normal(n) * cfg.bearing_sigma_deg * _DEG
    e_e = rng.standard_normal(n) * cfg.elevation_sigma_deg * _DEG
    u_out = rng.random(n)
    out_extra = rng.uniform(cfg.outlier_min_m, cfg.outlier_max_m, n)
    out_bear = rng.standard_normal(n) * cfg.outlier_bearing_sigma_deg * _DEG
    jitter = np.abs(rng.standard_normal(n)) * cfg.processing_jitter_s
    clock_offset = float(rng.normal(0.0, cfg.clock_offset_sigma_s))

    sent = u_drop >= cfg.dropout_probability(rng_true)
    outlier = sent & (u_out < cfg.outlier_prob)
    r_m = rng_true + e_r + np.where(outlier, out_extra, 0.0)
    az_m = az + cfg.bearing_bias_deg * _DEG + e_b + np.where(outlier, out_bear, 0.0)
    el_m = el + e_e
    meas = x[None, :] + r_m[:, None] * np.stack(
        [np.cos(el_m) * np.cos(az_m), np.cos(el_m) * np.sin(az_m), np.sin(el_m)], axis=1
    )
    t_valid = t + timebase.host_start_s
    t_ready = t_valid + rng_true / cfg.sound_speed_mps + cfg.processing_latency_s + jitter
    return UsblSamples(
        t_valid_s=t_valid,
        t_ready_s=t_ready,
        utc_sod_valid=timebase.utc_sod(t_valid) + clock_offset,
        true_ned_m=p_t,
        meas_ned_m=meas,
        slant_range_m=rng_true,
        accuracy_m=cfg.accuracy_m(rng_true),
        sent=sent,
        outlier=outlier,
        transceiver_ned_m=x,
        clock_offset_s=clock_offset,
    )


# -- RTK reference --------------------------------------------------------------------------
@dataclass(frozen=True)
class RtkConfig:
    """RTK GPS reference (the paper's truth source) on a mast above the vehicle."""

    rate_hz: float = 20.0
    noise_horizontal_m: float = 0.01
    noise_vertical_m: float = 0.02
    wander_m: float = 0.005
    wander_tau_s: float = 30.0
    antenna_lever_arm_m: tuple[float, float, float] = (0.0, 0.0, -1.2)
    solution_latency_s: float = 0.03
    jitter_s: float = 0.003
    satellites: int = 14
    hdop: float = 0.7
    fix_quality: int = 4
    talker: str = "GP"
    baudrate: int = 115200

    def __post_init__(self) -> None:
        if self.rate_hz <= 0 or self.baudrate <= 0:
            raise ValueError("rtk: rate_hz and baudrate must be > 0")
        if not 0 <= self.fix_quality <= 8:
            raise ValueError("rtk: fix_quality must be in 0..8")


@dataclass(frozen=True)
class RtkSamples:
    """Reported antenna positions (local NED) at UTC epochs."""

    t_valid_s: FloatArray
    t_ready_s: FloatArray
    utc_sod: FloatArray
    meas_ned_m: FloatArray
    true_ned_m: FloatArray
    satellites: IntArray
    hdop: FloatArray


def simulate_rtk(
    traj: Trajectory, cfg: RtkConfig, rng: np.random.Generator, timebase: TimeBase
) -> RtkSamples:
    """RTK fixes at whole UTC epochs of ``1 / rate_hz``: antenna position + cm noise."""
    period = 1.0 / cfg.rate_hz
    u0 = float(timebase.utc_sod(timebase.host_start_s))
    u1 = float(timebase.utc_sod(timebase.host_start_s + float(traj.t_s[-1])))
    k0, k1 = math.ceil(u0 / period - 1e-9), math.floor(u1 / period + 1e-9)
    utc = np.arange(k0, k1 + 1) * period
    t_host = timebase.host_of_utc_sod(utc)
    t = t_host - timebase.host_start_s
    keep = (t >= 0) & (t <= float(traj.t_s[-1]))
    utc, t_host, t = utc[keep], t_host[keep], t[keep]
    n = t.size
    pos = traj.sample("pos_ned_m", t)
    rot = rotation_nb(traj.sample("att_rad", t))
    ant = pos + np.einsum("nij,j->ni", rot, np.asarray(cfg.antenna_lever_arm_m))
    white = rng.standard_normal((n, 3)) * np.array(
        [cfg.noise_horizontal_m, cfg.noise_horizontal_m, cfg.noise_vertical_m]
    )
    wander = gauss_markov(rng, n, period, cfg.wander_m, cfg.wander_tau_s, 3)
    jitter = np.abs(rng.standard_normal(n)) * cfg.jitter_s
    sats = np.clip(cfg.satellites + np.round(gauss_markov(rng, n, period, 1.0, 60.0)[:, 0]), 5, 30)
    hdop = np.clip(cfg.hdop + gauss_markov(rng, n, period, 0.05, 60.0)[:, 0], 0.4, 5.0)
    return RtkSamples(
        t_valid_s=t_host,
        t_ready_s=t_host + cfg.solution_latency_s + jitter,
        utc_sod=utc,
        meas_ned_m=ant + white + wander,
        true_ned_m=ant,
        satellites=sats.astype(np.int64),
        hdop=np.round(hdop, 2),
    )
