"""Run every benchmark, one process each, and say which ran and how long each took.

Run:  .venv/bin/python bench/run_all.py [--quick] [--only NAME ...] [--list]

``--quick`` is CI's smoke step: each benchmark on a tiny input, to prove it still runs end to
end through the code a user runs (its figures are printed but mean nothing at that size, and
nothing is asserted about them). Without it, each runs with its defaults: those are the
figures docs/benchmarks.md quotes, and they want an idle machine (they print the load
average they saw). A benchmark that fails makes the exit status 1; the others still run.
Benchmarks that need a data set (``compare_smoothers.py``) get a small one simulated here.
``fit_output_scale.py``, ``fit_default_smoother.py`` and ``bundle_defaults.py`` are not
benchmarks (they fit or copy bundled parameter files) and are not run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Bench:
    """A benchmark script, its arguments for the smoke run, and whether it needs a data set
    (``{data}`` in the arguments is replaced by one)."""

    script: str
    quick: tuple[str, ...]
    full: tuple[str, ...] = ()
    needs_data: bool = False


BENCHES: tuple[Bench, ...] = (
    Bench("bench_decode.py", ("--seconds", "20")),
    Bench("bench_fuzz.py", ("--quick",)),
    Bench("bench_frontend.py", ("--records", "200", "--repeat", "1")),
    Bench("bench_service.py", ("--seconds", "3")),
    Bench("bench_gtsam.py", ("--repeat", "1")),
    Bench("bench_ardusub_output.py", ("--duration", "30")),
    Bench("bench_rates.py", ("--quick",)),
    Bench("smooth_vs_online.py", ()),
    Bench("bench_smooth.py", ("--duration", "60")),
    Bench("bench_residual_train.py", ("--hours", "0.1", "--duration-s", "60", "--smoke")),
    Bench(
        "bench_reliability.py",
        ("--minutes", "0.1", "--flood-seconds", "2"),
    ),
    Bench("bench_scale.py", ("--data", "{data}", "--workers", "1", "--skip-evaluate"), (), True),
    Bench(
        "compare_smoothers.py",
        ("--data", "{data}", "--folds", "2", "--generations", "1"),
        ("--data", "{data}"),
        needs_data=True,
    ),
)


def _simulate(out: Path) -> Path:
    """A small paper-preset data set for the benchmarks that need one."""
    exe = Path(sys.executable).parent / "companion"  # the entry point a user runs
    cmd = [str(exe), "simulate", "--preset", "paper", "--small"]
    subprocess.run([*cmd, "--out", str(out)], cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return out


def run(benches: Sequence[Bench], quick: bool) -> int:
    """Run ``benches``; print one summary line each; 0 if every one exited 0."""
    results: list[tuple[str, int, float]] = []
    with tempfile.TemporaryDirectory(prefix="companion-bench-") as tmp:
        data: Path | None = None
        for b in benches:
            args = list(b.quick if quick else b.full)
            if b.needs_data:
                if data is None:
                    print("== simulating a small data set for the benchmarks that need one")
                    data = _simulate(Path(tmp) / "data")
                args = [a.replace("{data}", str(data)) for a in args]
            print(f"== {b.script} {' '.join(args)}", flush=True)
            t0 = time.perf_counter()
            rc = subprocess.run(
                [sys.executable, str(ROOT / "bench" / b.script), *args],
                cwd=ROOT,
                env=os.environ | {"PYTHONUNBUFFERED": "1"},
            ).returncode
            results.append((b.script, rc, time.perf_counter() - t0))
    print("\n== summary" + (" (--quick: smoke run, figures not meaningful)" if quick else ""))
    for name, rc, s in results:
        print(f"{name:28s} {'ok' if rc == 0 else f'FAILED (exit {rc})':18s} {s:7.1f} s")
    print(f"load average now: {os.getloadavg()}")
    return 0 if all(rc == 0 for _, rc, _ in results) else 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smoke run on tiny inputs (CI)")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="these benchmarks only")
    ap.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    a = ap.parse_args()
    if a.list:
        for b in BENCHES:
            print(b.script)
        return 0
    chosen = list(BENCHES)
    if a.only:
        names = {n if n.endswith(".py") else f"{n}.py" for n in a.only}
        unknown = names - {b.script for b in BENCHES}
        if unknown:
            ap.error(f"unknown benchmarks {sorted(unknown)}; known: {[b.script for b in BENCHES]}")
        chosen = [b for b in BENCHES if b.script in names]
    return run(chosen, a.quick)


if __name__ == "__main__":
    raise SystemExit(main())
