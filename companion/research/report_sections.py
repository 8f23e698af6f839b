"""The report's sections, one renderer each: ``section(result) -> markdown lines``.

Each reads the typed :class:`~companion.research.result.EvaluationResult` (no string keys
above the leaves other modules own) and computes nothing: the numbers are the stages', the
words :mod:`companion.research.report_text`'s. :mod:`companion.research.report` lists them in
their order; the estimator sections are in :mod:`companion.research.report_estimators`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

from companion.research.labels import FAITHFUL, RESIDUAL, SERVICE_TWINS
from companion.research.report_text import (
    LEARNED,
    NAMES,
    bound_cell_text,
    bound_ratio,
    cell_text,
    data_origin_text,
    estimator_name,
    f,
    paper_text,
    ratio_text,
    rm,
    stop_reason,
    training_depths,
)
from companion.research.result import EvaluationResult
from companion.research.variance import HONEST_WITHIN

Lines = list[str]


def _trained_at(r: EvaluationResult) -> str:
    return training_depths(r.dataset.train_comparison_depths_m, r.comparison_cells)


def header_section(r: EvaluationResult) -> Lines:
    """The title and where the data came from."""
    d = r.dataset
    return [
        f"# Evaluation report: {d.preset or 'custom'} data set{' (small)' if d.small else ''}",
        "",
        data_origin_text(d.simulated),
        "",
    ]


def summary_section(r: EvaluationResult) -> Lines:
    """The report's opening summary: which engine to run and the headline numbers."""
    # The study rows that ``companion run`` can run -> its ``engine.estimator`` value.
    runnable_rows = {row: name for name, row in SERVICE_TWINS.items()}
    est = r.tables.estimators
    out: Lines = ["## Summary", ""]
    w = out.append
    if est and est.get("best_online"):
        rows, cell = est["rows"], est.get("best_cell", "all")

        def line(name: str) -> str:
            row = rows[name][cell]
            k = row.get("consistency", {})
            nees = k.get("mean_nees")
            return (
                f"RMSE {row['rmse_m']:.2f} m"
                + (f" (x{row['bound_ratio']:.2f} the bound)" if "bound_ratio" in row else "")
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
                fl = files[pick]
                keys = ", ".join(
                    f'`{k} = "{fl[k]}"`'
                    for k in ("model", "ekf_params", "smoother_params")
                    if k in fl
                )
                engine = f'`estimator = "{fl["estimator"]}"`, {keys}'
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
                    for c, row in rows["rts_smoother"].items()
                    if row["rmse_m"] < rows["smoother"][c]["rmse_m"]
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
    t3 = r.tables.propagation
    learned = [(m, rm(t3[m].get("all"))) for m in (*LEARNED, *RESIDUAL) if m in t3]
    if learned and "dead_reckoning" in t3:
        m, v = min(learned, key=lambda p: p[1] if math.isfinite(p[1]) else math.inf)
        w(
            f"- Propagation alone (alpha = 1, pooled): best learned model {NAMES[m]} "
            f"{v:.2f} m against dead reckoning {rm(t3['dead_reckoning'].get('all')):.2f} m."
        )
    o = r.orderings
    if o:
        w(
            f"- The paper's orderings: {sum(1 for x in o if x.ours)} of {len(o)} reproduced "
            "on this data set."
        )
    d = r.dataset
    w(
        f"- Data: {d.trajectories} trajectories"
        + (", simulated" if d.simulated else ", recorded")
        + (" (the small preset: numbers are a smoke test, not a result)" if d.small else "")
        + ("" if d.depth_study else "; no depth study (Tables 6 and 7 cut short)")
        + "."
    )
    w("")
    return out


def run_section(r: EvaluationResult) -> Lines:
    """When, where, how long, and which trajectories."""
    m, d, st = r.machine, r.dataset, r.stage_seconds

    def avg(v: tuple[float, ...] | None) -> list[float] | None:
        return None if v is None else list(v)

    out: Lines = ["## Run", "", f"- Date (UTC): {r.created_utc}"]
    w = out.append
    w(
        f"- Machine: {m.cpu}, {m.cpu_count} cores, {m.platform}; "
        f"load average at start {avg(m.loadavg_start)}, at end {avg(m.loadavg_end)} "
        "(the machine is shared: other jobs ran at the same time)"
    )
    w(
        f"- Wall time: **{st['total_s']:.0f} s** ("
        + ", ".join(f"{k[:-2]} {v:.0f} s" for k, v in st.items() if k != "total_s")
        + f"), {r.config.workers} worker process(es)"
    )
    if r.command:
        w(f"- Command: `{r.command}`")
    if r.reuse:
        u = r.reuse
        w(
            f"- Cache ({u['dir']}): {len(u['jobs_reused'])} of {u['jobs']} training/tuning jobs "
            f"and {len(u['calibrations_reused'])} of {u['calibrations']} calibrations"
            + (", the test scoring" if u.get("scoring_reused") else "")
            + (" and the estimator rows" if u.get("estimators_reused") else "")
            + " reused "
            "from an earlier run with the same data, settings and code"
            + ("" if u["enabled"] else " (--no-cache: computed afresh)")
            + (f": {', '.join(u['jobs_reused'])}" if u["jobs_reused"] else "")
        )
    w(
        f"- Data: {d.trajectories} trajectories; model comparison: "
        f"{len(d.train_comparison)} train ({d.rows_train_comparison} rows) / "
        f"{len(d.test_comparison)} test ({d.rows_test_comparison} rows); depth study test: "
        f"{len(d.test_depth_study)} ({d.rows_test_depth_study} rows); multi-depth training: "
        f"{len(d.train_multi_depth)} trajectories ({d.rows_train_multi_depth} rows). "
        f"Test: {', '.join((*d.test_comparison, *d.test_depth_study))}."
    )
    w("")
    return out


def protocol_section(r: EvaluationResult) -> Lines:
    """The split, the training and selection settings, and the metrics."""
    c, tr = r.config, r.config.train
    out: Lines = ["## Protocol", ""]
    w = out.append
    w(
        f"- Split: the manifest's trajectory-level train/test split. K = {tr.folds} folds over "
        f"training trajectory names (seed {tr.seed}); fold 0 is the selection fold."
    )
    w(
        f"- DNN/LSTM: Adam lr {tr.lr}, batch {tr.batch_size}, at most {tr.max_epochs} "
        f"epochs, early stopping (patience {tr.patience}) on fold 0; fitted on folds 1..K-1. "
        f"BSsMSLNN: at most {tr.bsmslnn_max_iter} iterations, stop at relative ELBO change "
        f"< {tr.bsmslnn_tol:g}, fitted on "
        + ("folds 1..K-1" if c.protocol == "holdout" else "all training trajectories")
        + f" (rows without reference enter as unlabelled, weight {tr.lambda_u}). Inputs and "
        "targets standardised with the fitted rows only."
    )
    if c.protocol == "holdout":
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
        f"(popsize {c.ekf_popsize}, {c.ekf_maxiter} generations, "
        f"{r.ekf.n_evals} evaluations)."
    )
    if c.labels == "smoother":
        infos = r.labels.get("sessions", {})
        sig = sorted(v["median_sigma_m"] for v in infos.values())
        w(
            "- Labels: **smoother labels**. No training step read a reference: every training "
            "session's targets are its own post-mission smoother track (`companion smooth` of "
            "that session alone, dead reckoning + its USBL/sonar fixes), each step weighted by "
            f"the inverse of the smoother's variance at its two ends ({len(infos)} sessions, "
            + (f"median 1-sigma {sig[len(sig) // 2]:.2f} m" if sig else "no sigma")
            + "). Early stopping, the fusion weights and the EKF's noise are fitted against "
            "those labels too; test sessions are never smoothed for training and are scored "
            "against their reference (`labels` in report.json lists each step's labels)."
        )
    else:
        w("- Labels: each training session's reference (RTK) track.")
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
    return out


