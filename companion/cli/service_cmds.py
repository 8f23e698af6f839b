"""``run`` and ``status``: the bridge as a service."""

from __future__ import annotations

import argparse
import json
import sys
import threading
from typing import Any

from companion.fusion.names import ESTIMATORS
from companion.service.signals import stop_on_signals


def add_run(sub: Any) -> None:
    sp = sub.add_parser(
        "run",
        help="run the bridge service (sensors -> fusion -> MAVLink)",
        description="Run the bridge as a service: read every configured sensor on one clock, "
        "fuse them with the configured online estimator and send the solution to the "
        "autopilot over MAVLink, with a status file and, if configured, a live page. Runs "
        "until SIGINT/SIGTERM. Exit status: 0 stopped on a signal; 2 a config or start-up "
        "error (one line on stderr). systemd/README.md shows it under systemd.",
    )
    sp.add_argument("--config", required=True, help="TOML config file")
    sp.add_argument(
        "--estimator",
        default=None,
        choices=ESTIMATORS,
        help="the online estimator (over the config's [engine] estimator and the environment)",
    )
    sp.set_defaults(func=run_run)


def run_run(args: argparse.Namespace) -> int:
    from companion.config import load_config
    from companion.service.run import run_service

    over = {"engine": {"estimator": args.estimator}} if args.estimator else {}
    cfg = load_config(args.config, overrides=over)
    stop = threading.Event()
    # The service is this process: hand the GIL over sooner than CPython's 5 ms default, so a
    # reader thread's read never waits behind the main loop (and vice versa) for a whole slice.
    sys.setswitchinterval(0.0005)
    with stop_on_signals(stop):
        return run_service(cfg, stop=stop)


def add_status(sub: Any) -> None:
    sp = sub.add_parser(
        "status",
        help="health of a running bridge (from its status file)",
        description="Read a running bridge's status file and say first whether the bridge is "
        "live, then each source's, the engine's and MAVLink's health. Exit status: 0 live; 3 "
        "stopped, its process gone or the file stale (older than --max-age); 2 no readable "
        "status file.",
    )
    sp.add_argument("--config", default=None, help="the service's config (to find its status file)")
    sp.add_argument("--file", default=None, help="the status file itself")
    sp.add_argument("--json", action="store_true")
    sp.add_argument(
        "--max-age",
        type=float,
        default=None,
        metavar="S",
        help="the file is stale when older (default: 3 of the service's status intervals, >= 5 s)",
    )
    sp.set_defaults(func=run_status)


def run_status(args: argparse.Namespace) -> int:
    """Print the status file; exit 0 when the bridge is live, 3 when it stopped, its process
    is gone or the file is stale, 2 when there is no readable file."""
    import datetime as _dt

    from companion.service.headline import headline
    from companion.service.liveness import assess, pid_exists
    from companion.service.run import read_status

    path = args.file
    if path is None and args.config is not None:
        from companion.config import load_config

        path = load_config(args.config).service.status_file
    if path is None:
        print(
            f"companion status: {args.config} sets no service.status_file; add one there "
            "(the running service writes it) or give --file"
            if args.config is not None
            else "companion status: give --file or --config (with service.status_file)",
            file=sys.stderr,
        )
        return 2
    st = read_status(path)
    pid = st.get("pid")
    live = assess(
        st,
        _dt.datetime.now(_dt.UTC),
        pid_exists(pid) if isinstance(pid, int) else None,
        args.max_age,
    )
    # Exit 0 only for a live bridge: scripts and health checks must not read a dead one as ok.
    rc = 0 if live.running else 3
    if args.json:
        print(json.dumps({**st, "liveness": live.state}, indent=2, sort_keys=True))
        return rc
    print(f"{live.line}  (updated {st.get('updated_utc', '?')})")
    if live.running:  # the page's verdict: green only when the vehicle takes the positions
        verdict = headline(st)
        print(
            f"  verdict  {verdict.level.label}: " + "; ".join(verdict.reasons or (verdict.reason,))
        )
    if not live.running:
        print(f"companion status: {path}: {live.line}", file=sys.stderr)
    transports = st.get("transports") or {}
    for name, src in st.get("sources", {}).items():
        state = src["state"] if live.running else f"({src['state']})"
        line = (
            f"  {name:<8} {state:<10} decoded {src['decoded']:>8}  rejected {src['rejected']:>6}"
            + (f"  age {src['age_s']:.2f} s" if src.get("age_s") is not None else "")
        )
        tr = transports.get(name) or {}
        if tr.get("last_error") and (not tr.get("open", True) or src["state"] != "ok"):
            line += f"  last error: {tr['last_error']}"
        q = tr.get("queue") or {}
        if q.get("dropped_bytes"):  # a flood: what its queue dropped (oldest first)
            line += (
                f"  {'flooding, ' if q.get('state') == 'flooding' else ''}queue dropped "
                f"{q['dropped_bytes'] / 1024:.0f} KiB ({q.get('floods', 0)} floods)"
            )
        print(line)
    e = st.get("engine", {})
    which = ""
    if e.get("engine"):
        which = f"  {e['engine']} ({'bundled default' if e.get('default') else 'NOT the default'})"
    sigma = e.get("sigma_m")
    print(
        f"  engine   {e.get('state')}{which}  weight {e.get('weight', '?')}  steps "
        f"{e.get('steps')}  sigma {'waiting' if sigma is None else f'{sigma} m'}  "
        f"fixes {e.get('fixes')}"
    )
    for note in e.get("overrides") or []:
        print(f"           {note}")
    out = e.get("output")
    if out:
        print(
            f"  output   sigma {out['sigma_m']} m  pending correction {out['pending_m']} m  "
            f"(tau {out['correction_tau_s']:g} s)  resets {out['resets']}"
        )
    page = st.get("status_page") or {}
    if page.get("url"):
        print(f"  page     {page['url']}")
    elif page.get("enabled"):
        print(f"  page     not listening: {page.get('last_error')}")
    m = st.get("mavlink")
    if m:
        print(
            f"  mavlink  {m['connection']}  link {'up' if m['link_up'] else 'down'}  origin "
            f"{m['origin']}  accepted {m['position_accepted']}  sent {m['sent']}"
        )
        for name, lat in (m.get("latency_ms") or {}).items():
            print(
                f"  latency  {name:<24} min {lat['min']:.1f}  median {lat['median']:.1f}  "
                f"p95 {lat['p95']:.1f}  max {lat['max']:.1f} ms  (validity -> sent, {lat['n']} sends)"
            )
        rec = m.get("recommended_params") or {}
        if rec:
            print(
                "  set      "
                + "  ".join(f"{k} = {v}" for k, v in sorted(rec.items()))
                + "  (the minimum latency: ArduPilot corrects the jitter itself)"
            )
    return rc
