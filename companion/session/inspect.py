"""What every sensor of a session delivered: counts, rejections, rates, spans, gaps, clocks.

The JSON form (``--json``) is a stable interface: keys are only ever added, never renamed.
"""

from __future__ import annotations

import dataclasses
import itertools
import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any

from companion.session.budget import read_drops
from companion.session.replay import SessionDecoder
from drivers.frames import DvlFrame, Frame, Rejection, frame_kind

INSPECT_SCHEMA = 1


def _gaps(times: list[float], t0: float) -> dict[str, Any]:
    """Intervals longer than 3 x the median interval (and 0.2 s): dropouts worth a look."""
    if len(times) < 3:
        return {"threshold_s": None, "count": 0, "total_s": 0.0, "longest_s": 0.0, "largest": []}
    dts = [b - a for a, b in itertools.pairwise(times)]
    med = statistics.median(dts)
    thr = max(3.0 * med, 0.2)
    gaps = [(dt, a) for dt, a in zip(dts, times, strict=False) if dt > thr]
    largest = sorted(gaps, key=lambda g: (-g[0], g[1]))[:5]
    return {
        "threshold_s": round(thr, 6),
        "count": len(gaps),
        "total_s": round(sum(g[0] for g in gaps), 6),
        "longest_s": round(max((g[0] for g in gaps), default=0.0), 6),
        "largest": [{"start_s": round(a - t0, 6), "duration_s": round(dt, 6)} for dt, a in largest],
    }


def _lock_lost(marks: list[tuple[float, bool]], t0: float) -> dict[str, Any]:
    """Stretches of DVL frames without a valid bottom-locked velocity (a frame that is not
    valid is still delivered): how many, their frames, total and longest duration (from the
    last good frame before to the first good one after, or the last frame), the 5 longest."""
    runs: list[tuple[float, float]] = []
    start: float | None = None
    last_good: float | None = None
    bad = 0
    for t, ok in marks:
        if ok:
            if start is not None:
                runs.append((start, t))
                start = None
            last_good = t
        else:
            bad += 1
            if start is None:
                start = last_good if last_good is not None else t
    if start is not None and marks:
        runs.append((start, marks[-1][0]))
    largest = sorted(runs, key=lambda r: (-(r[1] - r[0]), r[0]))[:5]
    return {
        "frames": bad,
        "count": len(runs),
        "total_s": round(sum(b - a for a, b in runs), 6),
        "longest_s": round(max((b - a for a, b in runs), default=0.0), 6),
        "largest": [
            {"start_s": round(a - t0, 6), "duration_s": round(b - a, 6)} for a, b in largest
        ],
    }


class FrameTimes:
    """Collects the host times of decoded frames per (source, kind) while a session decodes,
    and each DVL frame's validity."""

    def __init__(self) -> None:
        self.times: dict[tuple[str, str], list[float]] = defaultdict(list)
        self.dvl_ok: dict[tuple[str, str], list[tuple[float, bool]]] = defaultdict(list)
        self.frames = 0
        self.rejections = 0

    def observe(self, item: Frame | Rejection) -> None:
        if isinstance(item, Rejection):
            self.rejections += 1
        else:
            self.frames += 1
            key = (item.source, frame_kind(item))
            self.times[key].append(item.t_host_s)
            if isinstance(item, DvlFrame):
                ok = item.velocity_valid and item.bottom_lock
                self.dvl_ok[key].append((item.t_host_s, ok))


def inspect_session(path: str | Path) -> dict[str, Any]:
    """Decode a whole session and summarise it per source and frame kind."""
    dec = SessionDecoder(path)
    times = FrameTimes()
    for item in dec:
        times.observe(item)
    return build_report(dec, times)


