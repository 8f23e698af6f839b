"""Transports found by name: the one place that maps a config's ``type = "..."`` to a backend.

Each backend declares its options as a dataclass (:mod:`drivers.options`), so a transport table
is checked at config load (types, ranges, port numbers, interface names) without opening
anything, and opened later with the very same values.

Built-in backends are listed in :data:`TRANSPORTS`; other packages add backends with an entry
point in the group :data:`ENTRY_POINT_GROUP` naming a :class:`~drivers.transports.base.Transport`
subclass (its ``kind``, its ``Options`` dataclass, ``(source, options, *, clock)``). As for
codecs (:mod:`drivers.codecs.registry`), plugins are looked up only for a type that is not
built in or to list them all, a broken one is logged and left out (a config naming it gets a
ConfigError saying why), and none can replace a built-in.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from drivers.errors import ConfigError
from drivers.options import parse_table
from drivers.plugins import load_target, scan
from drivers.source import SourceKind
from drivers.transports.base import Transport

#: The entry-point group of transport plugins.
ENTRY_POINT_GROUP = "companion.transports"


@dataclass(frozen=True)
class TransportInfo:
    """Where a backend lives, what kind of source it carries, and what it is for."""

    target: str
    kind: SourceKind
    summary: str


TRANSPORTS: dict[str, TransportInfo] = {
    "serial": TransportInfo(
        "drivers.transports.serial_port:SerialTransport", "bytes", "serial port or pyserial URL"
    ),
    "udp": TransportInfo("drivers.transports.udp:UdpTransport", "bytes", "UDP datagrams"),
    "pty": TransportInfo(
        "drivers.transports.pty:PtyTransport", "bytes", "a new pseudo-terminal (bench output)"
    ),
    "can": TransportInfo(
        "drivers.transports.can_bus:PythonCanTransport", "can", "any python-can interface"
    ),
    "tcp": TransportInfo(
        "drivers.transports.tcp_client:TcpClientTransport", "bytes", "TCP client (reconnects)"
    ),
    "http_poll": TransportInfo(
        "drivers.transports.http_poll:HttpPollTransport", "bytes", "HTTP GET poller (JSON API)"
    ),
}


def _plugin_info(target: str, obj: Any) -> TransportInfo:
    """The registry entry of a loaded plugin backend; ValueError saying what it lacks."""
    if not (isinstance(obj, type) and issubclass(obj, Transport)):
        raise ValueError("not a Transport subclass")
    if obj.kind not in ("bytes", "can"):
        raise ValueError(f"kind must be 'bytes' or 'can', got {obj.kind!r}")
    options = getattr(obj, "Options", None)
    if not (isinstance(options, type) and dataclasses.is_dataclass(options)):
        raise ValueError("its Options must be a dataclass")
    doc = (obj.__doc__ or "").strip().splitlines()
    return TransportInfo(target, obj.kind, doc[0] if doc else target)


def _plugins(only: str | None = None) -> tuple[dict[str, TransportInfo], dict[str, str]]:
    """Plugin backends (all, or the one named ``only``) and, by name, why others are unusable."""
    builtins = {name: info.target for name, info in TRANSPORTS.items()}
    return scan(ENTRY_POINT_GROUP, "transport", builtins, _plugin_info, only)


def available_transports() -> dict[str, TransportInfo]:
    """Every usable backend: the built-ins, then the plugins (broken ones logged, left out)."""
    found, _ = _plugins()
    return {**TRANSPORTS, **{n: i for n, i in sorted(found.items()) if n not in TRANSPORTS}}


def transport_info(name: str) -> TransportInfo | None:
    """The registry entry of ``type = name``, None when there is none; ConfigError for a
    plugin of that name that cannot be used."""
    info = TRANSPORTS.get(name)
    if info is not None:
        return info
    found, broken = _plugins(name)
    if name in broken:
        raise ConfigError(f"transport type {name!r}: {broken[name]}")
    return found.get(name)


def transport_class(name: str) -> type[Transport]:
    """The backend class of ``type = name``; ConfigError listing the known ones."""
    info = transport_info(name)
    if info is None:
        raise ConfigError(
            f"unknown transport type {name!r}; known: {', '.join(sorted(available_transports()))}"
        )
    cls: type[Transport] = load_target(info.target)
    return cls


def parse_transport(source_kind: SourceKind, table: Mapping[str, Any], prefix: str) -> Any:
    """The checked options of a transport table for a ``source_kind`` source.

    Raises ConfigError naming ``prefix.key`` for a missing/unknown type, a type that does not
    carry this kind of source, or any bad option.
    """
    if not isinstance(table, Mapping):
        raise ConfigError(f"{prefix}: must be a table")
    kind = table.get("type")
    if kind is None:
        raise ConfigError(f"{prefix}.type: is required ({', '.join(sorted(TRANSPORTS))})")
    try:
        info = transport_info(kind) if isinstance(kind, str) else None
    except ConfigError as e:
        raise ConfigError(f"{prefix}.type: {e}") from None
    if info is None:
        known = ", ".join(sorted(available_transports()))
        raise ConfigError(f"{prefix}.type: unknown transport {kind!r}; known: {known}")
    if info.kind != source_kind:
        want = [n for n, i in available_transports().items() if i.kind == source_kind]
        raise ConfigError(
            f"{prefix}.type: a {source_kind} source needs type {' or '.join(map(repr, want))}, "
            f"got {kind!r}"
        )
    cls = transport_class(kind)
    body = {k: v for k, v in table.items() if k != "type"}
    return parse_table(cls.Options, body, prefix)


def open_transport(
    source: str,
    source_kind: SourceKind,
    table: Mapping[str, Any],
    *,
    clock: Callable[[], float] | None = None,
    prefix: str = "transport",
) -> Transport:
    """A transport for ``source`` from its table (not opened yet: :meth:`Transport.read`
    opens it, and reopens it after failures). ConfigError as :func:`parse_transport`."""
    options = parse_transport(source_kind, table, prefix)
    cls = transport_class(str(table["type"]))
    factory: Any = cls  # backends take (source, options, *, clock)
    transport: Transport = factory(source, options, clock=clock)
    transport.config_key = prefix
    return transport