def table3_section(r: EvaluationResult) -> Lines:
    """Table 3: propagation only, ours beside the paper's."""
    scen, t3, paper = r.scenarios, r.tables.propagation, r.paper
    out: Lines = ["## Table 3: propagation only (alpha = 1), RMSE m / R^2", ""]
    w = out.append
    w("| model | " + " | ".join(f"{sc} ours | {sc} paper" for sc in scen) + " | pooled ours |")
    w("|---|" + "---|---|" * len(scen) + "---|")
    for mdl in (*FAITHFUL, *RESIDUAL, "dead_reckoning"):
        if mdl not in t3:
            continue
        row = [NAMES[mdl]]
        for sc in scen:
            row.append(cell_text(t3[mdl].get(sc)))
            row.append(paper_text(paper["table3"].get(mdl, {}).get(sc)) or "(not in paper)")
        row.append(cell_text(t3[mdl].get("all")))
        w("| " + " | ".join(row) + " |")
    w("")
    return out


def table4_section(r: EvaluationResult) -> Lines:
    """Table 4: with correction, every row's fitted weights and its distance to the bound."""
    scen, t4, paper, est = r.scenarios, r.tables.corrected, r.paper, r.tables.estimators
    out: Lines = ["## Table 4: with USBL + sonar correction, RMSE m / R^2", ""]
    w = out.append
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
        if mdl not in t4:
            continue
        cal = r.calibration.get(mdl, {}).get("algorithm1")
        row = [NAMES[mdl], f(cal.alpha, 3) if cal else "", f(cal.beta, 3) if cal else ""]
        for sc in [*scen, "all"]:
            c4 = t4[mdl].get(sc)
            row.append(cell_text(c4))
            ratio = bound_ratio(est, sc, c4["rmse_m"] if c4 else None)
            row.append("" if ratio is None else f"x{ratio:.2f}")
            if sc != "all":
                key = "svin2" if mdl == "gtsam_fixed_lag" else mdl
                row.append(paper_text(paper["table4"].get(key, {}).get(sc)) or "(not in paper)")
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
    return out