def build_report(dec: SessionDecoder, frame_times: FrameTimes) -> dict[str, Any]:
    """The report of a session that ``dec`` has decoded to its end."""
    times = frame_times.times
    path = dec.reader.path
    pipes = dec.frontend.pipelines
    starts = [p.stats.first_t_host_s for p in pipes.values() if p.stats.first_t_host_s is not None]
    t0 = min(starts) if starts else 0.0
    out_sources: dict[str, Any] = {}
    for name, pipe in pipes.items():
        st = pipe.stats
        kinds: dict[str, Any] = {}
        for (src, kind), ts in sorted(times.items()):
            if src != name:
                continue
            span = ts[-1] - ts[0] if len(ts) > 1 else 0.0
            kinds[kind] = {
                "frames": len(ts),
                "rate_hz": round((len(ts) - 1) / span, 6) if span > 0 else None,
                "first_s": round(ts[0] - t0, 6),
                "last_s": round(ts[-1] - t0, 6),
                "span_s": round(span, 6),
                "gaps": _gaps(ts, t0),
            }
            marks = frame_times.dvl_ok.get((src, kind))
            if marks:
                kinds[kind]["lock_lost"] = _lock_lost(marks, t0)
        cs = pipe.clock_stats()
        clock = (
            {
                k: (round(v, 9) if isinstance(v, float) else v)
                for k, v in dataclasses.asdict(cs).items()
            }
            if cs.samples
            else None
        )
        out_sources[name] = {
            "codec": dec.reader.sources[name].codec,
            "records": st.records,
            "decoded": dict(sorted(st.decoded.items())),
            "rejected": dict(sorted(st.rejected.items())),
            "rejected_total": sum(st.rejected.values()),
            "kinds": kinds,
            "clock": clock,
        }
    # What a flood made the live service drop before it reached the log (queue-drops.json).
    for name, counts in read_drops(Path(path)).items():
        if name in out_sources:
            out_sources[name]["queue_drops"] = counts
    m = dec.reader.manifest
    ends = [p.stats.last_t_host_s for p in pipes.values() if p.stats.last_t_host_s is not None]
    return {
        "schema": INSPECT_SCHEMA,
        "session": str(Path(path)),
        "created_utc": m.get("created_utc"),
        "software": m.get("software"),
        "duration_s": round(max(ends) - t0, 6) if ends else 0.0,
        "origin": dataclasses.asdict(dec.frontend.origin) if dec.frontend.origin else None,
        "sources": out_sources,
    }


def format_report(rep: dict[str, Any]) -> str:
    """The human-readable form of :func:`inspect_session`'s result."""
    lines = [f"session {rep['session']}  ({rep['duration_s']:.1f} s, created {rep['created_utc']})"]
    for name, s in rep["sources"].items():
        lines.append(
            f"  {name} [{s['codec']}]: {s['records']} records, "
            f"{sum(s['decoded'].values())} frames, {s['rejected_total']} rejected"
        )
        for kind, k in s["kinds"].items():
            rate = f"{k['rate_hz']:.2f} Hz" if k["rate_hz"] else "-"
            g = k["gaps"]
            gap = f", {g['count']} gaps (longest {g['longest_s']:.2f} s)" if g["count"] else ""
            lines.append(
                f"    {kind:<11} {k['frames']:>7} frames  {rate:>10}  "
                f"{k['first_s']:.2f}..{k['last_s']:.2f} s{gap}"
            )
            lost = k.get("lock_lost")
            if lost and lost["count"]:
                top = ", ".join(
                    f"{r['duration_s']:.1f} s at {r['start_s']:.1f} s" for r in lost["largest"][:3]
                )
                lines.append(
                    f"      no bottom-locked velocity: {lost['count']} stretch(es), "
                    f"{lost['frames']} frames, longest {lost['longest_s']:.2f} s ({top})"
                )
        if s["rejected"]:
            lines.append("    rejected: " + ", ".join(f"{r} {n}" for r, n in s["rejected"].items()))
        q = s.get("queue_drops")
        if q and q.get("dropped_records"):
            lines.append(
                f"    dropped live, before the log (a flood): {q['dropped_records']} records, "
                f"{q.get('dropped_bytes', 0)} bytes, {q.get('floods', 0)} flood(s)"
            )
        c = s["clock"]
        if c:
            skew = f"{c['skew_ppm']:.1f} ppm" if c["skew_ppm"] is not None else "-"
            jit = f"{c['jitter_s'] * 1e3:.2f} ms" if c["jitter_s"] is not None else "-"
            lines.append(
                f"    clock: skew {skew}, jitter {jit}, dropped {c['dropped']}, "
                f"duplicates {c['duplicates']}, out-of-order {c['out_of_order']}, "
                f"jumps {c['jumps']}, wraps {c['wraps']}"
            )
    return "\n".join(lines)
