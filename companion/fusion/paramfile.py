"""Parameter files of the classical estimators (EKF, GTSAM smoothers): one JSON format.

``{"format": F, "version": V, "params": {...}, "info": {...}}`` where ``params`` are the
fields of the estimator's frozen parameter dataclass and ``info`` says what they were fitted
on (trajectory names, seeds, scores). Unknown keys are an error naming the file; missing
keys take the dataclass defaults (a newer release may add a setting).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from drivers.errors import ConfigError

P = TypeVar("P")


def save_params_file(
    path: str | Path,
    fmt: str,
    version: int,
    params: Any,
    info: Mapping[str, object] | None = None,
) -> Path:
    """Write the dataclass ``params`` (and ``info``) as a ``fmt`` file; returns the path."""
    out = Path(path)
    doc = {
        "format": fmt,
        "version": version,
        "params": dataclasses.asdict(params),
        "info": dict(info or {}),
    }
    out.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return out


def read_params_doc(path: str | Path, fmt: str, max_version: int) -> dict[str, Any]:
    """The parsed document of a ``fmt`` file. Raises ConfigError naming the file if it is
    missing, not JSON, of another format or a newer version, or has no ``params`` table."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError(f"{p}: cannot read parameters ({e.strerror or e})") from e
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{p}: not JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise ConfigError(f"{p}: not a {fmt} file")
    version = doc.get("version")
    if not isinstance(version, int) or version > max_version:
        raise ConfigError(f"{p}: version {version!r} is not supported (<= {max_version})")
    if not isinstance(doc.get("params"), dict):
        raise ConfigError(f"{p}: no 'params' object")
    return doc


def params_from_table(cls: type[P], data: Mapping[str, object], where: str) -> P:
    """``cls(**data)`` with unknown keys and bad values as ConfigError naming ``where``."""
    known = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown keys {unknown}")
    try:
        return cls(**data)
    except TypeError as e:
        raise ConfigError(f"{where}: {e}") from None
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def load_params_file(path: str | Path, fmt: str, max_version: int, cls: type[P]) -> P:
    """Read a ``fmt`` file's parameters as ``cls`` (ConfigError naming the file on any fault)."""
    doc = read_params_doc(path, fmt, max_version)
    return params_from_table(cls, doc["params"], str(path))
