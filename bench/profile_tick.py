"""Where a ``companion run`` tick's time goes: each stage of the live loop, per INS tick.

Run:  .venv/bin/python bench/profile_tick.py [--seconds 30] [--model dead_reckoning|FILE]

A simulated session is played in real time (``--speed``) by one reader thread per source into
the service's own objects, built as ``companion run`` builds them: the threaded
:class:`~companion.session.acquisition.Acquisition` with its per-source budgets, the field log
(:class:`~companion.service.fieldlog.FieldLog`: raw session and ``estimates.csv``), the
frontend, the navigation core with the engine ``--model`` names, the MAVLink adapter sending to
a bench autopilot on 127.0.0.1 (UDP, with its tlog) and the status collector with its status
file. The loop below is ``run_service``'s loop with timers around its stages.

Two passes over the same session, each with fresh objects:

* **bare**: no timers but the two ends of each tick: from the moment the reader's read returned
  (the record's reception, where the service stamps it) to the solution handed to MAVLink
  (``submit`` returned: bytes written when an output was due). This is the figure the
  service reports as ``latency_ms``.
* **staged**: every stage wrapped in ``perf_counter_ns`` timers (exclusive times: a stage's
  inner stages are subtracted). Each timer costs ~0.2-0.5 us, so the staged figures are upper
  bounds; their sum is printed beside the staged pass's own end-to-end tick.

Ticks are INS records that produced a solution; those that wrote MAVLink bytes are shown apart
from those that did not. The per-loop work after each batch (MAVLink poll, health, status) is
not inside a tick but delays the next one: it is printed per loop. ``--cprofile FILE`` also
writes a cProfile of the staged pass (for the detail of one stage).
"""

from __future__ import annotations

import argparse
import cProfile
import os
import sys
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

if TYPE_CHECKING:
    from drivers.source import SourceKind

ns = time.perf_counter_ns

#: Stages in loop order, with what each covers.
STAGES: dict[str, str] = {
    "handoff": "queue hand-off: reader's read returned -> main loop has the record",
    "fieldlog": "field-log write of the raw record (SessionWriter.write, its tick)",
    "decode": "codec (SourcePipeline.push less the clock)",
    "clock": "sensor clock / time of validity (SourcePipeline._on_clock)",
    "frontend": "frontend: local frame, lever arm, sonar, counts (Frontend.push, rest)",
    "row": "row builder (models.rows.RowBuilder.push)",
    "model": "propagation model step (the estimator's stepper)",
    "estimator": "estimator step and fixes, less the model",
    "continuity": "continuity (CorrectionSpreader)",
    "solution": "NavSolution build and checks (NavCore._solution)",
    "nav": "navigation core, rest (NavCore.push)",
    "schedule": "MAVLink scheduling (submit, due, context: MavlinkAdapter.submit, rest)",
    "compose": "MAVLink compose (OutputScheduler.compose: field values, or message objects)",
    "pack": "MAVLink pack (packer.frame_v2, or pymavlink MAVLink.send, less the write)",
    "send": "UDP send (the link's write)",
    "tlog": "tlog write",
    "sent": "counters after a send (MavlinkAdapter._send, rest)",
    "estimates": "estimates.csv line",
    "bridge": "bridge, rest (health window, fix bookkeeping, latency)",
    "charge": "decode-time charge to the source's budget",
}
#: Work done once per loop after each batch (not inside a tick).
LOOP_STAGES: dict[str, str] = {
    "poll": "Bridge.tick: MAVLink poll (read, timers, due sends) and health",
    "status": "status hooks: field-log check, queues, StatusCollector, status line and file",
}


class Timers:
    """Exclusive stage times (ns) of the record being processed."""

    def __init__(self) -> None:
        self.cur: dict[str, int] = defaultdict(int)
        self._stack: list[int] = []

    def wrap(self, fn: Callable[..., Any], stage: str) -> Callable[..., Any]:
        stack = self._stack

        def timed(*a: Any, **k: Any) -> Any:
            t0 = ns()
            stack.append(0)
            try:
                return fn(*a, **k)
            finally:
                el = ns() - t0
                inner = stack.pop()
                self.cur[stage] += el - inner
                if stack:
                    stack[-1] += el

        return timed

    def patch(self, obj: Any, attr: str, stage: str) -> None:
        setattr(obj, attr, self.wrap(getattr(obj, attr), stage))

    def take(self) -> dict[str, int]:
        out = dict(self.cur)
        self.cur.clear()
        return out


