"""Write a simulated run as a real session directory, wire-level, as ``companion record`` would.

Sources (names fixed, see docs/simulator.md):

* ``ins``   -- ``$VNYMR`` lines (codec ``vectornav``) on a 115200 Bd serial port, in USB reads;
* ``dvl``   -- DVL samples (three frames, rolling counter, DVL ms clock) and depth frames on
  one CAN bus (codec ``dvl_can``, default DBC copied into the session);
* ``usbl``  -- ``$PSONLLD`` (or ``$PSIMSSB``) sentences on a serial port (codec ``usbl``);
* ``sonar`` -- Ping360 ``device_data`` messages, one UDP datagram each (codec ``ping360``),
  with the landmark survey under ``extra.sonar_fix`` so replay extracts sonar fixes;
* ``rtk``   -- ``$GPGGA`` at 20 Hz on a serial port (codec ``gga``).

Beside the recorded files the session gets ``truth.csv`` (exact pose at 20 Hz, host clock),
``usbl_pings.csv`` (every ping: validity, arrival, range, dropout/outlier flags, true and
measured position) and ``sim.json`` (the full configuration, the values drawn per session and
the counts of every injected error).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any, cast

import numpy as np
import numpy.typing as npt

from companion.session.format import SessionWriter
from companion.sim.rng import Streams
from companion.sim.simulator import SIMULATOR_VERSION, SimResult, wrap_sod
from companion.sim.sonar import GRAD, SAMPLE_TICK_S
from companion.sim.timing import apply_wire_faults, serial_chunks
from drivers.codecs.dvl_can import DvlCanEncoder, default_dbc_path
from drivers.codecs.gga import encode_gga
from drivers.codecs.ping360 import encode_device_data
from drivers.codecs.usbl import encode_psimssb, encode_psonlld
from drivers.codecs.vectornav import ChecksumKind, encode_vnymr
from drivers.frames import (
    CanFrame,
    DepthFrame,
    DvlFrame,
    InsFrame,
    ReferenceFix,
    SonarPing,
    UsblFix,
)
from drivers.geodesy import GeoPoint, LocalFrame
from drivers.source import SourceSpec

FloatArray = npt.NDArray[np.floating[Any]]

TRUTH_FILE = "truth.csv"
USBL_FILE = "usbl_pings.csv"
SIM_FILE = "sim.json"
TRUTH_RATE_HZ = 20.0
TRUTH_COLUMNS = (
    "t_host_s",
    "north_m",
    "east_m",
    "depth_m",
    "latitude_deg",
    "longitude_deg",
    "heading_rad",
    "pitch_rad",
    "roll_rad",
    "v_north_mps",
    "v_east_mps",
    "v_down_mps",
)
_CAN_FRAME_S = 130.0  # bits of an 8-byte classic frame with stuffing, divided by the bitrate


def _origin(res: SimResult) -> GeoPoint:
    c = res.config
    return GeoPoint(c.origin_latitude_deg, c.origin_longitude_deg, c.origin_altitude_m)


def _line_latency(baud: int, nbytes: float, usb_s: float, jitter_s: float) -> float:
    return nbytes * 10.0 / baud + usb_s + jitter_s


# -- per-source encoding ---------------------------------------------------------------------
def _ins_messages(res: SimResult) -> list[bytes]:
    s = res.ins
    cs = cast(ChecksumKind, res.config.ins.checksum)  # checked by InsConfig
    out = []
    for i in range(s.t_valid_s.size):
        frame = InsFrame(
            source="ins",
            t_host_s=0.0,
            heading_rad=float(s.heading_rad[i]),
            pitch_rad=float(s.pitch_rad[i]),
            roll_rad=float(s.roll_rad[i]),
            angular_rate_body_radps=(
                float(s.rate_radps[i, 0]),
                float(s.rate_radps[i, 1]),
                float(s.rate_radps[i, 2]),
            ),
            specific_force_body_mps2=(
                float(s.force_mps2[i, 0]),
                float(s.force_mps2[i, 1]),
                float(s.force_mps2[i, 2]),
            ),
            magnetic_body_gauss=(
                float(s.mag_gauss[i, 0]),
                float(s.mag_gauss[i, 1]),
                float(s.mag_gauss[i, 2]),
            ),
        )
        out.append(encode_vnymr(frame, checksum=cs))
    return out


def _rtk_messages(res: SimResult, frame: LocalFrame) -> list[bytes]:
    s = res.rtk
    lat, lon = frame.to_geodetic_many(s.meas_ned_m[:, 0], s.meas_ned_m[:, 1])
    alt = res.config.origin_altitude_m - s.meas_ned_m[:, 2]
    cfg = res.config.rtk
    out = []
    for i in range(s.t_valid_s.size):
        fix = ReferenceFix(
            source="rtk",
            t_host_s=0.0,
            latitude_deg=float(lat[i]),
            longitude_deg=float(lon[i]),
            altitude_m=float(alt[i]),
            fix_quality=cfg.fix_quality,
            satellites=int(s.satellites[i]),
            hdop=float(s.hdop[i]),
            t_sensor_s=wrap_sod(float(s.utc_sod[i])),
        )
        out.append(encode_gga(fix, talker=cfg.talker))
    return out


def _usbl_messages(res: SimResult, frame: LocalFrame) -> tuple[list[bytes], FloatArray]:
    s = res.usbl
    cfg = res.config.usbl
    idx = np.flatnonzero(s.sent)
    lat, lon = frame.to_geodetic_many(s.meas_ned_m[idx, 0], s.meas_ned_m[idx, 1])
    x = s.transceiver_ned_m
    t_lat, t_lon = frame.to_geodetic(float(x[0]), float(x[1]))
    transceiver = GeoPoint(t_lat, t_lon, res.config.origin_altitude_m)
    out = []
    for j, i in enumerate(idx):
        fix = UsblFix(
            source="usbl",
            t_host_s=0.0,
            latitude_deg=float(lat[j]),
            longitude_deg=float(lon[j]),
            depth_m=float(s.meas_ned_m[i, 2]),
            horizontal_accuracy_m=float(s.accuracy_m[i]),
            beacon=cfg.beacon,
            t_sensor_s=wrap_sod(float(s.utc_sod_valid[i])),
        )
        if cfg.sentence == "psimssb":
            out.append(encode_psimssb(fix, transceiver=transceiver, coordinate_system="C"))
        else:
            out.append(encode_psonlld(fix, depth_sigma_m=0.05))
    return out, s.t_ready_s[idx]


def _sonar_messages(res: SimResult) -> list[bytes]:
    s = res.sonar
    cfg = res.config.sonar
    out = []
    for i in range(s.t_tx_s.size):
        ping = SonarPing(
            source="sonar",
            t_host_s=0.0,
            angle_rad=float(s.angle_grad[i]) * GRAD,
            gain_setting=cfg.gain_setting,
            mode=1,
            transmit_duration_s=cfg.transmit_duration_s,
            sample_period_s=s.sample_ticks * SAMPLE_TICK_S,
            transmit_frequency_hz=cfg.transmit_frequency_hz,
            intensities=s.intensities[i].tobytes(),
        )
        out.append(encode_device_data(ping))
    return out


def _can_messages(
    res: SimResult, encoder: DvlCanEncoder, rng: np.random.Generator
) -> tuple[list[CanFrame], int]:
    """DVL and depth frames on one bus, serialised (one frame at a time), in time order."""
    d, p = res.dvl, res.pressure
    cfg = res.config.dvl
    frame_s = _CAN_FRAME_S / cfg.can_bitrate
    shuffle = rng.random(d.t_valid_s.size) < cfg.frame_shuffle_prob
    perm = rng.permutation(3)
    items: list[tuple[float, int, CanFrame]] = []
    seq = 0
    for i in range(d.t_valid_s.size):
        v = d.velocity_mps[i]
        fr = DvlFrame(
            source="dvl",
            t_host_s=float(d.t_ready_s[i]),
            velocity_body_mps=(float(v[0]), float(v[1]), float(v[2])),
            velocity_valid=bool(d.valid[i]),
            bottom_lock=bool(d.bottom_lock[i]),
            altitude_m=None if math.isnan(d.altitude_m[i]) else min(float(d.altitude_m[i]), 655.0),
            figure_of_merit_mps=None if math.isnan(d.fom_mps[i]) else float(d.fom_mps[i]),
            t_sensor_s=float(d.t_sensor_ms[i]) / 1000.0,
        )
        msgs = encoder.encode_dvl(fr, counter=i, channel="can0")
        if shuffle[i]:
            msgs = [msgs[int(k)] for k in perm]
        for m in msgs:
            items.append((float(d.t_ready_s[i]), seq, m))
            seq += 1
    for i in range(p.t_valid_s.size):
        fr_d = DepthFrame(
            source="dvl",
            t_host_s=float(p.t_ready_s[i]),
            depth_m=float(p.depth_m[i]),
            pressure_pa=float(p.pressure_pa[i]),
            temperature_c=float(p.temperature_c[i]),
        )
        items.append((float(p.t_ready_s[i]), seq, encoder.encode_depth(fr_d, channel="can0")))
        seq += 1
    items.sort(key=lambda it: (it[0], it[1]))
    out: list[CanFrame] = []
    last = -math.inf
    for t, _, m in items:
        t = max(t, last + frame_s)
        last = t
        out.append(dataclasses.replace(m, timestamp=round(t, 6)))
    return out, int(shuffle.sum())


def _datagram_times(ready: FloatArray) -> list[float]:
    out: list[float] = []
    last = -math.inf
    for t in ready:
        t2 = max(float(t), last + 1e-6)
        out.append(t2)
        last = t2
    return out


# -- files beside the recording --------------------------------------------------------------
def _write_csv(
    path: Path, header: Iterable[str], columns: list[FloatArray], fmts: list[str]
) -> None:
    rows = [",".join(header)]
    cols = [[format(float(v), f) for v in c] for c, f in zip(columns, fmts, strict=True)]
    rows += [",".join(r) for r in zip(*cols, strict=True)]
    path.write_text("\n".join(rows) + "\n", encoding="ascii")


def write_truth(res: SimResult, path: Path, frame: LocalFrame) -> int:
    """``truth.csv``: the exact reference-point pose at 20 Hz (host clock); returns rows."""
    tr = res.trajectory
    n = math.floor(float(tr.t_s[-1]) * TRUTH_RATE_HZ + 1e-9) + 1
    t = np.arange(n) / TRUTH_RATE_HZ
    pos = tr.sample("pos_ned_m", t)
    lat, lon = frame.to_geodetic_many(pos[:, 0], pos[:, 1])
    att = tr.sample("att_rad", t)
    vel = tr.sample("vel_ned_mps", t)
    cols = [
        res.timebase.host(t),
        pos[:, 0],
        pos[:, 1],
        pos[:, 2],
        lat,
        lon,
        np.mod(att[:, 0], 2 * math.pi),
        att[:, 1],
        att[:, 2],
        vel[:, 0],
        vel[:, 1],
        vel[:, 2],
    ]
    fmts = [".6f", ".4f", ".4f", ".4f", ".9f", ".9f", ".6f", ".6f", ".6f", ".5f", ".5f", ".5f"]
    _write_csv(path, TRUTH_COLUMNS, cols, fmts)
    return n


def _write_usbl_pings(res: SimResult, path: Path, arrival: dict[int, float]) -> None:
    s = res.usbl
    n = s.t_valid_s.size
    arr = np.array([arrival.get(i, math.nan) for i in range(n)])
    cols = [
        s.t_valid_s,
        s.t_ready_s,
        arr,
        s.slant_range_m,
        s.sent.astype(float),
        s.outlier.astype(float),
        s.true_ned_m[:, 0],
        s.true_ned_m[:, 1],
        s.true_ned_m[:, 2],
        s.meas_ned_m[:, 0],
        s.meas_ned_m[:, 1],
        s.meas_ned_m[:, 2],
    ]
    header = (
        "t_valid_s",
        "t_ready_s",
        "t_arrival_s",
        "slant_range_m",
        "sent",
        "outlier",
        "true_north_m",
        "true_east_m",
        "true_depth_m",
        "meas_north_m",
        "meas_east_m",
        "meas_depth_m",
    )
    fmts = [".6f", ".6f", ".6f", ".3f", ".0f", ".0f"] + [".4f"] * 6
    _write_csv(path, header, cols, fmts)


def _r(x: float, nd: int = 9) -> float:
    return round(float(x), nd)


# -- the session -----------------------------------------------------------------------------
def write_session(res: SimResult, out_dir: str | Path) -> Path:
    """Write ``res`` as a session directory at ``out_dir`` (must not hold a session yet)."""
    cfg = res.config
    origin = _origin(res)
    frame = LocalFrame(origin)
    host = cfg.host
    # The wire stream of the seed, split once per job (order fixed, append only).
    wire_rng, chunk_rng, can_rng = Streams(cfg.seed)["wire"].spawn(3)

    ins_msgs, ins_faults = apply_wire_faults(wire_rng, cfg.wire, _ins_messages(res))
    rtk_msgs, rtk_faults = apply_wire_faults(wire_rng, cfg.wire, _rtk_messages(res, frame))
    usbl_raw, usbl_ready = _usbl_messages(res, frame)
    usbl_msgs, usbl_faults = apply_wire_faults(wire_rng, cfg.wire, usbl_raw)
    sonar_msgs, sonar_faults = apply_wire_faults(
        wire_rng, cfg.wire, _sonar_messages(res), keep_tail=2
    )

    ins_chunks, _ = serial_chunks(chunk_rng, host, res.ins.t_ready_s, ins_msgs, cfg.ins.baudrate)
    rtk_chunks, _ = serial_chunks(chunk_rng, host, res.rtk.t_ready_s, rtk_msgs, cfg.rtk.baudrate)
    usbl_chunks, usbl_done = serial_chunks(
        chunk_rng, host, usbl_ready, usbl_msgs, cfg.usbl.baudrate
    )
    arrival = {
        int(i): float(t) for i, t in zip(np.flatnonzero(res.usbl.sent), usbl_done, strict=True)
    }
    sonar_times = _datagram_times(res.sonar.t_ready_s)
    encoder = DvlCanEncoder()
    can_msgs, shuffled = _can_messages(res, encoder, can_rng)

    mean_ins_len = float(np.mean([len(m) for m in ins_msgs])) if ins_msgs else 120.0
    usb = host.usb_latency_s + host.usb_jitter_s
    sonar_fix = {
        "landmark": res.landmark.name,
        "landmark_north_m": _r(res.landmark.north_m, 4),
        "landmark_east_m": _r(res.landmark.east_m, 4),
        "landmark_depth_m": _r(res.landmark.depth_m, 4),
        "speed_of_sound_mps": cfg.sonar.sound_speed_mps,
        "lever_arm_forward_m": cfg.sonar.lever_arm_m[0],
        "lever_arm_right_m": cfg.sonar.lever_arm_m[1],
        "max_range_m": cfg.sonar.range_m - 0.5,
        "beam_width_rad": _r(math.radians(cfg.sonar.beam_width_deg)),
    }
    transceiver = res.usbl.transceiver_ned_m
    t_lat, t_lon = frame.to_geodetic(float(transceiver[0]), float(transceiver[1]))
    usbl_options: dict[str, Any] = {}
    if cfg.usbl.sentence == "psimssb":
        usbl_options = {
            "transceiver_latitude_deg": _r(t_lat, 10),
            "transceiver_longitude_deg": _r(t_lon, 10),
            "transceiver_altitude_m": cfg.origin_altitude_m,
        }
    serial = {"type": "serial", "baudrate": 115200}
    sources = {
        "ins": SourceSpec(
            kind="bytes",
            codec="vectornav",
            transport={**serial, "port": "/dev/ttyUSB0", "baudrate": cfg.ins.baudrate},
            latency_s=_r(
                cfg.ins.output_latency_s
                + _line_latency(cfg.ins.baudrate, mean_ins_len, 0, 0)
                + usb,
                6,
            ),
        ),
        "dvl": SourceSpec(
            kind="can",
            codec="dvl_can",
            codec_options={"depth_density_kgpm3": cfg.pressure.water_density_kgpm3},
            transport={"type": "can", "interface": "socketcan", "channel": "can0"},
            clock={
                "latency_floor_s": cfg.dvl.processing_latency_s,
                "nominal_period_s": _r(1.0 / cfg.dvl.rate_hz),
            },
            latency_s=_r(cfg.pressure.conversion_latency_s + 0.8 * cfg.pressure.jitter_s, 6),
        ),
        "usbl": SourceSpec(
            kind="bytes",
            codec="usbl",
            codec_options=usbl_options,
            transport={**serial, "port": "/dev/ttyUSB1", "baudrate": cfg.usbl.baudrate},
            # A GNSS-disciplined top-side: its UTC stamps give the time of validity directly.
            clock={"reference": "utc", "nominal_period_s": cfg.usbl.interval_s},
            # The transponder is not at the vehicle's reference point: the install's survey.
            extra={"lever_arm_body_m": list(cfg.usbl.transponder_lever_arm_m)},
        ),
        "sonar": SourceSpec(
            kind="bytes",
            codec="ping360",
            transport={"type": "udp", "host": "0.0.0.0", "port": 9092},
            latency_s=_r(cfg.sonar.nominal_latency_s(), 6),
            extra={"sonar_fix": sonar_fix},
        ),
        "rtk": SourceSpec(
            kind="bytes",
            codec="gga",
            transport={**serial, "port": "/dev/ttyUSB2", "baudrate": cfg.rtk.baudrate},
            clock={"reference": "utc", "nominal_period_s": _r(1.0 / cfg.rtk.rate_hz)},
            extra={
                "lever_arm_body_m": list(cfg.rtk.antenna_lever_arm_m),
                "reference_only": True,
            },
        ),
    }
    extra = {
        "simulator": {
            "version": SIMULATOR_VERSION,
            "scenario": cfg.scenario,
            "depth_m": cfg.depth_m,
            "duration_s": cfg.duration_s,
            "speed_mps": cfg.speed_mps,
            "seed": cfg.seed,
            "truth": TRUTH_FILE,
            "details": SIM_FILE,
        }
    }
    out = Path(out_dir)
    with SessionWriter(
        out,
        sources,
        created_utc=cfg.created_utc,
        monotonic_anchor_s=cfg.monotonic_anchor_s,
        origin={
            "latitude_deg": origin.latitude_deg,
            "longitude_deg": origin.longitude_deg,
            "altitude_m": origin.altitude_m,
        },
        extra=extra,
        dbc_files={"dvl": default_dbc_path()},
    ) as w:
        for t, data in ins_chunks:
            w.write_bytes("ins", t, data)
        for m in can_msgs:
            w.write_can("dvl", m)
        for t, data in usbl_chunks:
            w.write_bytes("usbl", t, data)
        for t, data in zip(sonar_times, sonar_msgs, strict=True):
            w.write_bytes("sonar", t, data)
        for t, data in rtk_chunks:
            w.write_bytes("rtk", t, data)
        path = w.path

    truth_rows = write_truth(res, path / TRUTH_FILE, frame)
    _write_usbl_pings(res, path / USBL_FILE, arrival)
    details = _details(res, truth_rows, shuffled, ins_faults, rtk_faults, usbl_faults, sonar_faults)
    (path / SIM_FILE).write_text(
        json.dumps(details, indent=2, sort_keys=True) + "\n", encoding="utf-8"
    )
    return path


def _details(
    res: SimResult,
    truth_rows: int,
    shuffled: int,
    ins_faults: dict[str, int],
    rtk_faults: dict[str, int],
    usbl_faults: dict[str, int],
    sonar_faults: dict[str, int],
) -> dict[str, Any]:
    d, u, s = res.dvl, res.usbl, res.sonar
    cfg = res.config
    return {
        "format": "companion-sim",
        "version": SIMULATOR_VERSION,
        "config": cfg.to_json(),
        "truth": {"file": TRUTH_FILE, "rate_hz": TRUTH_RATE_HZ, "rows": truth_rows},
        "drawn": {
            "host_skew_ppm": _r(res.timebase.host_skew * 1e6, 6),
            "ins_clock_ppm": _r(res.ins.clock_ppm, 6),
            "dvl_clock_offset_ms": d.clock_offset_ms,
            "dvl_clock_skew_ppm": _r(d.clock_skew_ppm, 6),
            "dvl_outages_s": [[_r(a, 3), _r(b, 3)] for a, b in d.outages_s],
            "depth_offset_m": _r(res.pressure.offset_m, 6),
            "usbl_clock_offset_s": _r(u.clock_offset_s, 6),
            "usbl_transceiver_ned_m": [_r(x, 4) for x in u.transceiver_ned_m],
            "current_direction_deg": _r(math.degrees(res.current_direction_rad), 6),
            "wave_mean_direction_deg": _r(math.degrees(res.waves.mean_direction_rad), 6),
            "wave_surface_rms_m": _r(res.waves.surface_rms_m(), 6),
            "wave_attenuation_at_depth": _r(res.waves.attenuation(cfg.depth_m), 6),
            "landmark": {
                "name": res.landmark.name,
                "north_m": _r(res.landmark.north_m, 4),
                "east_m": _r(res.landmark.east_m, 4),
                "depth_m": _r(res.landmark.depth_m, 4),
            },
            "waypoints_m": [[_r(p[0], 3), _r(p[1], 3)] for p in res.plan.waypoints_m],
        },
        "counts": {
            "ins": {"samples": int(res.ins.t_valid_s.size), **ins_faults},
            "dvl": {
                "samples": int(d.t_valid_s.size),
                "invalid": int((~d.valid).sum()),
                "gap_samples": int(d.gap.sum()),
                "above_max_altitude": int(d.above_max_altitude.sum()),
                "spikes": int(d.spike.sum()),
                "shuffled_samples": shuffled,
                "depth_samples": int(res.pressure.t_valid_s.size),
            },
            "usbl": {
                "pings": int(u.t_valid_s.size),
                "fixes_sent": int(u.sent.sum()),
                "dropouts": int((~u.sent).sum()),
                "outliers": int(u.outlier.sum()),
                **usbl_faults,
            },
            "sonar": {
                "pings": int(s.t_tx_s.size),
                "landmark_visible_pings": int(s.landmark_visible.sum()),
                **sonar_faults,
            },
            "rtk": {"samples": int(res.rtk.t_valid_s.size), **rtk_faults},
        },
    }
