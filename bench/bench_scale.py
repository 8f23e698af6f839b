"""Scaling of the research stages and of fleet smoothing: local processes against Ray.

Run:  .venv/bin/python bench/bench_scale.py --data DIR [--smooth-data DIR] [--workers 1 2]
      [--skip-evaluate] [--skip-smooth]

For each back end (local processes, a local Ray instance started by ``--ray local:N``) and each
worker count N, the very commands a user runs, as subprocesses timed on the wall clock:

* ``companion evaluate --data DIR --report ... --quiet --no-figures`` (``--workers N`` or
  ``--ray local:N``), with the stage times it writes into its report (tables, training,
  calibration, estimators, ...);
* ``companion smooth SMOOTH_DATA --out ... --no-plot --quiet`` (``--workers N`` or ``--ray
  local:N``): one job per session.

Each row prints the wall time, its speed-up over the same back end at 1 worker, and what the
run processed per hour of dive (the session durations in ``dataset.json``); the evaluate rows
check that every back end gave the same headline numbers. Ray's start-up (a few seconds)
is inside the Ray figures, as a user pays it. The load average before each run is printed:
figures from a shared machine are only comparable within one run of this script.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
EXE = Path(sys.executable).parent / "companion"


def _hours(data: Path) -> tuple[int, float]:
    manifest = json.loads((data / "dataset.json").read_text())
    trajs = manifest["trajectories"]
    return len(trajs), sum(float(t["duration_s"]) for t in trajs) / 3600.0


def _run(cmd: list[str]) -> tuple[float, str]:
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"failed ({p.returncode}): {' '.join(cmd)}\n{p.stderr[-2000:]}")
    return wall, f"load {load:.2f}"


def _back_ends(workers: list[int], with_ray: bool) -> list[tuple[str, int, list[str]]]:
    out = [("local processes", n, ["--workers", str(n)]) for n in workers]
    if with_ray:
        out += [("Ray (local)", n, ["--ray", f"local:{n}"]) for n in workers]
    return out


def bench_evaluate(
    data: Path, workers: list[int], with_ray: bool, tmp: Path
) -> list[dict[str, Any]]:
    n, hours = _hours(data)
    print(f"== companion evaluate on {data} ({n} dives, {hours:.2f} h)", flush=True)
    rows = []
    for name, w, opt in _back_ends(workers, with_ray):
        rep = tmp / f"eval_{name.split()[0]}_{w}"
        cmd = [str(EXE), "evaluate", "--data", str(data), "--report", str(rep), "--quiet",
               "--no-figures", *opt]  # fmt: skip
        wall, load = _run(cmd)
        result = json.loads((rep / "report.json").read_text())
        stages = result["stages"]
        t4 = result["tables"]["table4"]
        head = {m: round(t4[m][sc]["rmse_m"], 4) for m in t4 for sc in result["scenarios"]}
        rows.append({"back_end": name, "workers": w, "wall_s": wall, "stages": stages,
                     "headline": head, "load": load, "hours": hours})  # fmt: skip
    return rows


def bench_smooth(data: Path, workers: list[int], with_ray: bool, tmp: Path) -> list[dict[str, Any]]:
    n, hours = _hours(data)
    print(f"== companion smooth {data} ({n} dives, {hours:.2f} h)", flush=True)
    rows = []
    for name, w, opt in _back_ends(workers, with_ray):
        out = tmp / f"smooth_{name.split()[0]}_{w}"
        cmd = [str(EXE), "smooth", str(data), "--out", str(out), "--no-plot", "--quiet", *opt]
        wall, load = _run(cmd)
        index = (out / "index.csv").read_text()
        rows.append({"back_end": name, "workers": w, "wall_s": wall, "index": index,
                     "load": load, "hours": hours})  # fmt: skip
    return rows


def _print(rows: list[dict[str, Any]], what: str) -> None:
    base = {r["back_end"]: r["wall_s"] for r in rows if r["workers"] == 1}
    for r in rows:
        speed = base.get(r["back_end"])
        ratio = f"x{speed / r['wall_s']:.2f} over 1 worker" if speed else "(no 1-worker run)"
        per_h = r["wall_s"] / r["hours"] if r["hours"] else float("nan")
        extra = ""
        if "stages" in r:
            st = r["stages"]
            extra = "  (" + ", ".join(
                f"{k[:-2]} {v:.0f} s" for k, v in st.items() if v >= 1.0
            ) + ")"  # fmt: skip
        print(
            f"  {what} {r['back_end']:<16} {r['workers']} worker(s): wall {r['wall_s']:.1f} s, "
            f"{ratio}, {per_h:.0f} s per hour of dive, {r['load']}{extra}",
            flush=True,
        )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=None, help="data set for evaluate (default: a small one)")
    ap.add_argument("--smooth-data", default=None, help="sessions to smooth (default: --data)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--skip-evaluate", action="store_true")
    ap.add_argument("--skip-smooth", action="store_true")
    args = ap.parse_args()
    import importlib.util

    with_ray = importlib.util.find_spec("ray") is not None
    if not with_ray:
        print("ray not installed (pip install 'companion-nav[ray]'): local processes only")
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        data = Path(args.data) if args.data else None
        if data is None:
            data = tmp / "small"
            subprocess.run([str(EXE), "simulate", "--preset", "paper", "--small", "--out",
                            str(data)], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)  # fmt: skip
        sdata = Path(args.smooth_data) if args.smooth_data else data
        if not args.skip_evaluate:
            ev = bench_evaluate(data, args.workers, with_ray, tmp)
            _print(ev, "evaluate")
            heads = {json.dumps(r["headline"], sort_keys=True) for r in ev}
            print(
                f"  evaluate: {'the same' if len(heads) == 1 else 'DIFFERENT'} Table 4 on every back end and worker count"
            )
            if len(heads) != 1:
                return 1
        if not args.skip_smooth:
            sm = bench_smooth(sdata, args.workers, with_ray, tmp)
            _print(sm, "smooth")
            # every column but the last (smoother_seconds, a timing) must agree
            files = [[ln.rsplit(",", 1)[0] for ln in r["index"].splitlines()] for r in sm]
            same = all(f == files[0] for f in files)
            print(
                f"  smooth: {'the same' if same else 'DIFFERENT'} index on every back end and worker count"
            )
            if not same:
                return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
