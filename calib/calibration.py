"""A fitted fusion set-up (:class:`CalibrationResult`) and its file format.

Apart from the fitting (:mod:`calib.alpha_beta`, which needs SciPy's differential evolution)
so that the live service can read a calibration file without importing the search.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calib.blend import FusionOptions, FusionParams
from calib.folds import Fold
from drivers.errors import ConfigError

CALIBRATION_FORMAT = "companion-calibration"
CALIBRATION_VERSION = 1
#: The step rate of the files whose latency history was a number of steps (``history_steps``).
LEGACY_STEP_RATE_HZ = 20.0


@dataclass(frozen=True)
class CalibrationResult:
    """A fitted fusion set-up and how it scored (RMSE in metres).

    ``method`` is ``"algorithm1"`` (alpha, beta fitted) or ``"adaptive"`` (the noise scales in
    ``options`` fitted; ``alpha`` is then unused and ``beta`` only if not ``beta_from_variance``).
    ``propagation_only_val_rmse`` is the same objective at alpha = 1, on the same folds.
    """

    method: str
    alpha: float
    beta: float
    options: FusionOptions
    fold_scores: tuple[float, ...]
    mean_val_rmse: float
    propagation_only_val_rmse: float
    n_evals: int
    seconds: float
    seed: int
    folds: tuple[Fold, ...]

    @property
    def params(self) -> FusionParams:
        """The fitted weights as engine parameters."""
        return FusionParams(self.alpha, self.beta)


_FILE_KEYS = (
    "format",
    "version",
    "method",
    "alpha",
    "beta",
    "options",
    "fold_scores_m",
    "mean_val_rmse_m",
    "propagation_only_val_rmse_m",
    "n_evals",
    "seconds",
    "seed",
    "folds",
)


#: Keys a file may carry for people, not read back: where it was fitted (data set, report).
_OPTIONAL_KEYS = ("provenance",)


def calibration_to_dict(result: CalibrationResult) -> dict[str, Any]:
    """JSON-serialisable form (versioned)."""
    return {
        "format": CALIBRATION_FORMAT,
        "version": CALIBRATION_VERSION,
        "method": result.method,
        "alpha": result.alpha,
        "beta": result.beta,
        "options": dataclasses.asdict(result.options),
        "fold_scores_m": list(result.fold_scores),
        "mean_val_rmse_m": result.mean_val_rmse,
        "propagation_only_val_rmse_m": result.propagation_only_val_rmse,
        "n_evals": result.n_evals,
        "seconds": result.seconds,
        "seed": result.seed,
        "folds": [{"fit": list(f.fit), "validation": list(f.validation)} for f in result.folds],
    }


def save_calibration(result: CalibrationResult, path: str | Path) -> None:
    """Write the result as a small JSON file (for ``companion calibrate --out FILE``)."""
    Path(path).write_text(json.dumps(calibration_to_dict(result), indent=2, sort_keys=True) + "\n")


def _need(d: dict[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if key not in d:
        raise ConfigError(f"{where}: missing key {key!r}")
    value = d[key]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ConfigError(f"{where}: key {key!r} has the wrong type ({type(value).__name__})")
    return value


def calibration_from_dict(d: dict[str, Any], where: str = "calibration") -> CalibrationResult:
    """Inverse of :func:`calibration_to_dict`; raises ConfigError naming the bad key."""
    if d.get("format") != CALIBRATION_FORMAT:
        raise ConfigError(f"{where}: not a {CALIBRATION_FORMAT} file")
    version = _need(d, "version", int, where)
    if version > CALIBRATION_VERSION:
        raise ConfigError(
            f"{where}: calibration version {version} is newer than {CALIBRATION_VERSION}"
        )
    known = {*_FILE_KEYS, *_OPTIONAL_KEYS}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}")
    raw_opts = dict(_need(d, "options", dict, where))
    if "history_steps" in raw_opts and "history_s" not in raw_opts:
        # Files written before the history was in seconds: every one was fitted on 20 Hz rows.
        raw_opts["history_s"] = float(raw_opts.pop("history_steps")) / LEGACY_STEP_RATE_HZ
    option_fields = {f.name for f in dataclasses.fields(FusionOptions)}
    bad = sorted(set(raw_opts) - option_fields)
    if bad:
        raise ConfigError(f"{where}: unknown key(s) in options: {bad}")
    try:
        options = FusionOptions(**raw_opts)
        folds = tuple(
            Fold(i, tuple(f["fit"]), tuple(f["validation"]))
            for i, f in enumerate(_need(d, "folds", list, where))
        )
    except (TypeError, KeyError) as e:
        raise ConfigError(f"{where}: malformed options or folds ({e})") from e
    num = (int, float)
    return CalibrationResult(
        method=str(_need(d, "method", str, where)),
        alpha=float(_need(d, "alpha", num, where)),
        beta=float(_need(d, "beta", num, where)),
        options=options,
        fold_scores=tuple(float(v) for v in _need(d, "fold_scores_m", list, where)),
        mean_val_rmse=float(_need(d, "mean_val_rmse_m", num, where)),
        propagation_only_val_rmse=float(_need(d, "propagation_only_val_rmse_m", num, where)),
        n_evals=int(_need(d, "n_evals", int, where)),
        seconds=float(_need(d, "seconds", num, where)),
        seed=int(_need(d, "seed", int, where)),
        folds=folds,
    )


def load_calibration(path: str | Path) -> CalibrationResult:
    """Read a file written by :func:`save_calibration`; raises ConfigError if it is not one."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: cannot read calibration ({e})") from e
    if not isinstance(d, dict):
        raise ConfigError(f"{path}: calibration file must hold a JSON object")
    return calibration_from_dict(d, str(path))
