"""The report's estimator sections: every estimator beside the bound, consistency, and the
acceptance checks of the online estimators (their figure is in :mod:`companion.research.figures`).

Reads the ``estimators`` table of :func:`companion.research.estimators.compare` in the
result's tables; a result without one gives no section (empty lists).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from companion.research.report_text import (
    ESTIMATOR_NAMES,
    NAMES,
    comparison_text,
    estimator_name,
    pooled_text,
)
from companion.research.result import EvaluationResult

__all__ = ["ESTIMATOR_NAMES", "estimator_name"]

#: Shares beyond 1, 2, 3 sigma of an honest 2-D Gaussian.
HONEST_BEYOND = (math.exp(-0.5), math.exp(-2.0), math.exp(-4.5))
#: Acceptance levels of an online estimator (bound ratio, gain over raw USBL, 3-sigma tail).
BOUND_RATIO_MAX = 1.25
RAW_USBL_FACTOR_MIN = 5.0
BEYOND_3_SIGMA_MAX = 0.015


def best_mark(est: Mapping[str, Any]) -> str:
    """The mark beside the best online estimator: by RMSE among the sane ones, or RMSE only."""
    if est.get("best_rule") == "rmse_only":
        return " **(best by RMSE only: no estimator's NEES is sane)**"
    return " **(best)**"


def best_text(est: Mapping[str, Any]) -> str:
    """How **(best)** was chosen, and which lower-RMSE row it passed over (if any)."""
    lo, hi = est.get("sane_nees", (2.0 / 3.0, 6.0))
    cell = est.get("best_cell", "all")
    text = (
        f"**(best)**: the lowest RMSE in `{cell}` among the estimators whose mean NEES there "
        f"lies in [{lo:.2g}, {hi:.2g}] (within 3x of honest)"
    )
    if est.get("best_rule") == "rmse_only":
        return text + "; none does, so the mark goes to the lowest RMSE alone."
    by_rmse = est.get("best_by_rmse")
    if by_rmse and by_rmse != est.get("best_online"):
        nees = est["rows"][by_rmse][cell]["consistency"].get("mean_nees", math.nan)
        text += f"; `{by_rmse}` has a lower RMSE but a mean NEES of {nees:.2f}"
    return text + "."


def _cells(r: EvaluationResult) -> list[str]:
    """The estimator table's columns: the scenarios, ``all``, then the depth-study cells."""
    return [*r.scenarios, "all", *r.depth_cells[len(r.scenarios) :]]


def checks(result: EvaluationResult) -> list[dict[str, Any]]:
    """The online estimators' acceptance checks, measured: one entry per check with ``ok`` and
    the numbers (empty without an estimator table)."""
    est = result.tables.estimators
    if not est:
        return []
    rows = est["rows"]
    cells = _cells(result)
    out: list[dict[str, Any]] = []

    def rm(name: str, cell: str) -> float:
        return float(rows[name][cell]["rmse_m"]) if cell in rows.get(name, {}) else math.nan

    dr = "dead_reckoning:algorithm1"
    if "ekf" in rows and dr in rows:
        pairs = [(c, rm("ekf", c), rm(dr, c)) for c in cells]
        out.append(
            {
                "check": "EKF (delayed fixes) beats dead reckoning + Algorithm 1 in every cell",
                "ok": all(a < b for _, a, b in pairs),
                "detail": ", ".join(f"{c} {a:.2f} vs {b:.2f}" for c, a, b in pairs),
            }
        )
    best = est.get("best_online")
    if best and "smoother" in rows:
        ratios = [(c, rm(best, c) / rm("smoother", c)) for c in cells]
        out.append(
            {
                "check": f"best online estimator within {BOUND_RATIO_MAX}x of the bound in "
                "every cell",
                "ok": all(r <= BOUND_RATIO_MAX for _, r in ratios),
                "detail": f"{best}: " + ", ".join(f"{c} x{r:.2f}" for c, r in ratios),
            }
        )
    if best and "raw_usbl" in rows:
        f = [(c, rm("raw_usbl", c) / rm(best, c)) for c in cells]
        out.append(
            {
                "check": f"best online estimator >= {RAW_USBL_FACTOR_MIN:g}x better than raw "
                "USBL forwarding in every cell",
                "ok": all(v >= RAW_USBL_FACTOR_MIN for _, v in f),
                "detail": ", ".join(f"{c} {v:.1f}x" for c, v in f),
            }
        )
    if best:
        scen = [*result.scenarios, "all"]
        cons = [(c, rows[best][c]["consistency"]) for c in scen]
        ok3 = all(k.get("beyond_3_sigma", 1.0) <= BEYOND_3_SIGMA_MAX for _, k in cons)
        out.append(
            {
                "check": f"best online estimator: <= {BEYOND_3_SIGMA_MAX:.1%} of outputs beyond "
                f"3 sigma ({comparison_text(result.comparison_cells)})",
                "ok": ok3,
                "detail": ", ".join(
                    f"{c} {k.get('beyond_3_sigma', math.nan):.2%}" for c, k in cons
                ),
            }
        )
        out.append(
            {
                "check": "best online estimator: mean NEES inside its 95 % band",
                "ok": all(bool(k.get("inside_band")) for _, k in cons),
                "detail": ", ".join(
                    f"{c} {k.get('mean_nees', math.nan):.2f} in "
                    f"[{k['nees_band_95'][0]:.2f}, {k['nees_band_95'][1]:.2f}]"
                    if "nees_band_95" in k
                    else f"{c} n/a"
                    for c, k in cons
                ),
            }
        )
    return out


