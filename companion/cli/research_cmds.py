"""``train``, ``calibrate`` and ``evaluate``: the paper's study (offline)."""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from companion.fusion.names import ESTIMATORS
from companion.research.settings import (
    CALIBRATION_METHODS,
    FITTED_KINDS,
    FORMS,
    LABEL_SOURCES,
    PROPAGATION_KINDS,
    PROTOCOLS,
    EvalConfig,
    TrainSettings,
)
from drivers.errors import ConfigError

T = TypeVar("T")

TRAIN_DESCRIPTION = """\
Train one propagation model on a data set's training trajectories.

companion train --data DIR --model {dead_reckoning,dnn,lstm,bsmslnn} [--depth-aware] [--outage]
--out FILE reads the data
set's manifest (companion simulate --preset paper), takes its training trajectories (the
model-comparison ones; with --depth-aware every depth, as in the paper's Table 7; --depths
chooses), holds fold 0 of a K-fold split of their names out of fitting (DNN/LSTM early-stop on
it; companion calibrate fits the fusion weights on it), trains, and writes the model file FILE
plus FILE.train.json saying which trajectories were fitted, used for early stopping and held
out. Test trajectories are never read. --outage wraps the model with the learned DVL-outage
velocity model (fitted on the training trajectories' DVL alone; docs/outages.md).

Without a reference: --labels smoother labels every training session with its own
post-mission smoother track (what companion smooth makes of it), weighted by the smoother's
variance, and --data may be a folder of recorded sessions (every one a training session;
nothing is written into them). docs/field.md, step 7.
"""

CALIBRATE_DESCRIPTION = """\
Fit the fusion weights of a trained model by K-fold cross-validation over training trajectories.

companion calibrate --data DIR --model FILE --folds K --out FILE fits Algorithm 1's alpha and beta
(--method algorithm1, the paper) or our adaptive weight's noise scales (adaptive,
adaptive_gated) by differential evolution, minimising the mean validation RMSE over K folds.
For a learned model the folds are made of the training trajectories it was not fitted on (read
from FILE.train.json written by companion train), so every score comes from increments the
model predicts out of sample; dead reckoning uses every training trajectory. Test trajectories
are never read. The output is the fusion file of companion replay and companion run.
With --labels smoother (the default for a model trained so) the folds are scored against each
session's own smoother track: no reference is needed.
"""

EVALUATE_DESCRIPTION = """\
Run the paper's evaluation end to end on a data set and write its report (Tables 3-7).

companion evaluate --data DIR --report DIR reads the data set's manifest (companion simulate
--preset paper), trains every model on training trajectories only, selects every weight by
K-fold cross-validation over training trajectories, scores on the test trajectories and writes
REPORT/report.md, REPORT/report.json (every number) and PNG figures. docs/evaluation.md
describes the protocol: --protocol holdout (default) fits each learned model on folds 1..K-1
and its fusion weights on fold 0, which it never saw; --protocol kfold trains one model per
fold as well (K times the training cost). --labels smoother trains, early-stops, calibrates
and tunes on each training session's own smoother track (no training session needs a
reference); the test sessions are scored against their reference.
"""


def _parse_depths(text: str | None) -> list[float] | None:
    from companion.research.train import parse_depths

    return parse_depths(text)


