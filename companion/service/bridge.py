"""The bridge: frontend -> navigation core -> MAVLink, plus health. Driven by run and replay.

:class:`Bridge` has no threads and reads no ports: it is pushed received records and ticked.
``companion run`` pushes what the live transports deliver; ``companion replay --mavlink``
pushes a recorded session's records, so a bench run goes through exactly the code of a dive.
"""

from __future__ import annotations

import enum
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from calib.blend import FusionOptions, FusionParams
from companion.config import DEAD_RECKONING, EngineConfig, ResolvedEngine, resolve_engine
from companion.fusion.protocol import Health
from companion.fusion.select import EstimatorSpec
from companion.service.hysteresis import StaleHysteresis
from companion.service.nav import NavCore, NavSettings
from companion.service.status_collect import bridge_status
from companion.service.status_model import View, as_dict, status_line
from companion.service.statusfile import encode_status, replace_file
from drivers.errors import ConfigError, require_extra
from drivers.frames import Frame, Rejection
from drivers.frontend import Frontend, Received
from models.base import PropagationModel
from models.rows import Row

#: How long a source may be silent before it is "stale", by codec (override per source name).
DEFAULT_STALE_S: dict[str, float] = {
    "vectornav": 0.5,
    "dvl_can": 1.0,
    "usbl": 10.0,
    "ping360": 5.0,
    "gga": 2.0,
    "wl_dvl_json": 1.0,
    "wl_dvl_serial": 1.0,
    "nortek_dvl": 1.0,
    "pd6": 1.0,
    "wl_ugps": 10.0,
}


#: How often :meth:`Bridge.tick` re-evaluates health (and announces changes), in seconds.
HEALTH_INTERVAL_S = 0.2
#: A source is ``degraded`` when at least ``degraded_share`` of its last ``HEALTH_WINDOW``
#: inputs (frames and rejections) were rejected, and ``ok`` again below half that share.
HEALTH_WINDOW = 200
#: ... judged only once this many inputs are in the window.
HEALTH_MIN_INPUTS = 20
DEFAULT_DEGRADED_SHARE = 0.05
#: ``rejecting`` looks at the last this many inputs (most of them rejected).
REJECTING_WINDOW = 50
#: A stale source is ``ok`` again only once it has kept within its stale limit for this many
#: times that limit (at least ``FRESH_AFTER_MIN_S``): no stale/ok flapping around the limit.
FRESH_AFTER_FACTOR = 3.0
FRESH_AFTER_MIN_S = 1.0
#: The MAVLink adapter's ``fresh`` is announced only after this many seconds without ``stale``.
MAVLINK_FRESH_AFTER_S = 2.0
#: The first line of ``estimates.csv``.
ESTIMATES_HEADER = (
    "t_valid_s,north_m,east_m,var_north_m2,var_east_m2,source,health,fix_valid,reset,"
    "cov_north_east_m2,estimate_north_m,estimate_east_m,estimate_var_north_m2,"
    "estimate_var_east_m2\n"
)


class SourceState(enum.Enum):
    """Health of one source."""

    WAITING = "waiting"  # nothing decoded yet
    OK = "ok"
    STALE = "stale"  # silent for longer than its limit
    REJECTING = "rejecting"  # most of its recent input was rejected
    DEGRADED = "degraded"  # decoding, but a rejection share past the threshold


class _Window:
    """The last inputs of one source, rejected or not, with running counts (cheap per item)."""

    __slots__ = ("long", "n_long", "n_short", "short")

    def __init__(self) -> None:
        self.long: deque[bool] = deque(maxlen=HEALTH_WINDOW)
        self.short: deque[bool] = deque(maxlen=REJECTING_WINDOW)
        self.n_long = 0
        self.n_short = 0

    def add(self, rejected: bool) -> None:
        long, short = self.long, self.short
        if len(long) == HEALTH_WINDOW:
            self.n_long -= long[0]
        long.append(rejected)
        self.n_long += rejected
        if len(short) == REJECTING_WINDOW:
            self.n_short -= short[0]
        short.append(rejected)
        self.n_short += rejected

    @property
    def share(self) -> float:
        """Rejected share of the long window (0 when empty)."""
        return self.n_long / len(self.long) if self.long else 0.0


