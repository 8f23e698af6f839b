"""The variational state of one BSsMSLNN fit: q's parameters, the exact VB updates, the ELBO,
the experts' Adam step and pruning (``docs/bsmslnn.md`` derives every equation).

Training only; numpy only. The experts' forward/backward passes run in float32 (speed);
weights, Adam, all VB algebra and the ELBO are float64.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from models.base import FloatArray
from models.bsmslnn.model import N_OUTPUTS
from models.bsmslnn.numerics import (
    LN_2PI,
    AnyArray,
    block_diag_w2,
    digamma,
    group_matrix,
    lgamma,
    ln_mvgamma,
    logsumexp,
    sigmoid,
)
from models.bsmslnn.settings import Priors

#: An expert whose effective share of the data falls below this is removed.
PRUNE_FRACTION = 1e-3
#: The expert weights, by name (w1 (K, H, D), b1 (K, H), w2 (K, J, H), b2 (K, J)).
PARAM_NAMES = ("w1", "b1", "w2", "b2")
_ADAM_B1 = 0.9
_ADAM_B2 = 0.999
_ADAM_EPS = 1e-8


def hidden_layer(x: FloatArray, w1: FloatArray, b1: FloatArray) -> FloatArray:
    """Hidden activations of all experts, (N, K*H), expert-major columns (float64)."""
    k, h, d = w1.shape
    return sigmoid(x @ w1.reshape(k * h, d).T + b1.reshape(k * h))


class ExpertPass:
    """Training-time forward/backward of all experts at once, in float32.

    numpy's exp is SIMD-vectorised for float32 only on AVX2 CPUs, and the hidden layer is the
    bulk of a training run's time; float32 halves it. Weights, Adam and all VB algebra stay
    float64, and inference (:class:`models.bsmslnn.model.BsmslnnModel`) is float64 throughout.
    """

    def __init__(
        self, p: dict[str, FloatArray], dtype: type[np.floating[Any]] = np.float32
    ) -> None:
        k, h, d = p["w1"].shape
        self.k, self.h, self.j = k, h, p["w2"].shape[1]
        self.dtype = dtype
        self.w1t: AnyArray = p["w1"].reshape(k * h, d).T.astype(dtype)
        self.b1: AnyArray = p["b1"].reshape(k * h).astype(dtype)
        self.w2bd: AnyArray = block_diag_w2(p["w2"]).astype(dtype)
        self.b2 = p["b2"].reshape(k * self.j)

    def forward(self, x32: AnyArray) -> tuple[AnyArray, FloatArray]:
        """(hidden (N, K*H) in ``dtype``, outputs (N, K, J) float64) at rows ``x32`` in ``dtype``."""
        hid = x32 @ self.w1t
        hid += self.b1
        sigmoid(hid)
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


class VbState:
    """Everything one training run updates (:func:`models.bsmslnn.fit.train_bsmslnn` owns one).

    Rows are standardised, labelled first: ``x`` (N, D), ``y`` (NL, J), ``weight`` (N,) 1 for a
    labelled row and ``lambda_u`` for an unlabelled one; ``r`` (N, K) the starting
    responsibilities; ``experts`` the expert weights by :data:`PARAM_NAMES`.
    """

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
        self.effects: RandomEffects | None = None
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
        return data - self.kl_dirichlet() - self.kl_gauss_wishart() - self.kl_gamma() - kl_effects

    def kl_dirichlet(self) -> float:
        a0 = self.priors.a0
        a = self.alpha
        return float(
            math.lgamma(a.sum())
            - lgamma(a).sum()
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

    def kl_gauss_wishart(self) -> float:
        d, nu0, beta0 = self.dim, self.nu0, self.priors.beta0
        c_inv, ln_det_w, eln_lam = self._wishart_terms()
        w = np.transpose(c_inv, (0, 2, 1)) @ c_inv
        # ln B(W, nu) = -nu/2 ln|W| - nu D/2 ln 2 - ln Gamma_D(nu/2); ln|W0| = -D ln nu0.
        ln_b = (
            -self.nu / 2 * ln_det_w - self.nu * d / 2 * math.log(2.0) - ln_mvgamma(self.nu / 2, d)
        )
        ln_b0 = (
            nu0 / 2 * d * math.log(nu0)
            - nu0 * d / 2 * math.log(2.0)
            - ln_mvgamma(np.array(nu0 / 2), d)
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

    def kl_gamma(self) -> float:
        c0, d0 = self.priors.c0, self.priors.d0
        c, d = self.c, self.d
        kl = (
            (c - c0) * digamma(c)
            - lgamma(c)
            + math.lgamma(c0)
            + c0 * (np.log(d) - math.log(d0))
            + c * (d0 - d) / d
        )
        return float(kl.sum())

    # ---- VB steps (exact coordinate ascent)

    def update_responsibilities(self) -> None:
        ll = self._log_joint()
        self.lnr = ll - logsumexp(ll)[:, None]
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
        quad = z @ group_matrix(self.k, self.dim)
        self.lx = 0.5 * (eln_lam - self.dim * LN_2PI - self.dim / self.beta - self.nu * quad)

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
        self.ly = 0.5 * (e_ln_tau.sum(axis=1) - N_OUTPUTS * LN_2PI) - 0.5 * np.einsum(
            "nkj,kj->nk", self.sq, e_tau
        )

    # ---- experts (gradient step) and pruning

    def refresh_residuals(self) -> None:
        _, f = ExpertPass(self.experts).forward(self.x_lab32)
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
            net = ExpertPass(p)
            hid, f = net.forward(xb)
            g_f = (f.reshape(xb.shape[0], k * j) - np.tile(yb, k)) * np.repeat(rb, j, axis=1)
            g_f *= e_tau / xb.shape[0]
            grads = net.backward(xb, hid, g_f)
            self.adam_t += 1
            corr1 = 1.0 - _ADAM_B1**self.adam_t
            corr2 = 1.0 - _ADAM_B2**self.adam_t
            for name in PARAM_NAMES:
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
        self.lnr = lnr - logsumexp(lnr)[:, None]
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
            for name in PARAM_NAMES:
                store[name] = store[name][keep]
        self.eln_pi = digamma(self.alpha) - digamma(np.array([self.alpha.sum()]))[0]
        return True


class RandomEffects:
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
