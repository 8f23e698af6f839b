"""Wall time of training the residual BSsMSLNN on one hour of 20 Hz data (target <= 120 s).

Run:  .venv/bin/python bench/bench_residual_train.py [--data DIR] [--hours 1.0]

What is timed is exactly what ``companion train --model bsmslnn --form residual`` and
``companion evaluate`` run: :func:`companion.research.pipeline.train_final` with the default
:class:`~companion.research.settings.TrainSettings` (held-out selection fold, one BLAS thread),
on the training trajectories of ``--data`` (a ``companion simulate --preset paper`` data set),
taken in manifest order until they hold ``--hours`` of rows at 20 Hz. The hour is everything
the training sees: the fitted trajectories and the held-out ones its selection scores.

Without ``--data`` a data set of 20 trajectories of 180 s (``s1``/``s2`` at 0.3 m) is simulated
into a temporary directory first (not timed). Table decoding is not timed either (it is cached
in the data set, as ``evaluate`` caches it). Printed: rows, trajectories, the time of the
residual inputs (dead reckoning + features) and of the whole training, the iterations run and
kept, and whether the target is met. The machine is shared: load average is printed with it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

TARGET_S = 120.0


def _simulated(root: Path, hours: float, duration_s: float) -> Path:
    from companion.sim.dataset import TrajectorySpec, build_dataset

    specs = [
        TrajectorySpec(
            session=f"{sc}_{k:02d}",
            scenario=sc,
            depth_m=0.3,
            seed=7000 + 10 * k + (sc == "s2"),
            duration_s=duration_s,
            speed_mps=0.8 + 0.05 * k,
            split="train",
            purpose="model_comparison",
        )
        for k in range(max(3, math.ceil(hours * 3600.0 / duration_s / 2.0) + 1))
        for sc in ("s1", "s2")
    ]
    build_dataset(root, specs, preset="bench", workers=os.cpu_count() or 1)
    return root


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="data set (default: simulate one)")
    ap.add_argument("--hours", type=float, default=1.0, help="hours of 20 Hz rows (default 1)")
    ap.add_argument(
        "--duration-s", type=float, default=180.0, help="each simulated dive (default 180 s)"
    )
    ap.add_argument(
        "--smoke", action="store_true", help="exit 0 whatever the time (CI's smoke run)"
    )
    args = ap.parse_args(argv)

    from companion.research import pipeline
    from companion.research.settings import TrainSettings
    from models.residual import prepare_trajectory

    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or _simulated(Path(tmp) / "bench_data", args.hours, args.duration_s)
        _, entries = pipeline.read_dataset(data)
        train = [e for e in entries if e.split == "train"]
        pipeline.warm_tables(train, workers=os.cpu_count() or 1)
        chosen, rows = [], 0
        for traj in pipeline.load_tables(train, depth_aware=False):
            if rows >= args.hours * 3600 * 20:
                break
            chosen.append(traj)
            rows += traj.n_steps
        if rows < 0.95 * args.hours * 3600 * 20:
            print(f"the data set holds only {rows} training rows ({rows / 72000:.2f} h)")
            return 2

        t0 = time.perf_counter()
        for traj in chosen:
            prepare_trajectory(traj, depth_aware=False)
        prep_s = time.perf_counter() - t0

        settings = TrainSettings()
        load0 = os.getloadavg()
        t0 = time.perf_counter()
        done = pipeline.train_final("bsmslnn", chosen, settings, form="residual")
        wall_s = time.perf_counter() - t0
        load1 = os.getloadavg()

    info = done.info
    print(
        f"rows {rows} ({rows / 72000:.2f} h at 20 Hz) in {len(chosen)} trajectories: "
        f"{len(done.fit_names)} fitted, {len(chosen) - len(done.fit_names)} held out"
    )
    print(f"residual inputs (dead reckoning + features, all trajectories): {prep_s:.1f} s")
    kept = {k: info[k] for k in ("iterations", "experts", "selected_iteration") if k in info}
    print(f"train_final(bsmslnn, form=residual): {wall_s:.1f} s  {kept}")
    print(f"load average {load0[0]:.1f} at start, {load1[0]:.1f} at end on {os.cpu_count()} cores")
    ok = wall_s <= TARGET_S
    print(f"target <= {TARGET_S:.0f} s: {'met' if ok else 'NOT met'} ({wall_s / TARGET_S:.2f}x)")
    return 0 if ok or args.smoke else 1


if __name__ == "__main__":
    sys.exit(main())
