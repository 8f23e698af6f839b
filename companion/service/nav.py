"""The navigation core of the service: frames in, navigation solutions out. No I/O.

It turns the frontend's frames into the model's 20 Hz input rows, runs the
:class:`~companion.fusion.engine.FusionEngine`, and produces :class:`NavSolution` records for the
MAVLink adapter. The rules are those of the training table (:mod:`companion.research.table`), so the
service sees what the model was trained on:

* one engine step per INS frame (the 20 Hz base rate), ``dt`` = interval between INS frames;
* DVL velocity: the latest valid sample, held; depth likewise;
* fixes are blended at the first INS step after their arrival (with their time of validity
  for latency compensation).

What only the live service does (documented, never silent):

* the engine starts at the first absolute fix (USBL or sonar): before it there is no position
  to send, and none is invented;
* when no valid DVL sample came for ``dvl_hold_s``, the model's increment is not trusted: the
  step is *lost* (zero increment, variance growing at ``lost_process_var_m2ps``) until DVL comes
  back, so a DVL that lost bottom lock turns into honest, growing uncertainty, never into zero
  deltas;
* a solution whose horizontal sigma exceeds ``max_sigma_m`` is marked not valid (not sent);
* what is sent is continuous: each fix's correction is spread over the following steps with
  the pending part inside the sent covariance, or sent at once as a deliberate reset when the
  jump is the truth (:mod:`companion.service.continuity`).
"""

from __future__ import annotations

import math
import statistics
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from calib.blend import FixKind, FixReason, FusionOptions, FusionParams
from companion.fusion.engine import Estimate, FixDecision, FusionEngine, Health
from companion.fusion.solution import NavSolution
from companion.service.continuity import (
    ContinuitySettings,
    CorrectionSpreader,
    ResetReason,
    SmoothedOutput,
)
from drivers.frames import DepthFrame, DvlFrame, Frame, InsFrame, SonarFix, UsblFix
from models.base import DEPTH_FEATURE, FloatArray, PropagationModel, Stepper
from models.features import fix_variance_m2, ins_features

#: The measured-rate rule of the DVL hold: this many median intervals, at least the floor.
DVL_HOLD_INTERVALS = 2.5
DVL_HOLD_FLOOR_S = 1.0


@dataclass(frozen=True)
class NavSettings:
    """Settings of the navigation core (SI units). ``dvl_hold_s`` None: follow the DVL's own
    measured rate (:meth:`NavCore.dvl_hold_s`)."""

    dvl_hold_s: float | None = None
    depth_sigma_m: float = 0.05
    heading_sigma_rad: float = math.radians(2.0)
    dvl_sigma_mps: float = 0.02
    max_sigma_m: float = 50.0
    reset_jump_m: float = 5.0
    correction_tau_s: float = 1.0


class _LostAwareStepper:
    """Wraps a model stepper: a row with NaN inputs is a lost step (NaN increment)."""

    def __init__(self, inner: Stepper) -> None:
        self._inner = inner

    def step(self, x: FloatArray) -> tuple[FloatArray, FloatArray | None]:
        if not np.all(np.isfinite(x)):
            return np.full(2, np.nan), None
        return self._inner.step(x)


@dataclass
class NavCounters:
    """What the core did, for the status line."""

    steps: int = 0
    lost_steps: int = 0
    waiting_for_fix: int = 0
    waiting_for_dvl: int = 0
    fixes: Counter[str] = field(default_factory=Counter)


