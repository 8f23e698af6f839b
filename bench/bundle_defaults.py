"""Write the bundled estimators' parameter files from an evaluation report.

The defaults of ``companion run`` / ``replay --mavlink`` / ``demo`` are fitted by
``companion evaluate`` on the training trajectories of a data set (the paper preset for the
bundled ones) and copied out of its ``report.json`` here, so that what the service runs is
exactly what the evaluation scored (the report's service-path row checks the same objects):

* ``default_fusion.json``: dead reckoning's ``adaptive_gated`` calibration (K-fold CV on the
  training trajectories) run with latency compensation, with the reported-variance scale the
  evaluation fitted for that variant on the calibration's held-out folds;
* ``default_ekf.json``: the EKF's noise tuned by differential evolution on the training folds,
  with its covariance scale (mean NEES / 2 on the held-out folds);
* ``default_fixed_lag.json``: the fixed-lag smoother's noise (the EKF's, as the evaluation runs
  it) with its covariance scale fitted on the training trajectories.

It prints the evaluation's best online estimator (lowest RMSE over the pooled test cell) and
which estimator that is; choosing it as the bundled one is the line ``BUNDLED`` in
``companion/config.py``.

    .venv/bin/python bench/bundle_defaults.py --report out/report --out companion/data
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

#: The evaluation rows the bundled files come from, by estimator.
ROWS = {
    "fusion": "dead_reckoning:adaptive+gating+latency",
    "ekf": "ekf",
    "fixed_lag": "gtsam_fixed_lag",
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--report", required=True, help="a companion evaluate report directory")
    ap.add_argument("--out", required=True, help="where the three files go")
    args = ap.parse_args(argv)

    from calib.calibration import (
        CALIBRATION_FORMAT,
        CALIBRATION_VERSION,
        calibration_from_dict,
        calibration_to_dict,
    )
    from companion.fusion.ekf import EkfParams, save_ekf_params
    from companion.fusion.fixed_lag import smoother_params_from_ekf
    from companion.fusion.gtsam_smoother import save_params

    report = json.loads((Path(args.report) / "report.json").read_text(encoding="utf-8"))
    est = report["tables"]["estimators"]
    scales: dict[str, Any] = est["output_scales"]
    audit = report["audit"]
    dataset = report["dataset"]
    where = {
        "report": args.report,
        "created_utc": report["created_utc"],
        "data_set": {k: dataset.get(k) for k in ("preset", "base_seed", "path", "small")},
        "evaluate": report.get("command"),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    summary = report["calibration"]["dead_reckoning"]["adaptive_gated"]
    cal = calibration_from_dict(
        {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, **summary},
        "report.json calibration.dead_reckoning.adaptive_gated",
    )
    opts = dataclasses.replace(
        cal.options,
        latency_compensation=True,
        output_var_scale=float(scales[ROWS["fusion"]]),
    )
    fusion_doc = calibration_to_dict(dataclasses.replace(cal, options=opts))
    fusion_doc["provenance"] = {
        **where,
        "row": ROWS["fusion"],
        "fitted_on": audit.get("calibrate:dead_reckoning:adaptive_gated"),
    }
    (out / "default_fusion.json").write_text(
        json.dumps(fusion_doc, indent=2, sort_keys=True) + "\n", encoding="utf-8"
    )

    ekf = EkfParams(**report["ekf"]["params"])
    save_ekf_params(
        out / "default_ekf.json",
        ekf,
        {**where, "row": "ekf", "fitted_on": audit.get("tune:ekf"), **_scores(report, "ekf")},
    )
    sp = dataclasses.replace(
        smoother_params_from_ekf(ekf), output_cov_scale=float(scales[ROWS["fixed_lag"]])
    )
    save_params(
        out / "default_fixed_lag.json",
        sp,
        {
            **where,
            "row": ROWS["fixed_lag"],
            "fitted_on": audit.get("tune:ekf"),
            **_scores(report, ROWS["fixed_lag"]),
        },
    )

    best = est["best_online"]
    cell = est["best_cell"]
    print(f"wrote default_fusion.json, default_ekf.json, default_fixed_lag.json -> {out}")
    for name, row in ROWS.items():
        r = est["rows"][row][cell]
        print(f"  {name:<9} ({row}): RMSE {r['rmse_m']:.3f} m in {cell!r}")
    which = next((n for n, r in ROWS.items() if r == best), None)
    print(f"best online estimator of the evaluation: {best} -> estimator {which or '(none)'}")
    return 0


def _scores(report: dict[str, Any], row: str) -> dict[str, Any]:
    rows = report["tables"]["estimators"]["rows"][row]
    return {"test_rmse_m": {cell: round(v["rmse_m"], 4) for cell, v in rows.items()}}


if __name__ == "__main__":
    sys.exit(main())
