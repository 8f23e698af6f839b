"""The one protocol every propagation model implements, and the model file format.

The fusion estimator holds a :class:`PropagationModel` and never knows which kind it is (DNN,
LSTM, BSsMSLNN, dead reckoning). A model maps the input rows ``x_h`` of one trajectory, one
per INS frame, and the duration ``dt_s`` of each row's step (s) to 2-D position increments
``[d_north_m, d_east_m]`` per step, in the local metric frame. The step duration is always
given: nothing assumes a rate (real INS units stream at 10-400 Hz); how a model trained at one
rate serves another is :mod:`models.rates`'.

Model files are ``.npz`` archives: arrays by name plus ``meta``, a JSON string with
``format = "companion-model"``, ``version``, ``kind``, ``feature_names``, ``rate_hz`` (the rate
a learned model was trained at; absent for dead reckoning, which has none) and the model's own
settings. They load with numpy alone, so the bridge never pays torch's import.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from drivers.errors import EstimatorError

FloatArray = npt.NDArray[np.float64]

MODEL_FORMAT = "companion-model"
MODEL_VERSION = 1

#: The INS part of x_h: attitude, angular rates, specific force. Units in the names.
INS_FEATURES: tuple[str, ...] = (
    "heading_rad",
    "pitch_rad",
    "roll_rad",
    "rate_x_radps",
    "rate_y_radps",
    "rate_z_radps",
    "force_x_mps2",
    "force_y_mps2",
    "force_z_mps2",
)
#: Input columns of x_h, in order (paper: INS 9 + DVL 3). Units in the names.
BASE_FEATURES: tuple[str, ...] = (*INS_FEATURES, "dvl_vx_mps", "dvl_vy_mps", "dvl_vz_mps")
#: Extra column of the depth-aware variant (paper's Table 7).
DEPTH_FEATURE = "depth_m"


def feature_names(depth_aware: bool) -> tuple[str, ...]:
    """The x_h column names for the plain or the depth-aware model."""
    return (*BASE_FEATURES, DEPTH_FEATURE) if depth_aware else BASE_FEATURES


@dataclass(frozen=True)
class Standardizer:
    """Per-column ``(x - mean) / std`` with statistics from the training set only."""

    mean: FloatArray
    std: FloatArray

    @classmethod
    def fit(cls, x: FloatArray) -> Standardizer:
        """Fit on training rows ``x`` (N, d); constant columns get std 1 (no division by 0)."""
        if x.ndim != 2 or x.shape[0] < 2:
            raise EstimatorError("Standardizer.fit needs a (N>=2, d) array")
        mean = x.mean(axis=0)
        std = x.std(axis=0)
        std = np.where(std > 1e-12, std, 1.0)
        return cls(mean.astype(np.float64), std.astype(np.float64))

    def apply(self, x: FloatArray) -> FloatArray:
        """Standardise rows ``x`` (..., d)."""
        if x.shape[-1] != self.mean.shape[0]:
            raise EstimatorError(
                f"input has {x.shape[-1]} columns, model expects {self.mean.shape[0]}"
            )
        return np.asarray((x - self.mean) / self.std, dtype=np.float64)


@dataclass(frozen=True)
class Prediction:
    """Increments (N, 2) [north, east] in metres per step, and their variance (N, 2) if known."""

    increment_m: FloatArray
    variance_m2: FloatArray | None


def as_prediction(predictions: Prediction | FloatArray, n: int) -> Prediction:
    """Accept a Prediction or bare increments (N, 2); raise EstimatorError on a wrong length."""
    p = (
        predictions
        if isinstance(predictions, Prediction)
        else Prediction(np.asarray(predictions, dtype=np.float64), None)
    )
    if p.increment_m.shape != (n, 2):
        raise EstimatorError(
            f"predictions have shape {p.increment_m.shape}, trajectory needs ({n}, 2)"
        )
    if p.variance_m2 is not None and np.shape(p.variance_m2) != (n, 2):
        raise EstimatorError(
            f"prediction variances have shape {np.shape(p.variance_m2)}, need ({n}, 2)"
        )
    return p


@runtime_checkable
class Stepper(Protocol):
    """Online use of a model: one input row and its step duration in, one increment out."""

    def step(self, x: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray | None]:
        """Push one row ``x`` (d,) ending a step of ``dt_s`` seconds; return the increment (2,)
        in m and its per-axis variance (2,) in m^2, or None. A row with a NaN the model needs
        gives a NaN increment (a lost step), never an exception. Raises EstimatorError on a
        wrong row width or a ``dt_s`` that is not finite and > 0."""
        ...


@runtime_checkable
class PropagationModel(Protocol):
    """What the fusion estimator needs from any propagation model.

    ``rate_hz``: the rate the model was trained at, None when it has none (dead reckoning
    integrates any step). :meth:`check_rate` raises EstimatorError for a rate it cannot serve
    (:mod:`models.rates`), which callers check once the input rate is known.
    """

    kind: str
    feature_names: tuple[str, ...]
    window: int

    @property
    def rate_hz(self) -> float | None:
        """The rate (Hz) the model was trained at; None when it has none."""
        ...

    def predict(self, x: FloatArray, dt_s: FloatArray) -> Prediction:
        """Increments for the consecutive rows ``x`` (N, d) of ONE trajectory, row ``i`` over
        a step of ``dt_s[i]`` seconds.

        Window models use the ``window`` rows ending at each step (on their training grid,
        :mod:`models.rates`); the first rows, which have fewer predecessors, repeat row 0
        (the same padding :meth:`stepper` uses online).
        """
        ...

    def stepper(self) -> Stepper:
        """A fresh online stepper whose outputs equal :meth:`predict` row by row."""
        ...

    def check_rate(self, rate_hz: float) -> None:
        """Raise EstimatorError if rows at ``rate_hz`` cannot be served."""
        ...

    def save(self, path: str | Path) -> None:
        """Write the model file (see the module docstring)."""
        ...


def write_model_file(
    path: str | Path, kind: str, meta: Mapping[str, Any], arrays: Mapping[str, FloatArray]
) -> None:
    """Write a versioned model archive; ``meta`` must be JSON-serialisable."""
    full = {"format": MODEL_FORMAT, "version": MODEL_VERSION, "kind": kind, **meta}
    if "meta" in arrays:
        raise EstimatorError("array name 'meta' is reserved")
    payload: dict[str, Any] = {"meta": np.array(json.dumps(full, sort_keys=True)), **arrays}
    with open(path, "wb") as fh:
        np.savez(fh, **payload)


def read_model_file(path: str | Path) -> tuple[dict[str, Any], dict[str, FloatArray]]:
    """Read a model archive; raise EstimatorError if it is not one or its version is newer."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise EstimatorError(f"{path}: not a model file (not an .npz archive)")
            meta = json.loads(str(z["meta"]))
            arrays = {k: np.asarray(z[k]) for k in z.files if k != "meta"}
    except EstimatorError:
        raise
    except (zipfile.BadZipFile, EOFError, zlib.error) as e:
        raise EstimatorError(f"{path}: not a model file (a damaged archive: {e})") from e
    except KeyError as e:
        raise EstimatorError(f"{path}: not a model file (no {e} entry)") from e
    except (OSError, ValueError) as e:
        if "pickled" in str(e):  # numpy's advice to unpickle is wrong here
            raise EstimatorError(f"{path}: not a model file (not an .npz archive)") from e
        raise EstimatorError(f"{path}: not a model file ({e})") from e
    if not isinstance(meta, dict):
        raise EstimatorError(f"{path}: not a model file (its meta is not an object)")
    if meta.get("format") != MODEL_FORMAT:
        raise EstimatorError(f"{path}: not a {MODEL_FORMAT} file")
    if int(meta.get("version", 0)) > MODEL_VERSION:
        raise EstimatorError(
            f"{path}: model file version {meta['version']} is newer than {MODEL_VERSION}"
        )
    return meta, arrays
