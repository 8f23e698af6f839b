"""The navigation core of the service: frames in, navigation solutions out. No I/O.

It turns the frontend's frames into the model's input rows with the training table's own row
builder (:class:`models.rows.RowBuilder`: the same DVL hold, the same rows, fed in the same
order), runs the configured online estimator (:mod:`companion.fusion.protocol`: the fusion
engine, the EKF or the GTSAM fixed-lag smoother) and produces :class:`NavSolution` records for
the MAVLink adapter:

* one estimator step per INS frame, with ``dt_s`` = the interval between INS frames (any
  rate; nothing assumes the simulator's 20 Hz);
* fixes are offered at the first INS step after their arrival, with their time of validity
  (the estimator attaches them to that past step when it compensates latency).

What only the live service does (documented, never silent):

* the estimator starts at the first absolute fix (USBL or sonar): before it there is no
  position to send, and none is invented;
* before starting, the INS rate is measured and checked against the propagation model
  (:meth:`models.base.PropagationModel.check_rate`): a model that cannot serve it is a logged
  error and no solution, never a silently scaled one (:attr:`NavCore.rate_error`);
* a row whose DVL is past the hold is a *lost* step (the position is held and its variance
  grows at the estimator's lost-propagation rate) until DVL comes back, so a DVL that lost
  bottom lock turns into honest, growing uncertainty, never into zero deltas;
* a solution whose horizontal sigma exceeds ``max_sigma_m`` is marked not valid (not sent);
* what is sent is continuous: each fix's correction is spread over the following steps with
  the pending part inside the sent covariance, or sent at once as a deliberate reset when the
  jump is the truth (:mod:`companion.service.continuity`).
"""

from __future__ import annotations

import logging
import math
import statistics
from collections import Counter, deque
from dataclasses import dataclass, field

from calib.blend import FixKind, FixReason, FusionOptions, FusionParams
from companion.fusion.protocol import (
    Estimate,
    EstimatorFactory,
    FixDecision,
    Health,
    OnlineEstimator,
)
from companion.fusion.select import EstimatorSpec, make_factory
from companion.fusion.solution import NavSolution
from companion.service.continuity import (
    ContinuitySettings,
    CorrectionSpreader,
    ResetReason,
    SmoothedOutput,
)
from drivers.errors import EstimatorError
from drivers.frames import DepthFrame, DvlFrame, Frame, InsFrame, SonarFix, UsblFix
from models.base import DEPTH_FEATURE, PropagationModel
from models.features import fix_variance_m2
from models.rows import Row, RowBuilder

log = logging.getLogger(__name__)

#: INS intervals measured before the rate is checked against the model (at the first fix).
RATE_INTERVALS = 10


@dataclass(frozen=True)
class NavSettings:
    """Settings of the navigation core (SI units). ``dvl_hold_s`` None: follow the DVL's own
    measured rate (:class:`models.rows.RowBuilder`)."""

    dvl_hold_s: float | None = None
    depth_sigma_m: float = 0.05
    heading_sigma_rad: float = math.radians(2.0)
    dvl_sigma_mps: float = 0.02
    max_sigma_m: float = 50.0
    reset_jump_m: float = 5.0
    correction_tau_s: float = 1.0


@dataclass
class NavCounters:
    """What the core did, for the status line."""

    steps: int = 0
    lost_steps: int = 0
    waiting_for_fix: int = 0
    waiting_for_dvl: int = 0
    fixes: Counter[str] = field(default_factory=Counter)