def table5_section(r: EvaluationResult) -> Lines:
    """Table 5: inference time per step, this run on this machine."""
    t5, paper = r.tables.timing, r.paper
    out: Lines = [
        "## Table 5: inference time per INS step (this run, this machine, one thread)",
        "",
    ]
    w = out.append
    w(
        "| model | model step mean ms | model step p99 ms | engine step mean ms | "
        "engine step p99 ms | paper mean ms |"
    )
    w("|---|---|---|---|---|---|")
    for mdl in (
        "dead_reckoning", "dnn", "lstm", "bsmslnn", *RESIDUAL, "bsmslnn_depth",
        "bsmslnn_residual_depth",
    ):  # fmt: skip
        row = t5.get(mdl)
        if not row:
            continue
        pm = paper["table5_mean_ms"].get(mdl)
        w(
            f"| {NAMES[mdl]} | {f(row['stepper']['mean_ms'], 4)} | "
            f"{f(row['stepper']['p99_ms'], 4)} | "
            f"{f(row['engine']['mean_ms'], 4)} | {f(row['engine']['p99_ms'], 4)} | "
            f"{f(pm) if pm is not None else ''} |"
        )
    e = t5["ekf"]
    w(f"| EKF (whole-run mean) | | | {f(e['whole_run_mean_ms'], 4)} | n/a | |")
    w("")
    w(
        f"Model step: `stepper().step(x, dt_s)` on {t5['dnn']['steps']} consecutive rows of "
        f"test trajectory {t5['dnn']['trajectory']}; engine step: `FusionEstimator.step` plus "
        "the `fix` calls of that step (Algorithm 1). Budget: 50 ms per step."
    )
    w("")
    return out


def _mode_text(mode: str) -> str:
    return "Algorithm 1" if mode == "corrected" else "alpha = 1"


