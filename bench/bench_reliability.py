"""The service under load and abuse: a soak at 10x the nominal rates, and garbage floods.

Run:  .venv/bin/python bench/bench_reliability.py [--minutes 30] [--flood-seconds 40]
      [--skip-soak] [--skip-flood]

``companion run`` runs as its own process, as systemd would start it, reading real transports:
INS ``$VNYMR`` on a pty (serial), DVL as SLCAN over a pty read by python-can's ``slcan``
interface, USBL over UDP on 127.0.0.1; a bench autopilot (:class:`BenchAutopilot`) takes its
MAVLink. The sensors are a simulated dive (``companion.sim``) played in real time by this
script's own player, which can spoil what it sends:

* **soak** (issue 9's acceptance: 30 minutes by default, ``--minutes``): INS and DVL at 200 Hz
  (10x the nominal 20 Hz), 1 % of the INS and USBL lines corrupted by the simulator's wire
  model and 1 % of the SLCAN lines made unreadable (a non-hex identifier: python-can's slcan
  backend raises ValueError on it). Measured every 10 s from ``/proc`` and the service's
  status file: resident memory (growth after the first minute, the target is < 5 MB), every
  source's health (alive = decoding: ``ok`` or ``degraded``, never ``stale``/``waiting``),
  reader reopens (the target is 0: nothing else is injected), unreadable inputs, solutions and
  MAVLink messages the autopilot received.
* **flood**: the per-tick latency the service reports (reception of an INS record to its
  solution handed to MAVLink, p50/p99 over the run's last ticks) without garbage, then with 50
  kB/s of ``$`` on the INS port itself (the issue measured p50 492 ms at 46 kB/s), then with
  50 kB/s of random bytes on a fourth, separate serial port; the target is within 2x of clean.
  On a shared machine those wall-clock figures carry every other process's load, so the same
  three cases are also run in process through the field log and the bridge (``offline_cost``):
  the tick's own processing time and the main loop's CPU per second of session.

Each figure printed is what was measured in this run, on this machine, for the duration given.
"""

from __future__ import annotations

import argparse
import json
import random
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

RATE_HZ = 200.0  # 10x the nominal 20 Hz of INS and DVL
CORRUPT = 0.01


def _rss_kib(pid: int) -> tuple[int, int]:
    vals = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        k, _, v = line.partition(":")
        if k in ("VmRSS", "VmHWM"):
            vals[k] = int(v.split()[0])
    return vals.get("VmRSS", 0), vals.get("VmHWM", 0)


def make_session(
    path: Path, seconds: float, rate_hz: float = RATE_HZ, corrupt: float = CORRUPT
) -> None:
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate, with_overrides

    cfg = with_overrides(
        SimConfig(scenario="s1", duration_s=seconds, seed=17),
        {
            "ins.rate_hz": rate_hz,
            "ins.baudrate": 921600,  # 200 Hz of $VNYMR is 24 kB/s: more than 115200 baud carry
            "dvl.rate_hz": rate_hz,
            "wire.corrupt_prob": corrupt,
        },
    )
    write_session(simulate(cfg), path)


