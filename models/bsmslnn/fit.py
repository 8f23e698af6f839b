"""Fitting a BSsMSLNN: variational Bayes for the gates and noise, Adam for the experts.

Training only (the service never imports this module). The method, every equation and the
project's own choices are in ``docs/bsmslnn.md``; the state and its exact updates are
:mod:`models.bsmslnn.state`, the settings :class:`models.bsmslnn.settings.TrainingSettings`, and
the result a :class:`models.bsmslnn.model.BsmslnnModel`. One iteration: responsibilities, the
conjugate updates (Dirichlet, Gauss-Wishart, Gamma, random effects), ``adam_steps`` Adam steps
per expert, pruning; the ELBO is evaluated once, after the expert step (the stopping rule's
and the progress bar's figure), unless ``trace_elbo_steps`` asks for it after every sub-step.
After the last iteration one more VB sweep makes the stored q match the final experts.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.errors import EstimatorError
from models.base import FloatArray, Standardizer
from models.bsmslnn.model import ELBO_STEP_NAMES, N_OUTPUTS, BsmslnnModel
from models.bsmslnn.settings import TrainingSettings
from models.bsmslnn.state import PARAM_NAMES, RandomEffects, VbState, hidden_layer
from models.trajectory import check_row_weights


def kmeans_labels(x: FloatArray, k: int, rng: np.random.Generator, n_lloyd: int = 10) -> FloatArray:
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


def init_experts(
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
    hid = hidden_layer(x_lab, p["w1"], p["b1"])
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


@dataclass(frozen=True)
class _Rows:
    """The training rows, standardised (labelled first) with the scalers that did it."""

    names: tuple[str, ...]
    x: FloatArray  # (N, D): labelled rows, then unlabelled
    y: FloatArray  # (NL, J)
    weight: FloatArray  # (N,): 1 labelled, lambda_u unlabelled
    x_scaler: Standardizer
    y_scaler: Standardizer

    @property
    def n_labelled(self) -> int:
        return int(self.y.shape[0])


def _rows(
    train_x: Sequence[np.ndarray],
    train_y: Sequence[np.ndarray],
    feature_names: tuple[str, ...],
    unlabelled_x: Sequence[np.ndarray] | None,
    s: TrainingSettings,
    label_weights: Sequence[np.ndarray] | None = None,
) -> _Rows:
    """Check, stack and standardise the rows (scalers from the labelled rows only).
    ``label_weights``: per labelled row, a factor on its weight (labels of unequal trust)."""
    names = tuple(feature_names)
    dim = len(names)
    if len(train_x) != len(train_y) or not train_x:
        raise EstimatorError("train_x and train_y must be non-empty lists of the same length")
    for i, (a, b) in enumerate(zip(train_x, train_y, strict=True)):
        if np.shape(a)[:1] != np.shape(b)[:1]:
            raise EstimatorError(
                f"trajectory {i}: {np.shape(a)[0]} input rows but {np.shape(b)[0]} targets"
            )
    x_lab_raw = _stack(train_x, dim, "train_x")
    y_raw = _stack(train_y, N_OUTPUTS, "train_y")
    x_unl_raw = _stack(unlabelled_x or [], dim, "unlabelled_x")
    if x_lab_raw.shape[0] < max(2, s.n_experts):
        raise EstimatorError(
            f"need at least max(2, n_experts) labelled rows, got {x_lab_raw.shape[0]}"
        )
    x_scaler = Standardizer.fit(x_lab_raw)
    y_scaler = Standardizer.fit(y_raw)
    if not s.center_targets:
        spread = np.sqrt(np.mean(y_raw**2, axis=0))
        y_scaler = Standardizer(np.zeros(N_OUTPUTS), np.where(spread > 1e-12, spread, 1.0))
    x = np.vstack([x_scaler.apply(x_lab_raw), x_scaler.apply(x_unl_raw)])
    y = y_scaler.apply(y_raw)
    n_lab = y.shape[0]
    lab_w = np.ones(n_lab)
    if label_weights is not None:
        lab_w = check_row_weights(label_weights, [np.shape(a)[0] for a in train_x], "label_weights")
    weight = np.concatenate([lab_w, np.full(x.shape[0] - n_lab, float(s.lambda_u))])
    return _Rows(names, x, y, weight, x_scaler, y_scaler)


def _random_effects(
    effects: Sequence[np.ndarray], train_x: Sequence[np.ndarray], rows: _Rows
) -> RandomEffects:
    """The per-trajectory random effects along ``effects[i]`` (N_i, 2, E), in target units."""
    if len(effects) != len(train_x):
        raise EstimatorError("effects: one (N_i, 2, E) array per labelled trajectory")
    u_raw = np.concatenate([np.asarray(e, dtype=np.float64) for e in effects])
    if (
        u_raw.ndim != 3
        or u_raw.shape[:2] != (rows.n_labelled, N_OUTPUTS)
        or not np.all(np.isfinite(u_raw))
    ):
        raise EstimatorError("effects: rows must match the labelled rows, (N_i, 2, E), finite")
    groups = np.concatenate([np.full(len(a), i) for i, a in enumerate(train_x)])
    u_std = u_raw / rows.y_scaler.std[None, :, None]
    return RandomEffects(groups, u_std, np.ones(u_std.shape[2]))


def _vb_sweep(st: VbState) -> None:
    """Responsibilities, then the conjugate updates (exact coordinate ascent, no expert step)."""
    st.update_responsibilities()
    st.update_dirichlet()
    st.update_gauss_wishart()
    st.update_gamma()
    st.update_random_effects()


def _iterate(st: VbState, s: TrainingSettings, rng_adam: np.random.Generator) -> list[float]:
    """One iteration (VB sweep, then the expert step); its ELBO row.

    The row is ``[ELBO after the expert step]``, or with ``s.trace_elbo_steps`` the ELBO at the
    start and after each sub-step (:data:`ELBO_STEP_NAMES`). The ELBO only observes the state,
    so the trace changes nothing but the time taken.
    """
    trace = s.trace_elbo_steps
    row = [st.elbo()] if trace else []
    st.update_responsibilities()
    if trace:
        row.append(st.elbo())
    st.update_dirichlet()
    if trace:
        row.append(st.elbo())
    st.update_gauss_wishart()
    if trace:
        row.append(st.elbo())
    st.update_gamma()
    st.update_random_effects()  # (none: a no-op) exact, so logged with the gamma step
    if trace:
        row.append(st.elbo())
    st.adam_experts(s.adam_steps, s.lr, s.batch_size, rng_adam)
    row.append(st.elbo())
    return row


@dataclass
class _Log:
    """What the iterations recorded (grows during one fit; copied into every model made)."""

    history: list[float] = field(default_factory=list)
    steps: list[list[float]] = field(default_factory=list)
    experts: list[int] = field(default_factory=list)


def _model_from_state(
    st: VbState, rows: _Rows, log: _Log, settings: dict[str, Any], converged: bool
) -> BsmslnnModel:
    """A model from the current VB state (copies: training may go on)."""
    return BsmslnnModel(
        feature_names=rows.names,
        arrays={
            "x_mean": rows.x_scaler.mean,
            "x_std": rows.x_scaler.std,
            "y_mean": rows.y_scaler.mean,
            "y_std": rows.y_scaler.std,
            **{f"expert_{n}": st.experts[n].copy() for n in PARAM_NAMES},
            "alpha": st.alpha.copy(),
            "beta": st.beta.copy(),
            "m": st.m.copy(),
            "w_inv": st.w_inv.copy(),
            "nu": st.nu.copy(),
            "tau_shape": st.c.copy(),
            "tau_rate": st.d.copy(),
            "elbo_history": np.asarray(log.history),
            "elbo_steps": np.asarray(log.steps, dtype=np.float64).reshape(-1, len(ELBO_STEP_NAMES)),
            "experts_history": np.asarray(log.experts, dtype=np.float64),
        },
        settings=settings,
        converged=converged,
    )


def _settings_meta(s: TrainingSettings, rows: _Rows, elbo_final: float) -> dict[str, Any]:
    """The settings a model file records (provenance; ``a0`` and ``c0`` are read back)."""
    return {
        "rate_hz": float(s.rate_hz),
        "n_experts_initial": s.n_experts,
        "hidden": s.hidden,
        "max_iter": s.max_iter,
        "tol": s.tol,
        "lambda_u": s.lambda_u,
        "adam_steps": s.adam_steps,
        "lr": s.lr,
        "batch_size": s.batch_size,
        "seed": s.seed,
        "n_labelled": rows.n_labelled,
        "n_unlabelled": int(rows.x.shape[0] - rows.n_labelled),
        "a0": s.priors.a0,
        "beta0": s.priors.beta0,
        "c0": s.priors.c0,
        "d0": s.priors.d0,
        "elbo_final": elbo_final,
        "zero_start": s.zero_start,
        "center_targets": s.center_targets,
    }


#: Scores a snapshot (the model, the shared random effect's mean) on held-out data; lower wins.
Selector = Callable[[BsmslnnModel, FloatArray], float]


def train_bsmslnn(
    train_x: Sequence[np.ndarray],
    train_y: Sequence[np.ndarray],
    feature_names: tuple[str, ...],
    *,
    unlabelled_x: Sequence[np.ndarray] | None = None,
    label_weights: Sequence[np.ndarray] | None = None,
    effects: Sequence[np.ndarray] | None = None,
    select: Selector | None = None,
    progress: bool = False,
    settings: TrainingSettings | None = None,
    **overrides: Any,
) -> BsmslnnModel:
    """Fit a BSsMSLNN by variational Bayes + Adam (``docs/bsmslnn.md``); deterministic for a seed.

    ``train_x[i]`` (N_i, D) and ``train_y[i]`` (N_i, 2) are the input rows and the increments
    [d_north_m, d_east_m] of labelled trajectory i; ``unlabelled_x`` holds input rows without a
    reference (they shape the gates only, with weight ``lambda_u``); ``label_weights[i]``
    (N_i,), when given, multiplies each labelled row's weight (every term of its ELBO
    contribution: a label from the smoother counts as much as its variance says, mean 1 keeps
    the priors' balance). ``settings`` (default
    :class:`TrainingSettings`), with any of its fields overridden by keyword
    (``max_iter=100``). ``progress`` shows a tqdm bar with the ELBO and the number of experts.

    Residual form (:mod:`models.residual`): ``select(model, effect_mean)`` scores a snapshot of
    the model after every iteration (and before the first) on held-out data, lower is better,
    and the best snapshot is returned, training stopping ``select_patience`` iterations after it
    (model selection on held-out trajectories, the VB counterpart of early stopping).
    ``effects[i]`` (N_i, 2, E), in target units, adds one random-effect vector per labelled
    trajectory along those directions (:class:`models.bsmslnn.state.RandomEffects`): what
    differs from dive to dive without being predictable from the inputs is explained there, not
    learnt by the experts; predictions use E[b] = 0.

    Raises EstimatorError on bad shapes, values or settings.
    """
    s = (settings if settings is not None else TrainingSettings()).with_overrides(overrides)
    rows = _rows(train_x, train_y, feature_names, unlabelled_x, s, label_weights)
    n_lab = rows.n_labelled
    effects_q = None if effects is None else _random_effects(effects, train_x, rows)

    # Separate streams, so that e.g. the number of unlabelled rows cannot shift the Adam batches.
    rng_seed, rng_init, rng_adam = (
        np.random.default_rng(q) for q in np.random.SeedSequence(s.seed).spawn(3)
    )
    r0 = kmeans_labels(rows.x, s.n_experts, rng_seed)
    experts = init_experts(
        rows.x[:n_lab], rows.y, r0[:n_lab], s.hidden, rng_init, zero=s.zero_start
    )
    st = VbState(rows.x, rows.y, rows.weight, r0, experts, s.priors)
    st.effects = effects_q
    st.refresh_residuals()
    st.update_dirichlet()
    st.update_gauss_wishart()
    st.update_gamma()
    st.update_random_effects()

    log = _Log()
    converged = False
    pruned_last = False
    elbo_final = math.nan
    bar: Any = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=s.max_iter, desc="bsmslnn", unit="it")

    def effect_mean() -> FloatArray:
        return np.zeros(0) if st.effects is None else st.effects.prior_mean.copy()

    best: tuple[float, int, BsmslnnModel, FloatArray] | None = None
    if select is not None:
        first = _model_from_state(st, rows, log, {}, False)
        best = (select(first, effect_mean()), 0, first, effect_mean())
    try:
        for it in range(s.max_iter):
            row = _iterate(st, s, rng_adam)
            if s.trace_elbo_steps:
                log.steps.append(row)
            log.history.append(row[-1])
            if bar is not None:
                bar.update(1)
                bar.set_postfix(elbo=f"{row[-1]:.6g}", experts=st.k)
            # Relative ELBO change; a pruning changes the model, so no comparison across one.
            prev = log.history[-2] if len(log.history) > 1 and not pruned_last else None
            settled = prev is not None and abs(log.history[-1] - prev) < s.tol * abs(prev)
            pruned_last = st.prune()
            log.experts.append(st.k)
            if best is not None and select is not None:
                snap = _model_from_state(st, rows, log, {}, False)
                score = select(snap, effect_mean())
                if score < best[0]:
                    best = (score, it + 1, snap, effect_mean())
                elif it + 1 - best[1] >= s.select_patience:
                    break
            if settled and not pruned_last:
                converged = True
                break
        # One more VB sweep (no expert step), so the stored q matches the final experts (and the
        # experts that are left, if the last iteration pruned).
        _vb_sweep(st)
        elbo_final = st.elbo()
    finally:
        if bar is not None:
            bar.close()

    meta = _settings_meta(s, rows, elbo_final)
    if st.effects is not None:
        meta |= {
            "effect_mean": effect_mean().tolist(),
            "effect_std": np.sqrt(st.effects.prior_var).tolist(),
            "effect_dives": int(st.effects.n_groups),
        }
    if best is not None:
        score, iteration, model, mean = best
        meta |= {"selected_iteration": iteration, "selection_score": score}
        if st.effects is not None:
            meta["effect_mean"] = mean.tolist()
        return BsmslnnModel(
            feature_names=rows.names, arrays=model.parts()[1], settings=meta, converged=converged
        )
    return _model_from_state(st, rows, log, meta, converged)