def table6_section(r: EvaluationResult) -> Lines:
    """Table 6: the comparison-depth models at every depth cell."""
    cells, t6, est, at = r.depth_cells, r.tables.depth_single, r.tables.estimators, _trained_at(r)
    out: Lines = [f"## Table 6: BSsMSLNN trained at {at}, tested at other depths, RMSE m / R^2", ""]
    w = out.append
    if not r.dataset.depth_study:
        w(
            "This data set has no depth-study test trajectories, so Tables 6 and 7 hold only the "
            "model-comparison cells, and the multi-depth models of Table 7 were not trained "
            "(nothing would have scored them)."
        )
        w("")
    w("| model | fusion | " + " | ".join(cells) + " |")
    w("|---|---|" + "---|" * len(cells))
    for key in ("bsmslnn", "bsmslnn_residual", "dead_reckoning"):
        if key not in t6:
            continue
        for mode in ("corrected", "alpha1"):
            row = t6[key]
            w(
                f"| {NAMES[key]} ({at}) | {_mode_text(mode)} | "
                + " | ".join(bound_cell_text(est, k, row.get(k, {}).get(mode)) for k in cells)
                + " |"
            )
    ekf_row = t6["ekf"]
    w(
        f"| EKF (tuned at {at}) | EKF | "
        + " | ".join(
            bound_cell_text(est, k, ekf_row.get(k, {}).get("corrected"))
            if k in ekf_row
            else "see Table 4"
            for k in cells
        )
        + " |"
    )
    w("")
    w(
        f"Paper, Table 6: RMSE {' / '.join(str(v) for v in r.paper['table6_rmse_m'])} m "
        "(four depth/scenario cells; their order is not given in our summary of the paper). "
        "The alpha = 1 rows isolate the model; the corrected rows also reflect how good the "
        "fixes are at each depth (see the fix-quality table: near the surface they are worse)."
    )
    w("")
    return out


def table7_section(r: EvaluationResult) -> Lines:
    """Table 7: depth as input and multi-depth training."""
    cells, t7, est = r.depth_cells, r.tables.depth_multi, r.tables.estimators
    out: Lines = ["## Table 7: depth as input and multi-depth training, RMSE m / R^2", ""]
    w = out.append
    if not t7:
        w("No rows: the multi-depth models were not trained (no depth-study trajectories).")
        w("")
    else:
        w("| model | fusion | " + " | ".join(cells) + " |")
        w("|---|---|" + "---|" * len(cells))
    for k in ("bsmslnn_depth", "bsmslnn_multi", "bsmslnn_residual_depth"):
        if k not in t7:
            continue
        for mode in ("corrected", "alpha1"):
            row = t7[k]
            w(
                f"| {NAMES[k]} | {_mode_text(mode)} | "
                + " | ".join(bound_cell_text(est, c2, row.get(c2, {}).get(mode)) for c2 in cells)
                + " |"
            )
    w("")
    w(
        f"Paper, Table 7: RMSE {' / '.join(str(v) for v in r.paper['table7_rmse_m'])} m. The "
        "control row (same multi-depth training, no depth input) separates the effect of the "
        "depth input from that of more diverse training data."
    )
    w("")
    return out


def drift_section(r: EvaluationResult) -> Lines:
    """The error after pure propagation at fixed horizons."""
    drift, scen = r.tables.drift, r.scenarios
    if not drift:
        return []
    hz = drift["horizons_s"]
    out: Lines = [
        "## Drift: error after pure propagation (alpha = 1), RMS over test trajectories, m",
        "",
    ]
    w = out.append
    if drift.get("horizons_note"):
        w(f"Horizons: {drift['horizons_note']}.")
        w("")
    if not hz:
        w("No test trajectory lasts a second: there is no drift to read.")
        w("")
    w("| model | " + " | ".join(f"{sc} {h:g} s" for sc in scen for h in hz) + " |")
    w("|---|" + "---|" * (len(scen) * len(hz)))
    for mdl in ("dead_reckoning", *FAITHFUL, *RESIDUAL):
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
    return out


