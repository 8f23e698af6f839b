"""Codecs found by name: the one place that maps a config's ``codec = "..."`` to a class.

Modules are imported lazily, so a source list that has no CAN source never imports cantools.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from drivers.codecs.base import ByteCodec, CanCodec
from drivers.errors import ConfigError

SECONDS_PER_DAY = 86400.0


@dataclass(frozen=True)
class CodecInfo:
    """Where a codec lives, what it reads, and how its sensor clock wraps (if it sends time)."""

    target: str
    kind: Literal["bytes", "can"]
    clock_wrap_s: float | None
    summary: str


CODECS: dict[str, CodecInfo] = {
    "vectornav": CodecInfo(
        "drivers.codecs.vectornav:VectorNavCodec",
        "bytes",
        None,
        "VectorNav ASCII $VNYMR (INS/AHRS) over serial",
    ),
    "gga": CodecInfo(
        "drivers.codecs.gga:GgaCodec",
        "bytes",
        SECONDS_PER_DAY,
        "NMEA GGA reference (RTK GPS), UTC time of day",
    ),
    "usbl": CodecInfo(
        "drivers.codecs.usbl:UsblCodec",
        "bytes",
        SECONDS_PER_DAY,
        "USBL fixes $PSONLLD / $PSIMSSB over serial or UDP, UTC time of day",
    ),
    "ping360": CodecInfo(
        "drivers.codecs.ping360:Ping360Codec",
        "bytes",
        None,
        "Blue Robotics Ping360 scanning sonar (Ping protocol)",
    ),
    "dvl_can": CodecInfo(
        "drivers.codecs.dvl_can:DvlCanCodec",
        "can",
        float(2**32) / 1000.0,
        "DVL (and depth) over CAN, decoded with a DBC",
    ),
    "wl_dvl_json": CodecInfo(
        "drivers.codecs.wl_dvl_json:WlDvlJsonCodec",
        "bytes",
        None,
        "Water Linked DVL A50/A125 TCP JSON (velocity, transducers, dead reckoning, responses)",
    ),
    "wl_dvl_serial": CodecInfo(
        "drivers.codecs.wl_dvl_serial:WlDvlSerialCodec",
        "bytes",
        None,
        "Water Linked DVL serial wrz / wrp / wru (CRC-8 checksum)",
    ),
    "nortek_dvl": CodecInfo(
        "drivers.codecs.nortek_dvl:NortekDvlCodec",
        "bytes",
        None,
        "Nortek DVL bottom track $PNORBT7 / $PNORBT9",
    ),
    "pd6": CodecInfo(
        "drivers.codecs.pd6:Pd6Codec",
        "bytes",
        SECONDS_PER_DAY,
        "Teledyne RDI PD6 bottom track (:TS :BI :BS :BE :BD), UTC time of day",
    ),
    "wl_ugps": CodecInfo(
        "drivers.codecs.wl_ugps:WlUgpsCodec",
        "bytes",
        None,
        "Water Linked Underwater GPS HTTP API (acoustic filtered + master position)",
    ),
}


def codec_info(name: str) -> CodecInfo:
    """The registry entry for ``name``; ConfigError listing the known codecs otherwise."""
    info = CODECS.get(name)
    if info is None:
        raise ConfigError(f"unknown codec {name!r}; known: {', '.join(sorted(CODECS))}")
    return info


def codec_greeting(name: str, source: str, options: Mapping[str, Any]) -> bytes:
    """The bytes a codec's transport writes after every (re)connect (its ``startup_commands``:
    a DVL's configuration and reset), or b"" for codecs that command nothing."""
    info = codec_info(name)
    module_name, cls_name = info.target.split(":")
    cls = getattr(importlib.import_module(module_name), cls_name)
    if not hasattr(cls, "startup_commands"):
        return b""
    data: bytes = cls.from_options(source, dict(options)).startup_commands()
    return data


def make_codec(name: str, source: str, options: Mapping[str, Any]) -> ByteCodec | CanCodec:
    """Build codec ``name`` for ``source`` from its options (ConfigError on a bad option)."""
    info = codec_info(name)
    module_name, cls_name = info.target.split(":")
    cls = getattr(importlib.import_module(module_name), cls_name)
    codec: ByteCodec | CanCodec = cls.from_options(source, dict(options))
    return codec
