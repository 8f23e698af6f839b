"""Fuzz every registered codec with mutated valid inputs and count what escapes (issue 18).

Run:  .venv/bin/python bench/bench_fuzz.py [--n 100000] [--seed 0] [--only CODEC ...] [--quick]

Per codec: inputs fed, frames and rejections out, ParseErrors raised out of ``feed`` (the codec
contract says never), escapes (any other exception: what would end ``companion run``), frames
holding a NaN or inf, and the time taken. The inputs are the mutations of
``drivers/codecs/fuzz.py`` (huge integers, digit runs of 300-5000 digits, 1e999, NaN/Infinity,
deep JSON nesting, bit flips, insertions, deletions, truncation). The acceptance of issue 18 is
0 escapes in >= 1e5 inputs per codec: the exit status is 1 when any codec has an escape, a
raised ParseError or a non-finite frame. ``--quick`` (CI's smoke run) is 300 inputs per codec.
"""

from __future__ import annotations

import argparse
import os
import time

from drivers.codecs import fuzz


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="mutated inputs per codec")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="+", metavar="CODEC", choices=fuzz.codecs())
    ap.add_argument("--quick", action="store_true", help="smoke run: 300 inputs per codec")
    a = ap.parse_args()
    n = 300 if a.quick else a.n
    names = a.only or fuzz.codecs()
    print(f"fuzz: {n:,} mutated inputs per codec, seed {a.seed}, load {os.getloadavg()[0]:.2f}")
    head = f"{'codec':<14}{'inputs':>9}{'frames':>9}{'rejections':>12}{'raised':>8}"
    print(head + f"{'escapes':>9}{'non-finite':>12}{'s':>8}{'inputs/s':>10}")
    failed = False
    t0 = time.perf_counter()
    for name in names:
        t = fuzz.run(name, n, a.seed)
        bad = t.escapes + t.raised + t.non_finite
        failed |= bad > 0
        print(
            f"{name:<14}{t.inputs:>9,}{t.frames:>9,}{t.rejections:>12,}{t.raised:>8}"
            f"{t.escapes:>9}{t.non_finite:>12}{t.seconds:>8.1f}{t.inputs / t.seconds:>10,.0f}",
            flush=True,
        )
        for example in t.examples:
            print(f"    {example}")
    print(f"total {time.perf_counter() - t0:.1f} s; {'FAILED' if failed else 'ok'}: ", end="")
    print("escapes, raised and non-finite frames must all be 0")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
