"""Transports found by name: the one place that maps a config's ``type = "..."`` to a backend.

Each backend declares its options as a dataclass (:mod:`drivers.options`), so a transport table
is checked at config load (types, ranges, port numbers, interface names) without opening
anything, and opened later with the very same values.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from drivers.errors import ConfigError
from drivers.options import parse_table
from drivers.source import SourceKind
from drivers.transports.base import Transport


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


def transport_class(name: str) -> type[Transport]:
    """The backend class of ``type = name``; ConfigError listing the known ones."""
    info = TRANSPORTS.get(name)
    if info is None:
        raise ConfigError(
            f"unknown transport type {name!r}; known: {', '.join(sorted(TRANSPORTS))}"
        )
    module_name, cls_name = info.target.split(":")
    cls: type[Transport] = getattr(importlib.import_module(module_name), cls_name)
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
    if not isinstance(kind, str) or kind not in TRANSPORTS:
        raise ConfigError(
            f"{prefix}.type: unknown transport {kind!r}; known: {', '.join(sorted(TRANSPORTS))}"
        )
    info = TRANSPORTS[kind]
    if info.kind != source_kind:
        want = [n for n, i in TRANSPORTS.items() if i.kind == source_kind]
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