#: Row names of the outage study, in words.
OUTAGE_ROWS: dict[str, str] = {
    "dead_reckoning": "dead reckoning (as today: a lost step does not move)",
    "constant_velocity_hold": "constant body velocity (the last DVL sample held)",
    "outage_bridge": "learned outage velocity (models/outage.py) + dead reckoning",
}


def outage_section(r: EvaluationResult) -> Lines:
    """The outage study's section (:mod:`companion.research.outages`); nothing without one."""
    table = r.tables.outages
    if not table:
        return []
    out: Lines = ["## Through DVL outages: error at the outage's end, pure propagation, m", ""]
    w = out.append
    if "error" in table:
        w(f"The outage velocity model could not be fitted: {table['error']}.")
        w("")
        return out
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
        return out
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
            rt = f" (x{ratio:.2f})" if ratio is not None and name != "dead_reckoning" else ""
            vals.append(f"{c['mean_error_m']:.2f}{rt} [{c['outages']}]")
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
        "`outage_bridge` rows run it inside the fusion estimator, the EKF and the fixed-lag "
        "smoother."
    )
    w("")
    return out


def variance_section(r: EvaluationResult) -> Lines:
    """The predictive-variance calibration (:mod:`companion.research.variance`)."""
    table = r.tables.variance
    if not table:
        return []
    out: Lines = [
        "## Predictive variance against the windowed drift (coverage at 1 / 2 / 3 sigma)",
        "",
    ]
    w = out.append
    wins = list(next(iter(table.values()))["test_raw"])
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
    return out


def improvements_section(r: EvaluationResult) -> Lines:
    """Our fusion variants beside the faithful one."""
    scen, t, est = r.scenarios, r.tables, r.tables.estimators
    out: Lines = [
        "## Our improvements beside the faithful version (same models, same split), RMSE m",
        "",
    ]
    w = out.append
    w(
        "`algorithm1` is the paper's blend with the fitted alpha/beta; `+latency`: fixes blended "
        "at their validity time and the steps since re-propagated; `adaptive`: per-axis "
        "Kalman-like alpha_t from the accumulated prediction variance against the fix variance, "
        "inverse-variance USBL/sonar blend, noise scales fitted by `fit_adaptive` on the same "
        "folds; `+gating`: chi-square innovation gate (0.999)."
    )
    w("")
    variants = list(next(iter(t.improvements.values())))
    w("| model | " + " | ".join(variants) + " |")
    w("|---|" + "---|" * len(variants))
    for mdl, rows in t.improvements.items():
        for sc in [*scen, "all"]:
            w(
                f"| {NAMES[mdl]} {sc} | "
                + " | ".join(
                    f(rows[v][sc]["rmse_m"]) + ratio_text(est, sc, rows[v][sc]["rmse_m"])
                    for v in variants
                )
                + " |"
            )
    for sc in scen:
        w(
            f"| EKF {sc} | {cell_text(t.corrected['ekf'].get(sc))} (RMSE / R^2) |"
            + " |" * (len(variants) - 1)
        )
    w("")
    w(
        "In brackets: x the post-mission smoother's RMSE in the same cell (the bound; Tables 6 "
        "and 7 likewise)."
    )
    w("")
    return out


def orderings_section(r: EvaluationResult) -> Lines:
    """The paper's orderings (:mod:`companion.research.orderings`) on our data."""
    out: Lines = [
        "## The paper's orderings on our data",
        "",
        "| claim (holds in the paper) | ours | numbers |",
        "|---|---|---|",
    ]
    for o in r.orderings:
        mark = "yes" if o.ours else "**no**"
        out.append(f"| {o.claim} | {mark} | {o.detail} |")
    n_yes = sum(1 for o in r.orderings if o.ours)
    out += ["", f"{n_yes} of {len(r.orderings)} claims reproduced.", ""]
    return out


