"""An RTS smoother over the EKF: the offline yardstick the batch smoother's bound must meet.

Post-mission, every fix can be applied at the step of its time of validity straight away (no
rewinds: the whole record is there), and a Rauch-Tung-Striebel backward pass then gives each
step the estimate of the whole dive. The forward pass is :mod:`companion.fusion.ekf`'s filter
(:func:`~companion.fusion.ekf.predict` / :func:`~companion.fusion.ekf.update`, the same gate and
reacquire rule) with the noise tuned on the training folds; backward, per step ``k``::

    C_k   = P_k|k F_{k+1}^T P_{k+1|k}^-1
    x_k|N = x_k|k + C_k (x_{k+1}|N - x_{k+1|k})
    P_k|N = P_k|k + C_k (P_{k+1}|N - P_{k+1|k}) C_k^T

with ``F_{k+1}`` the transition Jacobian of step ``k + 1`` at ``x_k|k``. Angles differ by far
less than pi between neighbouring steps, so their differences need no wrapping. The evaluation
runs it beside the GTSAM batch smoother (the bound) on the same test dives with the tuned
EKF's noise, so the report shows whether the bound is as tight as a smoother tuned on the
same training dives (``docs/outages.md``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.blend import FixReason
from companion.fusion.ekf import (
    N_STATES,
    EkfInputs,
    EkfParams,
    initial_state,
    predict,
    transition_jacobian,
    update,
)
from models.base import FloatArray, Prediction
from models.trajectory import Trajectory


@dataclass(frozen=True)
class RtsRun:
    """Smoothed positions (N, 2), their covariances (N, 2, 2) and full states (N, 5)."""

    positions_ne_m: FloatArray
    covariance_ne_m2: FloatArray
    states: FloatArray


def run_rts(
    traj: Trajectory, params: EkfParams | None = None, prediction: Prediction | None = None
) -> RtsRun:
    """The RTS smoother over ``traj`` (module docstring); ``prediction``: a propagation
    model's increments (the hybrid filter), else the DVL's. Fixes without a validity step in
    the history (too old, from the future) are left out, as the filter leaves them."""
    prm = params if params is not None else EkfParams()
    inp = EkfInputs(
        traj,
        latency_compensation=prm.latency_compensation,
        history_s=prm.history_s,
        prediction=prediction,
    )
    n = traj.n_steps
    at: dict[int, list] = {}
    for i in range(n):
        for a in inp.arrivals(i):
            if a.valid_step is not None:
                at.setdefault(int(a.valid_step), []).append(a.fix)
    xp = np.empty((n, N_STATES))
    pp = np.empty((n, N_STATES, N_STATES))
    xf = np.empty((n, N_STATES))
    pf = np.empty((n, N_STATES, N_STATES))
    fj = np.empty((n, N_STATES, N_STATES))
    t0 = float(traj.t_s[0] - traj.dt_s[0]) if n else 0.0
    st = initial_state(traj.p0_ne, prm, t0)
    in_row = 0
    for i in range(n):
        u = inp.dvl_step(i)
        fj[i] = transition_jacobian(st.mean, u)
        st = predict(st, u, prm)
        xp[i], pp[i] = st.mean, st.covariance
        for fx in at.get(i, []):
            force = bool(prm.gate_max_rejections) and in_row >= prm.gate_max_rejections
            res = update(st, fx, prm, force=force)
            if res.reason is FixReason.GATED:
                in_row += 1
            elif res.accepted:
                in_row = 0
                st = res.state
        xf[i], pf[i] = st.mean, st.covariance
    xs, ps = xf.copy(), pf.copy()
    for k in range(n - 2, -1, -1):
        c = np.linalg.solve(pp[k + 1], fj[k + 1] @ pf[k]).T  # P_k|k F^T P_{k+1|k}^-1
        xs[k] = xf[k] + c @ (xs[k + 1] - xp[k + 1])
        pk = pf[k] + c @ (ps[k + 1] - pp[k + 1]) @ c.T
        ps[k] = 0.5 * (pk + pk.T)
    # Offline, like the bound: the covariance as the smoother has it (no output scale).
    return RtsRun(xs[:, :2].copy(), ps[:, :2, :2].copy(), xs)
