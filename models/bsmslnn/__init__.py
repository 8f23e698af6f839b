"""BSsMSLNN: Bayesian semi-supervised mixture of shallow neural networks, trained by the ELBO.

The method is written out in ``docs/bsmslnn.md``. Four modules, one job each:

- :mod:`models.bsmslnn.model`: the trained model (prediction, variance, model file); what the
  service imports, numpy only;
- :mod:`models.bsmslnn.settings`: :class:`Priors` and :class:`TrainingSettings`, frozen;
- :mod:`models.bsmslnn.state`: the variational state, its exact updates and the ELBO;
- :mod:`models.bsmslnn.fit`: :func:`train_bsmslnn`, the iteration around that state.

Importing this package loads the inference model and the settings only; ``train_bsmslnn`` is
loaded on first use, so the bridge never pays for the training code.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from models.bsmslnn.model import (
    ELBO_STEP_NAMES,
    KIND,
    N_OUTPUTS,
    BsmslnnModel,
    BsmslnnStepper,
    load_parts,
)
from models.bsmslnn.numerics import digamma
from models.bsmslnn.settings import Priors, TrainingSettings

if TYPE_CHECKING:  # typed for callers; loaded lazily by __getattr__ below
    from models.bsmslnn.fit import train_bsmslnn

__all__ = [
    "ELBO_STEP_NAMES",
    "KIND",
    "N_OUTPUTS",
    "BsmslnnModel",
    "BsmslnnStepper",
    "Priors",
    "TrainingSettings",
    "digamma",
    "load_parts",
    "train_bsmslnn",
]

#: Names served from the training module, imported when first asked for.
_TRAINING_NAMES = {"train_bsmslnn": "models.bsmslnn.fit"}


def __getattr__(name: str) -> Any:
    """``models.bsmslnn.train_bsmslnn`` without importing the fit at package import."""
    module = _TRAINING_NAMES.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