class SensorPlayer:
    """Plays a session's ins/dvl/usbl records in real time onto a pty, an SLCAN pty and UDP,
    looping at its end; ``slcan_corrupt`` spoils that share of the SLCAN lines; ``flood``
    writes garbage at ``flood_bps`` onto the INS pty (``"ins"``) or a separate pty
    (``"aux"``), between whole lines."""

    def __init__(
        self,
        session: Path,
        links: dict[str, Path],
        usbl_port: int,
        *,
        slcan_corrupt: float = 0.0,
        flood: str | None = None,
        flood_bps: float = 50_000.0,
        flood_pattern: str = "dollar",
    ) -> None:
        from companion.session.format import SessionReader
        from drivers.transports.pty import PtyOptions, PtyTransport

        self.reader = SessionReader(session)
        self.records = [r for r in self.reader.iter_merged() if r.source in ("ins", "dvl", "usbl")]
        self.ptys = {
            name: PtyTransport(name, PtyOptions(link=str(link), grace_s=0.5))
            for name, link in links.items()
        }
        for p in self.ptys.values():
            p.open()
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.usbl = ("127.0.0.1", usbl_port)
        self.slcan_corrupt = slcan_corrupt
        self.flood = flood
        self.flood_bps = flood_bps
        self.flood_pattern = flood_pattern
        self.stop = threading.Event()
        self.locks = {name: threading.Lock() for name in self.ptys}
        self.sent: Counter[str] = Counter()
        self.spoiled = 0
        self.flood_bytes = 0
        self.dropped = 0
        self._rng = random.Random(5)
        self._threads: list[threading.Thread] = []
        #: (wall monotonic time, session time, loop) of INS writes, every half second: what
        #: maps the service's times of validity back onto the session's truth.
        self.timeline: list[tuple[float, float, int]] = []

    def _write(self, name: str, data: bytes) -> None:
        with self.locks[name]:
            self.dropped += self.ptys[name].write(data)

    def _play(self) -> None:
        """Everything due is written at once, per output (one write per output and wake-up:
        a Python writer cannot afford a system call per record at 1000 records/s)."""
        from drivers.codecs.slcan import slcan_encode

        recs = self.records
        first = recs[0].t_host_s
        span = recs[-1].t_host_s - first
        offset = 0.0
        t0 = time.monotonic()
        i = 0
        loop = 0
        next_mark = 0.0
        while not self.stop.is_set():
            if i == len(recs):
                i = 0
                loop += 1
                offset += span + 0.05  # loop: the session again, continuing the timeline
            now = time.monotonic() - t0 - offset
            due = recs[i].t_host_s - first
            if due > now:
                time.sleep(min(0.005, due - now))
                continue
            ins, dvl = bytearray(), bytearray()
            while i < len(recs) and recs[i].t_host_s - first <= now:
                r = recs[i]
                i += 1
                if r.source == "ins":
                    ins += r.data
                elif r.source == "usbl":
                    self.udp.sendto(r.data, self.usbl)
                elif r.can is not None and not r.can.is_error_frame:
                    line = slcan_encode(r.can)
                    if self._rng.random() < self.slcan_corrupt:
                        line = line[:1] + b"G" + line[2:]  # not hex: python-can ValueError
                        self.spoiled += 1
                    dvl += line
                self.sent[r.source] += 1
            if ins:
                self._write("ins", bytes(ins))
                wall = time.monotonic()
                if wall >= next_mark:
                    next_mark = wall + 0.5
                    self.timeline.append((wall, recs[i - 1].t_host_s, loop))
            if dvl:
                self._write("dvl", bytes(dvl))

    def _flood(self) -> None:
        assert self.flood is not None
        piece = 1024
        period = piece / self.flood_bps
        next_t = time.monotonic()
        while not self.stop.is_set():
            data = b"$" * piece if self.flood_pattern == "dollar" else self._rng.randbytes(piece)
            self._write(self.flood, data)
            self.flood_bytes += piece
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))

    def start(self) -> None:
        self._threads.append(threading.Thread(target=self._play, daemon=True))
        if self.flood is not None:
            self._threads.append(threading.Thread(target=self._flood, daemon=True))
        for t in self._threads:
            t.start()

    def close(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(5.0)
        for p in self.ptys.values():
            p.close()
        self.udp.close()


def _config(
    tmp: Path,
    links: dict[str, Path],
    usbl_port: int,
    ap_port: int,
    session: Path,
    extra_sources: str = "",
) -> Path:
    aux = extra_sources
    if "aux" in links:
        aux += (
            f'[sources.aux]\ncodec = "gga"\n'
            f'transport = {{ type = "serial", port = "{links["aux"]}", baudrate = 115200 }}\n'
        )
    cfg = tmp / "bridge.toml"
    cfg.write_text(f"""
version = 1
[sources.ins]
codec = "vectornav"
transport = {{ type = "serial", port = "{links["ins"]}", baudrate = 921600 }}
[sources.dvl]
codec = "dvl_can"
transport = {{ type = "can", interface = "slcan", channel = "{links["dvl"]}", sleep_after_open = 0.2 }}
[sources.usbl]
codec = "usbl"
transport = {{ type = "udp", host = "127.0.0.1", port = {usbl_port} }}
extra = {{ lever_arm_body_m = {_usbl_lever(session)} }}
{aux}
[origin]
{_origin(session)}
[mavlink]
connection = "udpout:127.0.0.1:{ap_port}"
outputs = ["gps_input", "vision_position_estimate"]
rates_hz = {{ gps_input = 10.0, vision_position_estimate = 20.0 }}
[service]
status_file = "{tmp / "status.json"}"
status_interval_s = 1.0
[logging]
dir = "{tmp / "logs"}"
max_file_mib = 16
""")
    return cfg


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Run:
    """One ``companion run`` process with its player and bench autopilot (``extra_sources``:
    more ``[sources.*]`` tables for the config; ``usbl_port``: the USBL's UDP port)."""

    def __init__(
        self,
        tmp: Path,
        session: Path,
        *,
        extra_sources: str = "",
        usbl_port: int | None = None,
        **player_kw: Any,
    ) -> None:
        from companion.sim.autopilot import BenchAutopilot

        tmp.mkdir(parents=True, exist_ok=True)
        self.tmp = tmp
        links = {"ins": tmp / "ins-pty", "dvl": tmp / "dvl-pty"}
        if player_kw.get("flood") == "aux":
            links["aux"] = tmp / "aux-pty"
        usbl_port = usbl_port or _free_udp_port()
        self.usbl_port = usbl_port
        self.ap = BenchAutopilot()
        self.player = SensorPlayer(session, links, usbl_port, **player_kw)
        cfg = _config(tmp, links, usbl_port, self.ap.port, session, extra_sources)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "companion", "run", "--config", str(cfg)],
            stderr=open(tmp / "stderr.log", "w"),  # noqa: SIM115 (closed with the process)
        )
        # Start playing once the service is up (its status file lists the sources: the readers
        # have opened their ports; on a loaded machine start-up takes seconds, not a fixed 2).
        t_up = time.monotonic() + 30.0
        while time.monotonic() < t_up and self.proc.poll() is None:
            if self.status().get("sources"):
                break
            time.sleep(0.05)
        time.sleep(0.5)  # SLCAN: open + 0.2 s
        self.player.start()
        self.t_start = time.monotonic()

    def status(self) -> dict[str, Any]:
        try:
            return dict(json.loads((self.tmp / "status.json").read_text()))
        except (OSError, ValueError):
            return {}

    def status_now(self) -> dict[str, Any]:
        """The status written after this call (the service writes it every second)."""
        path = self.tmp / "status.json"
        try:
            before = path.stat().st_mtime_ns
        except OSError:
            before = 0
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            self.pump_for(0.05)
            try:
                if path.stat().st_mtime_ns != before:
                    break
            except OSError:
                pass
        return self.status()

    def pump_for(self, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self.ap.pump(time.monotonic())
            time.sleep(0.005)

    def close(self) -> int:
        self.proc.terminate()
        rc = self.proc.wait(30)
        self.player.close()
        self.ap.close()
        return rc


def _usbl_lever(session: Path) -> str:
    """The simulated USBL transponder's lever arm, as the install would configure it."""
    sim = json.loads((session / "sim.json").read_text())
    return json.dumps(sim["config"]["usbl"]["transponder_lever_arm_m"])


def _origin(session: Path) -> str:
    """The simulation's origin as ``[origin]`` keys (so the service's local frame is known)."""
    c = json.loads((session / "sim.json").read_text())["config"]
    return (
        f"latitude_deg = {c['origin_latitude_deg']}\nlongitude_deg = {c['origin_longitude_deg']}"
        f"\naltitude_m = {c['origin_altitude_m']}"
    )


#: Solutions in the first seconds of each pass over the looped session are not scored: the
#: loop jumps the vehicle back to the start, and the estimator must reacquire.
REACQUIRE_S = 30.0


def position_error(run: Run, session: Path) -> dict[str, Any]:
    """The service's estimates (its field log's ``estimates.csv``) against the simulator's
    truth: each estimate's time of validity is mapped back to session time through the
    player's timeline; the first :data:`REACQUIRE_S` of every pass are left out."""
    import numpy as np

    from drivers.geodesy import GeoPoint, LocalFrame

    files = sorted((run.tmp / "logs").glob("*/estimates.csv"))
    tl = run.player.timeline
    if not files or len(tl) < 2:
        return {"error": "no estimates.csv or no timeline"}
    est = np.genfromtxt(files[-1], delimiter=",", names=True, usecols=(0, 1, 2))
    tr = np.genfromtxt(session / "truth.csv", delimiter=",", names=True)
    c = json.loads((session / "sim.json").read_text())["config"]
    frame = LocalFrame(GeoPoint(c["origin_latitude_deg"], c["origin_longitude_deg"]))
    truth = np.array([frame.to_local(a, b) for a, b in zip(tr["latitude_deg"], tr["longitude_deg"], strict=True)])  # fmt: skip
    wall = np.array([w for w, _, _ in tl])
    k = np.clip(np.searchsorted(wall, est["t_valid_s"], side="right") - 1, 0, len(tl) - 1)
    sess = np.array([tl[j][1] for j in k]) + (est["t_valid_s"] - wall[k])
    loops = np.array([tl[j][2] for j in k])
    first = {lp: min(s for w, s, lq in tl if lq == lp) for lp in set(loops.tolist())}
    keep = np.array([s - first[lp] >= REACQUIRE_S for s, lp in zip(sess, loops, strict=True)])
    keep &= (sess >= tr["t_host_s"][0]) & (sess <= tr["t_host_s"][-1])
    if not keep.any():
        return {"error": "no estimate to score"}
    rn = np.interp(sess[keep], tr["t_host_s"], truth[:, 0])
    re_ = np.interp(sess[keep], tr["t_host_s"], truth[:, 1])
    err = np.hypot(est["north_m"][keep] - rn, est["east_m"][keep] - re_)
    return {
        "n": int(err.size),
        "passes": len(first),
        "rmse_m": float(np.sqrt(np.mean(err**2))),
        "p95_m": float(np.percentile(err, 95)),
        "max_m": float(err.max()),
    }


def soak(tmp: Path, minutes: float) -> dict[str, Any]:
    seconds = minutes * 60.0
    session = tmp / "soak-session"
    length = min(seconds, 600.0) + 10.0
    print(
        f"simulating {length:.0f} s at {RATE_HZ:g} Hz INS/DVL (looped if shorter) ...", flush=True
    )
    make_session(session, length)
    run = Run(tmp / "soak", session, slcan_corrupt=CORRUPT)
    samples: list[tuple[float, int, dict[str, Any]]] = []
    states: dict[str, Counter[str]] = {}
    print(
        f"{'t s':>6}{'RSS MiB':>9}{'ins':>10}{'dvl':>10}{'usbl':>8}{'VPE':>8}"
        f"{'reopens':>9}{'bad SLCAN':>10}  states",
        flush=True,
    )
    t0 = time.monotonic()
    next_print = 60.0
    while time.monotonic() - t0 < seconds:
        run.pump_for(10.0)
        el = time.monotonic() - t0
        rss, _ = _rss_kib(run.proc.pid)
        st = run.status()
        samples.append((el, rss, st))
        for name, src in st.get("sources", {}).items():
            states.setdefault(name, Counter())[src["state"]] += 1
        if el >= next_print or el >= seconds:
            next_print += 60.0
            tr = st.get("transports", {})
            reopens = sum(t.get("reopens", 0) for t in tr.values())
            bad = sum(tr.get("dvl", {}).get("bad_input", {}).values())
            s = st.get("sources", {})
            print(
                f"{el:>6.0f}{rss / 1024:>9.1f}{s.get('ins', {}).get('decoded', 0):>10}"
                f"{s.get('dvl', {}).get('decoded', 0):>10}{s.get('usbl', {}).get('decoded', 0):>8}"
                f"{run.ap.counts['VISION_POSITION_ESTIMATE']:>8}{reopens:>9}{bad:>10}  "
                + " ".join(f"{n}={v['state']}" for n, v in s.items()),
                flush=True,
            )
    final = run.status()
    _, hwm = _rss_kib(run.proc.pid)
    vpe = run.ap.counts["VISION_POSITION_ESTIMATE"]
    gps = run.ap.counts["GPS_INPUT"]
    rc = run.close()
    pos = position_error(run, session)
    print(
        "position error of what the service sent against the simulator's truth "
        f"({RATE_HZ:g} Hz INS/DVL, first {REACQUIRE_S:g} s of each pass left out): "
        + (
            f"RMSE {pos['rmse_m']:.3f} m, p95 {pos['p95_m']:.3f} m, max {pos['max_m']:.2f} m "
            f"over {pos['n']} solutions, {pos['passes']} pass(es)"
            if "rmse_m" in pos
            else pos["error"]
        ),
        flush=True,
    )
    warm = [rss for el, rss, _ in samples if el >= 60.0]
    tr = final.get("transports", {})
    return {
        "seconds": time.monotonic() - t0,
        "rss_warm_mib": warm[0] / 1024 if warm else float("nan"),
        "rss_end_mib": warm[-1] / 1024 if warm else float("nan"),
        "rss_growth_mib": (warm[-1] - warm[0]) / 1024 if len(warm) > 1 else float("nan"),
        "rss_max_after_warm_mib": max(warm) / 1024 if warm else float("nan"),
        "peak_rss_mib": hwm / 1024,
        "states": {n: dict(c) for n, c in states.items()},
        "reopens": {n: t.get("reopens", 0) for n, t in tr.items()},
        "errors": {n: t.get("errors", {}) for n, t in tr.items()},
        "bad_input": {n: t.get("bad_input", {}) for n, t in tr.items()},
        "spoiled_slcan": run.player.spoiled,
        "sent": dict(run.player.sent),
        "decoded": {n: s["decoded"] for n, s in final.get("sources", {}).items()},
        "rejected": {n: s["rejected_by_reason"] for n, s in final.get("sources", {}).items()},
        "solutions": final.get("solutions"),
        "vpe": vpe,
        "gps_input": gps,
        "latency_ms": final.get("latency_ms"),
        "logging": final.get("logging", {}).get("state"),
        "position_error": pos,
        "exit_code": rc,
    }


def flood(tmp: Path, seconds: float) -> list[dict[str, Any]]:
    session = tmp / "flood-session"
    print(f"simulating {seconds + 10:.0f} s for the flood runs ...", flush=True)
    make_session(session, seconds + 10.0)
    out = []
    cases = [
        ("clean", {}),
        ("50 kB/s '$' on the INS port", {"flood": "ins", "flood_pattern": "dollar"}),
        ("50 kB/s random bytes on a 4th port", {"flood": "aux", "flood_pattern": "random"}),
    ]
    for label, kw in cases:
        run = Run(tmp / f"flood-{len(out)}", session, **kw)
        run.pump_for(seconds)
        st = run.status()
        el = time.monotonic() - run.t_start
        vpe = run.ap.counts["VISION_POSITION_ESTIMATE"]
        fb = run.player.flood_bytes
        run.close()
        lat = st.get("latency_ms", {})
        out.append(
            {
                "case": label,
                "p50_ms": lat.get("p50"),
                "p99_ms": lat.get("p99"),
                "max_ms": lat.get("max"),
                "n": lat.get("n"),
                "vpe_hz": vpe / el,
                "flood_kBps": fb / el / 1000.0,
                "ins": st.get("sources", {}).get("ins", {}),
                "aux": st.get("sources", {}).get("aux"),
                "seconds": el,
            }
        )
        r = out[-1]
        print(
            f"  {label:<36} p50 {r['p50_ms']} ms  p99 {r['p99_ms']} ms  max {r['max_ms']} ms  "
            f"(n {r['n']})  VPE {r['vpe_hz']:.1f} Hz  flood {r['flood_kBps']:.1f} kB/s  "
            f"ins {r['ins'].get('state')} rejected {r['ins'].get('rejected_by_reason')}",
            flush=True,
        )
    return out


def offline_cost(tmp: Path, seconds: float) -> list[dict[str, Any]]:
    """The main loop's own work, in one process, without the machine's other load: the flood
    session's records (and 50 kB/s of garbage in session time, 1 KiB every 20 ms) through the
    field log writer and the bridge (frontend, navigation core) exactly as ``run`` does them.
    Per INS tick: the time from the push of the record to its solution (perf_counter, p50 and
    p99); per session second: CPU spent (process_time), and on the garbage alone."""
    import dataclasses

    from companion.config import EngineConfig
    from companion.service.bridge import Bridge, load_engine, nav_settings
    from companion.service.nav import NavCore
    from companion.session.format import SessionReader, SessionWriter
    from drivers.frames import Received
    from drivers.frontend import Frontend
    from drivers.source import SourceSpec

    session = tmp / "flood-session"
    if not session.exists():
        make_session(session, seconds + 10.0)
    reader = SessionReader(session)
    recs = [r for r in reader.iter_merged() if r.source in ("ins", "dvl", "usbl")]
    rng = random.Random(3)
    out = []
    for label, where, pattern in (
        ("clean", None, ""),
        ("'$' on the INS port", "ins", "dollar"),
        ("random bytes on a 4th port", "aux", "random"),
    ):
        sources = {n: reader.sources[n] for n in ("ins", "dvl", "usbl")}
        dbc = reader.dbc_path("dvl")
        sources["dvl"] = dataclasses.replace(
            sources["dvl"], codec_options={**sources["dvl"].codec_options, "dbc": str(dbc)}
        )
        if where == "aux":
            sources["aux"] = SourceSpec("bytes", "gga")
        cfg = EngineConfig()  # the bundled engine (an alpha is not used: the weight is adaptive)
        eng = load_engine(cfg)
        clock = [0.0]
        bridge = Bridge(
            Frontend(sources, None, utc_anchor=reader.utc_anchor),
            NavCore(eng.model, eng.params, eng.options, nav_settings(cfg)),
            clock=lambda clock=clock: clock[0],
            codecs={n: s.codec for n, s in sources.items()},
        )
        writer = SessionWriter(tmp / f"cost-{len(out)}", sources, flush_interval_s=1.0)
        ticks: list[float] = []
        garbage_cpu = 0.0
        next_flood = recs[0].t_host_s
        cpu0 = time.process_time()
        for r in recs:
            todo = [r]
            if where is not None and r.t_host_s >= next_flood:
                next_flood += 1024 / 50_000.0
                junk = b"$" * 1024 if pattern == "dollar" else rng.randbytes(1024)
                if where == "ins" and r.source == "ins":
                    todo = [Received("ins", r.t_host_s, junk + r.data)]
                elif where == "aux":
                    g = Received("aux", r.t_host_s, junk)
                    c = time.process_time()
                    writer.write(g)
                    bridge.push(g)
                    garbage_cpu += time.process_time() - c
            for rec in todo:
                clock[0] = rec.t_host_s
                before = bridge.solutions
                t = time.perf_counter()
                writer.write(rec)
                bridge.push(rec)
                dt = time.perf_counter() - t
                if rec.source == "ins" and bridge.solutions != before:
                    ticks.append(dt)
        cpu = time.process_time() - cpu0
        writer.close()
        span = recs[-1].t_host_s - recs[0].t_host_s
        ticks.sort()
        h = bridge.source_health()
        out.append(
            {
                "case": label,
                "tick_p50_us": 1e6 * ticks[len(ticks) // 2],
                "tick_p99_us": 1e6 * ticks[int(0.99 * len(ticks))],
                "ticks": len(ticks),
                "cpu_per_s_ms": 1e3 * cpu / span,
                "garbage_cpu_per_s_ms": 1e3 * garbage_cpu / span,
                "ins_state": h["ins"].state.value,
                "ins_rejected": dict(bridge.frontend.pipelines["ins"].stats.rejected),
            }
        )
        r0 = out[-1]
        print(
            f"  {label:<28} tick p50 {r0['tick_p50_us']:.0f} us  p99 {r0['tick_p99_us']:.0f} us "
            f"({r0['ticks']} ticks)  main-loop CPU {r0['cpu_per_s_ms']:.0f} ms per session s"
            + (f" (aux garbage {r0['garbage_cpu_per_s_ms']:.1f} ms)" if where == "aux" else "")
            + f"  ins {r0['ins_state']}",
            flush=True,
        )
    return out


#: Issue 18's source floods run on a session at this INS/DVL rate (so the status's recent
#: latency window holds enough ticks) without corruption: what changes is the flood alone.
FLOOD_RATE_HZ = 50.0
MB = 1_000_000


class Flooder:
    """Garbage onto one non-INS source of a running service, over that source's transport.

    ``target``: ``udp`` (the USBL's own UDP port), ``tcp`` (a Water Linked DVL's TCP link: this
    server is what the service's ``dvl2`` source connects to) or ``http`` (a UGPS API that the
    service's ``ugps`` source polls at 20 Hz). ``pattern``: ``lines`` (short complete garbage
    lines at ``bps``: ``$\n`` datagrams of 1 KiB, ``{}\n`` in 64 KiB sends, 50 kB bodies of
    ``{}`` lines), ``long`` (TCP: ``size`` bytes of one line without a newline, as fast as the
    link takes them), ``body`` / ``chunked`` (HTTP: a ``size``-byte body per poll, with a
    Content-Length or streamed chunked). Nothing is sent until :meth:`start`; :meth:`stop`
    ends the garbage (HTTP answers ``{}`` again).
    """

    def __init__(
        self, target: str, pattern: str = "lines", bps: float = MB, size: int = 100 * MB
    ) -> None:
        self.target, self.pattern, self.bps, self.size = target, pattern, bps, size
        self.active = threading.Event()
        self.closed = threading.Event()
        self.sent = 0
        self.port = 0
        self.usbl_port = 0
        self._threads: list[threading.Thread] = []
        self._server: Any = None
        self._conn: socket.socket | None = None
        if target == "tcp":
            self._srv = socket.socket()
            self._srv.bind(("127.0.0.1", 0))
            self._srv.listen(4)
            self._srv.settimeout(0.2)
            self.port = int(self._srv.getsockname()[1])
            self._threads.append(threading.Thread(target=self._tcp, daemon=True))
        elif target == "http":
            self._http()
        elif target == "udp":
            self.usbl_port = _free_udp_port()
            self._threads.append(threading.Thread(target=self._udp, daemon=True))
        else:
            raise ValueError(f"no flood target {target!r}")
        for t in self._threads:
            t.start()

    def extra_sources(self) -> str:
        """The config tables of the flooded source (none for ``udp``: the USBL is flooded)."""
        if self.target == "tcp":
            return (
                '[sources.dvl2]\ncodec = "wl_dvl_json"\n'
                f'transport = {{ type = "tcp", host = "127.0.0.1", port = {self.port} }}\n'
            )
        if self.target == "http":
            return (
                '[sources.ugps]\ncodec = "wl_ugps"\n'
                f'transport = {{ type = "http_poll", host = "127.0.0.1", port = {self.port}, '
                "rate_hz = 20.0 }\n"
            )
        return ""

    @property
    def source(self) -> str:
        return {"tcp": "dvl2", "http": "ugps", "udp": "usbl"}[self.target]

    def start(self) -> None:
        self.active.set()

    def stop(self) -> None:
        self.active.clear()

    def close(self) -> None:
        self.active.clear()
        self.closed.set()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
        for t in self._threads:
            t.join(2.0)

    def _paced(self, send: Any, piece: bytes) -> None:
        """``send(piece)`` at ``bps`` while active."""
        period = len(piece) / self.bps
        next_t = time.monotonic()
        while self.active.is_set() and not self.closed.is_set():
            send(piece)
            self.sent += len(piece)
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _udp(self) -> None:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        piece = b"$\n" * 512
        while not self.closed.is_set():
            if not self.active.wait(0.1):
                continue
            self._paced(lambda d: tx.sendto(d, ("127.0.0.1", self.usbl_port)), piece)
        tx.close()

    def _tcp(self) -> None:
        import contextlib

        while not self.closed.is_set():
            try:
                conn, _ = self._srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.settimeout(5.0)
            self._conn = conn
            try:
                while not self.closed.is_set():
                    if not self.active.wait(0.1):
                        continue
                    if self.pattern == "long":
                        piece = b"x" * 65536
                        left = self.size
                        while left > 0 and self.active.is_set():
                            n = min(left, len(piece))
                            conn.sendall(piece[:n])
                            left -= n
                            self.sent += n
                        conn.sendall(b"\n")
                        self.active.clear()  # one line, then done
                    else:
                        self._paced(conn.sendall, b"{}\n" * 21845)
            except OSError:
                pass
            finally:
                with contextlib.suppress(OSError):
                    conn.close()

    def _http(self) -> None:
        import contextlib
        import http.server

        flooder = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: Any) -> None:
                pass

            def do_GET(self) -> None:
                mode = flooder.pattern if flooder.active.is_set() else "clean"
                with contextlib.suppress(OSError):
                    if mode in ("body", "chunked"):
                        self.send_response(200)
                        self.send_header("Content-Type", "application/json")
                        piece = b" " * 65536
                        if mode == "body":
                            self.send_header("Content-Length", str(flooder.size))
                            self.end_headers()
                        else:
                            self.send_header("Transfer-Encoding", "chunked")
                            self.end_headers()
                        left = flooder.size
                        while left > 0 and not flooder.closed.is_set():
                            n = min(left, len(piece))
                            if mode == "body":
                                self.wfile.write(piece[:n])
                            else:
                                self.wfile.write(b"%x\r\n" % n + piece[:n] + b"\r\n")
                            left -= n
                            flooder.sent += n
                        if mode == "chunked":
                            self.wfile.write(b"0\r\n\r\n")
                        return
                    # 50 kB of `{}` lines per path at 20 polls/s: about 2 MB/s for two paths,
                    # each body under the 64 KiB cap (read, decoded, rejected)
                    body = b"{}\n" * 16667 if mode == "lines" else b"{}"
                    self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                    if mode == "lines":
                        flooder.sent += len(body)

        class Server(http.server.ThreadingHTTPServer):
            def handle_error(self, request: Any, client_address: Any) -> None:
                pass  # the service closing a connection it will not read further

        self._server = Server(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self.port = int(self._server.server_address[1])
        th = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._threads.append(th)


def _dir_bytes(path: Path, glob: str = "**/*") -> int:
    return sum(p.stat().st_size for p in path.glob(glob) if p.is_file())


def _vpe_between(run: Run, t0: float, t1: float) -> int:
    return sum(1 for t, _ in run.ap.timed("VISION_POSITION_ESTIMATE") if t0 <= t < t1)


def source_flood(
    tmp: Path,
    session: Path,
    target: str,
    pattern: str = "lines",
    *,
    clean_s: float = 12.0,
    flood_s: float = 12.0,
    after_s: float = 3.0,
    bps: float = MB,
    size: int = 100 * MB,
) -> dict[str, Any]:
    """One ``companion run`` process, one flooded source (:class:`Flooder`): ``clean_s`` of
    clean running, ``flood_s`` of flood, ``after_s`` after it, then SIGTERM under a fresh flood.

    Measured: VPE received per second in each window (and in the first and second second after
    the flood), the service's recent tick latency (p50/p99 over the last 10 s, read at the end
    of the clean and of the flood window), its resident memory (before the flood and the most
    while it ran), the flooded source's log files and the whole log's growth over each window,
    the flooded source's health and queue counts, and how long SIGTERM took under the flood.
    """
    import signal as _signal

    fl = Flooder(target, pattern, bps=bps, size=size)
    run = Run(
        tmp,
        session,
        extra_sources=fl.extra_sources(),
        usbl_port=fl.usbl_port or None,
    )
    out: dict[str, Any] = {"target": target, "pattern": pattern, "source": fl.source}
    try:
        t_up = time.monotonic() + 60.0
        while time.monotonic() < t_up and run.ap.counts["VISION_POSITION_ESTIMATE"] < 5:
            run.pump_for(0.2)
        run.pump_for(1.0)
        logs = run.tmp / "logs"
        flooded_glob = f"*/{fl.source}.*"

        def window(seconds: float, sample_rss: bool) -> tuple[float, float, int]:
            t0 = time.monotonic()
            peak = 0
            while time.monotonic() - t0 < seconds:
                run.pump_for(0.1)
                if sample_rss:
                    peak = max(peak, _rss_kib(run.proc.pid)[0])
            return t0, time.monotonic(), peak

        rss0 = _rss_kib(run.proc.pid)[0]
        log0 = _dir_bytes(logs)
        a0, a1, rss_clean = window(clean_s, True)
        st_clean = run.status_now()
        log1 = _dir_bytes(logs)
        src0 = _dir_bytes(logs, flooded_glob)
        fl.start()
        b0, b1, rss_flood = window(flood_s, True)
        st_flood = run.status_now()
        fl.stop()
        log2 = _dir_bytes(logs)
        src1 = _dir_bytes(logs, flooded_glob)
        c0, _, _ = window(after_s, False)
        st_after = run.status_now()
        clean_rate = _vpe_between(run, a0, a1) / (a1 - a0)
        flood_rate = _vpe_between(run, b0, b1) / (b1 - b0)
        after1 = _vpe_between(run, c0, c0 + 1.0)
        after2 = _vpe_between(run, c0 + 1.0, c0 + 2.0)
        lat_c = st_clean.get("latency_ms", {}).get("recent", {})
        lat_f = st_flood.get("latency_ms", {}).get("recent", {})
        q = st_flood.get("transports", {}).get(fl.source, {}).get("queue") or {}
        out.update(
            {
                "vpe_hz_clean": clean_rate,
                "vpe_hz_flood": flood_rate,
                "vpe_ratio": flood_rate / clean_rate if clean_rate else float("nan"),
                "vpe_first_s_after": after1,
                "vpe_second_s_after": after2,
                "tick_p50_ms_clean": lat_c.get("p50"),
                "tick_p99_ms_clean": lat_c.get("p99"),
                "tick_p50_ms_flood": lat_f.get("p50"),
                "tick_p99_ms_flood": lat_f.get("p99"),
                "flood_MBps": fl.sent / (b1 - b0) / MB,
                "flood_bytes": fl.sent,
                "rss_start_mib": rss0 / 1024,
                "rss_growth_clean_mib": (rss_clean - rss0) / 1024,
                "rss_growth_flood_mib": (rss_flood - max(rss0, rss_clean)) / 1024,
                "log_growth_clean_mib": (log1 - log0) / 2**20,
                "log_growth_flood_mib": (log2 - log1) / 2**20,
                "flooded_source_log_mib": (src1 - src0) / 2**20,
                "state_flood": st_flood.get("sources", {}).get(fl.source, {}).get("state"),
                "state_after": st_after.get("sources", {}).get(fl.source, {}).get("state"),
                "ins_state_flood": st_flood.get("sources", {}).get("ins", {}).get("state"),
                "queue": q,
            }
        )
        # SIGTERM under a fresh flood.
        fl.start()
        run.pump_for(1.5)
        t_term = time.monotonic()
        run.proc.send_signal(_signal.SIGTERM)
        try:
            rc = run.proc.wait(30)
        except subprocess.TimeoutExpired:
            rc = None
        out["sigterm_s"] = time.monotonic() - t_term
        out["exit_code"] = rc
        log = (run.tmp / "stderr.log").read_text(errors="replace")
        out["statustext_flood"] = [
            str(m.text) for m in run.ap.of("STATUSTEXT") if "flood" in str(m.text)
        ][:3]
        out["stderr_flood_lines"] = [ln for ln in log.splitlines() if "flood" in ln][:3]
        out["replay"] = replay_matches(run)
    finally:
        fl.close()
        if run.proc.poll() is None:
            run.proc.kill()
            run.proc.wait(10)
        run.player.close()
        run.ap.close()
    return out


def replay_matches(run: Run) -> dict[str, Any]:
    """The service's field log replayed through the same drivers (``replay_bridge``): per
    source, frames decoded and rejections by reason against the service's final status."""
    from companion.service.run import replay_bridge

    final = run.status()
    (run_dir,) = list((run.tmp / "logs").iterdir())
    replayed = replay_bridge(run_dir).status()["sources"]
    live = final.get("sources", {})
    diff = {
        n: {
            "live": (v["decoded"], v["rejected_by_reason"]),
            "replay": (
                replayed.get(n, {}).get("decoded"),
                replayed.get(n, {}).get("rejected_by_reason"),
            ),
        }
        for n, v in live.items()
        if (v["decoded"], v["rejected_by_reason"])
        != (replayed.get(n, {}).get("decoded"), replayed.get(n, {}).get("rejected_by_reason"))
    }
    return {"stopped": bool(final.get("stopped")), "sources": sorted(live), "differ": diff}


def print_source_flood(r: dict[str, Any]) -> None:
    print(
        f"  {r['target']}/{r['pattern']} on {r['source']}: {r['flood_MBps']:.2f} MB/s  "
        f"VPE {r['vpe_hz_clean']:.2f} -> {r['vpe_hz_flood']:.2f} Hz ({r['vpe_ratio']:.1%}), "
        f"after: {r['vpe_first_s_after']} then {r['vpe_second_s_after']} in 1 s  "
        f"tick p50/p99 {r['tick_p50_ms_clean']}/{r['tick_p99_ms_clean']} -> "
        f"{r['tick_p50_ms_flood']}/{r['tick_p99_ms_flood']} ms  "
        f"RSS +{r['rss_growth_flood_mib']:.1f} MiB  log +{r['log_growth_flood_mib']:.2f} MiB "
        f"(clean +{r['log_growth_clean_mib']:.2f}; {r['source']} files "
        f"+{r['flooded_source_log_mib']:.3f})  {r['source']} {r['state_flood']} -> "
        f"{r['state_after']}, dropped {r['queue'].get('dropped_bytes', 0) / 2**20:.1f} MiB  "
        f"SIGTERM {r['sigterm_s']:.2f} s rc {r['exit_code']}  replay of the field log: "
        + ("same counts" if not r["replay"]["differ"] else f"DIFFERS {r['replay']['differ']}"),
        flush=True,
    )


#: (target, pattern, size) of every source-flood case; the quick run takes the first of each
#: target.
SOURCE_FLOODS: tuple[tuple[str, str, int], ...] = (
    ("udp", "lines", 0),
    ("tcp", "lines", 0),
    ("http", "lines", 0),
    ("tcp", "long", 100 * MB),
    ("http", "body", 50 * MB),
    ("http", "chunked", 50 * MB),
)


def source_floods(tmp: Path, seconds: float) -> list[dict[str, Any]]:
    """Issue 18's floods: 1 MB/s on each non-INS transport, a 100 MB line, 50 MB bodies."""
    session = tmp / "source-flood-session"
    clean_s = max(3.0, min(12.0, seconds))
    flood_s = max(2.0, min(12.0, seconds))
    print(f"simulating {clean_s + flood_s + 30:.0f} s at {FLOOD_RATE_HZ:g} Hz ...", flush=True)
    make_session(session, clean_s + flood_s + 30.0, rate_hz=FLOOD_RATE_HZ, corrupt=0.0)
    cases = SOURCE_FLOODS if seconds >= 10.0 else SOURCE_FLOODS[:1]
    out = []
    for target, pattern, size in cases:
        r = source_flood(
            tmp / f"src-{target}-{pattern}",
            session,
            target,
            pattern,
            clean_s=clean_s,
            flood_s=flood_s,
            size=size or 100 * MB,
        )
        print_source_flood(r)
        out.append(r)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="soak duration (default 30)")
    ap.add_argument("--flood-seconds", type=float, default=40.0, help="each flood run")
    ap.add_argument("--skip-soak", action="store_true")
    ap.add_argument("--skip-flood", action="store_true")
    ap.add_argument(
        "--skip-source-floods", action="store_true", help="skip issue 18's per-source floods"
    )
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        if not args.skip_flood:
            print(f"== flood: {args.flood_seconds:g} s per case ==", flush=True)
            cases = flood(tmp, args.flood_seconds)
            print("== flood, the main loop's own work (in process, same session) ==", flush=True)
            cost = offline_cost(tmp, args.flood_seconds)
            for c in cost[1:]:
                print(
                    f"  {c['case']}: tick p50 {c['tick_p50_us'] / cost[0]['tick_p50_us']:.2f}x, "
                    f"p99 {c['tick_p99_us'] / cost[0]['tick_p99_us']:.2f}x of clean",
                    flush=True,
                )
            clean = cases[0]["p50_ms"], cases[0]["p99_ms"]
            for c in cases[1:]:
                if None in (c["p50_ms"], c["p99_ms"]) or None in clean:
                    print(f"  {c['case']}: no latency figures", flush=True)
                    continue
                print(
                    f"  {c['case']}: p50 {c['p50_ms'] / clean[0]:.2f}x, "
                    f"p99 {c['p99_ms'] / clean[1]:.2f}x of clean (target <= 2x)",
                    flush=True,
                )
        if not args.skip_source_floods:
            print("== source floods (issue 18): one non-INS source flooded at a time ==")
            floods = source_floods(tmp, args.flood_seconds)
            for r in floods:
                ok = (
                    r["vpe_ratio"] >= 0.95
                    and r["sigterm_s"] <= 2.0
                    and r["exit_code"] == 0
                    and r["rss_growth_flood_mib"] < 20.0
                )
                p99 = (r["tick_p99_ms_clean"], r["tick_p99_ms_flood"])
                ratio = p99[1] / p99[0] if None not in p99 and p99[0] else float("nan")
                print(
                    f"  {r['target']}/{r['pattern']}: VPE {r['vpe_ratio']:.1%} of clean "
                    f"(target >= 95 %), tick p99 {ratio:.2f}x of clean (target <= 2x), "
                    f"SIGTERM {r['sigterm_s']:.2f} s (target <= 2), RSS "
                    f"+{r['rss_growth_flood_mib']:.1f} MiB, log +{r['log_growth_flood_mib']:.2f} "
                    f"MiB: {'ok' if ok else 'MISSED'}",
                    flush=True,
                )
        if not args.skip_soak:
            print(f"== soak: {args.minutes:g} min at {RATE_HZ:g} Hz, {CORRUPT:.0%} corrupt ==")
            r = soak(tmp, args.minutes)
            print(json.dumps(r, indent=2, sort_keys=True, default=str))
            alive = all(set(c) <= {"ok", "degraded"} for n, c in r["states"].items() if n != "aux")
            print(
                f"soak {r['seconds'] / 60:.1f} min: RSS growth after the first minute "
                f"{r['rss_growth_mib']:.2f} MiB (target < 5 MB), every source alive: {alive}, "
                f"reader reopens: {sum(r['reopens'].values())} (target 0), unreadable SLCAN "
                f"lines counted {r['bad_input'].get('dvl')} of {r['spoiled_slcan']} spoiled, "
                f"VPE {r['vpe']} GPS_INPUT {r['gps_input']}, exit code {r['exit_code']}"
            )


if __name__ == "__main__":
    main()
