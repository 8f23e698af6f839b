"""How one source is read: codec, its options, transport, clock settings, latency.

The same description drives the live service (from the config), a recorded session's manifest
(``record`` writes it, ``replay`` reads it back) and the frontend that decodes either.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from drivers.errors import SessionError

SourceKind = Literal["bytes", "can"]
SOURCE_KINDS: tuple[str, ...] = ("bytes", "can")
#: Source names: what a config, a manifest and a session's file names use.
NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,63}$")


@dataclass(frozen=True)
class SourceSpec:
    """How one source was (or is to be) read: codec, transport, clock settings."""

    kind: SourceKind
    codec: str
    codec_options: Mapping[str, Any] = field(default_factory=dict)
    transport: Mapping[str, Any] = field(default_factory=dict)
    clock: Mapping[str, Any] = field(default_factory=dict)
    latency_s: float = 0.0
    extra: Mapping[str, Any] = field(default_factory=dict)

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
        """Parse a manifest entry; raise SessionError naming the source and key."""
        if not isinstance(d, Mapping):
            raise SessionError(f"source {name!r}: must be an object, got {d!r}")
        known = {f.name for f in dataclasses.fields(cls)}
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
        return cls(
            kind=kind,
            codec=codec,
            codec_options=dict(d.get("codec_options", {})),
            transport=dict(d.get("transport", {})),
            clock=dict(d.get("clock", {})),
            latency_s=latency,
            extra=dict(d.get("extra", {})),
        )
