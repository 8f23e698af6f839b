"""PNG plot of a session: the track with its RTK reference, USBL fixes and sonar fixes.

The session is decoded through the real drivers (:func:`companion.session.replay.decode_session`),
so the plot shows what the bridge sees; for a simulated session the exact track
(``truth.csv``) is drawn too and the fixes' errors are plotted against time. Works on recorded
field sessions as well (without the truth panel). Uses matplotlib's Agg backend (no display).

Run as ``python -m companion.sim.plot SESSION [--out PNG]``.
"""

from __future__ import annotations

import argparse
import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.frames import ReferenceFix, SonarFix, UsblFix

FloatArray = npt.NDArray[np.floating[Any]]
DEFAULT_PNG = "trajectory.png"


def _read_truth(path: Path) -> dict[str, FloatArray] | None:
    if not path.is_file():
        return None
    with open(path, encoding="ascii", newline="") as fh:
        rows = list(csv.reader(fh))
    header, body = rows[0], rows[1:]
    data = np.array(body, dtype=np.float64) if body else np.zeros((0, len(header)))
    return {name: data[:, i] for i, name in enumerate(header)}


def _collect(session: Path) -> dict[str, list[Any]]:
    from companion.session.replay import decode_session

    out: dict[str, list[Any]] = {"rtk": [], "usbl": [], "sonar": []}
    for item in decode_session(session):
        if isinstance(item, ReferenceFix) and item.north_m is not None:
            out["rtk"].append((item.t_valid_s, item.north_m, item.east_m))
        elif isinstance(item, UsblFix) and item.north_m is not None:
            out["usbl"].append((item.t_valid_s, item.north_m, item.east_m))
        elif isinstance(item, SonarFix):
            out["sonar"].append((item.t_valid_s, item.north_m, item.east_m))
    return out


def _errors(fixes: list[Any], truth: dict[str, FloatArray]) -> tuple[FloatArray, FloatArray]:
    if not fixes:
        return np.zeros(0), np.zeros(0)
    f = np.array(fixes, dtype=np.float64)
    n = np.interp(f[:, 0], truth["t_host_s"], truth["north_m"])
    e = np.interp(f[:, 0], truth["t_host_s"], truth["east_m"])
    return f[:, 0] - truth["t_host_s"][0], np.hypot(f[:, 1] - n, f[:, 2] - e)


def plot_session(
    session: str | Path,
    out_png: str | Path | None = None,
    *,
    estimate_ne: Any = None,
    estimate_label: str = "bridge estimate",
) -> Path:
    """Write the PNG (default ``SESSION/trajectory.png``) and return its path.

    ``estimate_ne``: an estimated track to draw over the truth, an (N, 2) array of north, east
    (m) in the session's local frame (the demo passes what the autopilot received)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sdir = Path(session)
    truth = _read_truth(sdir / "truth.csv")
    fixes = _collect(sdir)
    details: dict[str, Any] = {}
    if (sdir / "sim.json").is_file():
        details = json.loads((sdir / "sim.json").read_text(encoding="utf-8"))
    ncols = 2 if truth is not None else 1
    fig, axes = plt.subplots(1, ncols, figsize=(7.5 * ncols, 7.0), squeeze=False)
    ax = axes[0][0]
    if truth is not None:
        ax.plot(truth["east_m"], truth["north_m"], "-", color="black", lw=1.2, label="truth")
        ax.plot(truth["east_m"][:1], truth["north_m"][:1], "o", color="black", ms=6, label="start")
    if fixes["rtk"]:
        r = np.array(fixes["rtk"])
        ax.plot(r[:, 2], r[:, 1], ".", color="tab:green", ms=1.5, label=f"RTK reference ({len(r)})")
    if fixes["usbl"]:
        u = np.array(fixes["usbl"])
        ax.plot(u[:, 2], u[:, 1], "x", color="tab:blue", ms=4, label=f"USBL fixes ({len(u)})")
    if fixes["sonar"]:
        s = np.array(fixes["sonar"])
        ax.plot(s[:, 2], s[:, 1], "+", color="tab:red", ms=6, label=f"sonar fixes ({len(s)})")
    if estimate_ne is not None and len(estimate_ne):
        est = np.asarray(estimate_ne, dtype=float)
        ax.plot(est[:, 1], est[:, 0], "-", color="tab:orange", lw=1.0, label=estimate_label)
    drawn = details.get("drawn", {})
    lm = drawn.get("landmark")
    if lm:
        ax.plot(
            [lm["east_m"]],
            [lm["north_m"]],
            "*",
            color="tab:orange",
            ms=12,
            label=f"landmark {lm['name']}",
        )
    xc = drawn.get("usbl_transceiver_ned_m")
    if xc:
        ax.plot([xc[1]], [xc[0]], "^", color="tab:purple", ms=9, label="USBL transceiver")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    cfg = details.get("config", {})
    title = sdir.name
    if cfg:
        title += f"  ({cfg.get('scenario')}, {cfg.get('depth_m')} m, seed {cfg.get('seed')})"
    ax.set_title(title)
    if truth is not None:
        ax2 = axes[0][1]
        styles = (
            ("usbl", "x", "USBL", "tab:blue"),
            ("sonar", "+", "sonar", "tab:red"),
            ("rtk", ".", "RTK", "tab:green"),
        )
        for key, marker, label, colour in styles:
            t, err = _errors(fixes[key], truth)
            if t.size:
                med = float(np.median(err))
                ax2.semilogy(
                    t,
                    np.maximum(err, 1e-3),
                    marker,
                    color=colour,
                    ms=1.5 if key == "rtk" else 4,
                    label=f"{label} (median {med:.2f} m)",
                )
        ax2.set_xlabel("time since start (s)")
        ax2.set_ylabel("horizontal error vs truth (m)")
        ax2.grid(True, which="both", lw=0.3)
        ax2.legend(loc="best", fontsize=8)
        ax2.set_title("fix errors (decoded through the drivers)")
    fig.tight_layout()
    target = Path(out_png) if out_png is not None else sdir / DEFAULT_PNG
    # Fixed metadata: the same session gives the same PNG bytes.
    fig.savefig(target, dpi=110, metadata={"Software": None})
    plt.close(fig)
    return target


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m companion.sim.plot SESSION [--out PNG]``."""
    p = argparse.ArgumentParser(
        prog="python -m companion.sim.plot", description=__doc__.splitlines()[0]
    )
    p.add_argument("session")
    p.add_argument("--out", default=None, help=f"PNG path (default SESSION/{DEFAULT_PNG})")
    args = p.parse_args(argv)
    print(plot_session(args.session, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