@dataclass(frozen=True)
class LoadedEngine:
    """The engine the service runs: the model loaded, the resolved settings, and the online
    estimator they make (:class:`companion.fusion.select.EstimatorSpec`)."""

    model: PropagationModel
    params: FusionParams
    options: FusionOptions
    notes: tuple[str, ...]
    setup: ResolvedEngine | None = None
    spec: EstimatorSpec | None = None

    def nav(self, settings: NavSettings | None = None, rows: list[Row] | None = None) -> NavCore:
        """A navigation core running this engine's estimator (``rows`` receives every input
        row it builds, see :class:`~companion.service.nav.NavCore`)."""
        return NavCore(self.model, self.params, self.options, settings, spec=self.spec, rows=rows)


def load_engine(cfg: EngineConfig) -> LoadedEngine:
    """Estimator, model, weights and options the config names (numpy only: no torch at run
    time; the EKF's and GTSAM's modules only for the estimator that needs them).

    The precedence between a calibration file and ``[engine]`` keys is
    :func:`companion.config.resolve_engine`'s. Raises ConfigError for a missing or bad file.
    """
    from models.registry import load_model

    setup = resolve_engine(cfg)
    if setup.model == DEAD_RECKONING:
        from models.dead_reckoning import DeadReckoning

        model: PropagationModel = DeadReckoning()
    else:
        if not Path(setup.model).is_file():
            raise ConfigError(f"engine.model: no model file {setup.model}")
        model = load_model(setup.model)
    ekf = smoother = None
    if setup.estimator == "ekf":
        from companion.fusion.ekf import load_ekf_params

        ekf = load_ekf_params(setup.ekf_params)
    elif setup.estimator == "fixed_lag":
        require_extra("gtsam", 'engine.estimator: "fixed_lag"')
        from companion.fusion.gtsam_smoother import load_params

        smoother = load_params(setup.smoother_params)
    spec = EstimatorSpec(setup.estimator, model, setup.params, setup.options, ekf, smoother)
    return LoadedEngine(model, setup.params, setup.options, setup.notes, setup, spec)


class TextSink(Protocol):
    """Where ``estimates.csv`` lines go (a text file, or the service's guarded one)."""

    def write(self, text: str, /) -> int: ...


@dataclass(frozen=True)
class SourceHealth:
    state: SourceState
    age_s: float | None
    decoded: int
    rejected: int
    recent_reject_share: float = 0.0


#: States a source or the engine starts in: not announced as a change.
_INITIAL_STATES = frozenset({"waiting", "waiting_for_fix", "starting"})
#: States for the worse: a WARNING STATUSTEXT and a warning in the log.
_WORSE_STATES = frozenset(
    {"stale", "rejecting", "degraded", "dvl_stale", Health.PROPAGATION_LOST.value}
)


