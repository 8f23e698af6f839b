"""The report's figures: trajectory plots (like the paper's Figures 4-7), error box plots
(Figures 8-9), the depth-study bars and the best online estimator's 3-sigma band.

Drawn with matplotlib's object API (``Figure`` + Agg canvas), so no pyplot global state is
touched. Each function writes PNGs into the report folder and returns their file names; it
plots what the stages measured and computes no metric.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from companion.research.report_text import COLOURS, NAMES, estimator_name, rm
from companion.research.result import Tables
from models.base import FloatArray
from models.trajectory import Trajectory

#: Positions per kind ("alpha1" | "corrected") -> scenario -> label -> one array per trajectory.
Positions = Mapping[str, Mapping[str, Mapping[str, Sequence[np.ndarray]]]]


def _figure(width: float, height: float) -> Any:
    fig = Figure(figsize=(width, height), dpi=90)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return path.name


def _track_plot(
    path: Path, traj: Trajectory, tracks: Mapping[str, np.ndarray], title: str, fixes: bool
) -> str:
    fig = _figure(6.4, 5.2)
    ax = fig.add_subplot(1, 1, 1)
    o = traj.p0_ne
    step = 4
    truth = traj.truth_ne - o
    ax.plot(truth[::step, 1], truth[::step, 0], color="black", lw=2.0, label="reference (RTK)")
    if fixes:
        u = traj.usbl_ne - o
        s = traj.sonar_ne - o
        ax.scatter(u[:, 1], u[:, 0], s=6, color="tab:purple", alpha=0.5, label="USBL fixes")
        ax.scatter(
            s[:, 1], s[:, 0], s=6, marker="x", color="tab:olive", alpha=0.6, label="sonar fixes"
        )
    for label, pos in tracks.items():
        p = pos - o
        ax.plot(
            p[::step, 1],
            p[::step, 0],
            lw=1.2,
            color=COLOURS.get(label),
            label=NAMES.get(label, label),
        )
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(title, fontsize=9)
    return _save(fig, path)


def _errors(traj: Trajectory, pos: np.ndarray) -> np.ndarray:
    ok = np.all(np.isfinite(traj.truth_ne), axis=1)
    return np.asarray(np.linalg.norm(pos[ok] - traj.truth_ne[ok], axis=1))


def _box_plot(
    path: Path,
    trajs: Sequence[Trajectory],
    panels: list[tuple[str, Mapping[str, Sequence[np.ndarray]]]],
    title: str,
) -> str:
    fig = _figure(8.0, 4.0)
    for i, (ptitle, runs) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        labels = list(runs)
        data = [
            np.concatenate([_errors(t, p) for t, p in zip(trajs, runs[lb], strict=True)])
            for lb in labels
        ]
        box = ax.boxplot(data, showfliers=False, patch_artist=True)
        for patch, lb in zip(box["boxes"], labels, strict=True):
            patch.set_facecolor(COLOURS.get(lb, "white"))
            patch.set_alpha(0.6)
        ax.set_xticks(range(1, len(labels) + 1))
        ax.set_xticklabels([NAMES.get(lb, lb) for lb in labels], fontsize=7, rotation=20)
        ax.set_ylabel("position error (m)")
        ax.set_title(ptitle, fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def _depth_plot(path: Path, tables: Tables, cells: Sequence[str], trained_at: str) -> str:
    rows = [("bsmslnn", tables.depth_single["bsmslnn"])]
    for k in ("bsmslnn_depth", "bsmslnn_multi"):
        if k in tables.depth_multi:
            rows.append((k, tables.depth_multi[k]))
    fig = _figure(7.5, 3.8)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(rows)
    x = np.arange(len(cells))
    for i, (label, row) in enumerate(rows):
        vals = [rm(row.get(c, {}).get("corrected")) for c in cells]
        name = f"BSsMSLNN trained at {trained_at}" if label == "bsmslnn" else NAMES[label]
        ax.bar(x + i * width, vals, width, label=name)
    ax.set_xticks(x + width * (len(rows) - 1) / 2)
    ax.set_xticklabels(cells)
    ax.set_ylabel("RMSE with correction (m)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=7)
    ax.set_title("Depth study (Tables 6 and 7), test trajectories", fontsize=9)
    return _save(fig, path)


def write_figures(
    report: Path,
    scenarios: Sequence[str],
    depth_cells: Sequence[str],
    tables: Tables,
    trained_at: str,
    test_tables: Mapping[str, Sequence[Trajectory]],
    positions: Positions,
) -> list[str]:
    """Trajectory plots (like the paper's Figures 4-7), error box plots (Figures 8-9) and the
    depth-study bars, as PNGs in ``report``; returns the file names. ``trained_at``: the
    comparison models' training depth as text."""
    files: list[str] = []
    for sc in scenarios:
        traj = test_tables[sc][0]
        a1 = {k: v[0] for k, v in positions["alpha1"][sc].items()}
        files.append(
            _track_plot(
                report / f"fig_{sc}_propagation.png",
                traj,
                a1,
                f"{sc}, test trajectory {traj.name}: propagation only (alpha = 1)",
                False,
            )
        )
    for sc in scenarios:
        traj = test_tables[sc][0]
        cor = {k: v[0] for k, v in positions["corrected"][sc].items()}
        files.append(
            _track_plot(
                report / f"fig_{sc}_corrected.png",
                traj,
                cor,
                f"{sc}, test trajectory {traj.name}: with USBL + sonar correction",
                True,
            )
        )
    for sc in scenarios:
        files.append(
            _box_plot(
                report / f"fig_{sc}_errors.png",
                test_tables[sc],
                [
                    ("propagation only (alpha = 1)", positions["alpha1"][sc]),
                    ("with correction", positions["corrected"][sc]),
                ],
                f"{sc}: position error over all test trajectories (whiskers 1.5 IQR, no fliers)",
            )
        )
    files.append(_depth_plot(report / "fig_depth.png", tables, depth_cells, trained_at))
    return files


def band_figures(
    report: Path,
    scenarios: Sequence[str],
    est: Mapping[str, Any] | None,
    test_tables: Mapping[str, Sequence[Trajectory]],
    runs: Mapping[tuple[str, str], tuple[FloatArray, FloatArray]],
) -> list[str]:
    """Per scenario: the best online estimator's north and east error over time on the first
    test trajectory, with its +-3 sigma band, beside the bound's error (``est``: the estimator
    table). Returns file names."""
    if not est or not est.get("best_online"):
        return []
    best = est["best_online"]
    files = []
    for sc in scenarios:
        traj = test_tables[sc][0]
        if (best, traj.name) not in runs:
            continue
        pos, cov = runs[(best, traj.name)]
        err = pos - traj.truth_ne
        fig = _figure(7.0, 5.0)
        for axis, label in enumerate(("north", "east")):
            ax = fig.add_subplot(2, 1, axis + 1)
            sd = 3.0 * np.sqrt(np.maximum(cov[:, axis, axis], 0.0))
            ax.fill_between(
                traj.t_s, -sd, sd, color="tab:blue", alpha=0.2, label="+-3 sigma (reported)"
            )
            ax.plot(
                traj.t_s, err[:, axis], color="tab:blue", lw=0.9, label=estimator_name(best, {})
            )
            if ("smoother", traj.name) in runs:
                sp, _ = runs[("smoother", traj.name)]
                ax.plot(
                    traj.t_s,
                    (sp - traj.truth_ne)[:, axis],
                    color="black",
                    lw=0.7,
                    alpha=0.7,
                    label="bound (batch smoother)",
                )
            ax.axhline(0.0, color="gray", lw=0.5)
            ax.set_ylabel(f"{label} error (m)")
            ax.grid(alpha=0.3)
            if axis == 0:
                ax.set_title(
                    f"{sc}, test trajectory {traj.name}: error with the reported 3-sigma band",
                    fontsize=9,
                )
                ax.legend(fontsize=7, loc="upper right")
        fig.axes[-1].set_xlabel("time (s)")
        files.append(_save(fig, report / f"fig_{sc}_sigma_band.png"))
    return files
