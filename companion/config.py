"""The one typed, versioned settings model, loaded once at start-up and passed down.

Precedence is written here and nowhere else: command-line options > environment
(``COMPANION_<SECTION>_<KEY>``, e.g. ``COMPANION_RECORD_MAX_FILE_MIB``) > the TOML file >
defaults. Unknown keys are errors that name the key and its line in the file, because a typo
in a field config must never be silently ignored.
"""

from __future__ import annotations

import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from companion.session.format import SourceSpec
from drivers.codecs.registry import codec_info
from drivers.errors import ConfigError
from drivers.geodesy import GeoPoint
from drivers.transports import validate_transport

CONFIG_VERSION = 1
_SOURCE_KEYS = {"codec", "codec_options", "transport", "clock", "latency_s", "extra", "enabled"}


@dataclass(frozen=True)
class SourceConfig:
    """One sensor: its codec (by name), the transport to read it from, its clock settings."""

    name: str
    codec: str
    kind: str
    transport: Mapping[str, Any]
    codec_options: Mapping[str, Any] = field(default_factory=dict)
    clock: Mapping[str, Any] = field(default_factory=dict)
    latency_s: float = 0.0
    extra: Mapping[str, Any] = field(default_factory=dict)

    def spec(self) -> SourceSpec:
        """This source as a session's source spec (what ``record`` writes to the manifest)."""
        kind: Literal["bytes", "can"] = "can" if self.kind == "can" else "bytes"
        return SourceSpec(
            kind,
            self.codec,
            self.codec_options,
            self.transport,
            self.clock,
            self.latency_s,
            self.extra,
        )

    def spec_json(self) -> dict[str, Any]:
        """This source as a session-manifest entry."""
        return self.spec().to_json()


@dataclass(frozen=True)
class RecordConfig:
    """Field-recording settings."""

    max_file_mib: float = 64.0
    flush_interval_s: float = 1.0


@dataclass(frozen=True)
class EngineConfig:
    """The navigation engine: which model, which fusion weights, which of our options."""

    model: str = "dead_reckoning"
    fusion: str | None = None
    alpha: float | None = None
    beta: float | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    dvl_hold_s: float = 1.0
    max_sigma_m: float = 50.0


@dataclass(frozen=True)
class ServiceConfig:
    """The running service: status output and per-source staleness limits."""

    status_interval_s: float = 1.0
    status_file: str | None = None
    stale_after_s: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class LoggingConfig:
    """Field logging while running: raw session + tlog + estimates, with a disk guard."""

    enabled: bool = True
    dir: str = "logs"
    max_file_mib: float = 64.0
    min_free_mib: float = 200.0


@dataclass(frozen=True)
class Config:
    """The whole validated configuration."""

    path: str
    sources: Mapping[str, SourceConfig]
    origin: GeoPoint | None = None
    record: RecordConfig = RecordConfig()
    engine: EngineConfig = EngineConfig()
    mavlink: Any = None  # companion.mavlink.MavlinkConfig (None: no MAVLink output)
    service: ServiceConfig = ServiceConfig()
    logging: LoggingConfig = LoggingConfig()
    raw: Mapping[str, Any] = field(default_factory=dict)


def line_of(text: str, dotted: str) -> int | None:
    """Best-effort line number of ``a.b.key`` in a TOML text (for error messages)."""
    parts = dotted.split(".")
    key = parts[-1]
    section = ".".join(parts[:-1])
    lines = text.splitlines()
    start = 0
    if section:
        hdr = re.compile(r"^\s*\[\s*" + re.escape(section) + r"\s*\]\s*(#.*)?$")
        for i, ln in enumerate(lines):
            if hdr.match(ln):
                start = i + 1
                break
    pat = re.compile(r"^\s*" + re.escape(key) + r"\s*=|[{,]\s*" + re.escape(key) + r"\s*=")
    for i in range(start, len(lines)):
        if pat.search(lines[i]):
            return i + 1
    for i, ln in enumerate(lines):
        if re.search(r"\b" + re.escape(key) + r"\b", ln):
            return i + 1
    return None


class _Ctx:
    def __init__(self, path: str, text: str) -> None:
        self.path = path
        self.text = text

    def error(self, dotted: str, msg: str) -> ConfigError:
        ln = line_of(self.text, dotted)
        where = f"{self.path}:{ln}" if ln else self.path
        return ConfigError(f"{where}: {dotted}: {msg}")

    def check_keys(self, table: Mapping[str, Any], allowed: set[str], prefix: str) -> None:
        for k in table:
            if k not in allowed:
                dotted = f"{prefix}.{k}" if prefix else k
                raise self.error(dotted, f"unknown key; known here: {', '.join(sorted(allowed))}")

    def number(self, table: Mapping[str, Any], key: str, prefix: str, default: float) -> float:
        v = table.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.error(f"{prefix}.{key}", f"must be a number, got {v!r}")
        return float(v)

    def table(self, table: Mapping[str, Any], key: str, prefix: str) -> dict[str, Any]:
        v = table.get(key, {})
        if not isinstance(v, Mapping):
            raise self.error(f"{prefix}.{key}", "must be a table")
        return dict(v)


