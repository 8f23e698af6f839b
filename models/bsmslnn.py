"""BSsMSLNN: Bayesian semi-supervised mixture of shallow neural networks, trained by the ELBO.

RECONSTRUCTION. The cited model (Shao et al., Expert Syst. Appl. 2024) has no public text we
could reach. What follows is our own implementable formulation after the same group's
semi-supervised Bayesian mixture papers and the "alternative mixture of experts" of Xu, Jordan &
Hinton (1994), as set out in ``docs/method.md``. Everything below the model definition (the
priors' values, the k-means++ start, the least-squares start of the output layers, mini-batch
Adam, the pruning rule, the Student-t gate) is our choice; ``docs/bsmslnn.md`` derives each
equation and says why.

Model (inputs ``x`` (D = 12 or 13) and targets ``y`` (J = 2) standardised with the labelled
training rows' mean/std; K experts, H sigmoid hidden units each)::

    f_k(x) = W2_k sigmoid(W1_k x + b1_k) + b2_k                     expert k (point estimate)
    pi ~ Dir(a0),  z_n ~ Cat(pi)
    (mu_k, Lambda_k) ~ N(mu | m0, (beta0 Lambda)^-1) W(Lambda | W0, nu0)
    x_n | z_n = k ~ N(mu_k, Lambda_k^-1)                            gate = input density
    tau_kj ~ Gamma(c0, d0),  y_nj | x_n, z_n = k ~ N(f_kj(x_n), 1/tau_kj)   labelled rows only
    q = q(z) q(pi) q(mu, Lambda) q(tau)                             mean field

with a0 = 1e-3, m0 = 0, beta0 = 1e-3, nu0 = D, W0^-1 = nu0 I, c0 = d0 = 1e-6. Every row n
carries a weight w_n: 1 if labelled, ``lambda_u`` if unlabelled (the unlabelled rows' joint
log-density and the entropy of their q(z_n) are scaled by lambda_u, so all updates below stay
exact coordinate-ascent steps on one objective). One iteration:

1. responsibilities, ``r_nk = softmax_k(l_nk)`` (log-sum-exp), with
   ``l_nk = E[ln pi_k] + E[ln N(x_n | mu_k, Lambda_k)] + [n labelled] sum_j E[ln N(y_nj | f_kj, 1/tau_kj)]``,
   ``E[ln pi_k] = psi(alpha_k) - psi(sum alpha)``,
   ``E[ln N(x|mu_k,Lambda_k)] = (E ln|Lambda_k| - D ln 2pi - D/beta_k - nu_k (x-m_k)' W_k (x-m_k)) / 2``,
   ``E[ln N(y|f,1/tau)] = (psi(c) - ln d - ln 2pi - (c/d)(y-f)^2) / 2``;
2. ``N_k = sum_n w_n r_nk``; Dirichlet ``alpha_k = a0 + N_k``; Gauss-Wishart
   ``beta_k = beta0 + N_k``, ``m_k = (beta0 m0 + N_k xbar_k) / beta_k``, ``nu_k = nu0 + N_k``,
   ``W_k^-1 = W0^-1 + N_k S_k + beta0 N_k / beta_k (xbar_k - m0)(xbar_k - m0)'`` (weighted mean and
   scatter); Gamma ``c_kj = c0 + L_k / 2``, ``d_kj = d0 + sum_{n labelled} r_nk (y_nj - f_kj)^2 / 2``
   with ``L_k = sum_{n labelled} r_nk`` (unlabelled rows never reach q(tau) or the experts);
3. ``adam_steps`` Adam steps per expert on ``sum_n r_nk sum_j E[tau_kj] (y_nj - f_kj(x_n))^2 / 2``
   (labelled rows; a seeded random mini-batch of ``batch_size`` rows per step): the gradient
   ascent on the ELBO's only weight-dependent term;
4. prune expert k if ``N_k < 1e-3 sum_n w_n`` or ``L_k < 1e-3 * (labelled rows)``; stop when
   ``|ELBO_t - ELBO_{t-1}| < tol |ELBO_{t-1}|`` (not across a pruning) or after ``max_iter``.

ELBO = ``sum_n w_n sum_k r_nk (l_nk - ln r_nk) - KL[q(pi)||p(pi)] - sum_k KL[q(mu_k,Lambda_k)||p]
- sum_kj KL[q(tau_kj)||p]``, all in closed form. Steps 1-2 are exact maximisations, so the ELBO
never decreases in them (``BsmslnnModel.elbo_steps`` records it after every sub-step); step 3 is a
stochastic gradient step and may lower it (seen: up to 2 % in one iteration on small data).

After the last iteration one more VB sweep (steps 1-2, no expert step) makes the stored q match
the final experts.

Prediction (gate from the exact posterior predictive of the inputs, a Student-t, rather than the
plug-in Gaussian; with effective counts in the hundreds and more it is nearly Gaussian)::

    delta_k(x) ∝ E[pi_k] St(x | m_k, (nu_k + 1 - D) beta_k / (1 + beta_k) W_k, nu_k + 1 - D)
    y(x) = sum_k delta_k f_k(x)
    var_j(x) = sum_k delta_k (1/E[tau_kj] + f_kj^2) - y_j^2
             = sum_k delta_k (d_kj / c_kj + (f_kj - y_j)^2)      (the form computed: never < 0)

then ``y * y_std + y_mean`` and ``var * y_std^2``. The variance has no term for uncertainty in
the expert weights (they are point estimates): it grows away from the data only where the gates
are unsure and the experts disagree, not inside one expert's region.

Numpy only: training and inference (``psi`` is computed here, ``ln Gamma`` by :mod:`math`). The
experts' forward/backward passes in training run in float32 (speed); weights, Adam, all VB algebra,
the ELBO and inference are float64. Model files hold arrays only (no pickle).

Raises :class:`drivers.errors.EstimatorError` on inputs of the wrong shape, width or with
non-finite values, and on invalid settings or model files.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from drivers.errors import EstimatorError
from models.base import FloatArray, Prediction, Standardizer, write_model_file
from models.rates import LEGACY_RATE_HZ, TrainedRateModel, parse_rate

#: An array of any float dtype (the float32 training passes).
AnyArray = npt.NDArray[np.floating[Any]]
_ArrayT = TypeVar("_ArrayT", bound=AnyArray)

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
#: An expert whose effective share of the data falls below this is removed.
PRUNE_FRACTION = 1e-3
_LN_2PI = math.log(2.0 * math.pi)
_ADAM_B1 = 0.9
_ADAM_B2 = 0.999
_ADAM_EPS = 1e-8
_PARAM_NAMES = ("w1", "b1", "w2", "b2")


@dataclass(frozen=True)
class Priors:
    """Hyper-parameters of the (near non-informative) priors, in standardised units.

    ``nu0`` is the input dimension D and ``W0^-1 = nu0 I`` (prior mean precision I, the scale of
    standardised inputs); ``m0 = 0``.
    """

    a0: float = 1e-3
    beta0: float = 1e-3
    c0: float = 1e-6
    d0: float = 1e-6


# --------------------------------------------------------------------------- special functions


def digamma(x: FloatArray) -> FloatArray:
    """psi(x) = d ln Gamma(x) / dx for x > 0, elementwise, to about 1e-15 relative.

    Recurrence psi(x) = psi(x + 1) - 1/x up to x >= 10, then the asymptotic series.
    """
    v = np.array(x, dtype=np.float64, copy=True)
    if not np.all(v > 0.0):
        raise EstimatorError("digamma needs x > 0")
    out = np.zeros_like(v)
    small = v < 10.0
    while np.any(small):
        out[small] -= 1.0 / v[small]
        v[small] += 1.0
        small = v < 10.0
    inv2 = 1.0 / (v * v)
    series = inv2 * (
        1 / 12
        - inv2
        * (
            1 / 120
            - inv2
            * (1 / 252 - inv2 * (1 / 240 - inv2 * (1 / 132 - inv2 * (691 / 32760 - inv2 / 12))))
        )
    )
    out += np.log(v) - 0.5 / v - series
    return out


def _lgamma(x: FloatArray) -> FloatArray:
    """ln Gamma(x) elementwise (small arrays only: one :func:`math.lgamma` call per entry)."""
    flat = np.asarray(x, dtype=np.float64).ravel()
    return np.array([math.lgamma(float(v)) for v in flat], dtype=np.float64).reshape(np.shape(x))


def _ln_mvgamma(a: FloatArray, dim: int) -> FloatArray:
    """ln Gamma_D(a), the multivariate gamma function, for each entry of ``a``."""
    i = np.arange(1, dim + 1, dtype=np.float64)
    terms = _lgamma(np.asarray(a, dtype=np.float64)[..., None] + (1.0 - i) / 2.0)
    return np.asarray(dim * (dim - 1) / 4.0 * math.log(math.pi) + terms.sum(axis=-1))


def _logsumexp(a: FloatArray) -> FloatArray:
    """ln sum_k exp(a_nk) over the columns of (N, K) ``a``, stable for any magnitude."""
    top = a[:, 0].copy()
    for col in range(1, a.shape[1]):  # K column passes: far faster than a short-axis max
        np.maximum(top, a[:, col], out=top)
    e = np.exp(a - top[:, None])
    return np.asarray(top + np.log(e @ np.ones(a.shape[1])))


def _group_matrix(groups: int, size: int) -> FloatArray:
    """(G*M, G) 0/1 matrix: ``a @ it`` sums each block of M consecutive columns of ``a``.

    A matmul is much faster than numpy's reduction over a short trailing axis.
    """
    return np.asarray(np.kron(np.eye(groups), np.ones((size, 1))), dtype=np.float64)


def _sigmoid(a: _ArrayT) -> _ArrayT:
    """1 / (1 + exp(-a)), computed in place on ``a`` (exp overflow gives the exact limit 0)."""
    with np.errstate(over="ignore"):
        np.negative(a, out=a)
        np.exp(a, out=a)
    np.add(a, 1.0, out=a)
    np.reciprocal(a, out=a)
    return a


# --------------------------------------------------------------------------- experts


def _block_diag_w2(w2: FloatArray) -> FloatArray:
    """(K, J, H) output weights -> (K*H, K*J) block-diagonal matrix, so all experts share a matmul."""
    k, j, h = w2.shape
    out = np.zeros((k * h, k * j))
    for i in range(k):
        out[i * h : (i + 1) * h, i * j : (i + 1) * j] = w2[i].T
    return out


def _hidden(x: FloatArray, w1: FloatArray, b1: FloatArray) -> FloatArray:
    """Hidden activations of all experts, (N, K*H), expert-major columns (float64)."""
    k, h, d = w1.shape
    return _sigmoid(x @ w1.reshape(k * h, d).T + b1.reshape(k * h))


class _ExpertPass:
    """Training-time forward/backward of all experts at once, in float32.

    numpy's exp is SIMD-vectorised for float32 only on AVX2 CPUs, and the hidden layer is the
    bulk of a training run's time; float32 halves it. Weights, Adam and all VB algebra stay
    float64, and inference (:class:`BsmslnnModel`) is float64 throughout.
    """

    def __init__(
        self, p: dict[str, FloatArray], dtype: type[np.floating[Any]] = np.float32
    ) -> None:
        k, h, d = p["w1"].shape
        self.k, self.h, self.j = k, h, p["w2"].shape[1]
        self.dtype = dtype
        self.w1t: AnyArray = p["w1"].reshape(k * h, d).T.astype(dtype)
        self.b1: AnyArray = p["b1"].reshape(k * h).astype(dtype)
        self.w2bd: AnyArray = _block_diag_w2(p["w2"]).astype(dtype)
        self.b2 = p["b2"].reshape(k * self.j)

    def forward(self, x32: AnyArray) -> tuple[AnyArray, FloatArray]:
        """(hidden (N, K*H) in ``dtype``, outputs (N, K, J) float64) at rows ``x32`` in ``dtype``."""
        hid = x32 @ self.w1t
        hid += self.b1
        _sigmoid(hid)
        f = (hid @ self.w2bd).astype(np.float64) + self.b2
        return hid, f.reshape(x32.shape[0], self.k, self.j)

    def backward(self, x32: AnyArray, hid: AnyArray, g_f: FloatArray) -> dict[str, FloatArray]:
        """Gradients of a loss whose derivative w.r.t. the outputs (N, K*J) is ``g_f``."""
        k, h, j = self.k, self.h, self.j
        g32: AnyArray = g_f.astype(self.dtype)
        d_w2bd = (hid.T @ g32).astype(np.float64)
        g_a = g32 @ self.w2bd.T
        g_a *= hid
        g_a *= 1.0 - hid
        return {
            "w1": (g_a.T @ x32).astype(np.float64).reshape(k, h, -1),
            "b1": g_a.sum(axis=0, dtype=np.float64).reshape(k, h),
            "w2": np.stack([d_w2bd[i * h : (i + 1) * h, i * j : (i + 1) * j].T for i in range(k)]),
            "b2": g_f.sum(axis=0).reshape(k, j),
        }


# --------------------------------------------------------------------------- training state


class _VbState:
    """Everything one training run updates. Private and local to :func:`train_bsmslnn`."""

    def __init__(
        self,
        x: FloatArray,
        y: FloatArray,
        weight: FloatArray,
        r: FloatArray,
        experts: dict[str, FloatArray],
        priors: Priors,
    ) -> None:
        self.x = x  # (N, D): labelled rows first, then unlabelled
        self.y = y  # (NL, J)
        self.x_lab32 = x[: y.shape[0]].astype(np.float32)
        self.weight = weight  # (N,)
        self.n_lab = y.shape[0]
        self.dim = x.shape[1]
        self.priors = priors
        self.nu0 = float(self.dim)
        self.r = r
        self.lnr = np.log(np.maximum(r, 1e-300))
        self.experts = experts
        k = r.shape[1]
        self.alpha = np.zeros(k)
        self.beta = np.zeros(k)
        self.m = np.zeros((k, self.dim))
        self.w_inv = np.zeros((k, self.dim, self.dim))
        self.nu = np.zeros(k)
        self.c = np.zeros((k, N_OUTPUTS))
        self.d = np.zeros((k, N_OUTPUTS))
        # Caches of the expectations that the responsibilities and the ELBO need.
        self.eln_pi = np.zeros(k)
        self.lx = np.zeros((x.shape[0], k))
        self.ly = np.zeros((self.n_lab, k))
        self.sq = np.zeros((self.n_lab, k, N_OUTPUTS))
        self.adam_m = {n: np.zeros_like(v) for n, v in experts.items()}
        self.adam_v = {n: np.zeros_like(v) for n, v in experts.items()}
        self.adam_t = 0
        self.y_obs = y  # the targets as given; self.y is them minus the random effects
        self.effects: _RandomEffects | None = None
        self.f_lab = np.zeros((self.n_lab, k, N_OUTPUTS))

    @property
    def k(self) -> int:
        return int(self.r.shape[1])

    # ---- expectations

    def _log_joint(self) -> FloatArray:
        ll = self.lx + self.eln_pi
        ll[: self.n_lab] += self.ly
        return ll

    def elbo(self) -> float:
        """The evidence lower bound at the current q and expert weights."""
        data = float((self.weight @ (self.r * (self._log_joint() - self.lnr))).sum())
        kl_effects = 0.0 if self.effects is None else self.effects.kl()
        return (
            data - self._kl_dirichlet() - self._kl_gauss_wishart() - self._kl_gamma() - kl_effects
        )

    def _kl_dirichlet(self) -> float:
        a0 = self.priors.a0
        a = self.alpha
        return float(
            math.lgamma(a.sum())
            - _lgamma(a).sum()
            - math.lgamma(self.k * a0)
            + self.k * math.lgamma(a0)
            + ((a - a0) * (digamma(a) - digamma(np.array([a.sum()]))[0])).sum()
        )

    def _wishart_terms(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(Cholesky inverse C^-1 with W_k = C^-T C^-1, ln|W_k|, E[ln|Lambda_k|]) per expert."""
        chol = np.linalg.cholesky(self.w_inv)
        c_inv = np.linalg.inv(chol)
        ln_det_w = -2.0 * np.log(np.diagonal(chol, axis1=1, axis2=2)).sum(axis=1)
        i = np.arange(1, self.dim + 1, dtype=np.float64)
        eln_lam = (
            digamma((self.nu[:, None] + 1.0 - i) / 2.0).sum(axis=1)
            + self.dim * math.log(2.0)
            + ln_det_w
        )
        return c_inv, ln_det_w, eln_lam

    def _kl_gauss_wishart(self) -> float:
        d, nu0, beta0 = self.dim, self.nu0, self.priors.beta0
        c_inv, ln_det_w, eln_lam = self._wishart_terms()
        w = np.transpose(c_inv, (0, 2, 1)) @ c_inv
        # ln B(W, nu) = -nu/2 ln|W| - nu D/2 ln 2 - ln Gamma_D(nu/2); ln|W0| = -D ln nu0.
        ln_b = (
            -self.nu / 2 * ln_det_w - self.nu * d / 2 * math.log(2.0) - _ln_mvgamma(self.nu / 2, d)
        )
        ln_b0 = (
            nu0 / 2 * d * math.log(nu0)
            - nu0 * d / 2 * math.log(2.0)
            - _ln_mvgamma(np.array(nu0 / 2), d)
        )
        trace_w0inv_w = nu0 * np.trace(w, axis1=1, axis2=2)
        kl_wishart = (
            ln_b
            - ln_b0
            + (self.nu - nu0) / 2 * eln_lam
            - self.nu * d / 2
            + self.nu / 2 * trace_w0inv_w
        )
        quad = np.einsum("ki,kij,kj->k", self.m, w, self.m)  # m0 = 0
        kl_mean = 0.5 * (
            d * beta0 / self.beta + beta0 * self.nu * quad - d + d * np.log(self.beta / beta0)
        )
        return float((kl_wishart + kl_mean).sum())

    def _kl_gamma(self) -> float:
        c0, d0 = self.priors.c0, self.priors.d0
        c, d = self.c, self.d
        kl = (
            (c - c0) * digamma(c)
            - _lgamma(c)
            + math.lgamma(c0)
            + c0 * (np.log(d) - math.log(d0))
            + c * (d0 - d) / d
        )
        return float(kl.sum())

    # ---- VB steps (exact coordinate ascent)

    def update_responsibilities(self) -> None:
        ll = self._log_joint()
        self.lnr = ll - _logsumexp(ll)[:, None]
        self.r = np.exp(self.lnr)

    def update_dirichlet(self) -> None:
        self.alpha = self.priors.a0 + self.weight @ self.r
        self.eln_pi = digamma(self.alpha) - digamma(np.array([self.alpha.sum()]))[0]

    def update_gauss_wishart(self) -> None:
        # With sx = sum w r x and M2 = sum w r x x': m = sx / beta and
        # W^-1 = W0^-1 + N S + beta0 N / beta xbar xbar' = W0^-1 + M2 - sx sx' / beta  (m0 = 0).
        k, d = self.k, self.dim
        wr = self.weight[:, None] * self.r
        n_k = wr.sum(axis=0)
        sx = wr.T @ self.x  # (K, D)
        m2 = (self.x.T @ (self.x[:, None, :] * wr[:, :, None]).reshape(-1, k * d)).reshape(d, k, d)
        self.beta = self.priors.beta0 + n_k
        self.nu = self.nu0 + n_k
        self.m = sx / self.beta[:, None]
        w_inv = (
            self.nu0 * np.eye(d) + np.transpose(m2, (1, 0, 2)) - sx[:, :, None] * self.m[:, None, :]
        )
        self.w_inv = 0.5 * (w_inv + np.transpose(w_inv, (0, 2, 1)))
        self._refresh_lx()

    def _refresh_lx(self) -> None:
        c_inv, _, eln_lam = self._wishart_terms()
        proj = np.concatenate(list(np.transpose(c_inv, (0, 2, 1))), axis=1)  # (D, K*D)
        offset = np.einsum("kd,kde->ke", self.m, np.transpose(c_inv, (0, 2, 1))).reshape(-1)
        z = self.x @ proj
        z -= offset
        z *= z
        quad = z @ _group_matrix(self.k, self.dim)
        self.lx = 0.5 * (eln_lam - self.dim * _LN_2PI - self.dim / self.beta - self.nu * quad)

    def update_gamma(self) -> None:
        r_lab = self.r[: self.n_lab] * self.weight[: self.n_lab, None]
        self.c = np.repeat((self.priors.c0 + r_lab.sum(axis=0) / 2.0)[:, None], N_OUTPUTS, axis=1)
        self.d = self.priors.d0 + 0.5 * np.einsum("nk,nkj->kj", r_lab, self.sq)
        self._refresh_ly()

    def refresh_expectations(self) -> None:
        """Recompute the cached expectations from the current q (after an outside change)."""
        self.eln_pi = digamma(self.alpha) - digamma(np.array([self.alpha.sum()]))[0]
        self._refresh_lx()
        self._refresh_ly()

    def _refresh_ly(self) -> None:
        e_tau = self.c / self.d
        e_ln_tau = digamma(self.c) - np.log(self.d)
        self.ly = 0.5 * (e_ln_tau.sum(axis=1) - N_OUTPUTS * _LN_2PI) - 0.5 * np.einsum(
            "nkj,kj->nk", self.sq, e_tau
        )

    # ---- experts (gradient step) and pruning

    def refresh_residuals(self) -> None:
        _, f = _ExpertPass(self.experts).forward(self.x_lab32)
        self.f_lab = np.asarray(f, dtype=np.float64).reshape(self.n_lab, self.k, N_OUTPUTS)
        self._refresh_sq()

    def _refresh_sq(self) -> None:
        """E[(y - b u - f_k)^2] per row, expert and output (the effects' variance included)."""
        e = self.f_lab - self.y[:, None, :]
        self.sq = e * e
        if self.effects is not None:
            self.sq += self.effects.extra_sq()[:, None, :]

    def update_random_effects(self) -> None:
        """Exact coordinate ascent on q(b_g) (Gaussian) and the prior variance (empirical
        Bayes), then the effective targets ``y_obs - b u`` every other step uses."""
        eff = self.effects
        if eff is None:
            return
        e_tau = self.c / self.d  # (K, J)
        r_lab = self.r[: self.n_lab] * self.weight[: self.n_lab, None]
        w = r_lab @ e_tau  # (NL, J): sum_k r_nk E[tau_kj]
        resid = self.y_obs[:, None, :] - self.f_lab  # (NL, K, J)
        e = np.einsum("nk,kj,nkj->nj", r_lab, e_tau, resid)
        eff.update(w, e)
        self.y = self.y_obs - eff.shift()
        self._refresh_sq()
        self._refresh_ly()

    def adam_experts(
        self, steps: int, lr: float, batch_size: int, rng: np.random.Generator
    ) -> None:
        """``steps`` Adam steps on sum_n r_nk sum_j E[tau_kj] (y_nj - f_kj)^2 / 2 (mean over the batch)."""
        p = self.experts
        k, j, _ = p["w2"].shape
        e_tau = (self.c / self.d).reshape(k * j)
        for _ in range(steps):
            if batch_size < self.n_lab:
                idx = np.sort(rng.choice(self.n_lab, size=batch_size, replace=False))
                xb, yb, rb = self.x_lab32[idx], self.y[idx], self.r[idx] * self.weight[idx, None]
            else:
                xb, yb, rb = (
                    self.x_lab32,
                    self.y,
                    self.r[: self.n_lab] * self.weight[: self.n_lab, None],
                )
            net = _ExpertPass(p)
            hid, f = net.forward(xb)
            g_f = (f.reshape(xb.shape[0], k * j) - np.tile(yb, k)) * np.repeat(rb, j, axis=1)
            g_f *= e_tau / xb.shape[0]
            grads = net.backward(xb, hid, g_f)
            self.adam_t += 1
            corr1 = 1.0 - _ADAM_B1**self.adam_t
            corr2 = 1.0 - _ADAM_B2**self.adam_t
            for name in _PARAM_NAMES:
                g = grads[name]
                self.adam_m[name] = _ADAM_B1 * self.adam_m[name] + (1.0 - _ADAM_B1) * g
                self.adam_v[name] = _ADAM_B2 * self.adam_v[name] + (1.0 - _ADAM_B2) * g * g
                step = (
                    lr
                    * (self.adam_m[name] / corr1)
                    / (np.sqrt(self.adam_v[name] / corr2) + _ADAM_EPS)
                )
                p[name] = p[name] - step
        self.refresh_residuals()
        self._refresh_ly()

    def prune(self) -> bool:
        """Drop experts with too little data; True if any was dropped (at least one is kept)."""
        gate_count = self.weight @ self.r
        w_lab = self.weight[: self.n_lab]
        lab_count = w_lab @ self.r[: self.n_lab]
        keep = (gate_count >= PRUNE_FRACTION * self.weight.sum()) & (
            lab_count >= PRUNE_FRACTION * w_lab.sum()
        )
        if keep.all():
            return False
        if not keep.any():
            keep[int(np.argmax(lab_count))] = True
        lnr = self.lnr[:, keep]
        self.lnr = lnr - _logsumexp(lnr)[:, None]
        self.r = np.exp(self.lnr)
        self.alpha, self.beta, self.m = self.alpha[keep], self.beta[keep], self.m[keep]
        self.w_inv, self.nu, self.c, self.d = (
            self.w_inv[keep],
            self.nu[keep],
            self.c[keep],
            self.d[keep],
        )
        self.lx, self.ly, self.sq = self.lx[:, keep], self.ly[:, keep], self.sq[:, keep]
        self.f_lab = self.f_lab[:, keep]
        for store in (self.experts, self.adam_m, self.adam_v):
            for name in _PARAM_NAMES:
                store[name] = store[name][keep]
        self.eln_pi = digamma(self.alpha) - digamma(np.array([self.alpha.sum()]))[0]
        return True