def details_section(r: EvaluationResult) -> Lines:
    """Calibration and training details, and the EKF's tuning (no blank line after it)."""
    out: Lines = ["## Calibration and training details", ""]
    w = out.append
    w(
        "| model | method | fitted | trajectories | CV RMSE m | CV RMSE at alpha = 1 | fold scores m |"
    )
    w("|---|---|---|---|---|---|---|")
    for mdl, methods in r.calibration.items():
        for meth, cal in methods.items():
            o = cal.options
            if meth == "algorithm1":
                fitted = f"alpha {f(cal.alpha, 3)}, beta {f(cal.beta, 3)}"
            else:
                fitted = f"process x{o.process_noise_scale:.3g}, sonar var x{o.sonar_var_scale:.3g}"
            n_traj = len({n for fo in cal.folds for n in fo.validation})
            w(
                f"| {NAMES.get(mdl, mdl)} | {meth} | {fitted} | {n_traj} | "
                f"{f(cal.mean_val_rmse)} | {f(cal.propagation_only_val_rmse)} | "
                + ", ".join(f(v) for v in cal.fold_scores)
                + " |"
            )
    w("")
    w(
        "| model | trajectories fitted | seconds | stop | increment RMSE m/step on fitted rows | "
        "on held-out training rows |"
    )
    w("|---|---|---|---|---|---|")
    max_iter = r.config.train.bsmslnn_max_iter
    for mdl, info in r.training.items():
        g = r.generalisation.get(mdl)
        fit_rmse = g.fit_increment_rmse_m_per_step if g else None
        held_rmse = g.held_out_increment_rmse_m_per_step if g else None
        if not info.get("fit_trajectories"):
            w(
                f"| {NAMES.get(mdl, mdl)} | (nothing to fit) | | | | "
                f"{f(held_rmse, 4)} (all training) |"
            )
            continue
        if "epochs_run" in info:
            stop = f"{info['epochs_run']} epochs, best {info['best_epoch']}" + (
                ", early stop" if info["stopped_early"] else ", epoch cap"
            )
        else:
            stop = f"{info.get('iterations')} iterations, {stop_reason(info, max_iter)}, " + (
                f"{info.get('experts')} experts"
            )
        w(
            f"| {NAMES.get(mdl, mdl)} | {info['fit_trajectories']} | {f(info['seconds'], 0)} | "
            f"{stop} | {f(fit_rmse, 4)} | {f(held_rmse, 4)} |"
        )
    ekf = r.ekf
    w("")
    w(
        f"EKF tuning: CV RMSE {f(ekf.mean_val_rmse_m)} m (folds "
        + ", ".join(f(v) for v in ekf.fold_scores_m)
        + f"), {ekf.seconds:.0f} s; parameters: "
        + ", ".join(
            f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
            for k, v in dataclasses.asdict(ekf.params).items()
        )
    )
    return out


def fix_quality_section(r: EvaluationResult) -> Lines:
    """The fixes' error at their arrival step (begins with a blank line)."""
    fq = r.fix_quality
    if not fq:
        return []
    out: Lines = [
        "",
        "## Fix quality on the test trajectories (error at the arrival step vs the reference)",
        "",
        "| cell | USBL fixes | median m | p90 m | share > 3 m | SONAR fixes | median m | "
        "p90 m | share > 3 m |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for cellname, q in fq.items():
        parts = [cellname]
        for kind in ("usbl", "sonar"):
            k = q.get(kind, {})
            parts += [
                str(k.get("fixes", 0)),
                f(k.get("error_median_m")),
                f(k.get("error_p90_m")),
                f(k.get("share_over_3m"), 3),
            ]
        out.append("| " + " | ".join(parts) + " |")
    out += [
        "",
        "Algorithm 1 blends every fix with the same weight, outliers included; the gated "
        "variants above refuse fixes whose innovation fails a chi-square test.",
    ]
    return out


def figures_section(r: EvaluationResult) -> Lines:
    """The figures, one image each (begins with a blank line)."""
    if not r.figures:
        return []
    out: Lines = ["", "## Figures", ""]
    for name in r.figures:
        out += [f"![{name}]({name})", ""]
    return out