def estimators_section(result: EvaluationResult) -> list[str]:
    """Every estimator beside the bound, and the service path beside its twin."""
    est = result.tables.estimators
    if not est:
        return []
    names = NAMES
    rows = est["rows"]
    cells = _cells(result)
    lines: list[str] = []
    w = lines.append
    w("## Every estimator beside the bound, RMSE m (x the bound's RMSE in that cell)")
    w("")
    w(
        "The bound is the post-mission GTSAM batch smoother over the same inputs (dead "
        "reckoning's increments, every fix at its time of validity, robust loss, iterative "
        "chi-square rejection): it also sees the fixes after each state, which no online "
        "estimator can. The EKF and the fixed-lag smoother share one noise model, the EKF's "
        "tuned on the training folds; the bound "
        + (
            f"takes `{sp}` (fitted for the batch objective on training trajectories only; its "
            "`fitted_on` names are in the audit)"
            if (sp := result.config.smoother_params)
            else "takes the same noise (no `--smoother-params`: a bound tuned for the batch "
            "objective is tighter)"
        )
        + ". Where an online estimator beats the bound (x < 1), the bound's noise model is "
        f"what limits it, not the data. `all`: {pooled_text(result.comparison_cells)}."
    )
    w("")
    w("| estimator | online | " + " | ".join(cells) + " |")
    w("|---|---|" + "---|" * len(cells))
    for name, per in rows.items():
        online = "yes" if name in est["online"] else "no"
        w(
            f"| {estimator_name(name, names)} | {online} | "
            + " | ".join(
                f"{per[c]['rmse_m']:.2f}"
                + (f" (x{per[c]['bound_ratio']:.2f})" if "bound_ratio" in per[c] else "")
                if c in per
                else "n/a"
                for c in cells
            )
            + " |"
        )
    w("")
    svc = est.get("service")
    if svc and "service" in rows and svc["twin"] in rows:
        diffs = [
            abs(rows["service"][c]["rmse_m"] - rows[svc["twin"]][c]["rmse_m"])
            for c in cells
            if c in rows["service"] and c in rows[svc["twin"]]
        ]
        w(
            f"The service path row is the `{svc['estimator']}` estimator as `companion run` "
            "holds it (`companion.fusion.select.make_factory`), driven row by row through the "
            f"online protocol with the parameters of the row `{estimator_name(svc['twin'], names)}`: "
            f"the largest RMSE difference between the two over the cells is {max(diffs):.4f} m "
            "(`evaluate --estimator NAME` chooses which estimator; default the bundled one)."
        )
        w("")
    w(
        "SVIn2 (the paper's optimisation baseline) fuses a stereo camera and sonar imagery with "
        "the inertial data; this vehicle class and our simulator have no camera, so it cannot "
        "run. Its place is taken by an optimisation-based estimator over the sensors we have: "
        "the GTSAM fixed-lag smoother (iSAM2, DVL/INS between-factors at 20 Hz, robust "
        "acoustic factors at their time of validity, DVL scale and heading-offset states)."
    )
    w("")
    return lines


def consistency_section(result: EvaluationResult) -> list[str]:
    """Mean NEES and the sigma tails of every online estimator, the best one marked."""
    est = result.tables.estimators
    if not est:
        return []
    names = NAMES
    rows = est["rows"]
    lines: list[str] = []
    w = lines.append
    best = est.get("best_online")
    w(
        "## Consistency of what each online estimator reports "
        f"({comparison_text(result.comparison_cells)})"
    )
    w("")
    w(
        "Mean NEES of the 2-D position error against the reported covariance (2 for an honest "
        "one) with its 95 % chi-square band for that many independent rows, and the share of "
        "outputs beyond 1, 2 and 3 sigma (Mahalanobis radius; honest: "
        + " / ".join(f"{v:.1%}" for v in HONEST_BEYOND)
        + "). Covariance scale: the factor fitted on training trajectories (held-out folds for "
        "the fusion estimator) so that the mean NEES there is 2; none for raw USBL forwarding "
        "(the fixes' own sigma, as such a bridge reports it). Errors are correlated in time, "
        "so the band is narrower than the spread over dives: outside it is a hint, not proof. "
        + best_text(est)
    )
    w("")
    scen = [*result.scenarios, "all"]
    w(
        "| estimator | scale | "
        + " | ".join(f"{c} NEES [band] | {c} >1/2/3 sigma" for c in scen)
        + " |"
    )
    w("|---|---|" + "---|---|" * len(scen))
    for name in est["online"]:
        sc = est["output_scales"].get(name)
        parts = [
            estimator_name(name, names) + (best_mark(est) if name == best else ""),
            "" if sc is None else f"{sc:.3g}",
        ]
        for c in scen:
            k = rows[name][c]["consistency"]
            if "mean_nees" not in k:
                parts += ["n/a", "n/a"]
                continue
            lo, hi = k["nees_band_95"]
            parts.append(f"{k['mean_nees']:.2f} [{lo:.2f}, {hi:.2f}]")
            parts.append(
                f"{k['beyond_1_sigma']:.1%} / {k['beyond_2_sigma']:.1%} / {k['beyond_3_sigma']:.1%}"
            )
        w("| " + " | ".join(parts) + " |")
    w("")
    return lines


def acceptance_section(result: EvaluationResult) -> list[str]:
    """The online estimators' acceptance checks (:func:`checks`), measured."""
    ch = checks(result)
    if not ch:
        return []
    lines: list[str] = []
    w = lines.append
    w("## The online estimators' acceptance, measured")
    w("")
    w("| check | holds | numbers |")
    w("|---|---|---|")
    for c in ch:
        w(f"| {c['check']} | {'yes' if c['ok'] else '**no**'} | {c['detail']} |")
    w("")
    return lines