def _pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))]


def _paced_transports(reader: Any, speed: float, stamps: dict[int, int]) -> list[Any]:
    """One reader per source, each pacing its records at the recording's time (one shared
    start), and stamping the moment its read returns (``stamps[id(record)]``)."""
    from drivers.errors import TransportClosed
    from drivers.transports.base import Transport

    start: list[tuple[float, float]] = []
    lock = threading.Lock()

    class Paced(Transport):
        kind: ClassVar[SourceKind] = "bytes"

        def __init__(self, source: str) -> None:
            super().__init__(source)
            self._it: Iterator[Any] | None = None
            self._next: Any = None

        def _open(self) -> None:
            self._it = reader.iter_source(self.source)

        def _read(self, timeout_s: float) -> Any:
            assert self._it is not None
            rec = self._next or next(self._it, None)
            if rec is None:
                raise TransportClosed("end")
            with lock:
                if not start:
                    start.append((rec.t_host_s - 0.5, time.monotonic()))
            t0_rec, t0_wall = start[0]
            wait = t0_wall + (rec.t_host_s - t0_rec) / speed - time.monotonic()
            if wait > timeout_s:
                self._next = rec
                time.sleep(timeout_s)
                return None
            if wait > 0:
                time.sleep(wait)
            self._next = None
            stamps[id(rec)] = ns()
            return rec

        def _close(self) -> None:
            self._it = None

    class PacedCan(Paced):
        kind = "can"

    paced = [(PacedCan if s.kind == "can" else Paced)(n) for n, s in reader.sources.items()]
    paced.append(start)  # type: ignore[arg-type]  # the shared start, for the clock
    return paced