class NavCore:
    """Frames -> estimator steps and fixes -> navigation solutions.

    ``model`` (and, for the fusion estimator, ``params`` / ``options``) or a full ``spec``
    (:class:`companion.fusion.select.EstimatorSpec`: which estimator, with its parameters).
    ``rows``, when given, receives every row built (the rows test compares them with the
    training table's).
    """

    def __init__(
        self,
        model: PropagationModel,
        params: FusionParams | None = None,
        options: FusionOptions | None = None,
        settings: NavSettings | None = None,
        *,
        spec: EstimatorSpec | None = None,
        rows: list[Row] | None = None,
    ) -> None:
        self.model = model
        self.params = params or FusionParams()
        self.options = options or FusionOptions()
        self.settings = settings or NavSettings()
        self.spec = spec or EstimatorSpec("fusion", model, self.params, self.options)
        #: The factory of the configured estimator (called at the first fix).
        self.make_estimator: EstimatorFactory = make_factory(self.spec)
        self.builder = RowBuilder(
            depth_aware=DEPTH_FEATURE in model.feature_names, dvl_hold_s=self.settings.dvl_hold_s
        )
        self.engine: OnlineEstimator | None = None
        self._ins_dt: deque[float] = deque(maxlen=RATE_INTERVALS)
        self._pending: list[UsblFix | SonarFix] = []
        self._last: Estimate | None = None
        self._rows = rows
        self.last_decisions: list[FixDecision] = []
        self.counters = NavCounters()
        self.dvl_stale = False
        #: Why the estimator cannot start (a rate the model cannot serve), or None.
        self.rate_error: str | None = None
        self.spreader = CorrectionSpreader(
            ContinuitySettings(self.settings.correction_tau_s, self.settings.reset_jump_m)
        )
        #: The output of the latest step (what was handed on), or None before the first.
        self.output: SmoothedOutput | None = None

    @property
    def estimator(self) -> str:
        """The online estimator's name (``fusion``, ``ekf``, ``fixed_lag``)."""
        return self.spec.name

    @property
    def estimate(self) -> Estimate | None:
        return self._last

    @property
    def dvl_hold_s(self) -> float:
        """How long a DVL sample is held (:attr:`models.rows.RowBuilder.dvl_hold_s`)."""
        return self.builder.dvl_hold_s

    @property
    def ins_rate_hz(self) -> float | None:
        """The INS rate measured over the last intervals (None before two frames)."""
        if not self._ins_dt:
            return None
        return 1.0 / statistics.median(self._ins_dt)

    def _start(self, fix: UsblFix | SonarFix, t_s: float) -> None:
        assert fix.north_m is not None and fix.east_m is not None
        self.engine = self.make_estimator((fix.north_m, fix.east_m), fix_variance_m2(fix), t_s)

    def _rate_ok(self) -> bool:
        """Check the measured INS rate against the model once, before the first start."""
        if self.rate_error is not None:
            return False
        rate = self.ins_rate_hz
        if rate is None:
            return True
        try:
            self.model.check_rate(rate)
        except EstimatorError as e:
            self.rate_error = str(e)
            log.error("navigation cannot start: %s", e)
            return False
        return True

    def push(self, frame: Frame) -> NavSolution | None:
        """Take one frame; return a new solution when an estimator step was made."""
        if isinstance(frame, DvlFrame | DepthFrame):
            self.builder.push(frame)
            return None
        if isinstance(frame, UsblFix | SonarFix):
            if frame.north_m is not None and frame.east_m is not None:
                self._pending.append(frame)
            return None
        if isinstance(frame, InsFrame):
            row = self.builder.push(frame)
            if row is None:
                return None  # out-of-order or repeated INS time: no step (counted)
            if self._rows is not None:
                self._rows.append(row)
            if row.dt_s is not None:
                self._ins_dt.append(row.dt_s)
            return self._on_row(frame, row)
        return None

    def _on_row(self, f: InsFrame, row: Row) -> NavSolution | None:
        self.dvl_stale = row.dvl_stale
        if self.engine is None:
            if not self._pending:
                self.counters.waiting_for_fix += 1
                return None
            if self.builder.dvl is None:
                self.counters.waiting_for_dvl += 1
                return None
            if len(self._ins_dt) < min(3, RATE_INTERVALS) or not self._rate_ok():
                return None  # the rate is not known yet, or the model cannot serve it
            self._start(self._pending[-1], f.t_valid_s)
            self._pending.clear()
            assert self.engine is not None
            self._last = est = self.engine.estimate
            self.output = self.spreader.start(est.north_m, est.east_m, est.covariance_ne_m2)
            return self._solution(f, est, self.output)
        assert row.dt_s is not None  # a started engine has seen an earlier INS frame
        dt = row.dt_s
        prior = self.engine.step(row.x, dt)
        self.counters.steps += 1
        if prior.health is Health.PROPAGATION_LOST:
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
            est.covariance_ne_m2,
            truth=self._truth(prior),
        )
        return self._solution(f, est, self.output)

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
        depth_frame = self.builder.depth
        depth = depth_frame.depth_m if depth_frame is not None else None
        dvar = s.depth_sigma_m**2 if depth is not None else math.nan
        cov = ((vn, c[0][1], 0.0), (c[1][0], ve, 0.0), (0.0, 0.0, dvar))
        vel = var_v = None
        dvl = self.builder.dvl
        if dvl is not None and not self.dvl_stale:
            ch, sh = math.cos(f.heading_rad), math.sin(f.heading_rad)
            vx, vy, vz = dvl.velocity_body_mps
            vel = (ch * vx - sh * vy, sh * vx + ch * vy, vz)
            var_v = (s.dvl_sigma_mps**2,) * 3
        valid = out.sigma_m <= s.max_sigma_m and est.health is not Health.PROPAGATION_LOST
        return NavSolution.trusted(  # built here: the checks in one pass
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
