"""How one source is read: codec, its options, transport, clock settings, latency.

The same description drives the live service (from the config), a recorded session's manifest
(``record`` writes it, ``replay`` reads it back) and the frontend that decodes either.

The codec's options are parsed once, where a spec is made, into the codec's own ``Options``
dataclass (:attr:`SourceSpec.options`); everything downstream (the frontend that builds the
codec, the transport's greeting) reads that. The table as written is kept beside it only so
that a session's manifest records exactly what was configured.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import InitVar, dataclass, field
from typing import Any, Literal

from drivers.errors import ConfigError, SessionError

SourceKind = Literal["bytes", "can"]
SOURCE_KINDS: tuple[str, ...] = ("bytes", "can")
#: Source names: what a config, a manifest and a session's file names use.
NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,63}$")


@dataclass(frozen=True)
class SourceSpec:
    """How one source was (or is to be) read: codec, transport, clock settings.

    ``codec_options`` is the table as written; :attr:`options` is its parse (the codec's
    ``Options`` dataclass), made here: an unknown codec or a bad option is a ConfigError when
    the spec is made, not when a codec is built. ``parsed_options`` hands over a parse the
    caller made itself (the config loader, whose errors name the file's keys); it must be the
    parse of ``codec_options``. :func:`dataclasses.replace` parses the new table again.
    """

    kind: SourceKind
    codec: str
    codec_options: Mapping[str, Any] = field(default_factory=dict)
    transport: Mapping[str, Any] = field(default_factory=dict)
    clock: Mapping[str, Any] = field(default_factory=dict)
    latency_s: float = 0.0
    extra: Mapping[str, Any] = field(default_factory=dict)
    parsed_options: InitVar[Any] = None
    #: The codec's typed options (its ``Options`` dataclass).
    options: Any = field(init=False, repr=False, compare=False)

    def __post_init__(self, parsed_options: Any) -> None:
        from drivers.codecs.registry import codec_class, parse_codec_options

        if parsed_options is None:
            parsed_options = parse_codec_options(self.codec, self.codec_options)
        elif not isinstance(parsed_options, codec_class(self.codec).Options):
            raise TypeError(f"parsed_options: not the options of codec {self.codec!r}")
        object.__setattr__(self, "options", parsed_options)

    def to_json(self) -> dict[str, Any]:
        """The manifest entry of this source."""
        return {
            "kind": self.kind,
            "codec": self.codec,
            "codec_options": dict(self.codec_options),
            "transport": dict(self.transport),
            "clock": dict(self.clock),
            "latency_s": self.latency_s,
            "extra": dict(self.extra),
        }

    @classmethod
    def from_json(cls, name: str, d: Mapping[str, Any]) -> SourceSpec:
        """Parse a manifest entry (its codec options too); raise SessionError naming the source
        and key, or the codec and option it refuses."""
        if not isinstance(d, Mapping):
            raise SessionError(f"source {name!r}: must be an object, got {d!r}")
        known = {f.name for f in dataclasses.fields(cls) if f.init}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SessionError(f"manifest: source {name!r}: unknown key(s) {', '.join(unknown)}")
        kind = d.get("kind")
        if kind not in SOURCE_KINDS:
            raise SessionError(
                f"manifest: source {name!r}: kind must be 'bytes' or 'can', got {kind!r}"
            )
        codec = d.get("codec")
        if not isinstance(codec, str) or not codec:
            raise SessionError(f"manifest: source {name!r}: 'codec' must be a non-empty string")
        raw_latency = d.get("latency_s", 0.0)
        if isinstance(raw_latency, bool) or not isinstance(raw_latency, int | float):
            raise SessionError(f"manifest: source {name!r}: latency_s must be a number")
        try:
            latency = float(raw_latency)
        except OverflowError:  # a 400-digit integer
            latency = math.inf
        if not 0.0 <= latency < math.inf:
            raise SessionError(
                f"manifest: source {name!r}: latency_s must be a finite number >= 0, got {latency!r}"
            )
        for key in ("codec_options", "transport", "clock", "extra"):
            if not isinstance(d.get(key, {}), Mapping):
                raise SessionError(f"manifest: source {name!r}: {key!r} must be an object")
        from drivers.codecs.registry import codec_info

        try:
            info = codec_info(codec)
        except ConfigError as e:
            raise SessionError(f"manifest: source {name!r}: {e}") from None
        if info.kind != kind:
            raise SessionError(
                f"manifest: source {name!r}: kind {kind!r} does not match codec {codec!r}, "
                f"which reads {info.kind!r} sources"
            )
        try:
            return cls(
                kind=kind,
                codec=codec,
                codec_options=dict(d.get("codec_options", {})),
                transport=dict(d.get("transport", {})),
                clock=dict(d.get("clock", {})),
                latency_s=latency,
                extra=dict(d.get("extra", {})),
            )
        except ConfigError as e:  # an option the codec refuses, or a file it names (a DBC)
            raise SessionError(f"manifest: source {name!r}: {e}") from None
