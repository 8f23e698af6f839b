"""The README's main job: a simulated dive through the whole bridge, on a bundled default.

No recorded session is bundled (the paper's data are private and we have no field log we may
ship), so the demo simulates one, deterministically, in the recording format, and then runs it
exactly as a field log: through the drivers, the clock and the local frame.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

from drivers.errors import ConfigError

DEMO_SCENARIO = "s1"
DEMO_DEPTH_M = 0.3
DEMO_DURATION_S = 120.0
DEMO_SEED = 1


def _fresh_dir(path: Path) -> None:
    """Remove an earlier demo session (only one this command made), never anything else."""
    if not path.exists():
        return
    if (path / "manifest.json").is_file() and (path / "sim.json").is_file():
        shutil.rmtree(path)
        return
    raise ConfigError(f"{path} exists and is not a demo session; choose another --out")


def write_demo_session(session: Path) -> Path:
    """Simulate the demo's dive into ``session`` (the benches use the same one); returns it."""
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate

    cfg = SimConfig(
        scenario=DEMO_SCENARIO, depth_m=DEMO_DEPTH_M, duration_s=DEMO_DURATION_S, seed=DEMO_SEED
    )
    write_session(simulate(cfg), session)
    return session


def run_demo(out: Path, *, quiet: bool = False, estimator: str | None = None) -> int:
    """Simulate the default session into ``out/session``, replay it, report, plot.

    ``estimator``: run this online estimator instead of the bundled engine's (with its bundled
    parameters; the environment's ``COMPANION_ENGINE_*`` apply as for ``run``)."""
    from companion.config import engine_and_mavlink_without_file
    from companion.session.inspect import format_report, inspect_session
    from companion.sim.plot import plot_session

    # The engine's settings first (COMPANION_ENGINE_*, --estimator): a mistake is one line
    # before the dive is simulated.
    engine_and_mavlink_without_file({"engine": {"estimator": estimator}} if estimator else {})
    session = out / "session"
    _fresh_dir(session)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    write_demo_session(session)
    t_sim = time.perf_counter() - t0
    say = (lambda *_: None) if quiet else print
    say(
        f"1/4 simulated a {DEMO_DURATION_S:.0f} s dive (scenario {DEMO_SCENARIO}, "
        f"{DEMO_DEPTH_M} m) as a recorded session in {t_sim:.1f} s -> {session}"
    )

    t0 = time.perf_counter()
    rep = inspect_session(session)
    t_rep = time.perf_counter() - t0
    say(
        f"2/4 replayed it through the drivers and clock in {t_rep:.1f} s "
        f"({rep['duration_s'] / t_rep:.0f}x real time); what every sensor delivered:"
    )
    say(format_report(rep))
    (out / "inspect.json").write_text(json.dumps(rep, indent=2, sort_keys=True) + "\n")

    summary = bridge_to_autopilot(session, out, estimator=estimator)
    track = summary.pop("track_ne")
    png = plot_session(
        session,
        out / "trajectory.png",
        estimate_ne=track,
        estimate_label="bridge estimate (what the autopilot received)",
    )
    say(
        "3/4 the whole bridge (drivers, engine, MAVLink) into a local bench autopilot "
        f"on udp 127.0.0.1:{summary['port']}:"
    )
    say(f"    engine: {summary['engine']}")
    say(f"    autopilot received: {summary['received']}")
    say(f"    origin: {summary['origin']}")
    for name, e in summary["errors"].items():
        print(
            f"{'    ' if not quiet else 'demo: '}{name}: {e['n']} messages, horizontal error "
            f"vs RTK reference RMSE {e['rmse_m']:.2f} m, p95 {e['p95_m']:.2f} m, "
            f"max {e['max_m']:.2f} m"
        )
    (out / "bridge.json").write_text(
        json.dumps(summary, indent=2, sort_keys=True, default=str) + "\n"
    )
    say(f"4/4 trajectory: truth, RTK reference, USBL/sonar fixes and the bridge's estimate: {png}")
    if quiet:
        print(f"demo: session {session}, plot {png}, summary {out / 'bridge.json'}")
        return 0
    print("\nnext, to look closer (one command per line):")
    print(f"    companion inspect {session} --json")
    print(f"    companion replay {session} --dump frames.jsonl --csv track.csv")
    return 0


def _describe_engine(kind: str, p: Any, o: Any, fusion: str | None, setup: Any = None) -> str:
    if setup is not None and setup.estimator == "ekf":
        return (
            "EKF (DVL dead reckoning with scale, heading-bias and misalignment states; fixes "
            f"at their time of validity), parameters in {Path(setup.ekf_params).name}"
        )
    if setup is not None and setup.estimator == "fixed_lag":
        return (
            f"GTSAM fixed-lag smoother over {kind} (fixes at their time of validity), "
            f"parameters in {Path(setup.smoother_params).name}"
        )
    latency = ", fixes at their time of validity" if o.latency_compensation else ""
    if fusion is None:
        return f"{kind}, alpha {p.alpha:.3f} (no calibration file)"
    if o.adaptive_alpha:
        how = (
            f"adaptive weight (process-noise scale {o.process_noise_scale:.3g}"
            + (", innovation gating" if o.gating else "")
            + latency
            + ")"
        )
    else:
        how = f"Algorithm 1, alpha {p.alpha:.3f}, beta {p.beta:.3f}{latency}"
    return f"{kind} + {how}, calibrated in {Path(fusion).name}"


