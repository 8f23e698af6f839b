"""The paper's qualitative claims (its orderings), and ours for the residual form, each checked
on the run's tables. Nothing here computes a metric: it compares what the stages measured."""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

from companion.research.labels import RESIDUAL
from companion.research.report_text import LEARNED, NAMES, depths_of, rm
from companion.research.result import Claim, Tables


def _claim(cid: str, text: str, ours: bool | None, detail: str) -> Claim:
    return Claim(id=cid, claim=text, paper=True, ours=ours, detail=detail)


def _chain(values: Sequence[tuple[str, float]]) -> tuple[bool, str]:
    ok = all(a[1] < b[1] for a, b in itertools.pairwise(values))
    return ok, " < ".join(
        f"{NAMES.get(n, n)} {v:.2f}" for n, v in sorted(values, key=lambda t: t[1])
    )


def orderings(
    t: Tables,
    scenarios: Sequence[str],
    depth_cells: Sequence[str],
    comparison_cells: Mapping[str, str],
    trained_at: str,
    budget_ms: float,
) -> tuple[Claim, ...]:
    """The paper's qualitative claims (its orderings), each checked on our numbers.

    Every claim holds in the paper's tables; ``ours`` says whether our run reproduces it.
    ``trained_at``: the comparison models' training depth as text; ``budget_ms``: the step
    budget of Table 5.
    """
    t3, t4 = t.propagation, t.corrected
    out: list[Claim] = []
    for sc in [*scenarios, "all"]:
        where = "both scenarios pooled" if sc == "all" else sc
        vals = [(m, rm(t3[m].get(sc))) for m in ("bsmslnn", "lstm", "dnn")]
        ok, det = _chain(vals)
        out.append(
            _claim(f"t3_order_{sc}", f"Table 3 {where}: BSsMSLNN < LSTM < DNN (alpha = 1)", ok, det)
        )
        vals = [(m, rm(t4[m].get(sc))) for m in ("bsmslnn", "lstm", "dnn", "ekf")]
        ok, det = _chain(vals)
        out.append(
            _claim(f"t4_order_{sc}", f"Table 4 {where}: BSsMSLNN < LSTM < DNN < EKF", ok, det)
        )
        for m in LEARNED:
            ours, ekf = rm(t4[m].get(sc)), rm(t4["ekf"].get(sc))
            out.append(
                _claim(
                    f"t4_beats_ekf_{m}_{sc}",
                    f"Table 4 {where}: {NAMES[m]} beats the EKF",
                    ours < ekf,
                    f"{ours:.2f} vs {ekf:.2f} m",
                )
            )
        for m in LEARNED:
            a, b = rm(t3[m].get(sc)), rm(t4[m].get(sc))
            out.append(
                _claim(
                    f"correction_{m}_{sc}",
                    f"{where}: correction improves {NAMES[m]} over alpha = 1",
                    b < a,
                    f"{a:.2f} -> {b:.2f} m",
                )
            )
    out += _residual_claims(t, scenarios, depth_cells, comparison_cells)
    t5 = t.timing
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
            worst < budget_ms,
            f"worst engine-step p99 {worst:.3f} ms",
        )
    )
    t6 = t.depth_single["bsmslnn"]
    t7 = t.depth_multi.get("bsmslnn_depth", {})
    cells = [k for k in depth_cells if k not in comparison_cells.values()]
    for mode, what in (("alpha1", "alpha = 1"), ("corrected", "with correction")):
        for k in cells:
            base = comparison_cells.get(k.split("@")[0], "")
            at = depths_of(base)
            ref = rm(t6.get(base, {}).get(mode))
            v6 = rm(t6.get(k, {}).get(mode))
            out.append(
                _claim(
                    f"t6_degrades_{mode}_{k}",
                    f"Table 6 {k} ({what}): the model trained at {trained_at} is worse here "
                    f"than at {at}",
                    v6 > ref,
                    f"{v6:.2f} m vs {ref:.2f} m at {at}",
                )
            )
        for k in cells:
            v6 = rm(t6.get(k, {}).get(mode))
            v7 = rm(t7.get(k, {}).get(mode))
            out.append(
                _claim(
                    f"t7_better_{mode}_{k}",
                    f"Table 7 {k} ({what}): depth-aware multi-depth training beats Table 6",
                    v7 < v6,
                    f"{v7:.2f} vs {v6:.2f} m",
                )
            )
    return tuple(out)


def _residual_claims(
    t: Tables,
    scenarios: Sequence[str],
    depth_cells: Sequence[str],
    comparison_cells: Mapping[str, str],
) -> list[Claim]:
    """What the residual form is for (our claims, not the paper's): beating dead reckoning."""
    t3, t6 = t.propagation, t.depth_single
    if not all(m in t3 for m in RESIDUAL):
        return []
    out: list[Claim] = []
    cells: dict[str, tuple[str, str, str]] = {}  # cell -> (table, row key, mode key)
    for sc in scenarios:
        cells[sc] = ("table3", sc, "")
    for k in depth_cells:
        cells[k] = ("table6", k, "alpha1")

    def alpha1(model: str, cell: str) -> float:
        table, key, mode = cells[cell]
        if table == "table3":
            return rm(t3[model].get(key))
        dr_or_model = t6.get(model, {}).get(key, {})
        return rm(dr_or_model.get(mode))

    for cell in cells:
        if cells[cell][0] == "table6" and cell in comparison_cells.values():
            continue  # the comparison cells are Table 3's
        for m in RESIDUAL:
            if cells[cell][0] == "table6" and m != "bsmslnn_residual":
                continue  # only BSsMSLNN is run at the other depths
            a, dr = alpha1(m, cell), alpha1("dead_reckoning", cell)
            if cells[cell][0] == "table6":
                dr = rm(t6.get("dead_reckoning", {}).get(cell, {}).get("alpha1"))
            out.append(
                Claim(
                    id=f"res_beats_dr_{m}_{cell}",
                    claim=f"{cell}: {NAMES[m]} beats dead reckoning at alpha = 1",
                    paper=None,
                    ours=a < dr,
                    detail=f"{a:.2f} vs {dr:.2f} m",
                )
            )
    for sc in scenarios:
        vals = {m: rm(t3[m].get(sc)) for m in RESIDUAL}
        best = min(vals, key=lambda m: vals[m])
        out.append(
            Claim(
                id=f"res_best_is_bsmslnn_{sc}",
                claim=f"{sc}: the residual BSsMSLNN is the best residual model (alpha = 1)",
                paper=None,
                ours=best == "bsmslnn_residual",
                detail=", ".join(f"{NAMES[m]} {v:.2f}" for m, v in vals.items()),
            )
        )
        imp = t.improvements
        ours_b = rm(imp["bsmslnn_residual"]["adaptive+gating+latency"].get(sc))
        ours_dr = rm(imp["dead_reckoning"]["adaptive+gating+latency"].get(sc))
        out.append(
            Claim(
                id=f"res_ours_beats_dr_{sc}",
                claim=f"{sc}: ours with the residual BSsMSLNN beats ours with dead reckoning",
                paper=None,
                ours=ours_b < ours_dr,
                detail=f"{ours_b:.2f} vs {ours_dr:.2f} m (adaptive + gating + latency)",
            )
        )
    return out
