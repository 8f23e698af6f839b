"""The trained BSsMSLNN as the service uses it: prediction, variance and the model file.

Numpy only, and nothing from the fit (:mod:`models.bsmslnn.fit`): this is the module the bridge
imports. The model and its training are written out in ``docs/bsmslnn.md``; prediction, with the
gate from the exact posterior predictive of the inputs (a Student-t; with effective counts in
the hundreds and more it is nearly the plug-in Gaussian)::

    delta_k(x) ∝ E[pi_k] St(x | m_k, (nu_k + 1 - D) beta_k / (1 + beta_k) W_k, nu_k + 1 - D)
    y(x) = sum_k delta_k f_k(x)
    var_j(x) = sum_k delta_k (1/E[tau_kj] + f_kj^2) - y_j^2
             = sum_k delta_k (d_kj / c_kj + (f_kj - y_j)^2)      (the form computed: never < 0)

in standardised units, then ``y * y_std + y_mean`` and ``var * y_std^2``. The variance has no term
for uncertainty in the expert weights (they are point estimates): it grows away from the data
only where the gates are unsure and the experts disagree, not inside one expert's region.
Inference is float64 throughout; model files hold arrays only (no pickle).

Raises :class:`drivers.errors.EstimatorError` on inputs of the wrong shape, width or with
non-finite values, and on malformed model files.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import EstimatorError
from models.base import FloatArray, Prediction, Standardizer, write_model_file
from models.bsmslnn.numerics import block_diag_w2, group_matrix, lgamma, logsumexp, sigmoid
from models.rates import TrainedRateModel, parse_rate

KIND = "bsmslnn"
N_OUTPUTS = 2
#: Columns of :attr:`BsmslnnModel.elbo_steps`: the ELBO at the start of an iteration and after
#: each of its sub-steps. Columns 1-4 are exact VB steps and must not be below the column before.
ELBO_STEP_NAMES: tuple[str, ...] = (
    "start",
    "responsibilities",
    "dirichlet",
    "gauss_wishart",
    "gamma",
    "experts",
)
#: The arrays of a model file, by name.
ARRAY_NAMES: tuple[str, ...] = (
    "x_mean",
    "x_std",
    "y_mean",
    "y_std",
    "expert_w1",
    "expert_b1",
    "expert_w2",
    "expert_b2",
    "alpha",
    "beta",
    "m",
    "w_inv",
    "nu",
    "tau_shape",
    "tau_rate",
    "elbo_history",
    "elbo_steps",
    "experts_history",
)


class BsmslnnModel(TrainedRateModel):
    """A trained BSsMSLNN; implements :class:`models.base.PropagationModel` (window 1).

    ``rate_hz`` (in ``settings``): the rate it was trained at; its per-step increments and
    variances scale to any other step duration (:mod:`models.rates`).

    Everything used at prediction time is derived in ``__init__`` from the stored arrays, so a
    model read back from its file predicts bit for bit as the one that wrote it.
    """

    kind: str = KIND
    window: int = 1

    def __init__(
        self,
        feature_names: tuple[str, ...],
        arrays: dict[str, FloatArray],
        settings: dict[str, Any],
        converged: bool,
    ) -> None:
        missing = [n for n in ARRAY_NAMES if n not in arrays]
        if missing:
            raise EstimatorError(f"bsmslnn model lacks arrays: {', '.join(missing)}")
        self.feature_names = tuple(feature_names)
        self.settings = dict(settings)
        self.rate_hz = parse_rate(self.settings)
        self.converged = bool(converged)
        self._arrays = {n: np.asarray(arrays[n], dtype=np.float64) for n in ARRAY_NAMES}
        a = self._arrays
        dim = len(self.feature_names)
        k, hid, d_w1 = a["expert_w1"].shape
        shapes = {
            "x_mean": (dim,),
            "x_std": (dim,),
            "y_mean": (N_OUTPUTS,),
            "y_std": (N_OUTPUTS,),
            "expert_b1": (k, hid),
            "expert_w2": (k, N_OUTPUTS, hid),
            "expert_b2": (k, N_OUTPUTS),
            "alpha": (k,),
            "beta": (k,),
            "m": (k, dim),
            "w_inv": (k, dim, dim),
            "nu": (k,),
            "tau_shape": (k, N_OUTPUTS),
            "tau_rate": (k, N_OUTPUTS),
        }
        bad = [n for n, s in shapes.items() if a[n].shape != s]
        if d_w1 != dim or bad:
            raise EstimatorError(
                f"bsmslnn model arrays have inconsistent shapes: {bad or ['expert_w1']}"
            )
        self._x_scaler = Standardizer(a["x_mean"], a["x_std"])
        self._y_mean = a["y_mean"]
        self._y_std = a["y_std"]
        self._k = k
        self._hidden_units = hid
        # Student-t posterior predictive of the inputs, per expert:
        # St(x | m, L = s W, nu' = nu + 1 - D), s = nu' beta / (1 + beta), with W = C^-T C^-1.
        try:
            chol = np.linalg.cholesky(a["w_inv"])
        except np.linalg.LinAlgError as e:
            raise EstimatorError("bsmslnn model: W^-1 is not positive definite") from e
        c_inv = np.linalg.inv(chol)
        ln_det_w = -2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
        dof = a["nu"] + 1.0 - dim
        scale = dof * a["beta"] / (1.0 + a["beta"])
        proj = np.sqrt(scale)[:, None, None] * np.transpose(c_inv, (0, 2, 1))  # (K, D, D)
        self._proj = np.concatenate(list(proj), axis=1)  # (D, K*D): z = x @ proj - m proj
        self._proj_offset = np.concatenate([a["m"][i] @ proj[i] for i in range(k)])
        self._dof = dof
        self._group = group_matrix(k, dim)
        self._dof_power = (dof + dim) / 2.0
        e_pi = a["alpha"] / a["alpha"].sum()
        self._gate_const = (
            np.log(e_pi)
            + lgamma((dof + dim) / 2.0)
            - lgamma(dof / 2.0)
            - dim / 2.0 * np.log(dof * math.pi)
            + 0.5 * (dim * np.log(scale) + ln_det_w)
        )
        self._w1 = a["expert_w1"].reshape(k * hid, dim).T.copy()
        self._b1 = a["expert_b1"].reshape(k * hid).copy()
        self._w2 = block_diag_w2(a["expert_w2"])
        self._b2 = a["expert_b2"].reshape(k * N_OUTPUTS).copy()
        self._noise_var = a["tau_rate"] / a["tau_shape"]  # 1 / E[tau]

    # ---- read-only views

    @property
    def n_experts(self) -> int:
        """Experts left after pruning."""
        return self._k

    @property
    def elbo_history(self) -> FloatArray:
        """ELBO at the end of each iteration (after the expert step)."""
        return self._arrays["elbo_history"].copy()

    @property
    def elbo_steps(self) -> FloatArray:
        """(iterations, 6) ELBO at the start and after each sub-step (:data:`ELBO_STEP_NAMES`)
        when trained with ``trace_elbo_steps``; (0, 6) otherwise (the trace costs five more
        ELBO evaluations per iteration)."""
        return self._arrays["elbo_steps"].copy()

    @property
    def elbo_final(self) -> float:
        """ELBO of the stored model: after the closing VB sweep that follows the last iteration."""
        return float(self.settings.get("elbo_final", math.nan))

    @property
    def experts_history(self) -> FloatArray:
        """Experts left at the end of each iteration (after pruning)."""
        return self._arrays["experts_history"].copy()

    @property
    def n_iter(self) -> int:
        """Iterations run."""
        return int(self._arrays["elbo_history"].shape[0])

    @property
    def gate_counts(self) -> FloatArray:
        """Effective rows per expert in the gates, sum_n w_n r_nk (labelled + lambda_u unlabelled)."""
        return self._arrays["alpha"] - float(self.settings["a0"])

    @property
    def noise_counts(self) -> FloatArray:
        """Effective labelled rows per expert in q(tau) and the expert fit, sum_{n labelled} r_nk."""
        return 2.0 * (self._arrays["tau_shape"][:, 0] - float(self.settings["c0"]))

    @property
    def gate_means(self) -> FloatArray:
        """Posterior means m_k of the gate centres, in standardised input units (K, D)."""
        return self._arrays["m"].copy()

    @property
    def noise_variance_m2(self) -> FloatArray:
        """1 / E[tau_kj] per expert and output, in m^2 (K, 2)."""
        return np.asarray(self._noise_var * self._y_std**2)

    # ---- prediction

    def _check_rows(self, x: FloatArray) -> FloatArray:
        arr = np.asarray(x, dtype=np.float64)
        if arr.ndim != 2:
            raise EstimatorError(
                f"bsmslnn.predict needs (N, {len(self.feature_names)}) rows, got shape {arr.shape}"
            )
        xs = self._x_scaler.apply(arr)
        if not np.all(np.isfinite(xs)):
            raise EstimatorError("bsmslnn input has non-finite values")
        return xs

    def _log_gates(self, xs: FloatArray) -> FloatArray:
        z = xs @ self._proj - self._proj_offset
        z *= z
        maha = z @ self._group
        return np.asarray(self._gate_const - self._dof_power * np.log1p(maha / self._dof))

    def _gates_std(self, xs: FloatArray) -> FloatArray:
        lg = self._log_gates(xs)
        return np.asarray(np.exp(lg - logsumexp(lg)[:, None]))

    def _predict_std(self, xs: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(mean, variance) (N, 2) in standardised target units at standardised rows ``xs``."""
        delta = self._gates_std(xs)
        hid = sigmoid(xs @ self._w1 + self._b1)
        f = (hid @ self._w2 + self._b2).reshape(xs.shape[0], self._k, N_OUTPUTS)
        mean = np.matmul(delta[:, None, :], f)  # (N, 1, J)
        spread = f - mean
        spread *= spread
        spread += self._noise_var
        var = np.matmul(delta[:, None, :], spread)
        return mean[:, 0, :], var[:, 0, :]

    def gates(self, x: FloatArray) -> FloatArray:
        """Gate probabilities delta_k(x) (N, K) at raw input rows ``x`` (N, D)."""
        return self._gates_std(self._check_rows(x))

    def kernel_predict(self, x: FloatArray) -> Prediction:
        """Increments (N, 2) in m per training step and their predictive variance (N, 2) in
        m^2, for finite rows.

        Raises EstimatorError if ``x`` is not (N, D) with this model's D or holds NaN/inf.
        """
        inc, var = self._predict_m(x)
        return Prediction(increment_m=inc, variance_m2=var)

    def _predict_m(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(increment (N, 2) m, variance (N, 2) m^2) at raw rows ``x``; the one code path."""
        mean, var = self._predict_std(self._check_rows(x))
        return np.asarray(mean * self._y_std + self._y_mean), np.asarray(var * self._y_std**2)

    def kernel_stepper(self) -> BsmslnnStepper:
        """The kernel's online form: memoryless, so step(x) == kernel_predict(x[None])[0]."""
        return BsmslnnStepper(self)

    # ---- persistence

    def parts(self) -> tuple[dict[str, Any], dict[str, FloatArray]]:
        """The model file's meta and arrays (arrays only, no pickle; see :mod:`models.base`)."""
        meta: dict[str, Any] = {
            "feature_names": list(self.feature_names),
            "settings": self.settings,
            "converged": self.converged,
            "n_experts": self._k,
            "hidden": self._hidden_units,
            "gate_density": "student_t",
            "elbo_step_names": list(ELBO_STEP_NAMES),
        }
        return meta, dict(self._arrays)

    def save(self, path: str | Path) -> None:
        """Write the model file (:meth:`parts`)."""
        write_model_file(path, KIND, *self.parts())


class BsmslnnStepper:
    """The kernel online, one row at a time: the operations of
    :meth:`BsmslnnModel.kernel_predict` in the same order on one-dimensional arrays, into
    buffers allocated once per stepper (the batch path's two-dimensional temporaries, reshapes
    and checks cost more than the arithmetic for one row). Equal to ``kernel_predict`` on a
    one-row batch to within 1e-12 relative: the matrix-vector products may round their last
    bit differently from the batch's matrix products (BLAS), every other operation is the same
    (tested in ``tests/models/test_bsmslnn.py``). The model is memoryless.
    """

    def __init__(self, model: BsmslnnModel) -> None:
        self._model = model
        self._width = len(model.feature_names)
        k = model.n_experts
        self._mean = model._x_scaler.mean
        self._std = model._x_scaler.std
        self._xs = np.empty(self._width)
        self._z = np.empty(model._proj.shape[1])
        self._maha = np.empty(k)
        self._hid = np.empty(model._w1.shape[1])
        self._f = np.empty(model._w2.shape[1])
        self._spread = np.empty((k, N_OUTPUTS))
        self._ones = np.ones(k)
        self._y_var_scale = model._y_std**2

    def step(self, x: FloatArray) -> tuple[FloatArray, FloatArray | None]:
        """Increment (2,) in m and its variance (2,) in m^2 for one input row ``x`` (D,).

        Raises EstimatorError if ``x`` is not a finite (D,) row.
        """
        row = np.asarray(x, dtype=np.float64)
        if row.shape != (self._width,):
            raise EstimatorError(
                f"bsmslnn step needs a ({self._width},) row, got shape {row.shape}"
            )
        m = self._model
        xs = self._xs
        np.subtract(row, self._mean, out=xs)
        np.divide(xs, self._std, out=xs)
        if not np.isfinite(xs).all():
            raise EstimatorError("bsmslnn input has non-finite values")
        # gates: Student-t log densities, normalised (logsumexp over the experts)
        z = np.dot(xs, m._proj, out=self._z)
        z -= m._proj_offset
        z *= z
        maha = np.dot(z, m._group, out=self._maha)
        maha /= m._dof
        np.log1p(maha, out=maha)
        maha *= m._dof_power
        lg = m._gate_const - maha
        top = lg.max()
        e = np.exp(lg - top)
        delta = np.exp(lg - (top + np.log(np.dot(e, self._ones))))
        # experts: one hidden layer each (block weights), then the mixture's mean and variance
        hid = np.dot(xs, m._w1, out=self._hid)
        hid += m._b1
        if hid.min() < -700.0:  # exp(-a) may overflow: the limit 0, as sigmoid() gives it
            sigmoid(hid)
        else:
            np.negative(hid, out=hid)
            np.exp(hid, out=hid)
            hid += 1.0
            np.reciprocal(hid, out=hid)
        f = np.dot(hid, m._w2, out=self._f)
        f += m._b2
        f2 = f.reshape(m._k, N_OUTPUTS)
        mean = np.dot(delta, f2)
        spread = np.subtract(f2, mean, out=self._spread)
        spread *= spread
        spread += m._noise_var
        var = np.dot(delta, spread)
        return mean * m._y_std + m._y_mean, var * self._y_var_scale


def load_parts(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> BsmslnnModel:
    """Rebuild a model from :func:`models.base.read_model_file` output; EstimatorError if malformed."""
    try:
        names = tuple(str(n) for n in meta["feature_names"])
        settings = dict(meta["settings"])
        converged = bool(meta["converged"])
    except (KeyError, TypeError, ValueError) as e:
        raise EstimatorError(f"bsmslnn model file: bad meta ({e})") from e
    for key in ("a0", "c0"):
        if key not in settings:
            raise EstimatorError(f"bsmslnn model file: settings lack {key!r}")
    return BsmslnnModel(names, {k: np.asarray(v) for k, v in arrays.items()}, settings, converged)
