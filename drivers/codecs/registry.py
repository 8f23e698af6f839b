"""Codecs found by name: the one place that maps a config's ``codec = "..."`` to a class.

Built-in codecs are listed in :data:`CODECS`; modules are imported lazily, so a source list
that has no CAN source never imports cantools. Other packages add codecs as python-can adds
interfaces: an entry point in the group :data:`ENTRY_POINT_GROUP` naming a codec class
(:class:`~drivers.codecs.base.CodecClass`: ``kind``, ``Options``, ``from_config``; optional
``clock_wrap_s`` and ``summary``). Plugins are looked up only for a name that is not built in
(or to list them all); one that cannot be loaded, or is not a codec class, is logged as an
error and left out, and naming it in a config is a ConfigError that says why. A plugin cannot
replace a built-in codec.

The registry keeps no state: plugins are read from the installed packages' metadata each time
they are looked up (at start-up, a few times), so a test may put one on ``sys.path``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from drivers.codecs.base import ByteCodec, CanCodec, CodecClass, parse_options
from drivers.errors import ConfigError
from drivers.plugins import load_target, scan

SECONDS_PER_DAY = 86400.0
#: The entry-point group of codec plugins.
ENTRY_POINT_GROUP = "companion.codecs"
_KINDS = ("bytes", "can")


@dataclass(frozen=True)
class CodecInfo:
    """Where a codec lives, what it reads, and how its sensor clock wraps (if it sends time)."""

    target: str
    kind: Literal["bytes", "can"]
    clock_wrap_s: float | None
    summary: str

    def load(self) -> type[CodecClass]:
        """The codec class (``module:attribute``, imported now)."""
        cls: type[CodecClass] = load_target(self.target)
        return cls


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


def _plugin_info(target: str, obj: Any) -> CodecInfo:
    """The registry entry of a loaded plugin class; ValueError saying what it lacks."""
    kind = getattr(obj, "kind", None)
    options = getattr(obj, "Options", None)
    if not isinstance(obj, type) or kind not in _KINDS:
        raise ValueError("not a codec class: it needs kind = 'bytes' or 'can'")
    if not (isinstance(options, type) and dataclasses.is_dataclass(options)):
        raise ValueError("not a codec class: its Options must be a dataclass")
    if not callable(getattr(obj, "from_config", None)):
        raise ValueError("not a codec class: it has no from_config(source, options)")
    wrap = getattr(obj, "clock_wrap_s", None)
    if wrap is not None and not (isinstance(wrap, int | float) and wrap > 0):
        raise ValueError(f"clock_wrap_s must be None or a positive number, got {wrap!r}")
    doc = (obj.__doc__ or "").strip().splitlines()
    summary = str(getattr(obj, "summary", None) or (doc[0] if doc else target))
    return CodecInfo(target, kind, None if wrap is None else float(wrap), summary)


def _plugins(only: str | None = None) -> tuple[dict[str, CodecInfo], dict[str, str]]:
    """Plugin codecs (all, or the one named ``only``) and, by name, why others are unusable."""
    builtins = {name: info.target for name, info in CODECS.items()}
    return scan(ENTRY_POINT_GROUP, "codec", builtins, _plugin_info, only)


def available_codecs() -> dict[str, CodecInfo]:
    """Every usable codec: the built-ins, then the plugins (broken ones logged, left out)."""
    found, _ = _plugins()
    return {**CODECS, **{n: i for n, i in sorted(found.items()) if n not in CODECS}}


def codec_info(name: str) -> CodecInfo:
    """The registry entry for ``name``; ConfigError listing the known codecs otherwise."""
    info = CODECS.get(name)
    if info is not None:
        return info
    found, broken = _plugins(name)
    if name in found:
        return found[name]
    if name in broken:
        raise ConfigError(f"codec {name!r}: {broken[name]}")
    raise ConfigError(f"unknown codec {name!r}; known: {', '.join(sorted(available_codecs()))}")


def codec_class(name: str) -> type[CodecClass]:
    """The class of codec ``name`` (imported now); ConfigError as :func:`codec_info`."""
    return codec_info(name).load()


def parse_codec_options(name: str, table: Mapping[str, Any], key: str | None = None) -> Any:
    """The ``Options`` of codec ``name`` from its ``codec_options`` table (errors name ``key``,
    the table's place in its file, when given): see :func:`~drivers.codecs.base.parse_options`."""
    cls = codec_class(name)
    return parse_options(name, cls.Options, table, key)


def _typed(name: str, options: Any) -> Any:
    """``options`` as codec ``name``'s Options: parsed when it is a table."""
    if isinstance(options, Mapping):
        return parse_codec_options(name, options)
    want = codec_class(name).Options
    if not isinstance(options, want):
        raise TypeError(f"codec {name!r}: options must be a table or {want.__name__}")
    return options


def prepare_codec_options(options: Any) -> None:
    """Read and check what parsed options name outside themselves (a DVL's DBC file), where
    the config is loaded; the codec built later reuses it. ConfigError naming the file."""
    prepare = getattr(options, "prepare", None)
    if callable(prepare):
        prepare()


def codec_greeting(name: str, source: str, options: Any) -> bytes:
    """The bytes a codec's transport writes after every (re)connect (its ``startup_commands``:
    a DVL's configuration and reset), or b"" for codecs that command nothing. ``options``:
    parsed options (or a table, parsed here). What to write follows from the options alone,
    so no codec is built for it."""
    del source  # the same greeting for every source of a codec
    startup = getattr(_typed(name, options), "startup_commands", None)
    if not callable(startup):
        return b""
    data: bytes = startup()
    return data


def build_codec(name: str, source: str, options: Any) -> ByteCodec | CanCodec:
    """Build codec ``name`` for ``source`` from its options: parsed ones (a SourceSpec's
    :attr:`~drivers.source.SourceSpec.options`) or a table, parsed here. ConfigError on a bad
    option or a resource it names that does not fit (a DBC)."""
    typed = _typed(name, options)
    cls = codec_class(name)
    if name in CODECS:
        codec: ByteCodec | CanCodec = cls.from_config(source, typed)
        return codec
    try:  # a plugin's own bug is a config error naming it, not a traceback
        codec = cls.from_config(source, typed)
    except ConfigError:
        raise
    except Exception as e:
        raise ConfigError(
            f"source {source!r}: codec {name!r} (plugin {codec_info(name).target}) could not "
            f"be built: {type(e).__name__}: {e}"
        ) from e
    return codec


def make_codec(name: str, source: str, options: Any) -> ByteCodec | CanCodec:
    """:func:`build_codec` (the name older callers use)."""
    return build_codec(name, source, options)