class NavCore:
    """Frames -> engine steps and fixes -> navigation solutions."""

    def __init__(
        self,
        model: PropagationModel,
        params: FusionParams | None = None,
        options: FusionOptions | None = None,
        settings: NavSettings | None = None,
    ) -> None:
        self.model = model
        self.params = params or FusionParams()
        self.options = options or FusionOptions()
        self.settings = settings or NavSettings()
        self._depth_aware = DEPTH_FEATURE in model.feature_names
        self.engine: FusionEngine | None = None
        self._dvl: DvlFrame | None = None
        self._dvl_dt: deque[float] = deque(maxlen=32)
        self._depth: DepthFrame | None = None
        self._ins_t: float | None = None
        self._pending: list[UsblFix | SonarFix] = []
        self._last: Estimate | None = None
        self.last_decisions: list[FixDecision] = []
        self.counters = NavCounters()
        self.dvl_stale = False
        self.spreader = CorrectionSpreader(
            ContinuitySettings(self.settings.correction_tau_s, self.settings.reset_jump_m)
        )
        #: The output of the latest step (what was handed on), or None before the first.
        self.output: SmoothedOutput | None = None

    @property
    def estimate(self) -> Estimate | None:
        return self._last

    @property
    def dvl_hold_s(self) -> float:
        """How long a DVL sample is held: the configured value, else 2.5 median intervals of the
        last valid samples (at least 1 s), so a 1 Hz DVL is not stale between its samples."""
        if self.settings.dvl_hold_s is not None:
            return self.settings.dvl_hold_s
        if len(self._dvl_dt) < 3:
            return DVL_HOLD_FLOOR_S
        return max(DVL_HOLD_FLOOR_S, DVL_HOLD_INTERVALS * statistics.median(self._dvl_dt))

    def _row(self, f: InsFrame) -> FloatArray:
        dvl = self._dvl
        fresh = dvl is not None and f.t_valid_s - dvl.t_valid_s <= self.dvl_hold_s
        self.dvl_stale = not fresh
        v = dvl.velocity_body_mps if (dvl is not None and fresh) else (math.nan,) * 3
        cols = [*ins_features(f), *v]
        if self._depth_aware:
            cols.append(self._depth.depth_m if self._depth is not None else math.nan)
        return np.array(cols, dtype=np.float64)

    def _start(self, fix: UsblFix | SonarFix, t_s: float) -> None:
        assert fix.north_m is not None and fix.east_m is not None
        var = fix_variance_m2(fix)
        if not math.isfinite(var):
            var = self.options.default_fix_var_m2
        opts = self.options
        if opts.initial_var_m2 < var:
            from dataclasses import replace

            opts = replace(opts, initial_var_m2=var)
        self.engine = FusionEngine(
            _LostAwareStepper(self.model.stepper()),
            self.params,
            opts,
            p0_ne=(fix.north_m, fix.east_m),
            t0_s=t_s,
        )

    def push(self, frame: Frame) -> NavSolution | None:
        """Take one frame; return a new solution when an engine step was made."""
        if isinstance(frame, DvlFrame):
            if frame.velocity_valid and all(math.isfinite(v) for v in frame.velocity_body_mps):
                if self._dvl is not None and frame.t_valid_s > self._dvl.t_valid_s:
                    self._dvl_dt.append(frame.t_valid_s - self._dvl.t_valid_s)
                self._dvl = frame
            return None
        if isinstance(frame, DepthFrame):
            self._depth = frame
            return None
        if isinstance(frame, UsblFix | SonarFix):
            if frame.north_m is not None and frame.east_m is not None:
                self._pending.append(frame)
            return None
        if isinstance(frame, InsFrame):
            return self._on_ins(frame)
        return None

    def _on_ins(self, f: InsFrame) -> NavSolution | None:
        prev_t, self._ins_t = self._ins_t, f.t_valid_s
        if self.engine is None:
            if not self._pending:
                self.counters.waiting_for_fix += 1
                return None
            if self._dvl is None:
                self.counters.waiting_for_dvl += 1
                return None
            self._start(self._pending[-1], f.t_valid_s)
            self._pending.clear()
            assert self.engine is not None
            self._last = est = self.engine.estimate
            self.output = self.spreader.start(est.north_m, est.east_m, self._cov2(est))
            return self._solution(f, est, self.output)
        if prev_t is None or f.t_valid_s <= prev_t:
            return None  # out-of-order or repeated INS time: no step (counted by the clock)
        x = self._row(f)
        dt = f.t_valid_s - prev_t
        prior = self.engine.step(x, dt)
        self.counters.steps += 1
        if not np.all(np.isfinite(x)):
            self.counters.lost_steps += 1
        self.last_decisions = []
        for fix in self._pending:
            assert fix.north_m is not None and fix.east_m is not None
            var = fix_variance_m2(fix)
            kind = FixKind.USBL if isinstance(fix, UsblFix) else FixKind.SONAR
            d = self.engine.fix(kind, (fix.north_m, fix.east_m), var, valid_time_s=fix.t_valid_s)
            self.counters.fixes[f"{kind.value}_{d.reason.value}"] += 1
            self.last_decisions.append(d)
        self._pending.clear()
        est = self.engine.estimate
        self._last = est
        self.output = self.spreader.step(
            dt,
            (prior.north_m, prior.east_m),
            (est.north_m, est.east_m),
            self._cov2(est),
            truth=self._truth(prior),
        )
        return self._solution(f, est, self.output)

    def _cov2(self, est: Estimate) -> tuple[tuple[float, float], tuple[float, float]]:
        """The estimate's north/east covariance as the engine reports it (diagonal, already
        times the fusion option ``output_var_scale``): what the output's uncertainty starts
        from."""
        vn, ve = est.variance_ne_m2
        return ((vn, 0.0), (0.0, ve))

    def _truth(self, prior: Estimate) -> ResetReason | None:
        """Whether this step's correction is a jump that is the truth (see continuity)."""
        accepted = [d for d in self.last_decisions if d.accepted]
        if any(d.reason is FixReason.REACQUIRED for d in accepted):
            return ResetReason.REACQUIRED
        if accepted and prior.health is Health.NO_RECENT_FIX:
            return ResetReason.OUTAGE
        return None

    def _solution(self, f: InsFrame, est: Estimate, out: SmoothedOutput) -> NavSolution:
        s = self.settings
        c = out.covariance_ne_m2
        vn, ve = c[0][0], c[1][1]
        depth = self._depth.depth_m if self._depth is not None else None
        dvar = s.depth_sigma_m**2 if depth is not None else math.nan
        cov = ((vn, c[0][1], 0.0), (c[1][0], ve, 0.0), (0.0, 0.0, dvar))
        vel = var_v = None
        dvl = self._dvl
        if dvl is not None and not self.dvl_stale:
            ch, sh = math.cos(f.heading_rad), math.sin(f.heading_rad)
            vx, vy, vz = dvl.velocity_body_mps
            vel = (ch * vx - sh * vy, sh * vx + ch * vy, vz)
            var_v = (s.dvl_sigma_mps**2,) * 3
        valid = out.sigma_m <= s.max_sigma_m and est.health is not Health.PROPAGATION_LOST
        return NavSolution(
            t_valid_s=f.t_valid_s,
            north_m=out.north_m,
            east_m=out.east_m,
            down_m=depth,
            covariance_ned_m2=cov,
            heading_rad=f.heading_rad,
            heading_variance_rad2=s.heading_sigma_rad**2,
            velocity_ned_mps=vel,
            velocity_variance_ned_m2s2=var_v,
            fix_valid=valid,
            reset=out.reset,
        )