def add_train(sub: Any) -> None:
    sp = sub.add_parser(
        "train",
        help="train one propagation model on a data set's training trajectories",
        description=TRAIN_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    d = TrainSettings()
    sp.add_argument(
        "--data",
        required=True,
        metavar="DIR",
        help="data set (dataset.json), or a folder of recorded sessions (all of them training)",
    )
    sp.add_argument("--model", required=True, choices=PROPAGATION_KINDS)
    sp.add_argument(
        "--form",
        choices=FORMS,
        default="paper",
        help="paper: the paper's model (default); residual: dead reckoning + a learned "
        "body-frame correction trained on drift (docs/bsmslnn.md)",
    )
    sp.add_argument("--depth-aware", action="store_true", help="depth as a model input")
    sp.add_argument(
        "--outage",
        action="store_true",
        help="wrap the model with the learned DVL-outage velocity model fitted on the same "
        "training trajectories' DVL (docs/outages.md; --model dead_reckoning --outage: dead "
        "reckoning that keeps moving through a DVL outage)",
    )
    sp.add_argument("--out", required=True, metavar="FILE", help="model file (.npz)")
    sp.add_argument(
        "--labels",
        choices=LABEL_SOURCES,
        default="reference",
        help="reference: each training session's RTK track (default); smoother: each one's own "
        "post-mission smoother track (companion smooth), weighted by its variance, so sessions "
        "need no reference (docs/field.md)",
    )
    sp.add_argument(
        "--depths", default=None, metavar="M,M", help="train on these depths' training sets"
    )
    sp.add_argument("--folds", type=int, default=d.folds, help=f"K (default {d.folds})")
    sp.add_argument("--seed", type=int, default=d.seed)
    sp.add_argument("--max-epochs", type=int, default=d.max_epochs)
    sp.add_argument("--patience", type=int, default=d.patience)
    sp.add_argument("--bsmslnn-max-iter", type=int, default=d.bsmslnn_max_iter)
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    add_ray_option(sp, "the training as one Ray task")
    sp.set_defaults(func=run_train)


def run_train(args: argparse.Namespace) -> int:
    """``companion train``: fit, write the model and its training record, print a summary."""
    from companion.cli.outputs import prepare_file
    from companion.research.train import train_to_file

    prepare_file(args.out, "--out")
    settings = TrainSettings(
        folds=args.folds,
        seed=args.seed,
        max_epochs=args.max_epochs,
        patience=args.patience,
        bsmslnn_max_iter=args.bsmslnn_max_iter,
    )
    call = functools.partial(
        train_to_file,
        _where(args.data, args.ray),
        args.model,
        _where(args.out, args.ray),
        settings,
        depth_aware=args.depth_aware,
        depths=_parse_depths(args.depths),
        progress=not args.quiet and args.ray is None,
        form=args.form,
        outage=args.outage,
        labels=args.labels,
    )
    done = _run_where(args.ray, call, f"train {args.model}")
    form = " (residual form)" if args.form == "residual" else ""
    form += " with the outage velocity model" if args.outage else ""
    form += " on smoother labels" if args.labels == "smoother" else ""
    held = len(done.record["held_out"])
    if done.trained.model.kind in FITTED_KINDS and held < 2:
        print(
            f"note: {held} trajectory held out of fitting; companion calibrate needs at least 2 "
            "(more sessions, or fewer --folds)",
            file=sys.stderr,
        )
    if done.recorded:
        print(
            f"note: {args.data} has no dataset.json: its {len(done.record['training'])} "
            "sessions were all taken as training sessions",
            file=sys.stderr,
        )
    print(
        f"trained {args.model}{form}{' (depth-aware)' if args.depth_aware else ''} on "
        f"{len(done.trained.fit_names)} trajectories ({done.trained.info['fit_rows']} rows), "
        f"{len(done.record['held_out'])} held out, in {done.seconds:.1f} s -> {args.out}"
    )
    return 0


def _where(path: str, ray: str | None) -> str:
    """A path as a job sees it: absolute on a cluster (whose workers share the storage, not
    necessarily the working directory), as given otherwise."""
    return path if ray is None else str(Path(path).resolve())


def _run_where(ray: str | None, call: Callable[[], T], name: str) -> T:
    """``call()`` here, or as one Ray task (``--ray``)."""
    if ray is None:
        return call()
    from companion.research.executor import make_executor, run_one

    executor = make_executor(ray)
    try:
        return run_one(executor, call, name)
    finally:
        executor.close()


def add_ray_option(sp: Any, what: str) -> None:
    """``--ray``: run ``what`` on a Ray cluster instead of local processes (docs/scale.md)."""
    sp.add_argument(
        "--ray",
        default=None,
        metavar="ADDR",
        help=f"run {what}: local[:N] (a Ray instance started here with N CPUs), "
        "auto (the cluster Ray finds: RAY_ADDRESS or ray start) or a head address; "
        "needs pip install 'companion-nav[ray]' (docs/scale.md)",
    )


def add_calibrate(sub: Any) -> None:
    sp = sub.add_parser(
        "calibrate",
        help="fit the fusion weights of a trained model by K-fold CV on training trajectories",
        description=CALIBRATE_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sp.add_argument(
        "--data",
        required=True,
        metavar="DIR",
        help="data set (dataset.json), or the folder of recorded sessions the model was trained on",
    )
    sp.add_argument("--model", required=True, metavar="FILE", help="model file")
    sp.add_argument("--folds", type=int, default=5, metavar="K", help="folds (default 5)")
    sp.add_argument("--out", required=True, metavar="FILE", help="fusion file (.json)")
    sp.add_argument("--method", choices=CALIBRATION_METHODS, default="algorithm1")
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument(
        "--labels",
        choices=LABEL_SOURCES,
        default=None,
        help="what the folds are scored against: reference (RTK) or smoother (each session's "
        "own smoother track); default: the model's training record's, else reference",
    )
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    add_ray_option(sp, "the calibration as one Ray task")
    sp.add_argument(
        "--depths",
        default=None,
        metavar="M,M",
        help="training depths (without FILE.train.json; default as companion train)",
    )
    sp.set_defaults(func=run_calibrate)


def run_calibrate(args: argparse.Namespace) -> int:
    """``companion calibrate``: fit, write the fusion file, print the weights and fold scores."""
    from companion.cli.outputs import prepare_file
    from companion.research.calibrate import calibrate_to_file

    prepare_file(args.out, "--out")
    call = functools.partial(
        calibrate_to_file,
        _where(args.data, args.ray),
        _where(args.model, args.ray),
        _where(args.out, args.ray),
        folds=args.folds,
        seed=args.seed,
        method=args.method,
        depths=_parse_depths(args.depths),
        labels=args.labels,
        progress=not args.quiet and args.ray is None,
    )
    done = _run_where(args.ray, call, f"calibrate {args.model}")
    result = done.result
    scores = ", ".join(f"{v:.3f}" for v in result.fold_scores)
    weights = (
        f"alpha {result.alpha:.4f}, beta {result.beta:.4f}"
        if args.method == "algorithm1"
        else f"process_noise_scale {result.options.process_noise_scale:.4g}, "
        f"sonar_var_scale {result.options.sonar_var_scale:.4g}"
    )
    print(
        f"{args.method} on {done.trajectories} trajectories ({done.labels} labels), "
        f"{done.folds} folds: {weights}; "
        f"CV RMSE {result.mean_val_rmse:.3f} m (alpha = 1: {result.propagation_only_val_rmse:.3f} m); "
        f"fold scores {scores} m -> {args.out}"
    )
    return 0


def add_evaluate(sub: Any) -> None:
    sp = sub.add_parser(
        "evaluate",
        help="the paper's protocol on a data set: Tables 3-7, figures, report",
        description=EVALUATE_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    d = EvalConfig()
    t = d.train
    sp.add_argument("--data", required=True, metavar="DIR", help="data set (dataset.json)")
    sp.add_argument("--report", required=True, metavar="DIR", help="where the report goes")
    sp.add_argument(
        "--work", default=None, metavar="DIR", help="model files (default REPORT/models)"
    )
    sp.add_argument(
        "--no-cache",
        action="store_true",
        help="train, tune and calibrate afresh instead of reusing WORK/cache (which is refreshed)",
    )
    sp.add_argument(
        "--folds",
        type=int,
        default=None,
        help=f"K (default {t.folds}, fewer when the data set has fewer training trajectories)",
    )
    sp.add_argument("--seed", type=int, default=t.seed, help=f"seed (default {t.seed})")
    sp.add_argument(
        "--max-epochs", type=int, default=t.max_epochs, help=f"DNN/LSTM (default {t.max_epochs})"
    )
    sp.add_argument(
        "--patience", type=int, default=t.patience, help=f"early stopping (default {t.patience})"
    )
    sp.add_argument(
        "--bsmslnn-max-iter",
        type=int,
        default=t.bsmslnn_max_iter,
        help=f"BSsMSLNN iterations (default {t.bsmslnn_max_iter})",
    )
    sp.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default=None,
        help="see above (default holdout; kfold when the data set is too small for holdout)",
    )
    sp.add_argument(
        "--workers", type=int, default=d.workers, help=f"processes (default {d.workers})"
    )
    add_ray_option(sp, "the stages' jobs (tables, training, calibration, estimators) as Ray tasks")
    sp.add_argument("--ekf-maxiter", type=int, default=d.ekf_maxiter)
    sp.add_argument("--ekf-popsize", type=int, default=d.ekf_popsize)
    sp.add_argument("--timing-steps", type=int, default=d.timing_steps)
    sp.add_argument(
        "--smoother-params",
        metavar="FILE",
        default=None,
        help="the bound's (post-mission smoother's) parameters, fitted on training trajectories "
        "(e.g. companion/data/default_smoother.json for the paper preset; default: the EKF's "
        "tuned noise)",
    )
    sp.add_argument(
        "--estimator",
        default=None,
        choices=ESTIMATORS,
        help="the online estimator whose service path (companion run's object, row by row) "
        "is scored beside its study row (default: the bundled engine's)",
    )
    sp.add_argument(
        "--model",
        default=None,
        choices=(
            "dead_reckoning",
            "dnn_residual",
            "lstm_residual",
            "bsmslnn_residual",
            "outage_bridge",
        ),
        help="the propagation model of that service path: dead reckoning (default), a "
        "residual model trained by this run (the hybrid EKF / fixed-lag smoother; with "
        "fusion, bsmslnn_residual's engine row) or outage_bridge (dead reckoning with the "
        "learned outage velocity; a data set with DVL outages)",
    )
    sp.add_argument(
        "--no-depth-control",
        action="store_true",
        help="skip the plain multi-depth BSsMSLNN (the control of Table 7)",
    )
    sp.add_argument(
        "--labels",
        choices=LABEL_SOURCES,
        default="reference",
        help="the training sessions' labels: reference (their RTK track, default) or smoother "
        "(each one's own post-mission smoother track: no reference is read for training; test "
        "sessions keep theirs, for scoring only)",
    )
    sp.add_argument("--no-figures", action="store_true")
    sp.add_argument("--quiet", action="store_true", help="no progress bars")
    sp.set_defaults(func=run_evaluate)


def eval_config_from_args(args: argparse.Namespace) -> EvalConfig:
    """The :class:`EvalConfig` of parsed arguments (ConfigError on a bad combination)."""
    try:
        train = TrainSettings(
            folds=TrainSettings().folds if args.folds is None else args.folds,
            seed=args.seed,
            max_epochs=args.max_epochs,
            patience=args.patience,
            bsmslnn_max_iter=args.bsmslnn_max_iter,
        )
    except ConfigError as e:
        raise ConfigError(f"evaluate: {e}") from None
    return EvalConfig(
        train=train,
        protocol=EvalConfig().protocol if args.protocol is None else args.protocol,
        workers=args.workers,
        ekf_maxiter=args.ekf_maxiter,
        ekf_popsize=args.ekf_popsize,
        timing_steps=args.timing_steps,
        depth_control=not args.no_depth_control,
        figures=not args.no_figures,
        progress=not args.quiet,
        adapt_folds=args.folds is None,
        adapt_protocol=args.protocol is None,
        smoother_params=args.smoother_params,
        estimator=args.estimator,
        model=args.model,
        ray=args.ray,
        cache=not args.no_cache,
        labels=args.labels,
    )


def run_evaluate(args: argparse.Namespace) -> int:
    """``companion evaluate``: run, write the report, print where it is and the headline."""
    from companion.cli.outputs import prepare_dir
    from companion.research.evaluate import COMPARED, run_evaluation

    config = eval_config_from_args(args)
    prepare_dir(args.report, "--report")
    prepare_dir(args.work, "--work")
    result = run_evaluation(
        args.data,
        args.report,
        config,
        work_dir=args.work,
        on_note=lambda note: print(note, file=sys.stderr, flush=True),
    )
    t4 = result.tables.corrected
    t3 = result.tables.propagation
    for sc in result.scenarios:
        parts = [f"{m} {t3[m][sc]['rmse_m']:.2f}->{t4[m][sc]['rmse_m']:.2f}" for m in COMPARED]
        print(
            f"{sc}: RMSE m (alpha=1 -> corrected): "
            + ", ".join(parts)
            + f"; ekf {t4['ekf'][sc]['rmse_m']:.2f}"
        )
    print(f"report -> {Path(args.report) / 'report.md'} ({result.wall_time_s:.0f} s)")
    return 0
