"""Find a model's loader by the ``kind`` written in its file (numpy only, no torch)."""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from drivers.errors import EstimatorError
from models.base import FloatArray, PropagationModel, read_model_file

#: kind -> "module:function"; the function takes (meta, arrays) and returns the model.
LOADERS: dict[str, str] = {
    "dnn": "models.dnn:load_parts",
    "lstm": "models.lstm:load_parts",
    "bsmslnn": "models.bsmslnn.model:load_parts",
    "dead_reckoning": "models.dead_reckoning:load_parts",
    "residual": "models.residual:load_parts",
    "outage_bridge": "models.outage:load_parts",
}


def load_parts_of(kind: str, meta: dict[str, Any], arrays: dict[str, FloatArray]) -> Any:
    """Rebuild a model of ``kind`` from a file's meta and arrays (nested models use this)."""
    target = LOADERS.get(kind)
    if target is None:
        raise EstimatorError(f"unknown model kind {kind!r}; known: {', '.join(sorted(LOADERS))}")
    module_name, func_name = target.split(":")
    return getattr(importlib.import_module(module_name), func_name)(meta, arrays)


def load_model(path: str | Path) -> PropagationModel:
    """Load any model file written by :func:`models.base.write_model_file`."""
    meta, arrays = read_model_file(path)
    kind = str(meta.get("kind"))
    target = LOADERS.get(kind)
    if target is None:
        raise EstimatorError(
            f"{path}: unknown model kind {kind!r}; known: {', '.join(sorted(LOADERS))}"
        )
    try:
        model: PropagationModel = load_parts_of(kind, meta, arrays)
    except EstimatorError as e:
        raise EstimatorError(f"{path}: {e}") from e
    except (KeyError, TypeError, ValueError, IndexError) as e:  # a damaged meta or array
        raise EstimatorError(f"{path}: not a valid {kind} model file ({e!r})") from e
    return model
