"""``record``, ``inspect``, ``replay`` and ``play``: the session commands."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import threading
from collections.abc import Mapping, Sequence
from typing import Any

from companion.cli.outputs import prepare_file
from companion.fusion.names import ESTIMATORS as ESTIMATOR_CHOICES
from companion.service.signals import stop_on_signals

#: ``companion record``'s exit status when the recording finished but something was lost.
RECORD_LOST = 3
#: ``companion replay --mavlink``'s exit status when the replay ran but no vehicle ever answered.
REPLAY_NO_VEHICLE = 3
REPLAY_DESCRIPTION = (
    "Run a recorded session through the drivers and the clock (as fast as possible, or paced "
    "with --realtime / --speed), optionally through the whole bridge into a MAVLink endpoint. "
    "Exit status: 0 done; 2 an error (bad option, config or session: one line on stderr); 3 "
    "with --mavlink, the replay ran but nothing was ever received from the other end (no "
    "heartbeat, no TCP client): nothing listened, so nothing was delivered (the send errors, "
    "e.g. 'connection refused' from a closed UDP port on this machine, are counted and "
    "printed)."
)


def add_record(sub: Any) -> None:
    sp = sub.add_parser(
        "record",
        help="record every configured sensor into a session directory",
        description="Record every configured sensor into a session directory. Exit status: 0 "
        "nothing lost; 3 recorded, but something was lost (transport errors, inputs a backend "
        "could not read, a source that never opened or never delivered a record; listed on stdout); 2 an error ended or "
        "prevented the recording (bad config, a disk that refused the writes: one line on "
        "stderr, the session holds what was written before).",
    )
    sp.add_argument("--config", required=True, help="TOML config file (sources, transports)")
    sp.add_argument("--out", required=True, help="new session directory")
    sp.add_argument(
        "--duration",
        type=float,
        default=None,
        help="stop after S seconds (default: until Ctrl-C / SIGTERM)",
    )
    sp.add_argument(
        "--max-file-mib", type=float, default=None, help="rotate data files at this size"
    )
    sp.add_argument("--quiet", action="store_true", help="no progress lines")
    sp.set_defaults(func=run_record)


def run_record(args: argparse.Namespace) -> int:
    from companion.config import load_config
    from companion.session.record import RecordStats, record

    overrides: dict[str, dict[str, float]] = {}
    if args.max_file_mib is not None:
        overrides["record"] = {"max_file_mib": args.max_file_mib}
    cfg = load_config(args.config, overrides=overrides)
    stop = threading.Event()

    def progress(st: RecordStats) -> None:
        if not args.quiet:
            parts = [f"{n} {st.records[n]}" for n in cfg.sources]
            print("recording: " + ", ".join(parts), file=sys.stderr, flush=True)

    with stop_on_signals(stop):
        stats = record(
            cfg, args.out, duration_s=args.duration, stop_event=stop, on_progress=progress
        )
    total = sum(stats.records.values())
    print(
        f"recorded {total} records into {args.out}: "
        + ", ".join(f"{n} {stats.records[n]}" for n in cfg.sources)
    )
    for line in stats.loss_lines():
        print(f"lost: {line}")
    if stats.log_error is not None:
        print(
            f"companion record: error: the disk refused the session's writes ({stats.log_error}); "
            f"{args.out} holds what was written before",
            file=sys.stderr,
        )
        return 2
    return RECORD_LOST if stats.lost else 0


def add_inspect(sub: Any) -> None:
    sp = sub.add_parser(
        "inspect",
        help="per source: frames, rejections by reason, rates, gaps, clock",
        description="Decode a recorded session through the drivers and report, per source: "
        "frames, rejections by reason, rates, gaps and the clock (host time against the "
        "device's). Reads only; --json gives the same report as stable JSON.",
    )
    sp.add_argument("session")
    sp.add_argument("--json", action="store_true", help="stable machine-readable output")
    sp.set_defaults(func=run_inspect)


def run_inspect(args: argparse.Namespace) -> int:
    from companion.session.inspect import format_report, inspect_session

    rep = inspect_session(args.session)
    if args.json:
        print(json.dumps(rep, indent=2, sort_keys=True))
    else:
        print(format_report(rep))
    return 0


def add_replay(sub: Any) -> None:
    sp = sub.add_parser(
        "replay",
        help="run a recorded session through the drivers and clock",
        description=REPLAY_DESCRIPTION,
    )
    sp.add_argument("session")
    sp.add_argument("--realtime", action="store_true", help="pace at the recording's own speed")
    sp.add_argument(
        "--speed",
        type=float,
        default=None,
        help="pace at this many times the recording's speed (implies --realtime; 0.5: half)",
    )
    sp.add_argument("--dump", default=None, help="write every frame and rejection as JSON lines")
    sp.add_argument("--quiet", action="store_true", help="no per-source report")
    sp.add_argument(
        "--mavlink",
        default=None,
        metavar="URL",
        help="drive the whole bridge into this MAVLink endpoint (udpout:127.0.0.1:14550, tcp:..., serial)",
    )
    sp.add_argument(
        "--model",
        default=None,
        help="model file for the engine (default: the bundled engine's, dead reckoning)",
    )
    sp.add_argument(
        "--fusion",
        default=None,
        help="calibration file for the engine (default: the bundled one; 'none': no calibration)",
    )
    sp.add_argument(
        "--estimator",
        default=None,
        choices=ESTIMATOR_CHOICES,
        help="the online estimator (default: the bundled engine's, or --config's)",
    )
    sp.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="take [engine] and [mavlink] from this service config (as `companion run` would)",
    )
    sp.add_argument(
        "--outputs",
        default=None,
        metavar="LIST",
        help="with --mavlink: comma-separated gps_input,vision_position_estimate,"
        "vision_speed_estimate (default: the config's, else vision_position_estimate)",
    )
    sp.add_argument(
        "--mcap",
        default=None,
        metavar="FILE",
        help="also write the session, fixes and estimates as MCAP (Foxglove)",
    )
    sp.add_argument(
        "--geojson", default=None, metavar="FILE", help="also write estimates and fixes as GeoJSON"
    )
    sp.add_argument(
        "--csv", default=None, metavar="FILE", help="also write estimates and fixes as CSV"
    )
    sp.set_defaults(func=run_replay)


def _track_outputs(args: argparse.Namespace, tlog_dir: str | None = None) -> None:
    """``--mcap`` / ``--geojson`` / ``--csv``: the session run through the bridge (no MAVLink;
    the engine of --config / --model / --fusion, else the bundled one) and written for
    Foxglove and GIS."""
    if not (args.mcap or args.geojson or args.csv):
        return
    from pathlib import Path

    from companion.service.run import replay_track
    from companion.session.export import export_mcap
    from companion.session.gis import write_csv, write_geojson

    engine, _ = _replay_settings(args)
    estimates, fixes = replay_track(args.session, engine_cfg=engine)
    points = [*estimates, *fixes]
    if args.geojson:
        from companion.session.format import SessionReader

        clock = "utc" if SessionReader(args.session).utc_anchor is not None else "host"
        write_geojson(args.geojson, points, name=Path(args.session).name, clock=clock)
    if args.csv:
        write_csv(args.csv, points)
    if args.mcap:
        tlogs = sorted(Path(tlog_dir).glob("*.tlog")) if tlog_dir else None
        counts = export_mcap(args.session, args.mcap, estimates=estimates, tlogs=tlogs)
        print(f"wrote {sum(counts.values())} messages on {len(counts)} channels -> {args.mcap}")
    print(
        f"{len(estimates)} estimates, {len(fixes)} fixes"
        + "".join(f" -> {f}" for f in (args.geojson, args.csv) if f)
    )


def run_replay(args: argparse.Namespace) -> int:
    # Settings first (the config, COMPANION_ENGINE_* / COMPANION_MAVLINK_*, the options) and
    # every output path: a mistake there is one line before any work, not after the whole
    # session was decoded.
    _replay_settings(args)
    _pace(args)
    for option in ("dump", "mcap", "geojson", "csv"):
        prepare_file(getattr(args, option), f"--{option}")
    if args.mavlink:
        rc = _replay_mavlink(args)
        _track_outputs(args)
        return rc
    if args.model and not (args.mcap or args.geojson or args.csv):
        return _replay_model(args)
    if args.model or args.fusion:
        _track_outputs(args)
        return 0
    from companion.session.inspect import FrameTimes, build_report, format_report
    from companion.session.replay import SessionDecoder, write_dump_line

    dec = SessionDecoder(args.session, realtime=args.realtime, speed=args.speed)
    times = FrameTimes()
    with contextlib.ExitStack() as stack:
        dump = (
            stack.enter_context(open(args.dump, "w", encoding="utf-8", newline="\n"))
            if args.dump
            else None
        )
        for item in dec:
            times.observe(item)
            if dump is not None:
                write_dump_line(dump, item)
    print(
        f"replayed {args.session}: {times.frames} frames, {times.rejections} rejections"
        + (f" -> {args.dump}" if args.dump else "")
    )
    if not args.quiet:
        print(format_report(build_report(dec, times)))
    _track_outputs(args)
    return 0


def _pace(args: argparse.Namespace) -> None:
    """``--speed X`` paces the replay, so it implies ``--realtime`` (it used to be ignored
    without it); without ``--speed`` the pace is the recording's own. ConfigError for X outside
    0.001 .. 1e6 (NaN too)."""
    from drivers.errors import ConfigError

    if args.speed is None:
        args.speed = 1.0
        return
    if not 0.001 <= args.speed <= 1e6:  # 1e-300 was accepted and never ended
        raise ConfigError(
            f"--speed {args.speed:g}: must be in 0.001 .. 1e6 (0.5: half speed; for as fast "
            "as possible, leave out --speed and --realtime)"
        )
    args.realtime = True


def _vehicle_lines(bridge: Any, url: str) -> tuple[list[str], int]:
    """What the other end of ``--mavlink`` did: the link's send/receive errors, and whether it
    ever sent anything (a heartbeat, a TCP client). Returns the lines to print and the exit
    status (:data:`REPLAY_NO_VEHICLE` when nothing was ever received)."""
    adapter = getattr(bridge, "adapter", None)
    if adapter is None:
        return [], 0
    st = adapter.status()
    lines = []
    if st.link_errors:
        lines.append(
            f"link errors: {st.link_errors} (sends or reads the OS refused; on this machine a "
            "UDP port nobody listens on answers 'connection refused')"
        )
    if not st.received:
        lines.append(
            f"companion replay: nothing was received from {url} (no heartbeat, no client): "
            "no vehicle listened, so nothing was delivered"
        )
        return lines, REPLAY_NO_VEHICLE
    return lines, 0


def add_export(sub: Any) -> None:
    sp = sub.add_parser(
        "export",
        help="a session (a field log with its tlog and estimates) as an MCAP file for Foxglove",
        description="Write a session (a recording, or a field log with its tlog and the "
        "bridge's estimates) as one MCAP file for Foxglove: every source's frames, the fixes, "
        "the estimates and the MAVLink traffic, each on its own channel.",
    )
    sp.add_argument("session")
    sp.add_argument("--mcap", required=True, metavar="FILE", help="the MCAP file to write")
    sp.set_defaults(func=run_export)


def run_export(args: argparse.Namespace) -> int:
    from companion.session.export import export_mcap

    prepare_file(args.mcap, "--mcap")
    counts = export_mcap(args.session, args.mcap)
    print(f"wrote {sum(counts.values())} messages on {len(counts)} channels -> {args.mcap}")
    for topic in sorted(counts):
        print(f"  {topic:<32} {counts[topic]}")
    return 0


def _replay_settings(args: argparse.Namespace) -> tuple[Any, Any]:
    cached = getattr(args, "_settings", None)
    if cached is not None:
        return cached
    settings = _read_replay_settings(args)
    args._settings = settings
    return settings


def _read_replay_settings(args: argparse.Namespace) -> tuple[Any, Any]:
    """The engine settings and MAVLink config of a replay: ``--config``'s ``[engine]`` and
    ``[mavlink]`` (with its environment overrides, as ``run`` reads them), then ``--model``,
    ``--fusion``, ``--mavlink`` and ``--outputs`` over them. Without ``--config``: the bundled
    engine and the MavlinkConfig defaults. Raises ConfigError for a bad file or value."""
    from pathlib import Path

    from companion.config import (
        BUNDLED_CHOICE,
        DEAD_RECKONING,
        NO_CALIBRATION,
        engine_and_mavlink_without_file,
        load_config,
    )

    def cli_path(v: str | None) -> str | None:
        if v is None or v in (NO_CALIBRATION, DEAD_RECKONING, BUNDLED_CHOICE):
            return v
        return str(Path(v).resolve())

    engine_over = {
        k: v
        for k, v in (
            ("model", cli_path(args.model)),
            ("fusion", cli_path(args.fusion)),
            ("estimator", getattr(args, "estimator", None)),
        )
        if v is not None
    }
    mav_over: dict[str, Any] = {}
    if getattr(args, "mavlink", None):
        mav_over["connection"] = args.mavlink
    if getattr(args, "outputs", None):
        mav_over["outputs"] = [o.strip() for o in args.outputs.split(",") if o.strip()]
    overrides: dict[str, dict[str, Any]] = {"engine": engine_over}
    if mav_over:
        overrides["mavlink"] = mav_over
    if args.config:
        cfg = load_config(args.config, overrides=overrides)
        return cfg.engine, cfg.mavlink
    # No file: the defaults, then COMPANION_ENGINE_* / COMPANION_MAVLINK_*, then the options.
    return engine_and_mavlink_without_file(overrides)


def _replay_mavlink(args: argparse.Namespace) -> int:
    from companion.service.run import replay_to_mavlink

    engine, mavlink = _replay_settings(args)
    stop = threading.Event()
    with stop_on_signals(stop):
        bridge = replay_to_mavlink(
            args.session,
            args.mavlink,
            realtime=args.realtime,
            speed=args.speed,
            engine_cfg=engine,
            mavlink_config=mavlink,
            stop=stop,
        )
    st = bridge.status()
    m = st.get("mavlink", {})
    e = st.get("engine", {})
    print(
        f"replayed {args.session} into {args.mavlink}: {st['solutions']} solutions; "
        f"sent {m.get('sent')}; origin {m.get('origin')}; link {'up' if m.get('link_up') else 'down'}"
    )
    print(
        f"engine {e.get('engine')} ({'the bundled default' if e.get('default') else 'NOT the bundled default'}), "
        f"weight {e.get('weight')}; output resets {(e.get('output') or {}).get('resets')}"
    )
    for note in e.get("overrides") or []:
        print(f"  {note}")
    for name, lat in (m.get("latency_ms") or {}).items():
        print(
            f"latency {name}: min {lat['min']:.1f} ms, median {lat['median']:.1f} ms, "
            f"p95 {lat['p95']:.1f} ms (time of validity -> sent)"
        )
    rec = m.get("recommended_params") or {}
    if rec:
        print("set " + ", ".join(f"{k} = {v}" for k, v in sorted(rec.items())))
    lines, rc = _vehicle_lines(bridge, args.mavlink)
    for line in lines:
        print(line, file=sys.stderr if rc else sys.stdout)
    return rc


def _replay_model(args: argparse.Namespace) -> int:
    from companion.research.pipeline import replay_with_model

    if not args.fusion:
        print(
            "companion replay: --model needs --fusion (a file from companion calibrate)",
            file=sys.stderr,
        )
        return 2
    r = replay_with_model(args.session, args.model, args.fusion)
    print(
        f"replayed {args.session} through {r['model_kind']} ({r['method']}, alpha "
        f"{r['alpha']:.3f}, beta {r['beta']:.3f}): {r['steps']} steps, {r['usbl_fixes']} USBL "
        f"and {r['sonar_fixes']} sonar fixes; decisions {r['fix_decisions']}"
    )
    if r["rmse_m"] is None:
        print("no RTK reference in this session: no RMSE / R^2")
    else:
        a1 = r.get("rmse_alpha1_m")
        print(
            f"against the reference ({r['reference_rows']} rows): RMSE {r['rmse_m']:.3f} m, "
            f"R^2 {r['r2']:.4f}" + (f"  (alpha = 1: RMSE {a1:.3f} m)" if a1 is not None else "")
        )
    if args.dump:
        with open(args.dump, "w", encoding="utf-8") as fh:
            json.dump(r, fh, indent=2, sort_keys=True, default=str)
    return 0


PLAY_DESCRIPTION = (
    "Write a recorded session back onto real transports with its original timing, "
    "so a reader (companion run) is tested exactly as against the sensors."
)


def add_play(sub: Any) -> None:
    sp = sub.add_parser(
        "play",
        help="write a recorded session back onto ptys, serial, UDP or CAN with its timing",
        description=PLAY_DESCRIPTION,
    )
    sp.add_argument("session", help="session directory (written by record, run or simulate)")
    sp.add_argument(
        "--map",
        dest="maps",
        action="append",
        default=[],
        metavar="SOURCE=TRANSPORT",
        help=(
            "where a source goes: pty[:LINK], serial:PATH[,BAUD], /dev/PATH, udp:HOST:PORT, "
            "can:INTERFACE:CHANNEL, slcan:PATH[,BAUD], slcan-pty[:LINK] (repeat per source; "
            "unmapped sources are skipped)"
        ),
    )
    sp.add_argument(
        "--speed", type=float, default=1.0, help="this many times faster (0.5: half speed)"
    )
    sp.add_argument("--loop", action="store_true", help="start over at the end, until stopped")
    sp.add_argument(
        "--start", type=float, default=None, metavar="S", help="skip the first S seconds"
    )
    sp.add_argument(
        "--end", type=float, default=None, metavar="S", help="stop S seconds into the session"
    )
    sp.add_argument(
        "--wait-ready",
        type=float,
        default=0.0,
        metavar="S",
        help="pause S seconds after opening (time to start a reader on a new pty)",
    )
    sp.add_argument(
        "--keep-utc",
        action="store_true",
        help="write the UTC time-of-day stamps of UTC-referenced sources (USBL, GGA) as "
        "recorded (default: moved to the playback time)",
    )
    sp.add_argument(
        "--write-config",
        default=None,
        metavar="FILE",
        help="write the run/record config that reads these outputs (codecs, clocks and lever "
        "arms from the session) once they are open",
    )
    sp.add_argument("--quiet", action="store_true", help="print only the summary")
    sp.set_defaults(func=run_play)


def format_play_summary(stats: Any, sources: Sequence[str]) -> str:
    """The end-of-playback report: per source counts, then the timing error."""
    lines = []
    for n in sources:
        parts = [f"{stats.sent[n]} records", f"{stats.bytes_sent[n]} bytes"]
        for label, counter in (
            ("dropped bytes", stats.dropped_bytes),
            ("error frames skipped", stats.skipped_error_frames),
            ("unencodable skipped", stats.skipped_unencodable),
            ("transport errors", stats.transport_errors),
        ):
            if counter[n]:
                parts.append(f"{counter[n]} {label}")
        lines.append(f"  {n}: " + ", ".join(parts))
    for n, c in sorted(stats.skipped_unmapped.items()):
        lines.append(f"  {n}: not mapped, {c} records skipped")
    lat = stats.lateness
    lines.append(
        f"timing error |actual - due| over {lat.count} writes: p50 {lat.p50_s * 1e3:.3f} ms, "
        f"p99 {lat.p99_s * 1e3:.3f} ms, max {lat.max_s * 1e3:.3f} ms"
    )
    head = (
        f"played {sum(stats.sent.values())} records in {stats.duration_s:.2f} s, "
        f"{stats.passes} pass{'es' if stats.passes != 1 else ''}"
        + (" (stopped)" if stats.stopped else "")
    )
    if stats.torn_lines:
        head += f", {stats.torn_lines} torn lines skipped"
    return "\n".join([head, *lines])


def run_play(args: argparse.Namespace) -> int:
    """``companion play``: returns 0 (also when stopped by SIGINT/SIGTERM)."""
    from companion.session.format import SessionReader
    from companion.session.play import parse_mapping, play_session

    mapping = parse_mapping(args.maps)
    stop = threading.Event()
    specs = SessionReader(args.session).sources
    sources = list(specs)
    config_path = prepare_file(args.write_config, "--write-config")

    def on_outputs(outputs: Mapping[str, Any]) -> None:
        if config_path is None:
            return
        from companion.session.benchconfig import bench_config, reader_transport

        readers = {
            name: reader_transport(out.spec.kind, out.spec.table, out.path)
            for name, out in outputs.items()
        }
        config_path.write_text(bench_config(args.session, specs, readers), encoding="utf-8")
        print(f"config -> {config_path}", flush=True)

    def on_open(opened: Mapping[str, str]) -> None:
        for name, desc in opened.items():
            print(f"{name} -> {desc}", flush=True)
        skipped = [n for n in sources if n not in opened]
        if skipped and not args.quiet:
            print(f"not mapped (skipped): {', '.join(skipped)}", flush=True)
        if args.wait_ready > 0 and not args.quiet:
            print(f"waiting {args.wait_ready:g} s for readers ...", flush=True)

    with stop_on_signals(stop):
        stats = play_session(
            args.session,
            mapping,
            speed=args.speed,
            loop=args.loop,
            start_s=args.start,
            end_s=args.end,
            wait_ready_s=args.wait_ready,
            stop_event=stop,
            on_open=on_open,
            utc="recorded" if args.keep_utc else "playback",
            on_outputs=on_outputs,
        )
    print(format_play_summary(stats, [n for n in sources if n in mapping]), flush=True)
    return 0
