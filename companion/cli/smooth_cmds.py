"""``smooth``: the post-mission smoother of a recorded session (the best track of a dive)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from companion.cli.research_cmds import add_ray_option

SMOOTH_DESCRIPTION = """\
Smooth a whole recorded dive after the mission: the best position of every INS epoch.

companion smooth SESSION --out DIR decodes the session through the drivers, builds its table
(one row per INS sample), and solves every state of the dive at once (GTSAM Levenberg-Marquardt
over positions and DVL scale / heading-offset states, robust loss on the USBL and sonar fixes
at their time of validity, fixes whose whitened residual exceeds the chi-square threshold
rejected and the problem re-solved until none is left). It writes DIR/smoothed.csv (t_valid_s,
north/east, lat/lon, covariance, sigma per epoch), DIR/fixes.csv (every fix and its verdict),
DIR/smoothed.geojson, DIR/smoothed.png (track, fixes, 2-sigma ellipses and error band) and
DIR/summary.json (with the RMSE against the RTK reference when the session has one).
--model M uses a propagation model file's increments instead of DVL dead reckoning; --params F
a smoother parameter file (default: the bundled one, companion/data/default_smoother.json).

A fleet: companion smooth DIR_OR_SESSIONS... --out DIR smooths every session named (a
directory without manifest.json stands for the sessions inside it) in its own job, on
--workers local processes or on a Ray cluster (--ray), into DIR/<session>/, and writes
DIR/index.csv and DIR/index.geojson (every dive's track and figures). A session that cannot be
smoothed is a failed row of the index; the others are written (exit 1 when any failed).
docs/scale.md has the measured scaling.
"""


def add_smooth(sub: Any) -> None:
    sp = sub.add_parser(
        "smooth",
        help="post-mission smoother: the best track of a recorded dive (CSV, GeoJSON, PNG)",
        description=SMOOTH_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sp.add_argument(
        "session",
        nargs="+",
        metavar="DIR_OR_SESSION",
        help="recorded session directory; several, or a folder of sessions: a fleet run",
    )
    sp.add_argument("--out", required=True, metavar="DIR", help="where the outputs go")
    sp.add_argument(
        "--workers",
        type=int,
        default=2,
        metavar="N",
        help="local processes of a fleet run (default 2)",
    )
    add_ray_option(sp, "a fleet run's sessions as Ray tasks")
    sp.add_argument("--model", default=None, metavar="FILE", help="propagation model file")
    sp.add_argument("--params", default=None, metavar="FILE", help="smoother parameter file")
    sp.add_argument("--no-plot", action="store_true", help="skip the PNG")
    sp.add_argument("--quiet", action="store_true", help="no progress bar (fleet runs)")
    sp.set_defaults(func=run_smooth)


def run_smooth(args: argparse.Namespace) -> int:
    """``companion smooth``: smooth, write the files, print the summary."""
    from drivers.errors import require_extra

    require_extra("gtsam", "companion smooth")
    from companion.cli.outputs import prepare_dir
    from companion.research.smooth import format_summary, smooth_session

    single = len(args.session) == 1 and (Path(args.session[0]) / "manifest.json").is_file()
    if not single or args.ray is not None:
        return _run_fleet(args)
    prepare_dir(args.out, "--out")
    summary = smooth_session(
        args.session[0],
        args.out,
        model_path=args.model,
        params_path=args.params,
        plot=not args.no_plot,
    )
    print(format_summary(summary))
    return 0


def _run_fleet(args: argparse.Namespace) -> int:
    """Several sessions (or a folder of them): one job each, then the index."""
    from tqdm import tqdm

    from companion.cli.outputs import prepare_dir
    from companion.fusion.gtsam_smoother import load_params
    from companion.research.executor import make_executor
    from companion.research.fleet import check_out, find_sessions, smooth_fleet

    sessions = find_sessions(args.session)
    check_out(sessions, args.out)
    # The files every dive shares are checked once, here: a bad one is one line, not a failed
    # row per dive.
    if args.params is not None:
        load_params(args.params)
    if args.model is not None:
        from models.registry import load_model

        load_model(args.model)
    if args.ray is not None and args.workers != 2:
        print("smooth: --workers is ignored with --ray (the cluster's CPUs run the dives)")
    prepare_dir(args.out, "--out")
    executor = make_executor(args.ray, args.workers)
    try:
        bar = tqdm(total=len(sessions), desc="smooth", unit="session", disable=args.quiet)

        def done(name: str) -> None:
            bar.update(1)
            bar.set_postfix_str(name)

        rows = smooth_fleet(
            sessions,
            args.out,
            executor,
            model_path=args.model,
            params_path=args.params,
            plot=not args.no_plot,
            on_done=done,
        )
        bar.close()
    finally:
        executor.close()
    failed = [r for r in rows if r["status"] != "ok"]
    for r in rows:
        if r["status"] == "ok":
            ref = f", RMSE {float(r['rmse_m']):.3f} m" if r["rmse_m"] else ""
            print(f"{r['session']}: {r['epochs']} epochs, {r['fixes_used']} fixes used{ref}")
        else:
            print(f"{r['session']}: FAILED: {r['error']}")
    out = Path(args.out)
    print(
        f"smoothed {len(rows) - len(failed)} of {len(rows)} sessions on {executor.name} -> "
        f"{out}/<session>/, {out / 'index.csv'}, {out / 'index.geojson'}"
    )
    return 1 if failed else 0
