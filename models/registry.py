"""Find a model's loader by the ``kind`` written in its file (numpy only, no torch)."""

from __future__ import annotations

import importlib
from pathlib import Path

from drivers.errors import EstimatorError
from models.base import PropagationModel, read_model_file

#: kind -> "module:function"; the function takes (meta, arrays) and returns the model.
LOADERS: dict[str, str] = {
    "dnn": "models.dnn:load_parts",
    "lstm": "models.lstm:load_parts",
    "bsmslnn": "models.bsmslnn:load_parts",
    "dead_reckoning": "models.dead_reckoning:load_parts",
}


def load_model(path: str | Path) -> PropagationModel:
    """Load any model file written by :func:`models.base.write_model_file`."""
    meta, arrays = read_model_file(path)
    kind = str(meta.get("kind"))
    target = LOADERS.get(kind)
    if target is None:
        raise EstimatorError(
            f"{path}: unknown model kind {kind!r}; known: {', '.join(sorted(LOADERS))}"
        )
    module_name, func_name = target.split(":")
    loader = getattr(importlib.import_module(module_name), func_name)
    model: PropagationModel = loader(meta, arrays)
    return model
