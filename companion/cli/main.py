"""The ``companion`` command: one entry point, one subcommand per job.

Every expected failure (bad config, unreadable session, dead port) is a
:class:`~drivers.errors.CompanionError`: it is printed as one line on stderr and the command
exits 2, with no traceback. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import logging
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from companion import __version__
from companion.service.signals import install_stop_signals
from drivers.errors import CompanionError

Handler = Callable[[argparse.Namespace], int]


def _cmd_inspect(args: argparse.Namespace) -> int:
    from companion.session.inspect import format_report, inspect_session

    rep = inspect_session(args.session)
    if args.json:
        print(json.dumps(rep, indent=2, sort_keys=True))
    else:
        print(format_report(rep))
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from companion.session.inspect import FrameTimes, build_report, format_report
    from companion.session.replay import SessionDecoder, write_dump_line

    if args.mavlink:
        return _replay_mavlink(args)
    if args.model:
        return _replay_model(args)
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
    return 0


def _replay_mavlink(args: argparse.Namespace) -> int:
    from companion.config import EngineConfig
    from companion.service.run import replay_to_mavlink

    engine = EngineConfig(model=args.model or "dead_reckoning", fusion=args.fusion)
    stop = threading.Event()
    install_stop_signals(stop)
    bridge = replay_to_mavlink(
        args.session,
        args.mavlink,
        realtime=args.realtime,
        speed=args.speed,
        engine_cfg=engine,
        stop=stop,
    )
    st = bridge.status()
    m = st.get("mavlink", {})
    print(
        f"replayed {args.session} into {args.mavlink}: {st['solutions']} solutions; "
        f"sent {m.get('sent')}; origin {m.get('origin')}; link {'up' if m.get('link_up') else 'down'}"
    )
    return 0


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


def _cmd_run(args: argparse.Namespace) -> int:
    from companion.config import load_config
    from companion.service.run import run_service

    cfg = load_config(args.config)
    stop = threading.Event()
    install_stop_signals(stop)
    # The service is this process: hand the GIL over sooner than CPython's 5 ms default, so a
    # reader thread's read never waits behind the main loop (and vice versa) for a whole slice.
    sys.setswitchinterval(0.0005)
    return run_service(cfg, stop=stop)


def _cmd_status(args: argparse.Namespace) -> int:
    from companion.service.run import read_status

    path = args.file
    if path is None and args.config is not None:
        from companion.config import load_config

        path = load_config(args.config).service.status_file
    if path is None:
        print(
            "companion status: give --file or --config (with service.status_file)", file=sys.stderr
        )
        return 2
    st = read_status(path)
    if args.json:
        print(json.dumps(st, indent=2, sort_keys=True))
        return 0
    print(f"updated {st.get('updated_utc', '?')}" + ("  (stopped)" if st.get("stopped") else ""))
    for name, src in st.get("sources", {}).items():
        print(
            f"  {name:<8} {src['state']:<10} decoded {src['decoded']:>8}  rejected {src['rejected']:>6}"
            + (f"  age {src['age_s']:.2f} s" if src.get("age_s") is not None else "")
        )
    e = st.get("engine", {})
    print(
        f"  engine   {e.get('state')}  model {e.get('model')}  steps {e.get('steps')}  "
        f"sigma {e.get('sigma_m')} m  fixes {e.get('fixes')}"
    )
    m = st.get("mavlink")
    if m:
        print(
            f"  mavlink  {m['connection']}  link {'up' if m['link_up'] else 'down'}  origin "
            f"{m['origin']}  accepted {m['position_accepted']}  sent {m['sent']}"
        )
    return 0


def _cmd_record(args: argparse.Namespace) -> int:
    from companion.config import load_config
    from companion.session.record import RecordStats, record

    overrides: dict[str, dict[str, float]] = {}
    if args.max_file_mib is not None:
        overrides["record"] = {"max_file_mib": args.max_file_mib}
    cfg = load_config(args.config, overrides=overrides)
    stop = threading.Event()
    install_stop_signals(stop)

    def progress(st: RecordStats) -> None:
        if not args.quiet:
            parts = [f"{n} {st.records[n]}" for n in cfg.sources]
            print("recording: " + ", ".join(parts), file=sys.stderr, flush=True)

    stats = record(cfg, args.out, duration_s=args.duration, stop_event=stop, on_progress=progress)
    total = sum(stats.records.values())
    print(
        f"recorded {total} records into {args.out}: "
        + ", ".join(f"{n} {stats.records[n]}" for n in cfg.sources)
    )
    errs = {n: c for n, c in stats.transport_errors.items() if c}
    if errs:
        print("transport errors: " + ", ".join(f"{n} {c}" for n, c in errs.items()))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from companion.cli.demo import run_demo

    return run_demo(Path(args.out), quiet=args.quiet)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand (kept in one place for --help)."""
    p = argparse.ArgumentParser(
        prog="companion",
        description="Underwater navigation bridge: drivers on one clock, fusion, MAVLink to ArduSub.",
    )
    p.add_argument("--version", action="version", version=f"companion {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    sp = sub.add_parser(
        "demo", help="simulate a session and run it through the drivers (the README's main job)"
    )
    sp.add_argument(
        "--out", default="out/demo", help="where the demo session goes (default out/demo)"
    )
    sp.add_argument("--quiet", action="store_true")
    sp.set_defaults(func=_cmd_demo)

    sp = sub.add_parser("record", help="record every configured sensor into a session directory")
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
    sp.set_defaults(func=_cmd_record)

    sp = sub.add_parser(
        "inspect", help="per source: frames, rejections by reason, rates, gaps, clock"
    )
    sp.add_argument("session")
    sp.add_argument("--json", action="store_true", help="stable machine-readable output")
    sp.set_defaults(func=_cmd_inspect)

    sp = sub.add_parser("replay", help="run a recorded session through the drivers and clock")
    sp.add_argument("session")
    sp.add_argument("--realtime", action="store_true", help="pace at the recording's own speed")
    sp.add_argument(
        "--speed", type=float, default=1.0, help="with --realtime: this many times faster"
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
        "--model", default=None, help="model file for the engine (default dead reckoning)"
    )
    sp.add_argument("--fusion", default=None, help="calibration file (alpha, beta) for the engine")
    sp.set_defaults(func=_cmd_replay)

    sp = sub.add_parser("run", help="run the bridge service (sensors -> fusion -> MAVLink)")
    sp.add_argument("--config", required=True, help="TOML config file")
    sp.set_defaults(func=_cmd_run)

    sp = sub.add_parser("status", help="health of a running bridge (from its status file)")
    sp.add_argument("--config", default=None, help="the service's config (to find its status file)")
    sp.add_argument("--file", default=None, help="the status file itself")
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=_cmd_status)

    for name, module in (
        ("simulate", "companion.sim.cli"),
        ("play", "companion.session.play"),
        ("train", "companion.research.train"),
        ("calibrate", "companion.research.calibrate"),
        ("evaluate", "companion.research.evaluate"),
    ):
        mod = importlib.import_module(module)
        summary = (mod.__doc__ or name).strip().splitlines()[0]
        sp = sub.add_parser(name, help=summary, description=mod.__doc__)
        mod.add_arguments(sp)
        sp.set_defaults(func=mod.run)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``companion`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    func: Handler = args.func
    try:
        return func(args)
    except CompanionError as e:
        print(f"companion {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0