def run_pass(
    session: Path,
    model: str,
    speed: float,
    staged: bool,
    tmp: Path,
    prof: Any = None,
    struct_packer: bool = True,
    name: str = "",
) -> dict[str, Any]:
    """One pass of the session through the service's objects; per-tick and per-loop figures.
    ``struct_packer`` False: GPS_INPUT / VPE through pymavlink's message objects (the old path,
    for a before/after in the same run)."""
    import companion.mavlink.adapter as adapter_mod
    from companion.config import EngineConfig
    from companion.mavlink import MavlinkAdapter
    from companion.mavlink.config import MavlinkConfig
    from companion.service.bridge import ESTIMATES_HEADER, Bridge, load_engine, nav_settings
    from companion.service.fieldlog import FieldLog
    from companion.service.status_collect import StatusCollector
    from companion.service.status_model import View, as_dict, status_line
    from companion.service.statusfile import StatusFileWriter
    from companion.session.acquire import Acquisition
    from companion.session.budget import priorities_of
    from companion.session.format import SessionReader, SessionWriter
    from companion.session.replay import frontend_for
    from companion.sim.autopilot import BenchAutopilot

    reader = SessionReader(session)
    stamps: dict[int, int] = {}
    transports = _paced_transports(reader, speed, stamps)
    start: list[tuple[float, float]] = transports.pop()

    def clock() -> float:  # the session's time, running in real time (x speed)
        if not start:
            return 0.0
        t0_rec, t0_wall = start[0]
        return t0_rec + (time.monotonic() - t0_wall) * speed

    ap = BenchAutopilot()
    ap_stop = threading.Event()

    def serve() -> None:  # the autopilot of the bench: heartbeats, answers, counts
        while not ap_stop.is_set():
            ap.pump(time.monotonic())
            time.sleep(0.005)

    ap_thread = threading.Thread(target=serve, daemon=True)
    ecfg = EngineConfig(model=model)
    engine = load_engine(ecfg)
    run_dir = tmp / (name or ("staged" if staged else "bare"))
    run_dir.mkdir()
    mcfg = MavlinkConfig.from_mapping(
        {
            "connection": f"udpout:127.0.0.1:{ap.port}",
            "outputs": ["gps_input", "vision_position_estimate"],
            "rates_hz": {"gps_input": 10.0, "vision_position_estimate": 20.0},
        }
    )
    frontend = frontend_for(reader)
    adapter = MavlinkAdapter(
        mcfg, frontend.origin, clock=clock, tlog_dir=run_dir, struct_packer=struct_packer
    )

    def make_writer(d: Path) -> SessionWriter:
        return SessionWriter(
            d, reader.sources, monotonic_anchor_s=clock(), clock=clock, flush_by_receive=True
        )

    def tlog_state() -> tuple[int, str | None]:
        st = adapter.status()
        return st.tlog_dropped, st.tlog_error

    field_log = FieldLog(
        run_dir,
        make_writer,
        min_free_mib=50.0,
        clock=clock,
        tlog=tlog_state,
        estimates_header=ESTIMATES_HEADER,
    )
    codecs = {n: s.codec for n, s in reader.sources.items()}
    acq = Acquisition(transports, writer=None, priorities=priorities_of(codecs), clock=clock)
    nav = engine.nav(nav_settings(ecfg))
    bridge = Bridge(
        frontend,
        nav,
        adapter=adapter,
        codecs=codecs,
        clock=clock,
        estimates=field_log.estimates,
        overload=acq.flood_detail,
        engine_notes=engine.notes,
        engine_setup=engine.setup,
        write_header=False,
    )
    bridge.extra_health["logging"] = field_log.state
    status_writer = StatusFileWriter(str(run_dir / "status.json"))
    collector = StatusCollector(
        bridge,
        field_log=field_log,
        acquisition=acq,
        status_writer=status_writer,
        status_interval_s=0.5,
        pid=os.getpid(),
    )
    tm = Timers()
    writer = field_log.writer
    write_rec = writer.write if writer is not None else (lambda rec: None)
    if staged:
        write_rec = tm.wrap(write_rec, "fieldlog")
        for pipe in frontend.pipelines.values():
            tm.patch(pipe, "push", "decode")
            tm.patch(pipe, "_on_clock", "clock")
        tm.patch(frontend, "push", "frontend")
        tm.patch(nav.builder, "push", "row")
        tm.patch(nav, "push", "nav")
        tm.patch(nav, "_solution", "solution")
        tm.patch(nav.spreader, "step", "continuity")
        make = nav.make_estimator

        def make_timed(*a: Any, **k: Any) -> Any:
            est = make(*a, **k)
            tm.patch(est, "step", "estimator")
            tm.patch(est, "fix", "estimator")
            if hasattr(est, "_stepper"):
                tm.patch(est._stepper, "step", "model")
            return est

        nav.make_estimator = make_timed
        tm.patch(adapter, "submit", "schedule")
        tm.patch(adapter._schedule, "compose", "compose")
        tm.patch(adapter, "_send", "sent")
        tm.patch(adapter._mav, "send", "pack")
        frame_v2 = adapter_mod.frame_v2
        adapter_mod.frame_v2 = tm.wrap(frame_v2, "pack")
        tm.patch(adapter._sink, "write", "send")
        if adapter._tlog is not None:
            tm.patch(adapter._tlog, "write", "tlog")
        if field_log.estimates is not None:
            tm.patch(field_log.estimates, "write", "estimates")
        push = tm.wrap(bridge.push, "bridge")
        charge = tm.wrap(acq.charge, "charge")
    else:
        push, charge = bridge.push, acq.charge

    ticks: list[tuple[bool, int, dict[str, int]]] = []  # (wrote bytes, e2e ns, stages)
    loops: dict[str, list[int]] = {k: [] for k in LOOP_STAGES}
    next_status = clock()
    perf = time.perf_counter
    ap_thread.start()
    acq.start()
    acq.wait_ready(5.0)
    if prof is not None:
        prof.enable()
    try:
        while not acq.finished:
            for rec in acq.records(0.02):
                t_got = ns()
                stamp = stamps.pop(id(rec), t_got)
                write_rec(rec)
                before, sent0 = bridge.solutions, adapter.sent_total
                t0 = perf()
                push(rec)
                charge(rec, perf() - t0)
                t_done = ns()
                if bridge.solutions != before:
                    st = tm.take()
                    st["handoff"] = t_got - stamp
                    ticks.append((adapter.sent_total != sent0, t_done - stamp, st))
                else:
                    tm.take()
            if writer is not None:
                writer.tick()
            t0n = ns()
            bridge.tick(0.0)
            t1n = ns()
            now = clock()
            queues = None
            due = now >= next_status
            if due:
                next_status = now + 0.5
                field_log.check()
                queues = acq.queue_status()
                field_log.note_drops(queues)
            collector.begin_tick(now, queues)
            if due:
                status = collector.current()
                status_line(status)
                status_writer.submit(as_dict(status, View.FILE))
            t2n = ns()
            loops["poll"].append(t1n - t0n)
            loops["status"].append(t2n - t1n)
    finally:
        if prof is not None:
            prof.disable()
        acq.stop()
        bridge.finish(clock())
        field_log.close()
        adapter.close()
        status_writer.close()
        ap_stop.set()
        ap_thread.join(2)
        ap.close()
        if staged:
            adapter_mod.frame_v2 = frame_v2
    return {"ticks": ticks, "loops": loops, "vpe": ap.counts["VISION_POSITION_ESTIMATE"]}