class Bridge:
    """Everything between received records and MAVLink messages, for one vehicle."""

    def __init__(
        self,
        frontend: Frontend,
        nav: NavCore,
        *,
        adapter: Any = None,
        stale_after_s: Mapping[str, float] | None = None,
        codecs: Mapping[str, str] | None = None,
        clock: Callable[[], float],
        estimates: TextSink | None = None,
        on_frame: Callable[[Frame | Rejection], None] | None = None,
        on_solution: Callable[[Any], None] | None = None,
        engine_notes: tuple[str, ...] = (),
        engine_setup: ResolvedEngine | None = None,
        degraded_share: float = DEFAULT_DEGRADED_SHARE,
        write_header: bool = True,
        overload: Callable[[str], str | None] | None = None,
    ) -> None:
        """``overload(source)``: why a source is flooding its budget, or None
        (:meth:`companion.session.acquire.Acquisition.flood_detail`); a flooding source is
        ``degraded``, and the change is announced with that reason."""
        self.frontend = frontend
        self._overload = overload
        self.engine_notes = engine_notes
        self.engine_setup = engine_setup
        self._on_solution = on_solution
        self.nav = nav
        self.adapter = adapter
        self.clock = clock
        self._estimates = estimates
        self._on_frame = on_frame
        codecs = codecs or {}
        self._stale = {
            n: (stale_after_s or {}).get(n, DEFAULT_STALE_S.get(codecs.get(n, ""), 5.0))
            for n in frontend.pipelines
        }
        self._recent: dict[str, _Window] = {n: _Window() for n in frontend.pipelines}
        self._degraded_share = degraded_share
        self._degraded: set[str] = set()
        self._fresh_hold = {
            n: StaleHysteresis(max(FRESH_AFTER_MIN_S, FRESH_AFTER_FACTOR * s))
            for n, s in self._stale.items()
        }
        #: Sources held stale by their hysteresis -> their last frame's time (gaps are watched).
        self._held: dict[str, float] = {}
        self._mav_stale = StaleHysteresis(MAVLINK_FRESH_AFTER_S)
        self._mav_raw: tuple[bool, str] = (False, "")  # the adapter's last stale/fresh event
        self._flooding: set[str] = set()
        #: Extra health entries shown and announced like the sources' (``logging``, ...):
        #: name -> callable giving (state, detail or None).
        self.extra_health: dict[str, Callable[[], tuple[str, str | None]]] = {}
        self._origin_sent = False
        self.solutions = 0
        self.last_solution: Any = None
        self._announced: dict[str, str] = {}
        #: The changes of the last :meth:`tick` that are for the worse (logged as warnings).
        self.worse: set[str] = set()
        self.latency_s: deque[float] = deque(maxlen=4096)
        #: When each of :attr:`latency_s` was taken (``clock``), for the recent window.
        self.latency_at_s: deque[float] = deque(maxlen=4096)
        #: Whether the adapter wrote MAVLink bytes during each of :attr:`latency_s`' ticks
        #: (an output was due): the two kinds of tick are reported apart.
        self.latency_wrote: deque[bool] = deque(maxlen=4096)
        #: When (``clock``) the engine last used an absolute fix, and its kind (``"start"``:
        #: the first solution, which starts from a fix); the page's "last fix used".
        self.last_fix: tuple[float, str] | None = None
        self._next_health: float | None = None
        if estimates is not None and write_header:
            estimates.write(ESTIMATES_HEADER)

    def push(self, rec: Received) -> None:
        """Decode one received record and act on what it yields.

        For a record that produced a navigation solution (an INS tick), the time from its
        reception (``rec.t_host_s``) to the solution having been handed to the MAVLink adapter
        (and its bytes written, when an output was due) is kept: the per-tick latency of the
        bridge, reported in the status (``latency_ms``).
        """
        before = self.solutions
        adapter = self.adapter
        sent0 = 0 if adapter is None else adapter.sent_total
        for item in self.frontend.push(rec):
            self._take(item)
        if self.solutions != before:
            now = self.clock()
            self.latency_s.append(now - rec.t_host_s)
            self.latency_at_s.append(now)
            self.latency_wrote.append(adapter is not None and adapter.sent_total != sent0)

    def finish(self, t_host_s: float) -> None:
        for item in self.frontend.finish(t_host_s):
            self._take(item)

    def _take(self, item: Frame | Rejection) -> None:
        self._recent[item.source].add(isinstance(item, Rejection))
        if self._on_frame is not None:
            self._on_frame(item)
        if isinstance(item, Rejection):
            return
        if item.source in self._held:
            self._note_gap(item.source, item.t_host_s)
        if self.adapter is not None and not self._origin_sent and self.frontend.origin is not None:
            self.adapter.set_local_origin(self.frontend.local or self.frontend.origin)
            self._origin_sent = True
        sol = self.nav.push(item)
        if sol is None:
            return
        self.solutions += 1
        self.last_solution = sol
        self._note_fix_used()
        if self._on_solution is not None:
            self._on_solution(sol)
        if self.adapter is not None and self._origin_sent:
            self.adapter.submit(sol)
        est = self.nav.estimate
        if self._estimates is not None and est is not None:
            c = sol.covariance_ned_m2
            self._estimates.write(
                f"{sol.t_valid_s:.6f},{sol.north_m:.4f},{sol.east_m:.4f},"
                f"{c[0][0]:.6g},{c[1][1]:.6g},{est.source.value},"
                f"{est.health.value},{int(sol.fix_valid)},{int(sol.reset)},{c[0][1]:.6g},"
                f"{est.north_m:.4f},{est.east_m:.4f},"
                f"{est.variance_ne_m2[0]:.6g},{est.variance_ne_m2[1]:.6g}\n"
            )

    def _note_fix_used(self) -> None:
        """After a solution: the last absolute fix the engine accepted, if any (for the
        status's ``vehicle.last_fix_age_s``)."""
        for d in reversed(self.nav.last_decisions):
            if d.accepted:
                self.last_fix = (self.clock(), d.kind.value)
                return
        if self.last_fix is None:  # the engine's first solution starts from a fix
            self.last_fix = (self.clock(), "start")

    # -- health ------------------------------------------------------------------------------
    def source_health(self) -> dict[str, SourceHealth]:
        now = self.clock()
        out: dict[str, SourceHealth] = {}
        for name, pipe in self.frontend.pipelines.items():
            st = pipe.stats
            last = st.last_frame_t_host_s
            w = self._recent[name]
            short = w.short
            share = w.share
            if last is None:
                state = (
                    SourceState.REJECTING
                    if len(short) >= 5 and w.n_short == len(short)
                    else SourceState.WAITING
                )
                age = None
            else:
                age = now - last
                stale = self._stale_held(name, age > self._stale[name], last, now)
                if len(short) >= 10 and w.n_short > len(short) / 2 and short[-1]:
                    state = SourceState.REJECTING
                elif stale:
                    state = SourceState.STALE
                elif self._is_degraded(name, w):
                    state = SourceState.DEGRADED
                else:
                    state = SourceState.OK
            if self._overload is not None and self._overload(name) is not None:
                state = SourceState.DEGRADED  # flooding: whatever it decodes, it is degraded
            out[name] = SourceHealth(
                state, age, sum(st.decoded.values()), sum(st.rejected.values()), share
            )
        return out

    def _stale_held(self, name: str, stale_now: bool, last_t: float, now: float) -> bool:
        """Stale with hysteresis: at once past the limit; ok again only after
        ``FRESH_AFTER_FACTOR`` times the limit with no gap past it (gaps between two health
        evaluations are seen too: :meth:`_note_gap`)."""
        if self._fresh_hold[name].update(stale_now, now):
            self._held.setdefault(name, last_t)
            return True
        self._held.pop(name, None)
        return False

    def _note_gap(self, name: str, t_s: float) -> None:
        """A frame of a source held stale: a gap past its limit restarts its fresh spell."""
        if t_s - self._held[name] > self._stale[name]:
            self._fresh_hold[name].update(True, t_s)
        self._held[name] = t_s

    def _is_degraded(self, name: str, w: _Window) -> bool:
        """Rejection share past the threshold (and, once degraded, until below half of it)."""
        if len(w.long) < HEALTH_MIN_INPUTS:
            return name in self._degraded
        limit = self._degraded_share * (0.5 if name in self._degraded else 1.0)
        if w.share >= limit:
            self._degraded.add(name)
            return True
        self._degraded.discard(name)
        return False

    def engine_state(self) -> str:
        est = self.nav.estimate
        if est is None:
            return "rate_unsupported" if self.nav.rate_error else "waiting_for_fix"
        if self.nav.dvl_stale:
            return "dvl_stale"
        return est.health.value

    def tick(self, poll_timeout_s: float = 0.0) -> list[str]:
        """Poll the MAVLink link; return health changes (also sent as STATUSTEXT).

        The link is polled on every call; health is evaluated at most every
        ``HEALTH_INTERVAL_S`` (it walks every source), not after every record. Stale / fresh,
        of a source and of the MAVLink solution, have hysteresis (:class:`StaleHysteresis`):
        stale at once, fresh only after a steady ``FRESH_AFTER_*`` / ``MAVLINK_FRESH_AFTER_S``.
        """
        changes: list[str] = []
        self.worse = set()
        if self.adapter is not None:
            for ev in self.adapter.poll(poll_timeout_s):
                if ev.kind.value in ("stale", "fresh"):  # announced with hysteresis, below
                    self._mav_raw = (ev.kind.value == "stale", ev.text)
                    if self._mav_raw[0]:
                        if not self._mav_stale.stale:
                            changes.append(f"mavlink: stale: {ev.text}")
                            self.worse.add(changes[-1])
                        self._mav_stale.update(True, self.clock())
                    continue
                changes.append(f"mavlink: {ev.kind.value}: {ev.text}")
                if ev.severity is not None and ev.severity <= 4:  # WARNING or worse
                    self.worse.add(changes[-1])
            hold = self._mav_stale
            if hold.stale and not hold.update(self._mav_raw[0], self.clock()):
                quiet = hold.suppressed
                flaps = f"; {quiet} short fresh spells not announced" if quiet else ""
                changes.append(
                    f"mavlink: fresh: {self._mav_raw[1]} (fresh for {hold.fresh_after_s:g} s{flaps})"
                )
                hold.suppressed = 0
        now = self.clock()
        if self._next_health is not None and now < self._next_health:
            return changes
        self._next_health = now + HEALTH_INTERVAL_S
        health = self.source_health()
        flooding: set[str] = set()
        states: dict[str, tuple[str, str | None]] = {}
        for n, h in health.items():
            detail = None
            flood = None if self._overload is None else self._overload(n)
            if flood is not None:
                detail = flood
                flooding.add(n)
            elif h.state in (SourceState.DEGRADED, SourceState.REJECTING):
                detail = f"{h.recent_reject_share:.0%} of recent inputs rejected" + (
                    f": {self._top_reasons(n)}" if self._top_reasons(n) else ""
                )
            states[n] = (h.state.value, detail)
        states["engine"] = (self.engine_state(), None)
        for key, fn in self.extra_health.items():
            states[key] = fn()
        for key, (value, detail) in states.items():
            before = self._announced.get(key)
            # A flood starting or ending is announced even when the state stays "degraded".
            flood_changed = (key in flooding) != (key in self._flooding)
            # The first state is announced too unless it is the initial wait: a source already
            # ok (or rejecting) at the first look was never logged.
            first = (
                before is None
                and value not in _INITIAL_STATES
                and (key in health or value in _WORSE_STATES)  # "logging ok" is no news
            )
            if first or (before is not None and (before != value or flood_changed)):
                if before == value:
                    what = "flood" if key in flooding else "flood over"
                    text = f"companion: {key} {value} ({what}" + (f": {detail})" if detail else ")")
                else:
                    text = f"companion: {key} {before or 'start'} -> {value}" + (
                        f" ({detail})" if detail else ""
                    )
                changes.append(text)
                bad = value in _WORSE_STATES or key in flooding
                if bad:
                    self.worse.add(text)
                if self.adapter is not None:
                    self.adapter.announce(4 if bad else 6, text)  # WARNING / INFO
            self._announced[key] = value
        self._flooding = flooding
        return changes

    def _top_reasons(self, name: str) -> str:
        """The commonest rejection reasons of a source so far (for announcements)."""
        rej = self.frontend.pipelines[name].stats.rejected
        return ", ".join(f"{r} {c}" for r, c in rej.most_common(2))

    def status(self) -> dict[str, Any]:
        """The machine-readable health summary: :func:`companion.service.status_collect.
        bridge_status` as the status file writes it (``companion status`` prints it)."""
        return as_dict(bridge_status(self), View.FILE)

    def status_line(self) -> str:
        """One line for systemd's STATUS= (with :attr:`extra_health`'s states)."""
        extra = "".join(f" {k}={fn()[0]}" for k, fn in self.extra_health.items())
        return status_line(bridge_status(self)) + extra


def write_status_file(path: str | Path, status: Mapping[str, Any]) -> None:
    """Atomically replace the status file read by ``companion status`` (on the caller's thread;
    the running service uses :class:`companion.service.statusfile.StatusFileWriter`)."""
    replace_file(Path(path), encode_status(status))


def nav_settings(cfg: EngineConfig) -> NavSettings:
    """The navigation core's settings from ``[engine]``."""
    return NavSettings(
        dvl_hold_s=cfg.dvl_hold_s,
        max_sigma_m=cfg.max_sigma_m,
        reset_jump_m=cfg.reset_jump_m,
        correction_tau_s=cfg.correction_tau_s,
    )
