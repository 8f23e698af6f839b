"""Issue 22's acceptance: models trained on smoother labels against reference-trained ones.

Run:  .venv/bin/python bench/labels_smoother.py --data DIR --work DIR [--workers 2]
      .venv/bin/python bench/labels_smoother.py --reference-report R1 --smoother-report R2

With ``--data`` (a data set, e.g. ``companion simulate --preset paper``), the data set is
copied to ``WORK/stripped`` with the reference removed from every training session
(:func:`companion.sim.strip.strip_dataset`: the RTK source, the simulator's truth files; the
test sessions keep theirs, they are what is scored), and the user's command runs twice as a
subprocess: ``companion evaluate`` on the data set as it is (``WORK/reference``) and
``companion evaluate --labels smoother`` on the stripped copy (``WORK/smoother``). Given two
reports instead, they are compared as they are.

Printed, for each residual model and cell (scenario and ``all``), the test RMSE of
propagation alone (alpha = 1, Table 3) and of the model's best online estimator (the lowest
RMSE among the estimator comparison's online rows that run it: the fusion estimator's,
the hybrid EKF's and fixed-lag smoother's), reference-trained and smoother-trained, their
ratio, and whether it is within the issue's 10 %.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RESIDUAL = ("dnn_residual", "lstm_residual", "bsmslnn_residual")
TOLERANCE = 0.10


def _evaluate(data: Path, report: Path, workers: int, labels: str) -> float:
    cmd = [
        str(Path(sys.executable).with_name("companion")),
        "evaluate",
        "--data",
        str(data),
        "--report",
        str(report),
        "--workers",
        str(workers),
        "--no-figures",
        "--quiet",
        "--labels",
        labels,
    ]
    print("$", " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True)
    return time.perf_counter() - t0


def best_online(report: dict[str, Any], model: str, cell: str) -> tuple[str, float]:
    """The online estimator row running ``model`` with the lowest RMSE in ``cell``."""
    est = report["tables"]["estimators"]
    runs_it = {
        f"{model}:adaptive+gating+latency",
        f"ekf+{model}",
        f"ekf+{model}+learned_q",
        f"gtsam_fixed_lag+{model}",
    }
    rows = [name for name in est["online"] if name in runs_it]
    scored = [(est["rows"][n][cell]["rmse_m"], n) for n in rows if est["rows"][n].get(cell)]
    if not scored:
        raise SystemExit(f"no online estimator row runs {model}")
    rmse, name = min(scored)
    return name, float(rmse)


def compare(ref: dict[str, Any], smo: dict[str, Any]) -> bool:
    """Print the table; True when every cell is within the tolerance."""
    if smo["config"].get("labels") != "smoother":
        raise SystemExit("the second report was not made with --labels smoother")
    cells = [*ref["scenarios"], "all"]
    ok_all = True
    print(
        f"{'model':<17} {'cell':<4} {'what':<12} {'reference':>9} {'smoother':>9} "
        f"{'ratio':>6}  within 10 %  (best online row: reference / smoother)"
    )
    for model in RESIDUAL:
        for cell in cells:
            a = ref["tables"]["table3"][model][cell]["rmse_m"]
            b = smo["tables"]["table3"][model][cell]["rmse_m"]
            na, ea = best_online(ref, model, cell)
            nb, eb = best_online(smo, model, cell)
            rows = [("alpha = 1", a, b, ""), ("best online", ea, eb, f"{na} / {nb}")]
            for what, x, y, names in rows:
                ok = y <= (1.0 + TOLERANCE) * x
                ok_all &= ok
                print(
                    f"{model:<17} {cell:<4} {what:<12} {x:9.3f} {y:9.3f} {y / x:6.3f}  "
                    f"{'yes' if ok else 'NO ':<11}  {names}"
                )
    sessions = smo.get("labels", {}).get("sessions", {})
    if sessions:
        sig = sorted(v["median_sigma_m"] for v in sessions.values())
        print(
            f"smoother labels: {len(sessions)} training sessions, median 1-sigma "
            f"{sig[len(sig) // 2]:.3f} m (max of the medians {sig[-1]:.3f} m)"
        )
    print(f"every cell within {100 * TOLERANCE:.0f} %: {'yes' if ok_all else 'NO'}")
    return ok_all


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, help="data set (reference in every session)")
    ap.add_argument("--work", type=Path, help="where the stripped copy and the reports go")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--reference-report", type=Path, help="an existing reference-label report")
    ap.add_argument("--smoother-report", type=Path, help="an existing smoother-label report")
    a = ap.parse_args()
    if a.reference_report and a.smoother_report:
        ref_dir, smo_dir = a.reference_report, a.smoother_report
    elif a.data and a.work:
        from companion.sim.strip import strip_dataset

        stripped = a.work / "stripped"
        if not stripped.exists():
            left = strip_dataset(a.data, stripped)
            print(f"stripped the reference from {len(left)} training sessions -> {stripped}")
        ref_dir, smo_dir = a.work / "reference", a.work / "smoother"
        t_ref = _evaluate(a.data, ref_dir, a.workers, "reference")
        t_smo = _evaluate(stripped, smo_dir, a.workers, "smoother")
        print(f"evaluate: reference labels {t_ref:.0f} s, smoother labels {t_smo:.0f} s")
    else:
        ap.error("give --data and --work, or --reference-report and --smoother-report")
    ref = json.loads((ref_dir / "report.json").read_text())
    smo = json.loads((smo_dir / "report.json").read_text())
    compare(ref, smo)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