class _RandomEffects:
    """Per-trajectory random effects of the labelled targets: y_n = f(x_n) + U_n b_g(n) + noise.

    ``U_n`` (J, E) are known directions per row (the residual form's: what a heading bias and a
    DVL scale error of one dive do to the body-frame residual), ``b_g ~ N(mu, diag(s2))`` one
    vector per trajectory; ``mu`` (what every dive shares: a fixed mounting misalignment and
    scale factor) and ``s2`` (how much dives differ) by empirical Bayes. Under mean field q(b_g)
    is Gaussian; both updates are exact coordinate-ascent steps on the ELBO. A new dive's
    effect is predicted by ``mu``.
    """

    def __init__(self, groups: np.ndarray, u: FloatArray, prior_var: FloatArray) -> None:
        self.groups = groups  # (NL,) int
        self.u = u  # (NL, J, E)
        self.n_groups = int(groups.max()) + 1 if groups.size else 0
        e = u.shape[2]
        self.prior_var = np.asarray(prior_var, dtype=np.float64)  # (E,)
        self.prior_mean = np.zeros(e)
        self.mean = np.zeros((self.n_groups, e))
        self.cov = np.tile(np.diag(self.prior_var), (self.n_groups, 1, 1))

    def shift(self) -> FloatArray:
        """U_n E[b_g(n)] (NL, J)."""
        return np.einsum("nje,ne->nj", self.u, self.mean[self.groups])

    def extra_sq(self) -> FloatArray:
        """U_n Cov[b_g(n)] U_n' diagonal (NL, J): the effects' share of E[(y - f)^2]."""
        return np.einsum("nje,nef,njf->nj", self.u, self.cov[self.groups], self.u)

    def update(self, w: FloatArray, e: FloatArray) -> None:
        """q(b_g) from per-row precisions ``w`` (NL, J) and weighted residuals ``e`` (NL, J),
        then the prior variance."""
        n_e = self.u.shape[2]
        prec_rows = np.einsum("nj,nje,njf->nef", w, self.u, self.u)  # (NL, E, E)
        rhs_rows = np.einsum("nje,nj->ne", self.u, e)  # (NL, E)
        prec = np.zeros((self.n_groups, n_e, n_e))
        rhs = np.zeros((self.n_groups, n_e))
        np.add.at(prec, self.groups, prec_rows)
        np.add.at(rhs, self.groups, rhs_rows)
        prec += np.diag(1.0 / self.prior_var)[None, :, :]
        rhs += (self.prior_mean / self.prior_var)[None, :]
        self.cov = np.asarray(np.linalg.inv(prec), dtype=np.float64)
        self.mean = np.asarray(np.einsum("gef,gf->ge", self.cov, rhs), dtype=np.float64)
        self.prior_mean = self.mean.mean(axis=0)
        second = (self.mean - self.prior_mean) ** 2 + np.diagonal(self.cov, axis1=1, axis2=2)
        self.prior_var = np.asarray(np.maximum(second.mean(axis=0), 1e-12), dtype=np.float64)

    def kl(self) -> float:
        """sum_g KL[q(b_g) || N(0, diag(s2))]."""
        inv = 1.0 / self.prior_var
        tr = np.einsum("gee,e->g", self.cov, inv)
        quad = ((self.mean - self.prior_mean) ** 2 * inv).sum(axis=1)
        _, logdet = np.linalg.slogdet(self.cov)
        e = self.u.shape[2]
        return float(0.5 * (tr + quad - e + np.log(self.prior_var).sum() - logdet).sum())


