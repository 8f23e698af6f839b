"""Algorithm 1 over whole trajectories: the reference loop, the vectorised form, and the fast
calibration objective.

Faithful form (method.md, Algorithm 1), for steps ``i = 0..N-1`` starting from ``p0``::

    pred_i = p_{i-1} + dp_i                       (p_{-1} = p0; dp_i from the model)
    obs_i  = beta U_i + (1 - beta) S_i            (or the one fix that exists at step i)
    p_i    = alpha pred_i + (1 - alpha) obs_i     if a fix exists at step i, else pred_i

``p_i`` is both the output of step i (compared with ``truth_ne[i]``) and the base of step i+1.
A step whose increment is not finite (a model that does not know, e.g. dead reckoning with the
DVL out for too long) propagates by zero.

Between fixes the recursion is a cumulative sum, and at a fix it is an affine map, so with
``C_i = sum_{j<=i} dp_j`` the output is ``p_i = C_i + b_{k(i)}`` where ``k(i)`` counts the fixes at
or before step i, ``b_0 = p0`` and ``b_k = alpha b_{k-1} + (1 - alpha)(obs_{f_k} - C_{f_k})``: a
first-order linear filter over the M fixes (:func:`algorithm1_vectorized`). The squared error
then splits into per-segment sufficient statistics, so one calibration evaluation costs O(M),
not O(N) (:class:`FixSchedule`), for the paper's blend and for our options alike (the blend
itself is :mod:`calib.blend`, shared with the online engine).
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from calib.blend import (
    FixReason,
    FixValue,
    FusionOptions,
    FusionParams,
    Gate,
    blend,
    check_weight,
    combine_fixes,
    innovation_d2,
)
from drivers.errors import ConfigError, EstimatorError
from models.base import FloatArray, Prediction, as_prediction
from models.trajectory import BoolArray, Trajectory, has_fix


def _check_inputs(
    increments: FloatArray, p0: FloatArray, usbl_ne: FloatArray, sonar_ne: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    inc = np.asarray(increments, dtype=np.float64)
    if inc.ndim != 2 or inc.shape[1] != 2:
        raise EstimatorError(f"increments must be (N, 2), got {inc.shape}")
    n = inc.shape[0]
    u = np.asarray(usbl_ne, dtype=np.float64)
    s = np.asarray(sonar_ne, dtype=np.float64)
    if u.shape != (n, 2) or s.shape != (n, 2):
        raise EstimatorError(f"fixes must be ({n}, 2), got {u.shape} and {s.shape}")
    p = np.asarray(p0, dtype=np.float64)
    if p.shape != (2,) or not np.all(np.isfinite(p)):
        raise EstimatorError("p0 must be a finite (2,) position")
    return inc, p, u, s


def algorithm1(
    increments: FloatArray,
    p0: FloatArray,
    usbl_ne: FloatArray,
    sonar_ne: FloatArray,
    alpha: float,
    beta: float,
) -> FloatArray:
    """The paper's Algorithm 1, literally, one step at a time (see the module docstring).

    Returns the fused positions (N, 2). A non-finite increment propagates by zero. Raises
    EstimatorError on bad shapes and ConfigError if alpha or beta is outside [0, 1].
    """
    inc, p, u, s = _check_inputs(increments, p0, usbl_ne, sonar_ne)
    alpha = check_weight("alpha", alpha)
    beta = check_weight("beta", beta)
    hu, hs = has_fix(u), has_fix(s)
    out = np.empty_like(inc)
    for i in range(inc.shape[0]):
        dp = inc[i] if np.all(np.isfinite(inc[i])) else np.zeros(2)
        pred = p + dp
        if hu[i] and hs[i]:
            obs = beta * u[i] + (1.0 - beta) * s[i]
        elif hu[i]:
            obs = u[i]
        elif hs[i]:
            obs = s[i]
        else:
            obs = None
        p = pred if obs is None else alpha * pred + (1.0 - alpha) * obs
        out[i] = p
    return out


def _combined_fixes(u: FloatArray, s: FloatArray, beta: float) -> tuple[BoolArray, FloatArray]:
    hu, hs = has_fix(u), has_fix(s)
    obs = np.where(hu[:, None], u, s)
    both = hu & hs
    obs[both] = beta * u[both] + (1.0 - beta) * s[both]
    return hu | hs, obs


def _clean_increments(inc: FloatArray) -> tuple[FloatArray, BoolArray]:
    lost = ~np.all(np.isfinite(inc), axis=1)
    return np.where(lost[:, None], 0.0, inc), lost


def algorithm1_vectorized(
    increments: FloatArray,
    p0: FloatArray,
    usbl_ne: FloatArray,
    sonar_ne: FloatArray,
    alpha: float,
    beta: float,
) -> FloatArray:
    """Algorithm 1 as a cumulative sum plus a first-order filter over the fixes, O(N).

    Equal to :func:`algorithm1` up to rounding (1e-9 m in the tests). Same errors.
    """
    inc, p, u, s = _check_inputs(increments, p0, usbl_ne, sonar_ne)
    alpha = check_weight("alpha", alpha)
    beta = check_weight("beta", beta)
    inc, _ = _clean_increments(inc)
    c = np.cumsum(inc, axis=0)
    fix, obs = _combined_fixes(u, s, beta)
    f = np.flatnonzero(fix)
    offsets = np.empty((f.size + 1, 2))
    offsets[0] = p
    if f.size:
        drive = obs[f] - c[f]
        offsets[1:] = lfilter([1.0 - alpha], [1.0, -alpha], drive, axis=0, zi=alpha * p[None, :])[0]
    return np.asarray(c + offsets[np.cumsum(fix)])


class FixSchedule:
    """One trajectory + one model's predictions, reduced to what fusion needs per fix.

    Precomputes the cumulative increments at the fixes and, per inter-fix segment, the count,
    mean and centred sum of squares of ``C_i - truth_i``, so that the squared error of a whole
    run is ``sum_k V_k + n_k |m_k + b_k|^2`` with ``b_k`` the offsets of the fix filter. Fixes
    are taken at their arrival steps (no latency compensation). Raises EstimatorError on shape
    mismatches.
    """

    def __init__(
        self,
        traj: Trajectory,
        predictions: Prediction | FloatArray,
        options: FusionOptions | None = None,
    ) -> None:
        o = options if options is not None else FusionOptions()
        self.options = o
        self.name = traj.name
        pred = as_prediction(predictions, traj.n_steps)
        inc, lost = _clean_increments(np.asarray(pred.increment_m, dtype=np.float64))
        dt = traj.dt_s
        if pred.variance_m2 is None:
            base = np.repeat((o.default_process_var_m2ps * dt)[:, None], 2, axis=1)
        else:
            v = np.asarray(pred.variance_m2, dtype=np.float64)
            ok = np.all(np.isfinite(v), axis=1)
            base = np.where(ok[:, None], v, (o.default_process_var_m2ps * dt)[:, None])
        base = np.where(lost[:, None], 0.0, base)
        lost_q = np.where(lost, o.lost_process_var_m2ps * dt, 0.0)[:, None] * np.ones(2)
        self.p0 = traj.p0_ne.copy()
        c = np.cumsum(inc, axis=0)
        u, s = traj.usbl_ne, traj.sonar_ne
        hu, hs = has_fix(u), has_fix(s)
        fix = hu | hs
        f = np.flatnonzero(fix)
        self.n_fixes = int(f.size)
        self.c_f = c[f]
        self.hu, self.hs = hu[f], hs[f]
        self.u, self.s = u[f], s[f]
        self.var_u = np.where(
            np.isfinite(traj.usbl_var_m2[f]) & (traj.usbl_var_m2[f] > 0),
            traj.usbl_var_m2[f],
            o.default_fix_var_m2,
        )
        self.var_s = np.where(
            np.isfinite(traj.sonar_var_m2[f]) & (traj.sonar_var_m2[f] > 0),
            traj.sonar_var_m2[f],
            o.default_fix_var_m2,
        )
        # algorithm 1: drive_k = obs_k - C_{f_k} = drive0_k + beta * drive1_k
        both = self.hu & self.hs
        self._drive0 = np.where(self.hs[:, None], self.s, self.u) - self.c_f
        self._drive1 = np.where(both[:, None], self.u - self.s, 0.0)
        # process variance accumulated in each segment up to and including its fix
        edges = np.concatenate([[0], f + 1])
        qm = np.vstack([np.zeros((1, 2)), np.cumsum(base, axis=0)])
        ql = np.vstack([np.zeros((1, 2)), np.cumsum(lost_q, axis=0)])
        self.dq_model = np.diff(qm[edges], axis=0)
        self.dq_lost = np.diff(ql[edges], axis=0)
        # segment statistics of r_i = C_i - truth_i over rows with a reference
        seg = np.cumsum(fix)
        valid = np.all(np.isfinite(traj.truth_ne), axis=1)
        r = (c - traj.truth_ne)[valid]
        sv = seg[valid]
        k = self.n_fixes + 1
        self.n_seg = np.bincount(sv, minlength=k).astype(np.float64)
        sums = np.stack(
            [np.bincount(sv, weights=r[:, j], minlength=k) for j in range(2)], axis=1
        ).astype(np.float64)  # an empty bincount is integer, even with float weights
        self.m_seg = np.divide(
            sums, self.n_seg[:, None], out=np.zeros_like(sums), where=self.n_seg[:, None] > 0
        )
        centred = r - self.m_seg[sv]
        self.v_seg = np.bincount(sv, weights=np.sum(centred**2, axis=1), minlength=k)
        self.n_valid = int(valid.sum())
        self._c = c
        self._seg = seg

    def offsets_algorithm1(self, alpha: float, beta: float) -> FloatArray:
        """Offsets ``b_0..b_M`` (M+1, 2) of Algorithm 1 with these weights."""
        out = np.empty((self.n_fixes + 1, 2))
        out[0] = self.p0
        if self.n_fixes:
            drive = self._drive0 + beta * self._drive1
            out[1:] = lfilter(
                [1.0 - alpha], [1.0, -alpha], drive, axis=0, zi=alpha * self.p0[None, :]
            )[0]
        return out

    def offsets_engine(
        self, params: FusionParams, options: FusionOptions | None = None
    ) -> tuple[FloatArray, int]:
        """Offsets (M+1, 2) of the engine with ``options`` (adaptive and/or gating, no latency).

        Returns the offsets and the number of rejected fixes. Raises ConfigError if the
        options ask for latency compensation (not representable here) or change the fill-in
        variances the schedule was built with.
        """
        o = options if options is not None else self.options
        if o.latency_compensation:
            raise ConfigError(
                "FixSchedule cannot evaluate latency compensation; use replay_trajectory"
            )
        for name in ("default_process_var_m2ps", "lost_process_var_m2ps", "default_fix_var_m2"):
            if getattr(o, name) != getattr(self.options, name):
                raise ConfigError(f"FixSchedule was built with another {name}; build a new one")
        gate = Gate(o.gating, o.gate_d2, o.gate_max_rejections)
        alpha = None if o.adaptive_alpha else params.alpha
        beta, from_variance = params.beta, o.beta_from_variance
        scale = o.process_noise_scale
        su, ss = o.usbl_var_scale, o.sonar_var_scale
        bn, be = float(self.p0[0]), float(self.p0[1])
        pn = pe = o.initial_var_m2
        out = [(bn, be)]
        rejected = 0
        rows = zip(
            self.c_f.tolist(),
            self.dq_model.tolist(),
            self.dq_lost.tolist(),
            self.hu.tolist(),
            self.hs.tolist(),
            self.u.tolist(),
            self.s.tolist(),
            self.var_u.tolist(),
            self.var_s.tolist(),
            strict=True,
        )
        for (cn, ce), (qmn, qme), (qln, qle), hu, hs, (un, ue), (sn, se), vu, vs in rows:
            ppn = pn + (scale * qmn + qln)
            ppe = pe + (scale * qme + qle)
            xn, xe = cn + bn, ce + be
            # USBL first, then sonar: the order the engine is offered them in.
            taken: list[FixValue | None] = []
            for present, zn, ze, r in ((hu, un, ue, vu * su), (hs, sn, se, vs * ss)):
                if not present:
                    taken.append(None)
                    continue
                dn, de = zn - xn, ze - xe
                verdict = gate.decide(innovation_d2(dn, de, ppn, ppe, r))
                if verdict is FixReason.GATED:
                    rejected += 1
                    taken.append(None)
                    continue
                if verdict is FixReason.REACQUIRED:
                    ppn, ppe = ppn + dn**2, ppe + de**2
                taken.append((zn, ze, r))
            obs = combine_fixes(taken[0], taken[1], beta, from_variance)
            if obs is None:
                pn, pe = ppn, ppe
                out.append((bn, be))
                continue
            xn, xe, pn, pe, _, _ = blend(xn, xe, ppn, ppe, obs, alpha)
            bn, be = xn - cn, xe - ce
            out.append((bn, be))
        return np.asarray(out, dtype=np.float64).reshape(-1, 2), rejected

    def sse(self, offsets: FloatArray) -> float:
        """Sum over reference rows of the squared 2-D error for these offsets (m^2)."""
        d = self.m_seg + offsets
        return float(np.sum(self.v_seg) + np.sum(self.n_seg * np.sum(d**2, axis=1)))

    def positions(self, offsets: FloatArray) -> FloatArray:
        """The fused positions (N, 2) for these offsets."""
        return np.asarray(self._c + offsets[self._seg])