def bridge_to_autopilot(
    session: Path, out: Path, *, estimator: str | None = None
) -> dict[str, Any]:
    """Replay ``session`` through the bridge into a :class:`BenchAutopilot`; measure errors.
    ``track_ne`` in the result: what the autopilot received, north and east (m).

    The engine is the bundled default (``estimator`` replaces its estimator), with the
    environment's ``COMPANION_ENGINE_*`` over it as for ``run``."""
    import numpy as np

    from companion.config import engine_and_mavlink_without_file
    from companion.mavlink.geo import ardupilot_offset
    from companion.service.run import replay_to_mavlink
    from companion.session.format import SessionReader
    from companion.sim.autopilot import BenchAutopilot
    from drivers.frames import ReferenceFix
    from drivers.geodesy import GeoPoint, LocalFrame

    reader = SessionReader(session)
    anchor = reader.utc_anchor
    assert anchor is not None
    over = {"engine": {"estimator": estimator}} if estimator else {}
    engine, _ = engine_and_mavlink_without_file(over)  # the bundled engine unless told
    ref: list[tuple[float, float, float]] = []

    def on_frame(item: Any) -> None:
        if isinstance(item, ReferenceFix) and item.north_m is not None and item.east_m is not None:
            ref.append((item.t_valid_s, item.north_m, item.east_m))

    ap = BenchAutopilot()
    try:
        bridge = replay_to_mavlink(
            session,
            f"udpout:127.0.0.1:{ap.port}",
            engine_cfg=engine,
            on_record=ap.pump,
            on_frame=on_frame,
            tlog_dir=session,
            mavlink_overrides={"outputs": ["vision_position_estimate", "gps_input"]},
        )
    finally:
        ap.close()
    origin = bridge.frontend.origin
    assert origin is not None
    frame = LocalFrame(origin)
    r = np.array(ref)
    vehicle = None
    if ap.origin is not None:
        vehicle = GeoPoint(ap.origin[0] / 1e7, ap.origin[1] / 1e7, ap.origin[2] / 1e3)
    errors: dict[str, dict[str, float]] = {}
    tracks: dict[str, list[tuple[float, float]]] = {}
    for kind in ("GPS_INPUT", "VISION_POSITION_ESTIMATE"):
        rows = []
        track = tracks.setdefault(kind, [])
        for _, m in ap.timed(kind):
            usec = m.time_usec if kind == "GPS_INPUT" else m.usec
            t_mono = anchor[1] + usec / 1e6 - anchor[0]
            if kind == "GPS_INPUT":
                n, e = frame.to_local(m.lat / 1e7, m.lon / 1e7)
            else:
                if vehicle is None:
                    continue
                # ArduPilot's own NE -> lat/lon (its spherical offset), as the vehicle reads it.
                lat, lon = ardupilot_offset(vehicle, m.x, m.y)
                n, e = frame.to_local(lat, lon)
            track.append((n, e))
            rn = float(np.interp(t_mono, r[:, 0], r[:, 1], left=np.nan, right=np.nan))
            re_ = float(np.interp(t_mono, r[:, 0], r[:, 2], left=np.nan, right=np.nan))
            if np.isfinite(rn):
                rows.append(math.hypot(n - rn, e - re_))
        if rows:
            a = np.array(rows)
            errors[kind] = {
                "n": len(a),
                "rmse_m": float(np.sqrt(np.mean(a**2))),
                "p95_m": float(np.percentile(a, 95)),
                "max_m": float(a.max()),
            }
    p = bridge.nav.params
    return {
        "port": ap.port,
        "engine": _describe_engine(
            bridge.nav.model.kind,
            p,
            bridge.nav.options,
            None if bridge.engine_setup is None else bridge.engine_setup.calibration,
            bridge.engine_setup,
        ),
        "received": dict(sorted(ap.counts.items())),
        "origin": "set by the bridge (the vehicle had none)"
        if ap.origin_set_by_bridge
        else "the vehicle's",
        "errors": errors,
        "status": bridge.status(),
        # (N, 2) north, east of what the autopilot received (GPS_INPUT, else the VPE), in the
        # session's local frame: the demo's plot draws it (not written to bridge.json).
        "track_ne": np.array(tracks["GPS_INPUT"] or tracks["VISION_POSITION_ESTIMATE"]),
    }