def _kmeans_labels(
    x: FloatArray, k: int, rng: np.random.Generator, n_lloyd: int = 10
) -> FloatArray:
    """k-means++ seeding (D^2 sampling) and a few Lloyd iterations; returns one-hot (N, k)."""
    n = x.shape[0]
    centres = np.empty((k, x.shape[1]))
    centres[0] = x[rng.integers(n)]
    d2 = ((x - centres[0]) ** 2).sum(axis=1)
    for i in range(1, k):
        total = d2.sum()
        pick = int(rng.choice(n, p=d2 / total)) if total > 0.0 else int(rng.integers(n))
        centres[i] = x[pick]
        d2 = np.minimum(d2, ((x - centres[i]) ** 2).sum(axis=1))
    x_sq = (x * x).sum(axis=1)[:, None]
    labels = np.zeros(n, dtype=np.int64)
    for _ in range(n_lloyd + 1):
        labels = np.argmin(x_sq - 2.0 * x @ centres.T + (centres * centres).sum(axis=1), axis=1)
        for i in range(k):
            members = labels == i
            if members.any():
                centres[i] = x[members].mean(axis=0)
    return np.eye(k)[labels]


def _init_experts(
    x_lab: FloatArray,
    y: FloatArray,
    r_lab: FloatArray,
    hidden: int,
    rng: np.random.Generator,
    *,
    zero: bool = False,
) -> dict[str, FloatArray]:
    """Random hidden layers (std 1/sqrt(D)); output layers by ridge least squares on each
    cluster, or zero (``zero``)."""
    k, d = r_lab.shape[1], x_lab.shape[1]
    p = {
        "w1": rng.normal(0.0, 1.0 / math.sqrt(d), (k, hidden, d)),
        "b1": rng.normal(0.0, 0.5, (k, hidden)),
        "w2": np.zeros((k, N_OUTPUTS, hidden)),
        "b2": np.zeros((k, N_OUTPUTS)),
    }
    if zero:
        return p
    hid = _hidden(x_lab, p["w1"], p["b1"])
    for i in range(k):
        a = np.hstack([hid[:, i * hidden : (i + 1) * hidden], np.ones((x_lab.shape[0], 1))])
        aw = a * r_lab[:, i : i + 1]
        gram = a.T @ aw + 1e-3 * max(float(r_lab[:, i].sum()), 1.0) * np.eye(hidden + 1)
        coef = np.linalg.solve(gram, aw.T @ y)  # (H+1, J)
        p["w2"][i] = coef[:hidden].T
        p["b2"][i] = coef[hidden]
    return p


