"""The evaluation report: the paper's orderings checked on our numbers, figures and Markdown.

Input is the JSON-ready dict built by :func:`companion.research.evaluate.run_evaluation`; nothing here
computes a metric, it only arranges and plots what the run measured. Figures are drawn with
matplotlib's object API (``Figure`` + Agg canvas), so no pyplot global state is touched.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from companion.research.report_estimators import bound_ratio, ratio_text
from companion.research.report_estimators import markdown as estimator_markdown
from models.trajectory import Trajectory

NAMES = {
    "dead_reckoning": "Dead reckoning",
    "dnn": "DNN",
    "lstm": "LSTM",
    "bsmslnn": "BSsMSLNN",
    "dnn_residual": "DNN (residual)",
    "lstm_residual": "LSTM (residual)",
    "bsmslnn_residual": "BSsMSLNN (residual)",
    "bsmslnn_depth": "BSsMSLNN depth-aware, multi-depth",
    "bsmslnn_multi": "BSsMSLNN plain, multi-depth (control)",
    "bsmslnn_residual_depth": "BSsMSLNN (residual) depth-aware, multi-depth",
    "ekf": "EKF",
    "ekf_on_arrival": "EKF, fixes on arrival",
    "raw_usbl": "raw USBL forwarding",
    "gtsam_fixed_lag": "optimisation (GTSAM fixed-lag), SVIn2's row",
    "smoother": "post-mission smoother (bound, offline)",
    "outage_bridge": "Dead reckoning + learned outage velocity",
}
COLOURS = {
    "dead_reckoning": "tab:gray",
    "dnn": "tab:blue",
    "lstm": "tab:orange",
    "bsmslnn": "tab:green",
    "dnn_residual": "tab:cyan",
    "lstm_residual": "tab:brown",
    "bsmslnn_residual": "tab:olive",
    "ekf": "tab:red",
}
LEARNED = ("dnn", "lstm", "bsmslnn")
RESIDUAL = ("dnn_residual", "lstm_residual", "bsmslnn_residual")


# --------------------------------------------------------------------------------------------
# Orderings
# --------------------------------------------------------------------------------------------
def _rm(cell: dict[str, Any] | None) -> float:
    if not cell:
        return math.nan
    return float(cell["rmse_m"])


def _claim(cid: str, text: str, ours: bool | None, detail: str) -> dict[str, Any]:
    return {"id": cid, "claim": text, "paper": True, "ours": ours, "detail": detail}


def _chain(values: Sequence[tuple[str, float]]) -> tuple[bool, str]:
    ok = all(a[1] < b[1] for a, b in itertools.pairwise(values))
    return ok, " < ".join(
        f"{NAMES.get(n, n)} {v:.2f}" for n, v in sorted(values, key=lambda t: t[1])
    )


def comparison_cells(result: dict[str, Any]) -> dict[str, str]:
    """Scenario -> model-comparison cell of a report (named by the manifest's depths; reports
    written before the cells had names were at 0.3 m)."""
    cells = result.get("comparison_cells")
    if isinstance(cells, dict):
        return {str(k): str(v) for k, v in cells.items()}
    return {sc: f"{sc}@0.3" for sc in result.get("scenarios", [])}


def _depths_of(cell: str) -> str:
    """``"s1@0.3"`` -> ``"0.3 m"``, ``"s1@11.6-25.0"`` -> ``"11.6-25.0 m"``."""
    return (cell.split("@", 1)[1] if "@" in cell else "?") + " m"


def comparison_depths(result: dict[str, Any]) -> str:
    """The model-comparison depth(s) of a report as text (``"0.3 m"``)."""
    depths = sorted({_depths_of(c) for c in comparison_cells(result).values()})
    return " / ".join(depths) or "?"


def training_depths(result: dict[str, Any]) -> str:
    """The depth(s) the model-comparison models were trained at, as text (``"0.3 m"``; reports
    written before the data set recorded them: the comparison cells' depths)."""
    depths = result.get("dataset", {}).get("train_comparison_depths_m")
    if not depths:
        return comparison_depths(result)
    lo, hi = min(depths), max(depths)
    return f"{lo:.1f} m" if lo == hi else f"{lo:.1f}-{hi:.1f} m"


def stop_reason(info: dict[str, Any], train: dict[str, Any]) -> str:
    """Why a BSsMSLNN fit stopped, from its training info: ``converged`` (relative ELBO change
    under tol), ``selected on held-out rows at iteration N`` (the residual form keeps its best
    held-out iteration), ``iteration cap`` (it ran ``bsmslnn_max_iter``), else ``stopped``."""
    if info.get("converged"):
        return "converged"
    sel = info.get("selected_iteration")
    if sel is not None:
        return f"best held-out score at iteration {sel}"
    cap = train.get("bsmslnn_max_iter")
    if cap is not None and info.get("iterations") is not None and info["iterations"] >= cap:
        return "iteration cap"
    return "stopped before the cap, not converged"


def data_origin_text(d: dict[str, Any]) -> str:
    """The report's first line on where its data came from (simulated or recorded)."""
    if d.get("simulated", d.get("simulator_version") is not None):
        return (
            "Simulated data (`companion simulate`), so the numbers below are ours, not the "
            "paper's; compare orderings and ratios, not values."
        )
    return (
        "Recorded data (a data set without a simulator version in its manifest): the "
        "reference is the data set's own, and the paper's numbers stand beside ours for "
        "orderings and ratios, not values."
    )


def summary_lines(result: dict[str, Any]) -> list[str]:
    """The report's opening summary: which engine to run and the headline numbers."""
    from companion.research.evaluate import SERVICE_TWINS
    from companion.research.report_estimators import estimator_name

    # The study rows that ``companion run`` can run -> its ``engine.estimator`` value.
    runnable_rows = {row: name for name, row in SERVICE_TWINS.items()}
    t = result["tables"]
    est = t.get("estimators")
    out: list[str] = ["## Summary", ""]
    w = out.append
    if est and est.get("best_online"):
        rows, cell = est["rows"], est.get("best_cell", "all")

        def line(name: str) -> str:
            r = rows[name][cell]
            k = r.get("consistency", {})
            nees = k.get("mean_nees")
            return (
                f"RMSE {r['rmse_m']:.2f} m"
                + (f" (x{r['bound_ratio']:.2f} the bound)" if "bound_ratio" in r else "")
                + (f", mean NEES {nees:.2f} (honest: 2)" if nees is not None else "")
            )

        files = est.get("engine_files", {})
        runnable = [n for n in (*runnable_rows, *files) if n in rows and n in est["online"]]
        lo, hi = est.get("sane_nees", (2.0 / 3.0, 6.0))
        sane = [
            n
            for n in runnable
            if lo <= (rows[n][cell].get("consistency", {}).get("mean_nees") or -1.0) <= hi
        ]
        pick = min(sane or runnable, key=lambda n: rows[n][cell]["rmse_m"]) if runnable else None
        if pick is not None:
            if pick in files:
                f = files[pick]
                keys = ", ".join(
                    f'`{k} = "{f[k]}"`'
                    for k in ("model", "ekf_params", "smoother_params")
                    if k in f
                )
                engine = f'`estimator = "{f["estimator"]}"`, {keys}'
            else:
                engine = f'`estimator = "{runnable_rows[pick]}"`'
            w(
                f"- **Engine to run**: {engine} in `[engine]` "
                f"({estimator_name(pick, NAMES)}): {line(pick)} in `{cell}`"
                + ("" if sane else "; no runnable estimator has a sane NEES here")
                + "."
            )
        best = est["best_online"]
        if best != pick:
            w(
                f"- Best online row of the study: {estimator_name(best, NAMES)}, {line(best)} "
                "(not an estimator `companion run` carries as such)."
            )
        if "raw_usbl" in rows:
            w(f"- Raw USBL forwarding (what existing bridges do): {line('raw_usbl')}.")
        if "smoother" in rows:
            rts = rows.get("rts_smoother", {}).get(cell)
            tight = ""
            if rts:
                worse = [
                    c
                    for c, r in rows["rts_smoother"].items()
                    if r["rmse_m"] < rows["smoother"][c]["rmse_m"]
                ]
                tight = (
                    f"; an RTS smoother over the tuned EKF {rts['rmse_m']:.2f} m, tighter than "
                    f"the bound in {len(worse)} of {len(rows['smoother'])} cells"
                    + (f" ({', '.join(worse)})" if worse else "")
                )
            w(
                f"- The bound (post-mission batch smoother, offline): RMSE "
                f"{rows['smoother'][cell]['rmse_m']:.2f} m{tight}."
            )
    t3 = t.get("table3", {})
    learned = [(m, _rm(t3[m].get("all"))) for m in (*LEARNED, *RESIDUAL) if m in t3]
    if learned and "dead_reckoning" in t3:
        m, v = min(learned, key=lambda p: p[1] if math.isfinite(p[1]) else math.inf)
        w(
            f"- Propagation alone (alpha = 1, pooled): best learned model {NAMES[m]} "
            f"{v:.2f} m against dead reckoning {_rm(t3['dead_reckoning'].get('all')):.2f} m."
        )
    o = result.get("orderings", [])
    if o:
        w(
            f"- The paper's orderings: {sum(1 for x in o if x['ours'])} of {len(o)} reproduced "
            "on this data set."
        )
    d = result.get("dataset", {})
    w(
        f"- Data: {d.get('trajectories')} trajectories"
        + (", simulated" if d.get("simulated", True) else ", recorded")
        + (" (the small preset: numbers are a smoke test, not a result)" if d.get("small") else "")
        + ("" if d.get("depth_study", True) else "; no depth study (Tables 6 and 7 cut short)")
        + "."
    )
    w("")
    return out


def orderings(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The paper's qualitative claims (its orderings), each checked on our numbers.

    Every claim holds in the paper's tables; ``ours`` says whether our run reproduces it.
    """
    t = result["tables"]
    out: list[dict[str, Any]] = []
    for sc in [*result["scenarios"], "all"]:
        where = "both scenarios pooled" if sc == "all" else sc
        vals = [(m, _rm(t["table3"][m].get(sc))) for m in ("bsmslnn", "lstm", "dnn")]
        ok, det = _chain(vals)
        out.append(
            _claim(f"t3_order_{sc}", f"Table 3 {where}: BSsMSLNN < LSTM < DNN (alpha = 1)", ok, det)
        )
        vals = [(m, _rm(t["table4"][m].get(sc))) for m in ("bsmslnn", "lstm", "dnn", "ekf")]
        ok, det = _chain(vals)
        out.append(
            _claim(f"t4_order_{sc}", f"Table 4 {where}: BSsMSLNN < LSTM < DNN < EKF", ok, det)
        )
        for m in LEARNED:
            ours, ekf = _rm(t["table4"][m].get(sc)), _rm(t["table4"]["ekf"].get(sc))
            out.append(
                _claim(
                    f"t4_beats_ekf_{m}_{sc}",
                    f"Table 4 {where}: {NAMES[m]} beats the EKF",
                    ours < ekf,
                    f"{ours:.2f} vs {ekf:.2f} m",
                )
            )
        for m in LEARNED:
            a, b = _rm(t["table3"][m].get(sc)), _rm(t["table4"][m].get(sc))
            out.append(
                _claim(
                    f"correction_{m}_{sc}",
                    f"{where}: correction improves {NAMES[m]} over alpha = 1",
                    b < a,
                    f"{a:.2f} -> {b:.2f} m",
                )
            )
    out += _residual_claims(result)
    t5 = t["table5"]
    means = [(m, float(t5[m]["stepper"]["mean_ms"])) for m in LEARNED if m in t5]
    ok, det = _chain(means)
    out.append(
        _claim("t5_order", "Table 5: DNN < LSTM < BSsMSLNN mean inference time", ok, det + " ms")
    )
    worst = max(float(t5[m]["engine"]["p99_ms"]) for m in LEARNED if m in t5)
    out.append(
        _claim(
            "t5_budget",
            "Table 5: every model fits the 50 ms step budget",
            worst < result["paper"]["table5_budget_ms"],
            f"worst engine-step p99 {worst:.3f} ms",
        )
    )
    t6 = t["table6"]["bsmslnn"]
    t7 = t["table7"].get("bsmslnn_depth", {})
    comp = comparison_cells(result)
    trained = training_depths(result)
    cells = [k for k in result["depth_cells"] if k not in comp.values()]
    for mode, what in (("alpha1", "alpha = 1"), ("corrected", "with correction")):
        for k in cells:
            base = comp.get(k.split("@")[0], "")
            at = _depths_of(base)
            ref = _rm(t6.get(base, {}).get(mode))
            v6 = _rm(t6.get(k, {}).get(mode))
            out.append(
                _claim(
                    f"t6_degrades_{mode}_{k}",
                    f"Table 6 {k} ({what}): the model trained at {trained} is worse here "
                    f"than at {at}",
                    v6 > ref,
                    f"{v6:.2f} m vs {ref:.2f} m at {at}",
                )
            )
        for k in cells:
            v6 = _rm(t6.get(k, {}).get(mode))
            v7 = _rm(t7.get(k, {}).get(mode))
            out.append(
                _claim(
                    f"t7_better_{mode}_{k}",
                    f"Table 7 {k} ({what}): depth-aware multi-depth training beats Table 6",
                    v7 < v6,
                    f"{v7:.2f} vs {v6:.2f} m",
                )
            )
    return out


def _residual_claims(result: dict[str, Any]) -> list[dict[str, Any]]:
    """What the residual form is for (our claims, not the paper's): beating dead reckoning."""
    t = result["tables"]
    if not all(m in t["table3"] for m in RESIDUAL):
        return []
    out: list[dict[str, Any]] = []
    cells: dict[str, tuple[str, str, str]] = {}  # cell -> (table, row key, mode key)
    for sc in result["scenarios"]:
        cells[sc] = ("table3", sc, "")
    for k in result["depth_cells"]:
        cells[k] = ("table6", k, "alpha1")

    def alpha1(model: str, cell: str) -> float:
        table, key, mode = cells[cell]
        if table == "table3":
            return _rm(t["table3"][model].get(key))
        dr_or_model = t["table6"].get(model, {}).get(key, {})
        return _rm(dr_or_model.get(mode))

    for cell in cells:
        if cells[cell][0] == "table6" and cell in comparison_cells(result).values():
            continue  # the comparison cells are Table 3's
        for m in RESIDUAL:
            if cells[cell][0] == "table6" and m != "bsmslnn_residual":
                continue  # only BSsMSLNN is run at the other depths
            a, dr = alpha1(m, cell), alpha1("dead_reckoning", cell)
            if cells[cell][0] == "table6":
                dr = _rm(t["table6"].get("dead_reckoning", {}).get(cell, {}).get("alpha1"))
            out.append(
                {
                    "id": f"res_beats_dr_{m}_{cell}",
                    "claim": f"{cell}: {NAMES[m]} beats dead reckoning at alpha = 1",
                    "paper": None,
                    "ours": a < dr,
                    "detail": f"{a:.2f} vs {dr:.2f} m",
                }
            )
    for sc in result["scenarios"]:
        vals = {m: _rm(t["table3"][m].get(sc)) for m in RESIDUAL}
        best = min(vals, key=lambda m: vals[m])
        out.append(
            {
                "id": f"res_best_is_bsmslnn_{sc}",
                "claim": f"{sc}: the residual BSsMSLNN is the best residual model (alpha = 1)",
                "paper": None,
                "ours": best == "bsmslnn_residual",
                "detail": ", ".join(f"{NAMES[m]} {v:.2f}" for m, v in vals.items()),
            }
        )
        imp = t["improvements"]
        ours_b = _rm(imp["bsmslnn_residual"]["adaptive+gating+latency"].get(sc))
        ours_dr = _rm(imp["dead_reckoning"]["adaptive+gating+latency"].get(sc))
        out.append(
            {
                "id": f"res_ours_beats_dr_{sc}",
                "claim": f"{sc}: ours with the residual BSsMSLNN beats ours with dead reckoning",
                "paper": None,
                "ours": ours_b < ours_dr,
                "detail": f"{ours_b:.2f} vs {ours_dr:.2f} m (adaptive + gating + latency)",
            }
        )
    return out


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------
def _figure(width: float, height: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=90)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    return path.name


def _track_plot(
    path: Path, traj: Trajectory, tracks: dict[str, np.ndarray], title: str, fixes: bool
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
    panels: list[tuple[str, dict[str, list[np.ndarray]]]],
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


def _depth_plot(path: Path, result: dict[str, Any]) -> str:
    t = result["tables"]
    cells = result["depth_cells"]
    rows = [("bsmslnn", t["table6"]["bsmslnn"])]
    for k in ("bsmslnn_depth", "bsmslnn_multi"):
        if k in t["table7"]:
            rows.append((k, t["table7"][k]))
    fig = _figure(7.5, 3.8)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(rows)
    x = np.arange(len(cells))
    for i, (label, row) in enumerate(rows):
        vals = [_rm(row.get(c, {}).get("corrected")) for c in cells]
        name = (
            f"BSsMSLNN trained at {training_depths(result)}" if label == "bsmslnn" else NAMES[label]
        )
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
    result: dict[str, Any],
    test_tables: dict[str, list[Trajectory]],
    positions: dict[str, dict[str, dict[str, list[np.ndarray]]]],
) -> list[str]:
    """Trajectory plots (like the paper's Figures 4-7), error box plots (Figures 8-9) and the
    depth-study bars, as PNGs in ``report``; returns the file names."""
    files: list[str] = []
    for sc in result["scenarios"]:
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
    for sc in result["scenarios"]:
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
    for sc in result["scenarios"]:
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
    files.append(_depth_plot(report / "fig_depth.png", result))
    return files


# --------------------------------------------------------------------------------------------
# Markdown
# --------------------------------------------------------------------------------------------
def _f(v: Any, nd: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{float(v):.{nd}f}"


def _cell(c: dict[str, Any] | None) -> str:
    if not c:
        return "n/a"
    return f"{_f(c['rmse_m'])} / {_f(c['r2'], 3)}"


def _bcell(result: dict[str, Any], cell: str, c: dict[str, Any] | None) -> str:
    """RMSE / R^2 and, where the report has a bound, x its RMSE in that cell."""
    return _cell(c) + (ratio_text(result, cell, c["rmse_m"]) if c else "")


def _paper(p: Any) -> str:
    if p is None:
        return ""
    return f"{p[0]:.2f} / {p[1]:.3f}"


#: Row names of the outage study, in words.
OUTAGE_ROWS: dict[str, str] = {
    "dead_reckoning": "dead reckoning (as today: a lost step does not move)",
    "constant_velocity_hold": "constant body velocity (the last DVL sample held)",
    "outage_bridge": "learned outage velocity (models/outage.py) + dead reckoning",
}


def _outage_section(w: Callable[[str], None], table: Mapping[str, Any] | None) -> None:
    """The outage study's section (:mod:`companion.research.outages`); nothing without one."""
    if not table:
        return
    w("## Through DVL outages: error at the outage's end, pure propagation, m")
    w("")
    if "error" in table:
        w(f"The outage velocity model could not be fitted: {table['error']}.")
        w("")
        return
    rows = table.get("rows")
    if not rows:
        w(
            f"No test trajectory loses the DVL for {table.get('min_outage_s', 10):g} s or "
            "more: nothing to show "
            "(`companion simulate --preset paper-outages` writes the same data set with "
            "20-60 s outages). The outage velocity model was fitted all the same and is "
            "written beside the trained models (`outage_bridge.npz`)."
        )
        w("")
        return
    bins = [k for k in next(iter(rows.values())) if k != "all"] + ["all"]
    w("| propagation | " + " | ".join(f"{b} s" if b != "all" else "all" for b in bins) + " |")
    w("|---|" + "---|" * len(bins))
    for name, cells in rows.items():
        label = OUTAGE_ROWS.get(name)
        if label is None and name.startswith("outage_bridge:"):
            inner = name.split(":", 1)[1]
            label = f"learned outage velocity + {NAMES.get(inner, inner)}"
        vals = []
        for b in bins:
            c = cells[b]
            if not c["outages"]:
                vals.append("")
                continue
            ratio = c.get("vs_dead_reckoning")
            r = f" (x{ratio:.2f})" if ratio is not None and name != "dead_reckoning" else ""
            vals.append(f"{c['mean_error_m']:.2f}{r} [{c['outages']}]")
        w(f"| {label or name} | " + " | ".join(vals) + " |")
    w("")
    fit = table.get("fit", {})
    w(
        "Mean error at the last row of each DVL outage of at least "
        f"{table.get('min_outage_s', 10):g} s in the test trajectories, starting from the "
        "reference at the last row before it and propagating with the increments alone; in "
        "brackets the number of outages, in parentheses the ratio to dead reckoning. The "
        "outage velocity model was fitted on the training trajectories' DVL alone "
        f"({fit.get('outage_ends', '?')} synthetic outage ends); the estimator table's "
        "`outage_bridge` rows run it inside the fusion engine, the EKF and the fixed-lag "
        "smoother."
    )
    w("")


def _variance_section(w: Callable[[str], None], table: Mapping[str, Any] | None) -> None:
    """The predictive-variance calibration (:mod:`companion.research.variance`)."""
    if not table:
        return
    from companion.research.variance import HONEST_WITHIN

    w("## Predictive variance against the windowed drift (coverage at 1 / 2 / 3 sigma)")
    w("")
    wins = [k for k in next(iter(table.values()))["test_raw"]]
    w("| model | scale | " + " | ".join(f"{x} s as given | {x} s scaled" for x in wins) + " |")
    w("|---|---|" + "---|---|" * len(wins))

    def cov(c: Mapping[str, Any] | None) -> str:
        if not c or not c.get("windows"):
            return ""
        return " / ".join(f"{100 * x:.0f}" for x in c["within"]) + f" ({c['windows']})"

    for name, row in table.items():
        k = row.get("scale")
        cells = []
        for x in wins:
            cells.append(cov(row["test_raw"].get(x)))
            cells.append(cov((row.get("test") or {}).get(x)))
        label = NAMES.get(name, name)
        w(f"| {label} | {'' if k is None else f'x{k:.3g}'} | " + " | ".join(cells) + " |")
    w("")
    h = " / ".join(f"{100 * x:.1f}" for x in HONEST_WITHIN)
    w(
        "Per window of pure propagation on the model-comparison test trajectories: the share "
        "of per-axis errors within 1 / 2 / 3 of the model's claimed sigma (honest: "
        f"{h} %; in brackets the windows), with the variance as the model gives it and "
        "times the scale that makes the mean z^2 equal 1 on held-out training trajectories "
        "(those the model was not fitted on). The hybrid EKF's learned Q weighs the variance "
        "by its own factor, chosen on the same held-out trajectories for the lowest RMSE."
    )
    w("")


def write_markdown(report: Path, result: dict[str, Any]) -> Path:
    """Write ``report/report.md`` from the run's result dict; returns its path."""
    t = result["tables"]
    paper = result["paper"]
    scen = result["scenarios"]
    m = result["machine"]
    d = result["dataset"]
    c = result["config"]
    st = result["stages"]
    lines: list[str] = []
    w = lines.append
    w(
        f"# Evaluation report: {d.get('preset') or 'custom'} data set{' (small)' if d.get('small') else ''}"
    )
    w("")
    w(data_origin_text(d))
    w("")
    lines += summary_lines(result)
    w("## Run")
    w("")
    w(f"- Date (UTC): {result['created_utc']}")
    w(
        f"- Machine: {m.get('cpu')}, {m.get('cpu_count')} cores, {m.get('platform')}; "
        f"load average at start {m.get('loadavg_start')}, at end {m.get('loadavg_end')} "
        "(the machine is shared: other jobs ran at the same time)"
    )
    w(
        f"- Wall time: **{st['total_s']:.0f} s** ("
        + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in st.items() if k != "total_s")
        + f"), {c['workers']} worker process(es)"
    )
    if result.get("command"):
        w(f"- Command: `{result['command']}`")
    w(
        f"- Data: {d['trajectories']} trajectories; model comparison: "
        f"{len(d['train_comparison'])} train ({d['rows_train_comparison']} rows) / "
        f"{len(d['test_comparison'])} test ({d['rows_test_comparison']} rows); depth study test: "
        f"{len(d['test_depth_study'])} ({d['rows_test_depth_study']} rows); multi-depth training: "
        f"{len(d['train_multi_depth'])} trajectories ({d['rows_train_multi_depth']} rows). "
        f"Test: {', '.join(d['test_comparison'] + d['test_depth_study'])}."
    )
    tr = c["train"]
    w("")
    w("## Protocol")
    w("")
    w(
        f"- Split: the manifest's trajectory-level train/test split. K = {tr['folds']} folds over "
        f"training trajectory names (seed {tr['seed']}); fold 0 is the selection fold."
    )
    w(
        f"- DNN/LSTM: Adam lr {tr['lr']}, batch {tr['batch_size']}, at most {tr['max_epochs']} "
        f"epochs, early stopping (patience {tr['patience']}) on fold 0; fitted on folds 1..K-1. "
        f"BSsMSLNN: at most {tr['bsmslnn_max_iter']} iterations, stop at relative ELBO change "
        f"< {tr['bsmslnn_tol']:g}, fitted on "
        + ("folds 1..K-1" if c["protocol"] == "holdout" else "all training trajectories")
        + f" (rows without reference enter as unlabelled, weight {tr['lambda_u']}). Inputs and "
        "targets standardised with the fitted rows only."
    )
    if c["protocol"] == "holdout":
        w(
            "- Fusion weights (protocol `holdout`): alpha/beta, and our adaptive weight's noise "
            "scales, by differential evolution on the mean validation RMSE over K folds of the "
            "training trajectories the model was *not* fitted on (fold 0, the selection fold; "
            "K = min(K, their number)); dead reckoning, which learns nothing, over K folds of all "
            "training trajectories. Why not all training trajectories with the one model: "
            "in-sample increments drift less than out-of-sample ones, so alpha comes out too "
            "high (the *generalisation* table below shows the gap)."
        )
    else:
        w(
            "- Fusion weights (protocol `kfold`): differential evolution on the mean validation "
            "RMSE over K folds of all training trajectories, each fold scored with a model "
            "trained without it (K models per kind)."
        )
    w(
        f"- EKF: noise tuned by differential evolution on the same K folds "
        f"(popsize {c['ekf_popsize']}, {c['ekf_maxiter']} generations, "
        f"{result['ekf']['n_evals']} evaluations)."
    )
    w(
        "- Test trajectories enter only the scoring. Audit of what each step received "
        "(`audit` in report.json) is checked: no test name reached a training, early-stopping, "
        "calibration or tuning step."
    )
    w(
        "- Metrics: RMSE = sqrt(mean of squared 2-D position error) in metres, and R^2 = "
        "1 - SS_res/SS_tot on local metric coordinates (north, east; origin = track start), both "
        "pooled over the test trajectories of a cell (SS_tot of each trajectory about its own "
        "mean). Per-trajectory values are in report.json."
    )
    w("")
    w("## Table 3: propagation only (alpha = 1), RMSE m / R^2")
    w("")
    w("| model | " + " | ".join(f"{sc} ours | {sc} paper" for sc in scen) + " | pooled ours |")
    w("|---|" + "---|---|" * len(scen) + "---|")
    for mdl in ("dnn", "lstm", "bsmslnn", *RESIDUAL, "dead_reckoning"):
        if mdl not in t["table3"]:
            continue
        row = [NAMES[mdl]]
        for sc in scen:
            row.append(_cell(t["table3"][mdl].get(sc)))
            row.append(_paper(paper["table3"].get(mdl, {}).get(sc)) or "(not in paper)")
        row.append(_cell(t["table3"][mdl].get("all")))
        w("| " + " | ".join(row) + " |")
    w("")
    w("## Table 4: with USBL + sonar correction, RMSE m / R^2")
    w("")
    w(
        "| model | alpha | beta | "
        + " | ".join(f"{sc} ours | {sc} x bound | {sc} paper" for sc in scen)
        + " | pooled ours | pooled x bound |"
    )
    w("|---|---|---|" + "---|---|---|" * len(scen) + "---|---|")
    table4_rows = (
        "raw_usbl", "ekf_on_arrival", "ekf", "gtsam_fixed_lag", "dead_reckoning", "dnn", "lstm",
        "bsmslnn", *RESIDUAL, "smoother",
    )  # fmt: skip
    for mdl in table4_rows:
        if mdl not in t["table4"]:
            continue
        cal = result["calibration"].get(mdl, {}).get("algorithm1")
        row = [NAMES[mdl], _f(cal["alpha"], 3) if cal else "", _f(cal["beta"], 3) if cal else ""]
        for sc in [*scen, "all"]:
            c4 = t["table4"][mdl].get(sc)
            row.append(_cell(c4))
            r = bound_ratio(result, sc, c4["rmse_m"] if c4 else None)
            row.append("" if r is None else f"x{r:.2f}")
            if sc != "all":
                key = "svin2" if mdl == "gtsam_fixed_lag" else mdl
                row.append(_paper(paper["table4"].get(key, {}).get(sc)) or "(not in paper)")
        w("| " + " | ".join(row) + " |")
    w("")
    w(
        "x bound: the row's RMSE over the post-mission smoother's in the same cell (x1.00 is "
        "the bound itself; below 1, an online estimator did better than the bound in that cell, "
        "which says the bound's noise model limits it, not that the data allow less). The "
        "paper's SVIn2 numbers stand beside "
        "our optimisation row: SVIn2 needs a stereo camera and sonar imagery, which this "
        "vehicle class (and our simulator) does not have, so it cannot run; the GTSAM fixed-lag "
        "smoother is the optimisation-based estimator over the sensors we have. beta only "
        "matters at the rare steps where a USBL and a sonar fix arrive together, so its fitted "
        "value is poorly determined."
    )
    w("")
    w("## Table 5: inference time per INS step (this run, this machine, one thread)")
    w("")
    w(
        "| model | model step mean ms | model step p99 ms | engine step mean ms | "
        "engine step p99 ms | paper mean ms |"
    )
    w("|---|---|---|---|---|---|")
    for mdl in (
        "dead_reckoning", "dnn", "lstm", "bsmslnn", *RESIDUAL, "bsmslnn_depth",
        "bsmslnn_residual_depth",
    ):  # fmt: skip
        r = t["table5"].get(mdl)
        if not r:
            continue
        pm = paper["table5_mean_ms"].get(mdl)
        w(
            f"| {NAMES[mdl]} | {_f(r['stepper']['mean_ms'], 4)} | {_f(r['stepper']['p99_ms'], 4)} | "
            f"{_f(r['engine']['mean_ms'], 4)} | {_f(r['engine']['p99_ms'], 4)} | "
            f"{_f(pm) if pm is not None else ''} |"
        )
    e = t["table5"]["ekf"]
    w(f"| EKF (whole-run mean) | | | {_f(e['whole_run_mean_ms'], 4)} | n/a | |")
    w("")
    w(
        f"Model step: `stepper().step(x, dt_s)` on {t['table5']['dnn']['steps']} consecutive rows of "
        f"test trajectory {t['table5']['dnn']['trajectory']}; engine step: `FusionEngine.step` plus "
        "the `fix` calls of that step (Algorithm 1). Budget: 50 ms per step."
    )
    cells = result["depth_cells"]
    w("")
    at = training_depths(result)
    w(f"## Table 6: BSsMSLNN trained at {at}, tested at other depths, RMSE m / R^2")
    w("")
    if not d.get("depth_study", True):
        w(
            "This data set has no depth-study test trajectories, so Tables 6 and 7 hold only the "
            "model-comparison cells, and the multi-depth models of Table 7 were not trained "
            "(nothing would have scored them)."
        )
        w("")
    w("| model | fusion | " + " | ".join(cells) + " |")
    w("|---|---|" + "---|" * len(cells))
    for key in ("bsmslnn", "bsmslnn_residual", "dead_reckoning"):
        if key not in t["table6"]:
            continue
        for mode in ("corrected", "alpha1"):
            row = t["table6"][key]
            w(
                f"| {NAMES[key]} ({at}) | {'Algorithm 1' if mode == 'corrected' else 'alpha = 1'} | "
                + " | ".join(_bcell(result, k, row.get(k, {}).get(mode)) for k in cells)
                + " |"
            )
    ekf_row = t["table6"]["ekf"]
    w(
        f"| EKF (tuned at {at}) | EKF | "
        + " | ".join(
            _bcell(result, k, ekf_row.get(k, {}).get("corrected"))
            if k in ekf_row
            else "see Table 4"
            for k in cells
        )
        + " |"
    )
    w("")
    w(
        f"Paper, Table 6: RMSE {' / '.join(str(v) for v in paper['table6_rmse_m'])} m "
        "(four depth/scenario cells; their order is not given in our summary of the paper). "
        "The alpha = 1 rows isolate the model; the corrected rows also reflect how good the "
        "fixes are at each depth (see the fix-quality table: near the surface they are worse)."
    )
    w("")
    w("## Table 7: depth as input and multi-depth training, RMSE m / R^2")
    w("")
    if not t["table7"]:
        w("No rows: the multi-depth models were not trained (no depth-study trajectories).")
        w("")
    else:
        w("| model | fusion | " + " | ".join(cells) + " |")
        w("|---|---|" + "---|" * len(cells))
    for k in ("bsmslnn_depth", "bsmslnn_multi", "bsmslnn_residual_depth"):
        if k not in t["table7"]:
            continue
        for mode in ("corrected", "alpha1"):
            row = t["table7"][k]
            w(
                f"| {NAMES[k]} | {'Algorithm 1' if mode == 'corrected' else 'alpha = 1'} | "
                + " | ".join(_bcell(result, c2, row.get(c2, {}).get(mode)) for c2 in cells)
                + " |"
            )
    w("")
    w(
        f"Paper, Table 7: RMSE {' / '.join(str(v) for v in paper['table7_rmse_m'])} m. The control "
        "row (same multi-depth training, no depth input) separates the effect of the depth input "
        "from that of more diverse training data."
    )
    w("")
    drift = t.get("drift")
    if drift:
        hz = drift["horizons_s"]
        w("## Drift: error after pure propagation (alpha = 1), RMS over test trajectories, m")
        w("")
        if drift.get("horizons_note"):
            w(f"Horizons: {drift['horizons_note']}.")
            w("")
        if not hz:
            w("No test trajectory lasts a second: there is no drift to read.")
            w("")
        w("| model | " + " | ".join(f"{sc} {h:g} s" for sc in scen for h in hz) + " |")
        w("|---|" + "---|" * (len(scen) * len(hz)))
        for mdl in ("dead_reckoning", "dnn", "lstm", "bsmslnn", *RESIDUAL):
            if mdl not in drift:
                continue
            vals = []
            for sc in scen:
                for h in hz:
                    c = drift[mdl].get(sc, {}).get(f"{h:g}", {})
                    v = c.get("rms_error_m")
                    vals.append(f"{v:.2f} ({c.get('trajectories', 0)})" if v is not None else "")
            w(f"| {NAMES[mdl]} | " + " | ".join(vals) + " |")
        w("")
        w(
            "From the reference start position, the model's increments alone; in brackets the "
            "number of test trajectories long enough. The residual models are dead reckoning's "
            "geometry plus a learned body-frame correction trained on drift (docs/bsmslnn.md)."
        )
        w("")
    _outage_section(w, t.get("outages"))
    _variance_section(w, t.get("variance"))
    w("## Our improvements beside the faithful version (same models, same split), RMSE m")
    w("")
    w(
        "`algorithm1` is the paper's blend with the fitted alpha/beta; `+latency`: fixes blended "
        "at their validity time and the steps since re-propagated; `adaptive`: per-axis "
        "Kalman-like alpha_t from the accumulated prediction variance against the fix variance, "
        "inverse-variance USBL/sonar blend, noise scales fitted by `fit_adaptive` on the same "
        "folds; `+gating`: chi-square innovation gate (0.999)."
    )
    w("")
    variants = list(next(iter(t["improvements"].values())))
    w("| model | " + " | ".join(variants) + " |")
    w("|---|" + "---|" * len(variants))
    for mdl, rows in t["improvements"].items():
        for sc in [*scen, "all"]:
            w(
                f"| {NAMES[mdl]} {sc} | "
                + " | ".join(
                    _f(rows[v][sc]["rmse_m"]) + ratio_text(result, sc, rows[v][sc]["rmse_m"])
                    for v in variants
                )
                + " |"
            )
    for sc in scen:
        w(
            f"| EKF {sc} | {_cell(t['table4']['ekf'].get(sc))} (RMSE / R^2) |"
            + " |" * (len(variants) - 1)
        )
    w("")
    w(
        "In brackets: x the post-mission smoother's RMSE in the same cell (the bound; Tables 6 "
        "and 7 likewise)."
    )
    w("")
    lines += estimator_markdown(result, NAMES)
    w("## The paper's orderings on our data")
    w("")
    w("| claim (holds in the paper) | ours | numbers |")
    w("|---|---|---|")
    for o in result["orderings"]:
        mark = "yes" if o["ours"] else "**no**"
        w(f"| {o['claim']} | {mark} | {o['detail']} |")
    n_yes = sum(1 for o in result["orderings"] if o["ours"])
    w("")
    w(f"{n_yes} of {len(result['orderings'])} claims reproduced.")
    w("")
    w("## Calibration and training details")
    w("")
    w(
        "| model | method | fitted | trajectories | CV RMSE m | CV RMSE at alpha = 1 | fold scores m |"
    )
    w("|---|---|---|---|---|---|---|")
    for mdl, methods in result["calibration"].items():
        for meth, cal in methods.items():
            o = cal["options"]
            if meth == "algorithm1":
                fitted = f"alpha {_f(cal['alpha'], 3)}, beta {_f(cal['beta'], 3)}"
            else:
                fitted = f"process x{o['process_noise_scale']:.3g}, sonar var x{o['sonar_var_scale']:.3g}"
            n_traj = len({n for f in cal["folds"] for n in f["validation"]})
            w(
                f"| {NAMES.get(mdl, mdl)} | {meth} | {fitted} | {n_traj} | "
                f"{_f(cal['mean_val_rmse_m'])} | {_f(cal['propagation_only_val_rmse_m'])} | "
                + ", ".join(_f(v) for v in cal["fold_scores_m"])
                + " |"
            )
    w("")
    w(
        "| model | trajectories fitted | seconds | stop | increment RMSE m/step on fitted rows | "
        "on held-out training rows |"
    )
    w("|---|---|---|---|---|---|")
    for mdl, info in result["training"].items():
        if not info.get("fit_trajectories"):
            g = result["generalisation"].get(mdl, {})
            held = _f(g.get("held_out_increment_rmse_m_per_step"), 4)
            w(f"| {NAMES.get(mdl, mdl)} | (nothing to fit) | | | | {held} (all training) |")
            continue
        if "epochs_run" in info:
            stop = f"{info['epochs_run']} epochs, best {info['best_epoch']}" + (
                ", early stop" if info["stopped_early"] else ", epoch cap"
            )
        else:
            stop = f"{info.get('iterations')} iterations, {stop_reason(info, tr)}, " + (
                f"{info.get('experts')} experts"
            )
        g = result["generalisation"].get(mdl, {})
        w(
            f"| {NAMES.get(mdl, mdl)} | {info['fit_trajectories']} | {_f(info['seconds'], 0)} | "
            f"{stop} | {_f(g.get('fit_increment_rmse_m_per_step'), 4)} | "
            f"{_f(g.get('held_out_increment_rmse_m_per_step'), 4)} |"
        )
    ekf = result["ekf"]
    w("")
    w(
        f"EKF tuning: CV RMSE {_f(ekf['mean_val_rmse_m'])} m (folds "
        + ", ".join(_f(v) for v in ekf["fold_scores_m"])
        + f"), {ekf['seconds']:.0f} s; parameters: "
        + ", ".join(
            f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in ekf["params"].items()
        )
    )
    fq = result.get("fix_quality", {})
    if fq:
        w("")
        w("## Fix quality on the test trajectories (error at the arrival step vs the reference)")
        w("")
        w(
            "| cell | USBL fixes | median m | p90 m | share > 3 m | SONAR fixes | median m | "
            "p90 m | share > 3 m |"
        )
        w("|---|---|---|---|---|---|---|---|---|")
        for cellname, q in fq.items():
            parts = [cellname]
            for kind in ("usbl", "sonar"):
                k = q.get(kind, {})
                parts += [
                    str(k.get("fixes", 0)),
                    _f(k.get("error_median_m")),
                    _f(k.get("error_p90_m")),
                    _f(k.get("share_over_3m"), 3),
                ]
            w("| " + " | ".join(parts) + " |")
        w("")
        w(
            "Algorithm 1 blends every fix with the same weight, outliers included; the gated "
            "variants above refuse fixes whose innovation fails a chi-square test."
        )
    if result.get("figures"):
        w("")
        w("## Figures")
        w("")
        for f in result["figures"]:
            w(f"![{f}]({f})")
            w("")
    notes = result.get("notes")
    if notes:
        w("## Notes")
        w("")
        for n in notes:
            w(f"- {n}")
        w("")
    path = report / "report.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
