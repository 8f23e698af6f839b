"""Fit the fusion weights of a trained model by K-fold cross-validation over training trajectories.

``companion calibrate --data DIR --model FILE --folds K --out FILE`` fits Algorithm 1's alpha and
beta (``--method algorithm1``, the paper) or our adaptive weight's noise scales (``adaptive``,
``adaptive_gated``) by differential evolution, minimising the mean validation RMSE over K folds.
For a learned model the folds are made of the training trajectories it was *not* fitted on
(read from ``FILE.train.json`` written by ``companion train``), so every score comes from
increments the model predicts out of sample; dead reckoning uses every training trajectory.
Test trajectories are never read. The output is the fusion file of ``companion replay``.
"""

from __future__ import annotations

import argparse
import sys

from calib.alpha_beta import save_calibration
from companion.research.pipeline import (
    CALIBRATION_METHODS,
    LEARNED_KINDS,
    TrainSettings,
    calibrate,
    calibration_trajectories,
    default_training_entries,
    load_tables,
    read_dataset,
)
from companion.research.train import parse_depths, read_training_record
from drivers.errors import ConfigError
from models.base import DEPTH_FEATURE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``companion calibrate``."""
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--data", required=True, metavar="DIR", help="data set (dataset.json)")
    parser.add_argument("--model", required=True, metavar="FILE", help="model file")
    parser.add_argument("--folds", type=int, default=5, metavar="K", help="folds (default 5)")
    parser.add_argument("--out", required=True, metavar="FILE", help="fusion file (.json)")
    parser.add_argument("--method", choices=CALIBRATION_METHODS, default="algorithm1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--depths",
        default=None,
        metavar="M,M",
        help="training depths (without FILE.train.json; default as companion train)",
    )


def run(args: argparse.Namespace) -> int:
    """``companion calibrate``: fit, write the fusion file, print the weights and fold scores."""
    from models.registry import load_model

    model = load_model(args.model)
    depth_aware = DEPTH_FEATURE in model.feature_names
    _, entries = read_dataset(args.data)
    record = read_training_record(args.model)
    if record is not None:
        by = {e.session: e for e in entries}
        missing = [n for n in record["training"] if n not in by]
        if missing:
            raise ConfigError(
                f"{args.model}: trained on trajectories not in {args.data}: {missing}"
            )
        chosen = [by[n] for n in record["training"]]
        fit_names = list(record["fit"])
    else:
        chosen = default_training_entries(entries, depth_aware, parse_depths(args.depths))
        fit_names = []
        if model.kind in LEARNED_KINDS:
            print(
                f"warning: no {args.model}.train.json; calibrating on every training trajectory, "
                "some of which the model was probably fitted on (alpha will come out too high)",
                file=sys.stderr,
            )
    test = [e.session for e in chosen if e.split != "train"]
    if test:
        raise ConfigError(f"refusing to calibrate on test trajectories {test}")
    settings = TrainSettings(folds=args.folds, seed=args.seed)
    trajs = load_tables(chosen, depth_aware=depth_aware)
    cal_set, k = calibration_trajectories(model.kind, trajs, fit_names, settings, "holdout")
    if k < args.folds:
        print(f"note: {len(cal_set)} calibration trajectories, so {k} folds", file=sys.stderr)
    result = calibrate(model, cal_set, folds=k, seed=args.seed, method=args.method)
    save_calibration(result, args.out)
    scores = ", ".join(f"{v:.3f}" for v in result.fold_scores)
    weights = (
        f"alpha {result.alpha:.4f}, beta {result.beta:.4f}"
        if args.method == "algorithm1"
        else f"process_noise_scale {result.options.process_noise_scale:.4g}, "
        f"sonar_var_scale {result.options.sonar_var_scale:.4g}"
    )
    print(
        f"{args.method} on {len(cal_set)} trajectories, {k} folds: {weights}; "
        f"CV RMSE {result.mean_val_rmse:.3f} m (alpha = 1: {result.propagation_only_val_rmse:.3f} m); "
        f"fold scores {scores} m -> {args.out}"
    )
    return 0