def _stack(rows: Sequence[np.ndarray], width: int, what: str) -> FloatArray:
    """Concatenate per-trajectory arrays, checking shape and finiteness."""
    out: list[FloatArray] = []
    for i, a in enumerate(rows):
        arr = np.asarray(a, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != width:
            raise EstimatorError(f"{what}[{i}] has shape {arr.shape}, expected (N, {width})")
        if not np.all(np.isfinite(arr)):
            raise EstimatorError(f"{what}[{i}] has non-finite values")
        out.append(arr)
    return np.concatenate(out, axis=0) if out else np.zeros((0, width))


def train_bsmslnn(
    train_x: list[np.ndarray],
    train_y: list[np.ndarray],
    feature_names: tuple[str, ...],
    *,
    unlabelled_x: list[np.ndarray] | None = None,
    n_experts: int = 3,
    hidden: int = 20,
    max_iter: int = 300,
    tol: float = 1e-6,
    lambda_u: float = 0.5,
    adam_steps: int = 5,
    lr: float = 1e-2,
    batch_size: int = 4096,
    seed: int = 0,
    priors: Priors | None = None,
    progress: bool = False,
    zero_start: bool = False,
    center_targets: bool = True,
    select: Callable[[BsmslnnModel, FloatArray], float] | None = None,
    select_patience: int = 10,
    effects: list[np.ndarray] | None = None,
    rate_hz: float = LEGACY_RATE_HZ,
) -> BsmslnnModel:
    """Fit a BSsMSLNN by variational Bayes + Adam (see the module docstring for the equations).

    ``rate_hz``: the rate of the training rows (the increments are per step at that rate).

    ``train_x[i]`` (N_i, D) and ``train_y[i]`` (N_i, 2) are the input rows and the increments
    [d_north_m, d_east_m] of labelled trajectory i; ``unlabelled_x`` holds input rows without a
    reference (they shape the gates only, with weight ``lambda_u``). ``lr`` and ``batch_size``
    are Adam's step size and the rows per Adam step (``batch_size >= rows`` is full batch).
    Deterministic for a given ``seed``. Raises EstimatorError on bad shapes, values or settings.

    Options of the residual form (:mod:`models.residual`): ``zero_start`` starts every expert's
    output layer at zero (the model first predicts ``y_mean``, 0 with ``center_targets=False``:
    no correction); ``select(model, effect_mean)`` scores a snapshot of the model after every iteration (and
    before the first) on held-out data, lower is better, and the best snapshot is returned,
    training stopping ``select_patience`` iterations after it (model selection on held-out
    trajectories, the VB counterpart of early stopping). ``effects[i]`` (N_i, 2, E), in target
    units, adds one random-effect vector per labelled trajectory along those directions
    (:class:`_RandomEffects`): what differs from dive to dive without being predictable from
    the inputs is explained there, not learnt by the experts; predictions use E[b] = 0.
    """
    names = tuple(feature_names)
    dim = len(names)
    if len(train_x) != len(train_y) or not train_x:
        raise EstimatorError("train_x and train_y must be non-empty lists of the same length")
    for i, (a, b) in enumerate(zip(train_x, train_y, strict=True)):
        if np.shape(a)[:1] != np.shape(b)[:1]:
            raise EstimatorError(
                f"trajectory {i}: {np.shape(a)[0]} input rows but {np.shape(b)[0]} targets"
            )
    if n_experts < 1 or hidden < 1 or max_iter < 1 or adam_steps < 0 or batch_size < 1:
        raise EstimatorError(
            "n_experts, hidden, max_iter, batch_size must be >= 1 and adam_steps >= 0"
        )
    if not 0.0 < lambda_u <= 1.0:
        raise EstimatorError(f"lambda_u must be in (0, 1], got {lambda_u}")
    if not (tol >= 0.0 and lr > 0.0):
        raise EstimatorError("tol must be >= 0 and lr > 0")
    pri = priors if priors is not None else Priors()
    x_lab_raw = _stack(train_x, dim, "train_x")
    y_raw = _stack(train_y, N_OUTPUTS, "train_y")
    x_unl_raw = _stack(unlabelled_x or [], dim, "unlabelled_x")
    if x_lab_raw.shape[0] < max(2, n_experts):
        raise EstimatorError(
            f"need at least max(2, n_experts) labelled rows, got {x_lab_raw.shape[0]}"
        )

    x_scaler = Standardizer.fit(x_lab_raw)
    y_scaler = Standardizer.fit(y_raw)
    if not center_targets:
        spread = np.sqrt(np.mean(y_raw**2, axis=0))
        y_scaler = Standardizer(np.zeros(N_OUTPUTS), np.where(spread > 1e-12, spread, 1.0))
    x = np.vstack([x_scaler.apply(x_lab_raw), x_scaler.apply(x_unl_raw)])
    y = y_scaler.apply(y_raw)
    n_lab = y.shape[0]
    weight = np.concatenate([np.ones(n_lab), np.full(x.shape[0] - n_lab, float(lambda_u))])

    # Separate streams, so that e.g. the number of unlabelled rows cannot shift the Adam batches.
    rng_seed, rng_init, rng_adam = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3)
    )
    r0 = _kmeans_labels(x, n_experts, rng_seed)
    experts = _init_experts(x[:n_lab], y, r0[:n_lab], hidden, rng_init, zero=zero_start)
    st = _VbState(x, y, weight, r0, experts, pri)
    if effects is not None:
        if len(effects) != len(train_x):
            raise EstimatorError("effects: one (N_i, 2, E) array per labelled trajectory")
        u_raw = np.concatenate([np.asarray(e, dtype=np.float64) for e in effects])
        if (
            u_raw.ndim != 3
            or u_raw.shape[:2] != (n_lab, N_OUTPUTS)
            or not np.all(np.isfinite(u_raw))
        ):
            raise EstimatorError("effects: rows must match the labelled rows, (N_i, 2, E), finite")
        groups = np.concatenate([np.full(len(a), i) for i, a in enumerate(train_x)])
        u_std = u_raw / y_scaler.std[None, :, None]
        st.effects = _RandomEffects(groups, u_std, np.ones(u_std.shape[2]))
    st.refresh_residuals()
    st.update_dirichlet()
    st.update_gauss_wishart()
    st.update_gamma()
    st.update_random_effects()

    steps_log: list[list[float]] = []
    history: list[float] = []
    experts_history: list[int] = []
    converged = False
    pruned_last = False
    elbo_final = math.nan
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max_iter, desc="bsmslnn", unit="it")

    def snapshot(conv: bool) -> BsmslnnModel:
        return _model_from_state(
            st, names, x_scaler, y_scaler, history, steps_log, experts_history, {}, conv
        )

    def effect_mean() -> FloatArray:
        return np.zeros(0) if st.effects is None else st.effects.prior_mean.copy()

    best: tuple[float, int, BsmslnnModel, FloatArray] | None = None
    if select is not None:
        first = snapshot(False)
        best = (select(first, effect_mean()), 0, first, effect_mean())
    try:
        for it in range(max_iter):
            row = [st.elbo()]
            st.update_responsibilities()
            row.append(st.elbo())
            st.update_dirichlet()
            row.append(st.elbo())
            st.update_gauss_wishart()
            row.append(st.elbo())
            st.update_gamma()
            st.update_random_effects()  # (none: a no-op) exact, so logged with the gamma step
            row.append(st.elbo())
            st.adam_experts(adam_steps, lr, batch_size, rng_adam)
            row.append(st.elbo())
            steps_log.append(row)
            history.append(row[-1])
            if bar is not None:
                bar.update(1)
                bar.set_postfix(elbo=f"{row[-1]:.6g}", experts=st.k)
            # Relative ELBO change; a pruning changes the model, so no comparison across one.
            prev = history[-2] if len(history) > 1 and not pruned_last else None
            settled = prev is not None and abs(history[-1] - prev) < tol * abs(prev)
            pruned_last = st.prune()
            experts_history.append(st.k)
            if best is not None and select is not None:
                snap = snapshot(False)
                score = select(snap, effect_mean())
                if score < best[0]:
                    best = (score, it + 1, snap, effect_mean())
                elif it + 1 - best[1] >= select_patience:
                    break
            if settled and not pruned_last:
                converged = True
                break
        # One more VB sweep (no expert step), so the stored q matches the final experts (and the
        # experts that are left, if the last iteration pruned).
        st.update_responsibilities()
        st.update_dirichlet()
        st.update_gauss_wishart()
        st.update_gamma()
        st.update_random_effects()
        elbo_final = st.elbo()
    finally:
        if bar is not None:
            bar.close()

    settings: dict[str, Any] = {
        "rate_hz": float(rate_hz),
        "n_experts_initial": n_experts,
        "hidden": hidden,
        "max_iter": max_iter,
        "tol": tol,
        "lambda_u": lambda_u,
        "adam_steps": adam_steps,
        "lr": lr,
        "batch_size": batch_size,
        "seed": seed,
        "n_labelled": int(n_lab),
        "n_unlabelled": int(x.shape[0] - n_lab),
        "a0": pri.a0,
        "beta0": pri.beta0,
        "c0": pri.c0,
        "d0": pri.d0,
        "elbo_final": elbo_final,
        "zero_start": zero_start,
        "center_targets": center_targets,
    }
    if st.effects is not None:
        settings |= {
            "effect_mean": effect_mean().tolist(),
            "effect_std": np.sqrt(st.effects.prior_var).tolist(),
            "effect_dives": int(st.effects.n_groups),
        }
    if best is not None:
        score, iteration, model, mean = best
        settings |= {"selected_iteration": iteration, "selection_score": score}
        if st.effects is not None:
            settings["effect_mean"] = mean.tolist()
        return BsmslnnModel(
            feature_names=names, arrays=model._arrays, settings=settings, converged=converged
        )
    return _model_from_state(
        st, names, x_scaler, y_scaler, history, steps_log, experts_history, settings, converged
    )


