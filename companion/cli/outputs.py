"""Output paths checked before the work starts, so that a typo costs one line, not a run.

``replay --geojson out/x.geojson`` into a missing folder used to replay the whole session
and then end in a traceback. Each command calls these first: a missing parent folder is
made; a path that can never be written (a folder where a file is wanted, a file where a
folder is wanted, a parent that is a file, no permission) is a ConfigError naming the option,
which the CLI prints as one line with exit code 2.
"""

from __future__ import annotations

import os
from pathlib import Path

from drivers.errors import ConfigError


def _make_dir(path: Path, option: str) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise ConfigError(f"{option} {path}: a file is in the way of this folder") from None
    except OSError as e:
        raise ConfigError(f"{option} {path}: cannot make the folder: {e.strerror or e}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(f"{option} {path}: the folder is not writable")


def prepare_file(path: str | os.PathLike[str] | None, option: str) -> Path | None:
    """Check that the file ``path`` (given as ``option``) can be written; make its folder.
    None passes through (the option was not given)."""
    if path is None:
        return None
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{option} {p}: is a folder; give a file name")
    _make_dir(p.parent if str(p.parent) else Path("."), option)
    if p.exists() and not os.access(p, os.W_OK):
        raise ConfigError(f"{option} {p}: the file is not writable")
    return p


def prepare_dir(path: str | os.PathLike[str] | None, option: str) -> Path | None:
    """Check that the folder ``path`` can hold outputs; make it. None passes through."""
    if path is None:
        return None
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{option} {p}: is a file; give a folder")
    _make_dir(p, option)
    return p
