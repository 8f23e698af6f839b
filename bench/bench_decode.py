"""Decode throughput per codec, and whole-session replay speed against real time.

Run:  .venv/bin/python bench/bench_decode.py [--seconds 600]

Prints, per codec, frames/s and MB/s decoding a realistic stream pushed in serial-sized chunks,
then the replay speed of a simulated session (20 Hz INS + 20 Hz DVL on CAN + ~1 Hz USBL +
Ping360 sonar + 20 Hz RTK) through the full frontend (codecs, clock, local frame, sonar fixes)
as a multiple of real time, and its floor: the same records read beforehand and pushed through
a fresh frontend (replay / floor is what the session path costs; issue 24: >= 0.5); then both
for the target mix alone (INS + DVL + USBL; target >= 1000x real time on one core) and the
load average. Everything runs in this one process, on one core.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from drivers.frames import DvlFrame, InsFrame, ReferenceFix, Rejection, SonarPing, UsblFix


def _time(fn: Callable[[], int], min_s: float = 1.0) -> tuple[float, int]:
    n_total = 0
    t0 = time.perf_counter()
    while True:
        n_total += fn()
        dt = time.perf_counter() - t0
        if dt >= min_s:
            return dt, n_total


def bench_byte_codec(
    name: str, codec_factory: Callable[[], object], stream: bytes, chunk: int
) -> None:
    chunks = [stream[i : i + chunk] for i in range(0, len(stream), chunk)]

    def run() -> int:
        codec = codec_factory()
        n = 0
        for i, c in enumerate(chunks):
            for item in codec.feed(c, i * 0.001):  # type: ignore[attr-defined]
                if not isinstance(item, Rejection):
                    n += 1
        return n

    dt, n = _time(run)
    reps = n / max(1, run())
    print(f"  {name:<10} {n / dt:>10,.0f} frames/s  {len(stream) * reps / dt / 1e6:>7.2f} MB/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=600.0, help="simulated session length")
    args = ap.parse_args()

    from drivers.codecs.dvl_can import DvlCanCodec, DvlCanEncoder
    from drivers.codecs.gga import GgaCodec, encode_gga
    from drivers.codecs.ping360 import Ping360Codec, encode_device_data
    from drivers.codecs.usbl import UsblCodec, encode_psonlld
    from drivers.codecs.vectornav import VectorNavCodec, encode_vnymr

    print("codec decode throughput (one core):")
    ins = b"".join(
        encode_vnymr(
            InsFrame(
                "ins",
                0.0,
                (i * 0.01) % 6.28,
                0.01,
                -0.02,
                (0.001, 0.002, 0.01),
                (0.1, -0.05, -9.79),
                (0.2, 0.01, 0.4),
            )
        )
        for i in range(2000)
    )
    bench_byte_codec("vectornav", lambda: VectorNavCodec("ins"), ins, 64)
    usbl = b"".join(
        encode_psonlld(
            UsblFix("usbl", 0.0, 28.8 + i * 1e-6, -87.8, 12.0, 0.8, "1", t_sensor_s=36000.0 + i)
        )
        for i in range(2000)
    )
    bench_byte_codec("usbl", lambda: UsblCodec("usbl"), usbl, 64)
    gga = b"".join(
        encode_gga(
            ReferenceFix(
                "rtk", 0.0, 30.7 + i * 1e-7, 114.35, 10.0, 4, 12, 0.7, t_sensor_s=36000.0 + i * 0.05
            )
        )
        for i in range(2000)
    )
    bench_byte_codec("gga", lambda: GgaCodec("rtk"), gga, 64)
    sonar = b"".join(
        encode_device_data(
            SonarPing(
                "sonar",
                0.0,
                (i % 400) * math.tau / 400,
                1,
                1,
                32e-6,
                2e-6,
                750e3,
                bytes((j * 7 + i) % 256 for j in range(600)),
            )
        )
        for i in range(400)
    )
    bench_byte_codec("ping360", lambda: Ping360Codec("sonar"), sonar, 1024)

    enc = DvlCanEncoder()
    msgs = []
    for i in range(2000):
        msgs += enc.encode_dvl(
            DvlFrame(
                "dvl", i * 0.05, (0.5, 0.01, -0.02), True, True, 3.0, 0.004, t_sensor_s=i * 0.05
            ),
            counter=i % 16,
        )

    def run_can() -> int:
        codec = DvlCanCodec("dvl")
        n = 0
        for m in msgs:
            for item in codec.feed_message(m):
                if not isinstance(item, Rejection):
                    n += 1
        return n

    dt, n = _time(run_can)
    print(
        f"  {'dvl_can':<10} {n / dt:>10,.0f} frames/s  {len(msgs) * n / run_can() / dt:>10,.0f} CAN msgs/s"
    )

    from companion.session.replay import SessionDecoder
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench"
        t0 = time.perf_counter()
        write_session(simulate(SimConfig(scenario="s1", duration_s=args.seconds, seed=7)), path)
        t_sim = time.perf_counter() - t0
        print(
            f"\nsession replay ({args.seconds:.0f} s simulated, written in {t_sim:.1f} s; "
            f"load {_load()}):"
        )
        t0 = time.perf_counter()
        n = 0
        dec = SessionDecoder(path)
        for _ in dec:
            n += 1
        dt = time.perf_counter() - t0
        for name, pipe in dec.frontend.pipelines.items():
            print(f"  {name:<6} {dict(pipe.stats.decoded)}  rejected {dict(pipe.stats.rejected)}")
        print(
            f"  {n} frames+rejections in {dt:.2f} s = {args.seconds / dt:,.0f}x real time "
            f"(target >= 1000x)"
        )
        _floor("all sources", path, dt, args.seconds)
        mix = Path(tmp) / "mix"
        _subset_session(path, mix, TARGET_MIX)
        t0 = time.perf_counter()
        n = sum(1 for _ in SessionDecoder(mix))
        dt = time.perf_counter() - t0
        print(
            f"  target mix ({' + '.join(TARGET_MIX)}): {n} frames+rejections in {dt:.2f} s = "
            f"{args.seconds / dt:,.0f}x real time (target >= 1000x)"
        )
        _floor("target mix", mix, dt, args.seconds)
        print(f"  load after: {_load()}")


#: The sources of the issue's target (replay >= 1000x real time): INS + DVL + USBL.
TARGET_MIX = ("ins", "dvl", "usbl")


def _load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def _floor(label: str, path: Path, replay_s: float, seconds: float) -> None:
    """The floor of a replay: the same records, read beforehand, pushed through a fresh
    frontend (no files, no acquisition loop). Replay / floor is what the session path costs."""
    from companion.session.format import SessionReader
    from companion.session.replay import frontend_for

    reader = SessionReader(path)
    recs = list(reader.iter_merged())
    push = frontend_for(reader).push
    t0 = time.perf_counter()
    for rec in recs:
        push(rec)
    dt = time.perf_counter() - t0
    print(
        f"    floor ({label}): the frontend alone on the same {len(recs)} records in "
        f"{dt:.2f} s = {seconds / dt:,.0f}x real time; replay / floor speed "
        f"{dt / replay_s:.2f} (target >= 0.5)"
    )


def _subset_session(src: Path, dst: Path, names: tuple[str, ...]) -> None:
    """A copy of session ``src`` holding only the sources ``names`` (manifest and files)."""
    import json
    import shutil

    manifest = json.loads((src / "manifest.json").read_text())
    manifest["sources"] = {n: s for n, s in manifest["sources"].items() if n in names}
    dst.mkdir()
    (dst / "manifest.json").write_text(json.dumps(manifest))
    for f in src.iterdir():
        if f.name.split(".", 1)[0] in names and f.name != "manifest.json":
            shutil.copy(f, dst / f.name)


if __name__ == "__main__":
    main()