def _env_overrides(env: Mapping[str, str]) -> dict[str, dict[str, str]]:
    out: dict[str, dict[str, str]] = {}
    for k, v in env.items():
        m = re.match(r"^COMPANION_(RECORD)_([A-Z0-9_]+)$", k)
        if m:
            out.setdefault(m.group(1).lower(), {})[m.group(2).lower()] = v
    return out


def load_config(
    path: str | Path,
    *,
    env: Mapping[str, str] | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> Config:
    """Load and validate a TOML config. ``overrides`` are command-line values by section."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{p}: cannot read config: {e.strerror or e}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    ctx = _Ctx(str(p), text)
    ctx.check_keys(
        data,
        {"version", "origin", "sources", "record", "mavlink", "engine", "service", "logging"},
        "",
    )
    version = data.get("version")
    if version != CONFIG_VERSION:
        raise ctx.error(
            "version", f"must be {CONFIG_VERSION} (this software's config version), got {version!r}"
        )

    origin = None
    if "origin" in data:
        o = ctx.table(data, "origin", "")
        ctx.check_keys(o, {"latitude_deg", "longitude_deg", "altitude_m"}, "origin")
        for k in ("latitude_deg", "longitude_deg"):
            if k not in o:
                raise ctx.error(f"origin.{k}", "is required when [origin] is given")
        lat = ctx.number(o, "latitude_deg", "origin", 0.0)
        lon = ctx.number(o, "longitude_deg", "origin", 0.0)
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise ctx.error("origin.latitude_deg", "latitude/longitude out of range")
        origin = GeoPoint(lat, lon, ctx.number(o, "altitude_m", "origin", 0.0))

    src_tables = ctx.table(data, "sources", "")
    if not src_tables:
        raise ctx.error("sources", "at least one [sources.NAME] table is required")
    sources: dict[str, SourceConfig] = {}
    for name, st in src_tables.items():
        prefix = f"sources.{name}"
        if not isinstance(st, Mapping):
            raise ctx.error(prefix, "must be a table")
        if not re.match(r"^[A-Za-z][A-Za-z0-9_-]{0,63}$", name):
            raise ctx.error(prefix, "source names use letters, digits, '_' or '-'")
        ctx.check_keys(st, _SOURCE_KEYS, prefix)
        if st.get("enabled", True) is False:
            continue
        codec = st.get("codec")
        if not isinstance(codec, str):
            raise ctx.error(f"{prefix}.codec", "is required (a codec name)")
        try:
            info = codec_info(codec)
        except ConfigError as e:
            raise ctx.error(f"{prefix}.codec", str(e)) from None
        transport = ctx.table(st, "transport", prefix)
        if not transport:
            raise ctx.error(f"{prefix}.transport", "is required")
        try:
            validate_transport(info.kind, transport)
        except ConfigError as e:
            raise ctx.error(f"{prefix}.transport", str(e)) from None
        codec_options = ctx.table(st, "codec_options", prefix)
        if "dbc" in codec_options and not Path(str(codec_options["dbc"])).is_absolute():
            codec_options["dbc"] = str((p.parent / str(codec_options["dbc"])).resolve())
        latency = ctx.number(st, "latency_s", prefix, 0.0)
        if latency < 0:
            raise ctx.error(f"{prefix}.latency_s", "must be >= 0")
        sources[name] = SourceConfig(
            name=name,
            codec=codec,
            kind=info.kind,
            transport=transport,
            codec_options=codec_options,
            clock=ctx.table(st, "clock", prefix),
            latency_s=latency,
            extra=ctx.table(st, "extra", prefix),
        )
    if not sources:
        raise ctx.error("sources", "every source is disabled")

    rec_t = ctx.table(data, "record", "")
    ctx.check_keys(rec_t, {"max_file_mib", "flush_interval_s"}, "record")
    merged: dict[str, Any] = dict(rec_t)
    for k, v in _env_overrides(os.environ if env is None else env).get("record", {}).items():
        if k not in {"max_file_mib", "flush_interval_s"}:
            raise ConfigError(f"environment: COMPANION_RECORD_{k.upper()}: unknown setting")
        try:
            merged[k] = float(v)
        except ValueError:
            raise ConfigError(f"environment: COMPANION_RECORD_{k.upper()}: not a number") from None
    merged.update((overrides or {}).get("record", {}))
    record = RecordConfig(
        max_file_mib=ctx.number(merged, "max_file_mib", "record", 64.0),
        flush_interval_s=ctx.number(merged, "flush_interval_s", "record", 1.0),
    )
    if record.max_file_mib <= 0 or not 0 < record.flush_interval_s <= 1.0:
        raise ctx.error(
            "record.flush_interval_s", "need max_file_mib > 0 and 0 < flush_interval_s <= 1"
        )
    engine = _engine(ctx, ctx.table(data, "engine", ""), p)
    mavlink = None
    if "mavlink" in data:
        from companion.mavlink import MavlinkConfig

        try:
            mavlink = MavlinkConfig.from_mapping(ctx.table(data, "mavlink", ""))
        except ConfigError as e:
            m = re.search(r"(mavlink\.[A-Za-z0-9_.]+)", str(e))
            ln = line_of(text, m.group(1)) if m else line_of(text, "mavlink")
            raise ConfigError(f"{p}:{ln}: {e}" if ln else f"{p}: {e}") from None
    service = _service(ctx, ctx.table(data, "service", ""), sources)
    logging_cfg = _logging(ctx, ctx.table(data, "logging", ""), p)
    return Config(
        path=str(p),
        sources=sources,
        origin=origin,
        record=record,
        engine=engine,
        mavlink=mavlink,
        service=service,
        logging=logging_cfg,
        raw=data,
    )


def _engine(ctx: _Ctx, t: Mapping[str, Any], path: Path) -> EngineConfig:
    from dataclasses import fields as dc_fields

    from calib.blend import FusionOptions

    option_keys = {f.name for f in dc_fields(FusionOptions)}
    base = {"model", "fusion", "alpha", "beta", "dvl_hold_s", "max_sigma_m"}
    ctx.check_keys(t, base | option_keys, "engine")
    model = t.get("model", "dead_reckoning")
    if not isinstance(model, str) or not model:
        raise ctx.error("engine.model", "must be 'dead_reckoning' or a model file path")
    if model != "dead_reckoning" and not Path(model).is_absolute():
        model = str((path.parent / model).resolve())
    fusion = t.get("fusion")
    if fusion is not None:
        if not isinstance(fusion, str):
            raise ctx.error("engine.fusion", "must be a calibration file path")
        if not Path(fusion).is_absolute():
            fusion = str((path.parent / fusion).resolve())
    weights: dict[str, float | None] = {}
    for k in ("alpha", "beta"):
        if k in t:
            v = ctx.number(t, k, "engine", 0.0)
            if not 0.0 <= v <= 1.0:
                raise ctx.error(f"engine.{k}", "must be in [0, 1]")
            weights[k] = v
    options = {k: v for k, v in t.items() if k in option_keys}
    try:
        FusionOptions(**options)
    except (ConfigError, TypeError) as e:
        raise ctx.error("engine." + next(iter(options), "options"), str(e)) from None
    hold = ctx.number(t, "dvl_hold_s", "engine", 1.0)
    sigma = ctx.number(t, "max_sigma_m", "engine", 50.0)
    if hold <= 0 or sigma <= 0:
        raise ctx.error("engine.dvl_hold_s", "dvl_hold_s and max_sigma_m must be > 0")
    return EngineConfig(
        model=model,
        fusion=fusion,
        alpha=weights.get("alpha"),
        beta=weights.get("beta"),
        options=options,
        dvl_hold_s=hold,
        max_sigma_m=sigma,
    )


def _service(ctx: _Ctx, t: Mapping[str, Any], sources: Mapping[str, SourceConfig]) -> ServiceConfig:
    ctx.check_keys(t, {"status_interval_s", "status_file", "stale_after_s"}, "service")
    interval = ctx.number(t, "status_interval_s", "service", 1.0)
    if interval <= 0:
        raise ctx.error("service.status_interval_s", "must be > 0")
    status_file = t.get("status_file")
    if status_file is not None and not isinstance(status_file, str):
        raise ctx.error("service.status_file", "must be a path")
    stale = ctx.table(t, "stale_after_s", "service")
    for name, v in stale.items():
        if name not in sources:
            raise ctx.error(f"service.stale_after_s.{name}", f"no source named {name!r}")
        if isinstance(v, bool) or not isinstance(v, int | float) or v <= 0:
            raise ctx.error(f"service.stale_after_s.{name}", "must be a number > 0")
    return ServiceConfig(interval, status_file, {k: float(v) for k, v in stale.items()})


def _logging(ctx: _Ctx, t: Mapping[str, Any], path: Path) -> LoggingConfig:
    ctx.check_keys(t, {"enabled", "dir", "max_file_mib", "min_free_mib"}, "logging")
    enabled = t.get("enabled", True)
    if not isinstance(enabled, bool):
        raise ctx.error("logging.enabled", "must be true or false")
    d = t.get("dir", "logs")
    if not isinstance(d, str) or not d:
        raise ctx.error("logging.dir", "must be a directory path")
    if not Path(d).is_absolute():
        d = str((path.parent / d).resolve())
    mx = ctx.number(t, "max_file_mib", "logging", 64.0)
    mn = ctx.number(t, "min_free_mib", "logging", 200.0)
    if mx <= 0 or mn < 0:
        raise ctx.error("logging.max_file_mib", "need max_file_mib > 0 and min_free_mib >= 0")
    return LoggingConfig(enabled, d, mx, mn)
