"""Entry-point plugins, as python-can finds interfaces: the scan both registries share.

A registry (codecs, transports) names its entry-point group, its built-ins' targets and how to
check a loaded object; :func:`scan` returns the usable plugins and, by name, why the others
are not. A broken plugin never stops the built-ins or the other plugins.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Mapping
from importlib.metadata import entry_points
from typing import Any, TypeVar

log = logging.getLogger(__name__)

Info = TypeVar("Info")


def load_target(target: str) -> Any:
    """The object an entry-point style ``package.module:attr.path`` names (ValueError for a
    value of another shape)."""
    module_name, _, attr = target.partition(":")
    parts = [module_name.strip(), *attr.strip().split(".")] if attr.strip() else [target]
    if not all(part.isidentifier() for name in parts for part in name.split(".")):
        raise ValueError(f"malformed entry point value {target!r}: want package.module:attribute")
    obj: Any = importlib.import_module(module_name.strip())
    for part in attr.strip().split(".") if attr.strip() else ():
        obj = getattr(obj, part)
    return obj


def scan(
    group: str,
    what: str,
    builtins: Mapping[str, str],
    info_of: Callable[[str, Any], Info],
    only: str | None = None,
) -> tuple[dict[str, Info], dict[str, str]]:
    """The plugins of entry-point ``group`` (all, or the one named ``only``) and, by name, why
    others are unusable.

    ``what`` names the kind in log lines (``"codec"``); ``builtins`` maps built-in names to their
    targets (a plugin of such a name is ignored, logged unless it is the built-in itself);
    ``info_of(target, obj)`` checks a loaded object and raises for one that does not fit.
    Broken plugins are logged when all are listed; asked for by name, the caller's error says
    why, so nothing is said twice.
    """
    found: dict[str, Info] = {}
    broken: dict[str, str] = {}
    for ep in entry_points(group=group):
        if (only is not None and ep.name != only) or ep.name in found or ep.name in broken:
            continue
        if ep.name in builtins:
            if ep.value.replace(" ", "") != builtins[ep.name]:
                log.error("%s plugin %r (%s) ignored: a built-in %s has that name",
                          what, ep.name, ep.value, what)  # fmt: skip
            continue
        try:
            found[ep.name] = info_of(ep.value, load_target(ep.value))
        except Exception as e:  # a broken plugin must never stop the built-ins
            broken[ep.name] = f"its plugin {ep.value} cannot be used: {type(e).__name__}: {e}"
            if only is None:
                log.error("%s plugin %r (%s) cannot be used: %s: %s",
                          what, ep.name, ep.value, type(e).__name__, e)  # fmt: skip
    return found, broken