def _model_from_state(
    st: _VbState,
    names: tuple[str, ...],
    x_scaler: Standardizer,
    y_scaler: Standardizer,
    history: Sequence[float],
    steps_log: Sequence[Sequence[float]],
    experts_history: Sequence[int],
    settings: dict[str, Any],
    converged: bool,
) -> BsmslnnModel:
    """A model from the current VB state (copies: training may go on)."""
    return BsmslnnModel(
        feature_names=names,
        arrays={
            "x_mean": x_scaler.mean,
            "x_std": x_scaler.std,
            "y_mean": y_scaler.mean,
            "y_std": y_scaler.std,
            **{f"expert_{n}": st.experts[n].copy() for n in _PARAM_NAMES},
            "alpha": st.alpha.copy(),
            "beta": st.beta.copy(),
            "m": st.m.copy(),
            "w_inv": st.w_inv.copy(),
            "nu": st.nu.copy(),
            "tau_shape": st.c.copy(),
            "tau_rate": st.d.copy(),
            "elbo_history": np.asarray(history),
            "elbo_steps": np.asarray(steps_log, dtype=np.float64).reshape(-1, len(ELBO_STEP_NAMES)),
            "experts_history": np.asarray(experts_history, dtype=np.float64),
        },
        settings=settings,
        converged=converged,
    )


