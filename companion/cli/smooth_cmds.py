"""``smooth``: the post-mission smoother of a recorded session (the best track of a dive)."""

from __future__ import annotations

import argparse
from typing import Any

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
"""


def add_smooth(sub: Any) -> None:
    sp = sub.add_parser(
        "smooth",
        help="post-mission smoother: the best track of a recorded dive (CSV, GeoJSON, PNG)",
        description=SMOOTH_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sp.add_argument("session", help="recorded session directory")
    sp.add_argument("--out", required=True, metavar="DIR", help="where the outputs go")
    sp.add_argument("--model", default=None, metavar="FILE", help="propagation model file")
    sp.add_argument("--params", default=None, metavar="FILE", help="smoother parameter file")
    sp.add_argument("--no-plot", action="store_true", help="skip the PNG")
    sp.set_defaults(func=run_smooth)


def run_smooth(args: argparse.Namespace) -> int:
    """``companion smooth``: smooth, write the files, print the summary."""
    from drivers.errors import require_extra

    require_extra("gtsam", "companion smooth")
    from companion.cli.outputs import prepare_dir
    from companion.research.smooth import format_summary, smooth_session

    prepare_dir(args.out, "--out")
    summary = smooth_session(
        args.session,
        args.out,
        model_path=args.model,
        params_path=args.params,
        plot=not args.no_plot,
    )
    print(format_summary(summary))
    return 0