def _row(name: str, xs_ns: list[float]) -> str:
    us = [x / 1e3 for x in xs_ns]
    mean = sum(us) / len(us) if us else float("nan")
    return f"  {name:<12}{mean:>9.1f}{_pct(us, 0.5):>9.1f}{_pct(us, 0.99):>9.1f}"


def report(results: dict[str, dict[str, Any]]) -> None:
    head = f"  {'stage':<12}{'mean us':>9}{'p50 us':>9}{'p99 us':>9}"
    for name, p in results.items():
        label = name + (" pass (stage timers)" if "staged" in name else " pass (no stage timers)")
        print(f"\n{label}: VPE received by the bench autopilot {p['vpe']}")
        print(head)
        for wrote, what in ((True, "wrote bytes"), (False, "no bytes")):
            e2e = [e for w, e, _ in p["ticks"] if w is wrote]
            print(_row("tick", e2e) + f"   n={len(e2e)} ticks, {what}")
    for name, staged in results.items():
        if "staged" in name:
            _stages(name, staged, head)


def _stages(name: str, staged: dict[str, Any], head: str) -> None:
    print(f"\nper stage, ticks that wrote bytes ({name} pass; upper bounds: each timer adds)")
    print(head)
    rows = [st for w, _, st in staged["ticks"] if w]
    total = [0.0] * len(rows)
    for k in STAGES:
        vals = [float(st.get(k, 0)) for st in rows]
        total = [a + b for a, b in zip(total, vals, strict=True)]
        print(_row(k, vals) + f"   {STAGES[k]}")
    print(_row("sum", total) + "   the stages added up, per tick")
    print(_row("tick", [float(e) for w, e, _ in staged["ticks"] if w]) + "   measured end to end")
    print("\nper loop, after each batch (not inside a tick; delays the next one)")
    print(head)
    for k, v in staged["loops"].items():
        print(_row(k, [float(x) for x in v]) + f"   {LOOP_STAGES[k]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0, help="session seconds per pass")
    ap.add_argument("--speed", type=float, default=1.0, help="x real time (1: as a dive)")
    ap.add_argument("--model", default="dead_reckoning", help="dead_reckoning or a model file")
    ap.add_argument("--session", type=Path, help="a recorded session (default: simulated)")
    ap.add_argument("--cprofile", type=Path, help="write a cProfile of the staged pass here")
    ap.add_argument(
        "--passes",
        default="bare,staged",
        help="which passes, in order: bare, staged, and either with -pymavlink (GPS_INPUT and "
        "VPE through pymavlink's message objects: the path before the struct packer)",
    )
    args = ap.parse_args()

    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate

    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} at the start")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        session = args.session
        if session is None:
            session = tmp / "session"
            sim = SimConfig(scenario="s1", duration_s=args.seconds + 5.0, seed=5)
            write_session(simulate(sim), session)
        results: dict[str, dict[str, Any]] = {}
        for i, name in enumerate(args.passes.split(",")):
            kind, _, path = name.partition("-")
            if kind not in ("bare", "staged") or path not in ("", "pymavlink"):
                raise SystemExit(f"unknown pass {name!r}")
            prof = cProfile.Profile() if kind == "staged" and args.cprofile else None
            results[name] = run_pass(
                session,
                args.model,
                args.speed,
                kind == "staged",
                tmp,
                prof,
                struct_packer=path != "pymavlink",
                name=f"{i}-{name}",
            )
            print(f"pass {name} done, load average {os.getloadavg()[0]:.2f}", flush=True)
            if prof is not None:
                prof.dump_stats(str(args.cprofile))
        report(results)
    print(f"model {args.model}; speed {args.speed:g}x; python {sys.version.split()[0]}")
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())} at the end")


if __name__ == "__main__":
    main()