# --------------------------------------------------------------------------- the model

_ARRAY_NAMES = (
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
        missing = [n for n in _ARRAY_NAMES if n not in arrays]
        if missing:
            raise EstimatorError(f"bsmslnn model lacks arrays: {', '.join(missing)}")
        self.feature_names = tuple(feature_names)
        self.settings = dict(settings)
        self.rate_hz = parse_rate(self.settings)
        self.converged = bool(converged)
        self._arrays = {n: np.asarray(arrays[n], dtype=np.float64) for n in _ARRAY_NAMES}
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
        self._group = _group_matrix(k, dim)
        self._dof_power = (dof + dim) / 2.0
        e_pi = a["alpha"] / a["alpha"].sum()
        self._gate_const = (
            np.log(e_pi)
            + _lgamma((dof + dim) / 2.0)
            - _lgamma(dof / 2.0)
            - dim / 2.0 * np.log(dof * math.pi)
            + 0.5 * (dim * np.log(scale) + ln_det_w)
        )
        self._w1 = a["expert_w1"].reshape(k * hid, dim).T.copy()
        self._b1 = a["expert_b1"].reshape(k * hid).copy()
        self._w2 = _block_diag_w2(a["expert_w2"])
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
        """(iterations, 6) ELBO at the start and after each sub-step; see :data:`ELBO_STEP_NAMES`."""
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
        return np.asarray(np.exp(lg - _logsumexp(lg)[:, None]))

    def _predict_std(self, xs: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(mean, variance) (N, 2) in standardised target units at standardised rows ``xs``."""
        delta = self._gates_std(xs)
        hid = _sigmoid(xs @ self._w1 + self._b1)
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
    """The kernel online: the same code path as :meth:`BsmslnnModel.kernel_predict` on a one-row batch
    (equal to it up to BLAS rounding, ~1e-16 relative); the model is memoryless."""

    def __init__(self, model: BsmslnnModel) -> None:
        self._model = model
        self._width = len(model.feature_names)

    def step(self, x: FloatArray) -> tuple[FloatArray, FloatArray | None]:
        """Increment (2,) in m and its variance (2,) in m^2 for one input row ``x`` (D,).

        Raises EstimatorError if ``x`` is not a finite (D,) row.
        """
        row = np.asarray(x, dtype=np.float64)
        if row.shape != (self._width,):
            raise EstimatorError(
                f"bsmslnn step needs a ({self._width},) row, got shape {row.shape}"
            )
        inc, var = self._model._predict_m(row[None, :])
        return inc[0], var[0]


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
