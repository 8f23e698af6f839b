"""The one settings model: loaded once at start-up, validated whole, passed down.

Every section is a frozen dataclass checked by :func:`drivers.options.parse_table` (the same
code checks each transport's and codec's options): an unknown key, a wrong type, an out-of-range
or non-finite number is a :class:`~drivers.errors.ConfigError` naming the key and its line in
the file, because a typo in a field config must never be silently ignored.

Precedence, decided here and nowhere else (lowest first):

1. the defaults of each dataclass;
2. for the engine: the calibration file named by ``engine.fusion`` (its alpha, beta and
   options), by default the bundled engine's (:data:`BUNDLED`), see :func:`resolve_engine`;
3. the TOML file;
4. the environment: ``COMPANION_<SECTION>_<KEY>`` for every scalar key of ``[origin]``,
   ``[record]``, ``[engine]``, ``[mavlink]``, ``[service]``, ``[logging]`` and
   ``[status_page]`` (``COMPANION_MAVLINK_CONNECTION=udpout:127.0.0.1:14550``,
   ``COMPANION_STATUS_PAGE_PORT=8091``; lists comma-separated; tables and
   the per-source ``[sources.NAME]`` tables cannot be set this way);
5. command-line options (``overrides`` by section).

An ``[engine]`` key that differs from the calibration file's value wins, and says so: a logged
warning and a line in :attr:`ResolvedEngine.notes` (shown in the service status), never silently.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import logging
import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from calib.blend import FusionOptions, FusionParams
from companion.fusion.names import ESTIMATORS
from companion.mavlink.config import MavlinkConfig
from drivers.clock import ClockConfig
from drivers.codecs.registry import codec_info, parse_codec_options, prepare_codec_options
from drivers.errors import ConfigError, SessionError
from drivers.frontend import LEVER_ARM_KEYS, lever_arm_of
from drivers.geodesy import GeoPoint
from drivers.options import check_field, opt, parse_table, parse_text, scalar_fields
from drivers.source import NAME_RE, SourceSpec
from drivers.transports.registry import parse_transport

log = logging.getLogger(__name__)

CONFIG_VERSION = 1
SECTIONS = (
    "version",
    "origin",
    "sources",
    "record",
    "engine",
    "mavlink",
    "service",
    "logging",
    "status_page",
)
_SOURCE_KEYS = ("codec", "codec_options", "transport", "clock", "latency_s", "extra", "enabled")
#: The model name that needs no model file.
DEAD_RECKONING = "dead_reckoning"
#: ``engine.model`` / ``engine.fusion`` = ``"bundled"`` (their default): the bundled engine's.
BUNDLED_CHOICE = "bundled"
#: ``engine.fusion = "none"``: no calibration file at all (the engine runs on the
#: :class:`~calib.blend.FusionParams` / :class:`~calib.blend.FusionOptions` defaults and the
#: ``[engine]`` keys; alpha = 1 there is pure dead reckoning).
NO_CALIBRATION = "none"
DATA_DIR = Path(__file__).resolve().parent / "data"


@dataclass(frozen=True)
class BundledEngine:
    """The engine shipped with the package, which every command runs unless a config or the
    command line names another: ``estimator`` (one of
    :data:`~companion.fusion.protocol.ESTIMATORS`), ``model`` (:data:`DEAD_RECKONING` or a
    model file in ``companion/data/``), ``calibration`` (the fusion estimator's calibration file, from
    ``companion calibrate``), ``ekf`` and ``smoother`` (the EKF's and the fixed-lag
    smoother's parameter files, used when that estimator is chosen)."""

    estimator: str
    model: str
    calibration: Path
    ekf: Path
    smoother: Path

    @property
    def name(self) -> str:
        model = self.model if self.model == DEAD_RECKONING else Path(self.model).name
        return f"{self.estimator}: {model} + {self.parameter_file.name}"

    @property
    def parameter_file(self) -> Path:
        """The file that calibrates the bundled estimator."""
        return {"fusion": self.calibration, "ekf": self.ekf, "fixed_lag": self.smoother}[
            self.estimator
        ]


#: THE default engine, chosen here and nowhere else (``companion run``, ``replay --mavlink``,
#: ``demo`` and the example config all follow it): dead reckoning + our adaptive, gated fusion
#: weight, fitted with ``companion calibrate`` on the simulator's paper preset; its calibration
#: file also carries the reported-variance scale (``output_var_scale``) fitted on the
#: calibration's held-out folds (``bench/fit_output_scale.py``); ``companion/data/README.md``
#: says how each was fitted. To ship a better engine, put its files in ``companion/data/`` and
#: change this line.
BUNDLED = BundledEngine(
    estimator="fusion",
    model=DEAD_RECKONING,
    calibration=DATA_DIR / "default_fusion.json",
    ekf=DATA_DIR / "default_ekf.json",
    smoother=DATA_DIR / "default_fixed_lag.json",
)
#: The bundled calibration file (kept as a name of its own for callers that need the file).
BUNDLED_CALIBRATION = BUNDLED.calibration


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class OriginConfig:
    """``[origin]``: the local frame's origin (else the first geodetic fix)."""

    latitude_deg: float = opt(lo=-90.0, hi=90.0)
    longitude_deg: float = opt(lo=-180.0, hi=180.0)
    altitude_m: float = opt(0.0, lo=-12_000.0, hi=10_000.0)

    def point(self) -> GeoPoint:
        return GeoPoint(self.latitude_deg, self.longitude_deg, self.altitude_m)


@dataclass(frozen=True)
class RecordConfig:
    """``[record]``: field recording (``companion record``)."""

    max_file_mib: float = opt(64.0, lo=0.0, lo_open=True)
    flush_interval_s: float = opt(1.0, lo=0.0, lo_open=True, hi=1.0)


@dataclass(frozen=True)
class EngineConfig:
    """``[engine]``: which online estimator, model and fusion the service runs.

    ``estimator``: ``"fusion"`` (the propagation model's increments blended with the fixes:
    Algorithm 1 and our options), ``"ekf"`` (the error-state EKF, fixes at their time of
    validity), ``"fixed_lag"`` (the GTSAM fixed-lag smoother over the model's increments), or
    ``"bundled"`` (default): the bundled engine's (:data:`BUNDLED`). ``ekf_params`` /
    ``smoother_params``: the EKF's / the smoother's parameter file (``"bundled"``: the bundled
    one). ``model``: ``"dead_reckoning"`` or a model file, ``"bundled"`` (default): the bundled
    engine's (:data:`BUNDLED`); ``fusion``: a calibration file (from ``companion calibrate``),
    ``"bundled"`` (default): the bundled calibration, ``"none"``: no calibration file; ``alpha``/``beta`` and ``options``
    (any :class:`~calib.blend.FusionOptions` key, written flat in ``[engine]``) are the values
    given explicitly, which win over the calibration file (:func:`resolve_engine`).
    ``dvl_hold_s`` unset: the DVL's measured rate decides how long a sample is held (2.5 median
    intervals, at least 1 s). ``correction_tau_s``: time constant (s) with which a fix's
    correction is spread over the following outputs (0: sent at once);
    ``reset_jump_m``: a pending correction larger than this is sent at once as a deliberate
    jump (reset_counter bumped) instead (:mod:`companion.service.continuity`). The factor on
    the estimator's reported covariance is the fusion option ``output_var_scale`` (the
    calibration's, overridable in ``[engine]`` like any option).
    """

    estimator: str = opt(BUNDLED_CHOICE, choices=(BUNDLED_CHOICE, *ESTIMATORS))
    model: str = BUNDLED_CHOICE
    fusion: str = BUNDLED_CHOICE
    ekf_params: str = BUNDLED_CHOICE
    smoother_params: str = BUNDLED_CHOICE
    alpha: float | None = opt(None, lo=0.0, hi=1.0)
    beta: float | None = opt(None, lo=0.0, hi=1.0)
    options: Mapping[str, Any] = field(default_factory=dict)
    dvl_hold_s: float | None = opt(None, lo=0.0, lo_open=True)
    max_sigma_m: float = opt(50.0, lo=0.0, lo_open=True)
    correction_tau_s: float = opt(1.0, lo=0.0, hi=60.0)
    reset_jump_m: float = opt(5.0, lo=0.0, lo_open=True)


@dataclass(frozen=True)
class ServiceConfig:
    """``[service]``: status output, per-source staleness limits (seconds), and the share of
    rejected inputs (of a source's last 200) at which its health turns ``degraded``."""

    status_interval_s: float = opt(1.0, lo=0.0, lo_open=True)
    status_file: str | None = None
    stale_after_s: Mapping[str, float] = opt(lo=0.0, lo_open=True, default_factory=dict)
    degraded_reject_share: float = opt(0.05, lo=0.0, lo_open=True, hi=1.0)


@dataclass(frozen=True)
class LoggingConfig:
    """``[logging]``: field logging while running (raw session + tlog + estimates)."""

    enabled: bool = True
    dir: str = "logs"
    max_file_mib: float = opt(64.0, lo=0.0, lo_open=True)
    min_free_mib: float = opt(200.0, lo=0.0)


#: A DNS name as a ``Host`` header carries it (letters, digits, '-', '_', dots; no port).
_HOST_NAME_RE = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9_]([A-Za-z0-9_-]*[A-Za-z0-9_])?"
                           r"(\.[A-Za-z0-9_]([A-Za-z0-9_-]*[A-Za-z0-9_])?)*\.?$")  # fmt: skip


@dataclass(frozen=True)
class StatusPageConfig:
    """``[status_page]``: the live status page ``companion run`` serves over HTTP.

    ``bind``: an IP address (``127.0.0.1``, the default, reaches only this host; ``0.0.0.0``
    every interface). ``port``: TCP port; ``0`` picks a free one (the URL is logged and in the
    status file). ``interval_s``: how often the page's data is refreshed (server-sent events).
    ``track_points``: how many points of the estimated track are kept (older points are
    thinned, so memory stays bounded and the whole dive stays on the plot); ``fix_points``:
    the same for the absolute fixes of each source (USBL, sonar, reference); ``max_clients``:
    how many pages may follow the live stream at once.

    Against hostile clients: ``header_timeout_s``: the whole request (line and headers) must
    arrive within this many seconds of the connection (a client that trickles its headers is
    dropped); ``max_per_address``: connections at once from one IP address (more are
    refused, or take the place of one of its connections still slow to send its request);
    ``allowed_hosts``: more names the page may be reached by (the ``Host`` header; an IP
    address, ``localhost`` and this machine's name are always allowed, ``"*"``: any name),
    anything else gets 421, so that a foreign site cannot read the page by DNS rebinding.
    """

    enabled: bool = True
    bind: str = "127.0.0.1"
    port: int = opt(8090, lo=0, hi=65535)
    interval_s: float = opt(0.5, lo=0.05, hi=60.0)
    track_points: int = opt(1000, lo=10, hi=100_000)
    fix_points: int = opt(300, lo=10, hi=100_000)
    max_clients: int = opt(8, lo=1, hi=256)
    header_timeout_s: float = opt(5.0, lo=0.05, hi=60.0)
    max_per_address: int = opt(16, lo=1, hi=1024)
    allowed_hosts: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        try:
            ipaddress.ip_address(self.bind)
        except ValueError:
            raise ConfigError(
                f"status_page.bind: must be an IP address (127.0.0.1: this host only; 0.0.0.0: "
                f"every interface), got {self.bind!r}"
            ) from None
        for i, name in enumerate(self.allowed_hosts):
            if name != "*" and not _HOST_NAME_RE.match(name):
                raise ConfigError(
                    f"status_page.allowed_hosts[{i}]: must be a host name without a port "
                    f'(vehicle.example.org) or "*" (any name), got {name!r}'
                )


@dataclass(frozen=True)
class Config:
    """The whole validated configuration."""

    path: str
    sources: Mapping[str, SourceSpec]
    origin: GeoPoint | None = None
    record: RecordConfig = RecordConfig()
    engine: EngineConfig = EngineConfig()
    mavlink: MavlinkConfig | None = None
    service: ServiceConfig = ServiceConfig()
    logging: LoggingConfig = LoggingConfig()
    status_page: StatusPageConfig = StatusPageConfig()

    def error(self, err: ConfigError | str) -> ConfigError:
        """A problem found after loading (a log directory that cannot be made, a port in use)
        as a ConfigError located like the loader's: ``FILE:LINE: key: message`` when the
        message starts with a dotted key of this file."""
        msg = str(err)
        if msg.startswith(f"{self.path}:"):
            return ConfigError(msg)
        try:
            text = Path(self.path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError):
            text = ""
        return _Located(self.path, text).error(msg)


# --------------------------------------------------------------------------------------------
# Engine precedence
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ResolvedEngine:
    """What the engine runs, resolved: estimator, model, weights, options, where they came
    from.

    ``estimator``: one of :data:`~companion.fusion.protocol.ESTIMATORS`; ``ekf_params`` /
    ``smoother_params``: the parameter files of the EKF and of the fixed-lag smoother (loaded
    when that estimator runs). ``method``: the calibration's method
    (``algorithm1``/``adaptive``), or ``"config"`` when no calibration file is used.
    ``notes``: one line naming what differs from the bundled engine (when anything does),
    then every ``[engine]`` value that overrode the file's. ``default``: exactly the bundled
    engine (:data:`BUNDLED`), nothing overridden.
    """

    model: str
    params: FusionParams
    options: FusionOptions
    calibration: str | None
    method: str
    notes: tuple[str, ...] = ()
    default: bool = False
    estimator: str = "fusion"
    ekf_params: str = str(BUNDLED.ekf)
    smoother_params: str = str(BUNDLED.smoother)

    @property
    def name(self) -> str:
        """What runs, in words: ``estimator: model + its parameter file``
        (``fusion: dead_reckoning + default_fusion.json``; the EKF with dead reckoning
        propagates the DVL itself: ``ekf: default_ekf.json``, a hybrid EKF
        ``ekf: model.npz + default_ekf.json``)."""
        model = self.model if self.model == DEAD_RECKONING else Path(self.model).name
        if self.estimator == "ekf":
            if self.model == DEAD_RECKONING:
                return f"ekf: {Path(self.ekf_params).name}"
            return f"ekf: {model} + {Path(self.ekf_params).name}"
        if self.estimator == "fixed_lag":
            return f"fixed_lag: {model} + {Path(self.smoother_params).name}"
        cal = Path(self.calibration).name if self.calibration else "no calibration"
        return f"fusion: {model} + {cal}"

    @property
    def weight(self) -> str:
        """How fixes are weighted: ``adaptive`` (per step, from the variances) or ``alpha X``
        for the fusion estimator; the EKF's gain or the smoother's factors for the others."""
        if self.estimator == "ekf":
            return "EKF gain"
        if self.estimator == "fixed_lag":
            return "fixed-lag factors"
        if self.options.adaptive_alpha:
            return "adaptive"
        return f"alpha {self.params.alpha:g}" + (
            " (fixes unused)" if self.params.alpha == 1 else ""
        )


def _same_file(a: str | Path, b: str | Path) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False


def resolve_engine(cfg: EngineConfig) -> ResolvedEngine:
    """Apply the precedence of the module docstring to the engine settings.

    The base is the bundled engine (:data:`BUNDLED`): its model and its calibration file, unless
    ``engine.model`` / ``engine.fusion`` name others (``fusion = "none"``: no calibration file).
    Anything that makes the engine differ from the bundled one is said in one note (logged as a
    warning and shown in the status), so a non-default engine is never silent.

    Raises ConfigError for a missing or malformed calibration file, or options that do not
    combine (a FusionOptions rule).
    """
    from calib.calibration import load_calibration

    model = BUNDLED.model if cfg.model == BUNDLED_CHOICE else cfg.model
    estimator = BUNDLED.estimator if cfg.estimator == BUNDLED_CHOICE else cfg.estimator
    ekf_params = str(BUNDLED.ekf) if cfg.ekf_params == BUNDLED_CHOICE else cfg.ekf_params
    smoother_params = (
        str(BUNDLED.smoother) if cfg.smoother_params == BUNDLED_CHOICE else cfg.smoother_params
    )
    for key, path in (("ekf_params", ekf_params), ("smoother_params", smoother_params)):
        needed = {"ekf_params": "ekf", "smoother_params": "fixed_lag"}[key]
        if estimator == needed and not Path(path).is_file():
            raise ConfigError(f"engine.{key}: no parameter file {path}")
    if cfg.fusion == BUNDLED_CHOICE:
        fusion: str | None = str(BUNDLED.calibration)
    elif cfg.fusion == NO_CALIBRATION:
        fusion = None
    else:
        fusion = cfg.fusion
    params = FusionParams()
    base = FusionOptions()
    method = "config"
    notes: list[str] = []
    if fusion is not None:
        if not Path(fusion).is_file():
            raise ConfigError(f"engine.fusion: no calibration file {fusion}")
        cal = load_calibration(fusion)
        params, base, method = cal.params, cal.options, cal.method
    given = {"alpha": cfg.alpha, "beta": cfg.beta}
    weights = {"alpha": params.alpha, "beta": params.beta}
    overridden: list[str] = []
    for key, value in given.items():
        if value is None:
            continue
        if fusion is not None and value != weights[key]:
            notes.append(
                f"engine.{key} = {value:g} overrides {weights[key]:g} of {Path(fusion).name}"
            )
            overridden.append(key)
        weights[key] = value
    changes: dict[str, Any] = {}
    for key, value in cfg.options.items():
        before = getattr(base, key)
        if fusion is not None and value != before:
            notes.append(f"engine.{key} = {value!r} overrides {before!r} of {Path(fusion).name}")
            overridden.append(key)
        changes[key] = value
    try:
        options = dataclasses.replace(base, **changes)
        params = FusionParams(weights["alpha"], weights["beta"])
    except ConfigError as e:
        raise ConfigError(f"engine: {e}") from None
    if estimator != "fusion" and (cfg.options or cfg.alpha is not None or cfg.beta is not None):
        unused = [*(k for k in ("alpha", "beta") if given[k] is not None), *cfg.options]
        notes.append(
            f"{', '.join('engine.' + k for k in unused)} apply to the fusion estimator only: "
            f"the {estimator} estimator does not use them"
        )
    if (
        estimator == "fusion"
        and model != BUNDLED.model
        and fusion is not None
        and _same_file(fusion, BUNDLED.calibration)
    ):
        notes.append(
            f"engine.model {Path(model).name if model != DEAD_RECKONING else model} runs with "
            f"the bundled calibration, fitted for {BUNDLED.model}: calibrate it "
            "(companion calibrate --model ...) and give engine.fusion"
        )
    if options.adaptive_alpha and cfg.alpha is not None:
        notes.append(
            f"engine.alpha = {cfg.alpha:g} is not used: the weight is adaptive "
            "(set adaptive_alpha = false for a fixed alpha)"
        )
    differs: list[str] = []
    if estimator != BUNDLED.estimator:
        differs.append(f"estimator {estimator}")
    if estimator == "ekf" and not _same_file(ekf_params, BUNDLED.ekf):
        differs.append(f"EKF parameters {Path(ekf_params).name}")
    if estimator == "fixed_lag" and not _same_file(smoother_params, BUNDLED.smoother):
        differs.append(f"smoother parameters {Path(smoother_params).name}")
    if model != BUNDLED.model:
        differs.append(f"model {model if model == DEAD_RECKONING else Path(model).name}")
    if fusion is None:
        differs.append("no calibration file (engine.fusion = none)")
    elif not _same_file(fusion, BUNDLED.calibration):
        differs.append(f"calibration {Path(fusion).name}")
    if fusion is None:
        explicit = {**{k: v for k, v in given.items() if v is not None}, **cfg.options}
        differs.extend(f"engine.{k} = {v!r}" for k, v in explicit.items())
    elif overridden:
        differs.append(f"{', '.join('engine.' + k for k in overridden)} overridden")
    setup = ResolvedEngine(
        model,
        params,
        options,
        fusion,
        method,
        estimator=estimator,
        ekf_params=ekf_params,
        smoother_params=smoother_params,
    )
    if differs:
        notes.insert(
            0,
            f"engine: not the bundled default ({BUNDLED.name}): {'; '.join(differs)}; "
            f"runs {setup.name}, weight {setup.weight}",
        )
    for note in notes:
        log.warning("%s", note)
    return dataclasses.replace(setup, notes=tuple(notes), default=not differs)


def engine_file_error(cfg: EngineConfig, err: Exception) -> ConfigError:
    """A problem with one of the engine's files (a calibration that is not JSON, a model file
    that is not one, found when the engine loads) as a ConfigError that starts with the
    ``[engine]`` key naming that file (``engine.fusion: /x/cal.json: not JSON``), so that
    :meth:`Config.error` can give its line; ``engine:`` when no key names it (a bundled
    file)."""
    msg = str(err)
    if _KEY_AT_START.match(msg) and msg.startswith("engine"):
        return ConfigError(msg)
    for key in ("model", "fusion", "ekf_params", "smoother_params"):
        value = getattr(cfg, key)
        if value not in (BUNDLED_CHOICE, NO_CALIBRATION, DEAD_RECKONING) and value in msg:
            return ConfigError(f"engine.{key}: {msg}")
    return ConfigError(f"engine: {msg}")


# --------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------
def line_of(text: str, dotted: str) -> int | None:
    """Best-effort line number of ``a.b.key`` in a TOML text (for error messages).

    Under the nearest ``[a.b]`` header, the line of ``key``; for a key that is not there (a
    required one, missing), the line of its parent key (``transport = {...}`` for
    ``sources.x.transport.type``), else the header's own line."""
    parts = [re.sub(r"\[\d+\]$", "", part) for part in dotted.split(".")]
    key = parts[-1]
    lines = text.splitlines()
    for depth in range(len(parts) - 1, 0, -1):
        section = ".".join(parts[:depth])
        hdr = re.compile(r"^\s*\[\s*" + re.escape(section) + r"\s*\]\s*(#.*)?$")
        start = next((i + 1 for i, ln in enumerate(lines) if hdr.match(ln)), None)
        if start is None:
            continue
        end = next(
            (i for i in range(start, len(lines)) if lines[i].lstrip().startswith("[")), len(lines)
        )
        for name in reversed(parts[depth:]):  # the key, then its parents under this header
            pat = re.compile(
                r"^\s*" + re.escape(name) + r"\s*=|[{,]\s*" + re.escape(name) + r"\s*="
            )
            for i in range(start, end):
                if pat.search(lines[i]):
                    return i + 1
        return start
    for i, ln in enumerate(lines):
        if re.search(r"(?<![\w.])" + re.escape(key) + r"\s*=", ln):
            return i + 1
    for i, ln in enumerate(lines):
        if re.search(r"\b" + re.escape(key) + r"\b", ln):
            return i + 1
    return None


_KEY_AT_START = re.compile(r"^([A-Za-z_][A-Za-z0-9_.\[\]-]*): ")


class _Located:
    """Turns a ConfigError that starts with a dotted key into ``FILE:LINE: key: message``."""

    def __init__(self, path: str, text: str) -> None:
        self.path = path
        self.text = text

    def error(self, e: ConfigError | str) -> ConfigError:
        """``FILE:LINE: message``: the line of the message's key, else line 1 (a key that is
        missing from the file, a problem of the file as a whole)."""
        msg = str(e)
        m = _KEY_AT_START.match(msg)
        ln = (line_of(self.text, m.group(1)) if m else None) or 1
        return ConfigError(f"{self.path}:{ln}: {msg}")


def _toml_error_line(e: tomllib.TOMLDecodeError, text: str) -> int:
    """The line tomllib's message names (``(at line 3, column 5)``; at the end of the
    document: the last line)."""
    m = re.search(r"\(at line (\d+), column \d+\)", str(e))
    return int(m.group(1)) if m else max(1, len(text.splitlines()))


def _deepest_line(text: str) -> int:
    """The line with the most opening brackets (where TOML nested too deeply for the
    parser)."""
    counts = [ln.count("[") + ln.count("{") for ln in text.splitlines()] or [0]
    return counts.index(max(counts)) + 1


def _env_for(section: str, classes: tuple[type, ...], env: Mapping[str, str]) -> dict[str, Any]:
    """``COMPANION_<SECTION>_<KEY>`` values of one section, parsed by the field's type."""
    fields: dict[str, Any] = {}
    owner: dict[str, type] = {}
    for cls in classes:
        for k, tp in scalar_fields(cls).items():
            fields[k] = tp
            owner.setdefault(k, cls)
    prefix = f"COMPANION_{section.upper()}_"
    out: dict[str, Any] = {}
    for var, text in env.items():
        if not var.startswith(prefix):
            continue
        key = var[len(prefix) :].lower()
        if key not in fields:
            raise ConfigError(
                f"environment: {var}: unknown setting; known: "
                + ", ".join(f"{prefix}{k.upper()}" for k in sorted(fields))
            )
        value = parse_text(f"environment: {var}", text, fields[key])
        # Its range and choices, checked here so that the error names the variable.
        out[key] = check_field(owner[key], key, value, f"environment: {var}")
    return out


def _merged(
    section: str,
    table: Mapping[str, Any],
    classes: tuple[type, ...],
    env: Mapping[str, str],
    overrides: Mapping[str, Mapping[str, Any]],
) -> dict[str, Any]:
    """The section's table from the file, then the environment, then the command line."""
    out = dict(table)
    out.update(_env_for(section, classes, env))
    out.update(overrides.get(section, {}))
    return out


def engine_and_mavlink_without_file(
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    *,
    env: Mapping[str, str] | None = None,
) -> tuple[EngineConfig, MavlinkConfig | None]:
    """``[engine]`` and ``[mavlink]`` for a command run without a config file (``replay``,
    ``demo``): the defaults, then the environment, then the command line, the same precedence
    ``run`` applies to its file. ``[mavlink]`` is None unless the environment or ``overrides``
    set one of its keys. Raises ConfigError naming the variable or key that is wrong."""
    env = os.environ if env is None else env
    over = overrides or {}
    engine = _engine(_merged("engine", {}, (EngineConfig, FusionOptions), env, over), Path.cwd())
    mav_t = _merged("mavlink", {}, (MavlinkConfig,), env, over)
    return engine, (MavlinkConfig.from_mapping(mav_t) if mav_t else None)


def _path_relative_to(base: Path, value: str) -> str:
    return value if Path(value).is_absolute() else str((base / value).resolve())


def _source(name: str, table: Any, base: Path) -> SourceSpec | None:
    prefix = f"sources.{name}"
    if not isinstance(table, Mapping):
        raise ConfigError(f"{prefix}: must be a table")
    if not NAME_RE.match(name):
        raise ConfigError(f"{prefix}: source names use letters, digits, '_' or '-'")
    for k in table:
        if k not in _SOURCE_KEYS:
            raise ConfigError(f"{prefix}.{k}: unknown key; known here: {', '.join(_SOURCE_KEYS)}")
    enabled = table.get("enabled", True)
    if not isinstance(enabled, bool):
        raise ConfigError(f"{prefix}.enabled: must be true or false")
    if not enabled:
        return None
    codec = table.get("codec")
    if not isinstance(codec, str):
        raise ConfigError(f"{prefix}.codec: is required (a codec name)")
    try:
        info = codec_info(codec)
    except ConfigError as e:
        raise ConfigError(f"{prefix}.codec: {e}") from None
    for key in ("codec_options", "transport", "clock", "extra"):
        if not isinstance(table.get(key, {}), Mapping):
            raise ConfigError(f"{prefix}.{key}: must be a table")
    transport = dict(table.get("transport", {}))
    if not transport:
        raise ConfigError(f"{prefix}.transport: is required")
    parse_transport(info.kind, transport, f"{prefix}.transport")
    codec_options = dict(table.get("codec_options", {}))
    if isinstance(codec_options.get("dbc"), str):
        codec_options["dbc"] = _path_relative_to(base, codec_options["dbc"])
    # Parsed once, here, into the codec's Options (errors name the option's key and line);
    # what they name outside the file (a DBC and its mapped signals) is read now too.
    options = parse_codec_options(codec, codec_options, f"{prefix}.codec_options")
    try:
        prepare_codec_options(options)
    except ConfigError as e:
        raise ConfigError(f"{prefix}.codec_options: {e}") from None
    clock = dict(table.get("clock", {}))
    parse_table(ClockConfig, clock, f"{prefix}.clock")
    latency = table.get("latency_s", 0.0)
    if (
        isinstance(latency, bool)
        or not isinstance(latency, int | float)
        or not 0 <= float(latency) < math.inf
    ):
        raise ConfigError(f"{prefix}.latency_s: must be a finite number >= 0, got {latency!r}")
    extra = dict(table.get("extra", {}))
    try:
        lever_arm_of(name, extra)
    except ConfigError as e:
        key = next(k for k in LEVER_ARM_KEYS if k in extra)
        raise ConfigError(f"{prefix}.extra.{key}: {str(e).split(': ', 1)[-1]}") from None
    if "sonar_fix" in extra:
        from drivers.sonar import SonarFixConfig

        parse_table(SonarFixConfig, extra["sonar_fix"], f"{prefix}.extra.sonar_fix")
    try:
        return SourceSpec(
            kind=info.kind,
            codec=codec,
            codec_options=codec_options,
            transport=transport,
            clock=clock,
            latency_s=float(latency),
            extra=extra,
            parsed_options=options,
        )
    except SessionError as e:
        raise ConfigError(f"{prefix}: {e}") from None


def _engine(t: Mapping[str, Any], base: Path) -> EngineConfig:
    option_keys = {f.name for f in dataclasses.fields(FusionOptions)}
    plain = {k: v for k, v in t.items() if k not in option_keys}
    given = {k: v for k, v in t.items() if k in option_keys}
    if "options" in plain:
        raise ConfigError("engine.options: write the fusion options flat in [engine]")
    cfg = parse_table(EngineConfig, plain, "engine")
    checked = parse_table(FusionOptions, given, "engine")  # types and each option's rule
    options = {k: getattr(checked, k) for k in given}
    model = cfg.model
    if model not in (BUNDLED_CHOICE, DEAD_RECKONING):
        model = _path_relative_to(base, model)
    fusion = cfg.fusion
    if fusion not in (BUNDLED_CHOICE, NO_CALIBRATION):
        fusion = _path_relative_to(base, fusion)

    def file_of(v: str) -> str:
        return v if v == BUNDLED_CHOICE else _path_relative_to(base, v)

    return dataclasses.replace(
        cfg,
        model=model,
        fusion=fusion,
        options=options,
        ekf_params=file_of(cfg.ekf_params),
        smoother_params=file_of(cfg.smoother_params),
    )


def load_config(
    path: str | Path,
    *,
    env: Mapping[str, str] | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> Config:
    """Load and validate a TOML config. ``overrides`` are command-line values by section.

    Raises ConfigError naming the file, the line and the key for anything wrong.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read config: {e.strerror or e}") from None
    try:  # newlines as read_text reads them (CR LF and CR: LF)
        text = raw.decode("utf-8").replace("\r\n", "\n").replace("\r", "\n")
    except UnicodeDecodeError as e:
        ln = raw[: e.start].count(b"\n") + 1
        raise ConfigError(f"{p}:{ln}: cannot read config: not UTF-8 ({e.reason})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}:{_toml_error_line(e, text)}: not valid TOML: {e}") from None
    except RecursionError:
        ln = _deepest_line(text)
        raise ConfigError(f"{p}:{ln}: not valid TOML: nested too deeply") from None
    except ValueError as e:  # an integer past Python's 4300-digit conversion limit
        m = re.search(r"\d{4300,}", text)
        ln = text[: m.start()].count("\n") + 1 if m else 1
        del e  # its text quotes Python's limit; the line and the rule are what helps
        raise ConfigError(
            f"{p}:{ln}: not a usable number: an integer of over 4300 digits"
        ) from None
    loc = _Located(str(p), text)
    try:
        return _load(p, data, os.environ if env is None else env, overrides or {})
    except ConfigError as e:
        if str(e).startswith(("environment:", f"{p}:")):
            raise
        raise loc.error(e) from None


def _load(
    p: Path,
    data: Mapping[str, Any],
    env: Mapping[str, str],
    overrides: Mapping[str, Mapping[str, Any]],
) -> Config:
    for k in data:
        if k not in SECTIONS:
            raise ConfigError(f"{k}: unknown key; known here: {', '.join(SECTIONS)}")
    if data.get("version") != CONFIG_VERSION:
        raise ConfigError(
            f"version: must be {CONFIG_VERSION} (this software's config version), "
            f"got {data.get('version')!r}"
        )
    for section in SECTIONS[1:]:
        if section in data and not isinstance(data[section], Mapping):
            raise ConfigError(f"{section}: must be a table")
    base = p.parent

    origin = None
    origin_t = _merged("origin", data.get("origin", {}), (OriginConfig,), env, overrides)
    if origin_t:
        origin = parse_table(OriginConfig, origin_t, "origin").point()

    src_tables = data.get("sources", {})
    if not src_tables:
        raise ConfigError("sources: at least one [sources.NAME] table is required")
    sources: dict[str, SourceSpec] = {}
    for name, st in src_tables.items():
        spec = _source(name, st, base)
        if spec is not None:
            sources[name] = spec
    if not sources:
        raise ConfigError("sources: every source is disabled")

    record = parse_table(
        RecordConfig, _merged("record", data.get("record", {}), (RecordConfig,), env, overrides),
        "record",
    )  # fmt: skip
    engine_t = _merged(
        "engine", data.get("engine", {}), (EngineConfig, FusionOptions), env, overrides
    )
    engine = _engine(engine_t, base)
    mavlink = None
    if "mavlink" in data or overrides.get("mavlink"):
        mav_t = _merged("mavlink", data.get("mavlink", {}), (MavlinkConfig,), env, overrides)
        mavlink = MavlinkConfig.from_mapping(mav_t)
    service = parse_table(
        ServiceConfig, _merged("service", data.get("service", {}), (ServiceConfig,), env, overrides),
        "service",
    )  # fmt: skip
    for name in service.stale_after_s:
        if name not in sources:
            raise ConfigError(f"service.stale_after_s.{name}: no source named {name!r}")
    logging_cfg = parse_table(
        LoggingConfig, _merged("logging", data.get("logging", {}), (LoggingConfig,), env, overrides),
        "logging",
    )  # fmt: skip
    logging_cfg = dataclasses.replace(logging_cfg, dir=_path_relative_to(base, logging_cfg.dir))
    if service.status_file:  # relative to the config file, as every other path in it
        service = dataclasses.replace(
            service, status_file=_path_relative_to(base, service.status_file)
        )
    page_t = _merged(
        "status_page", data.get("status_page", {}), (StatusPageConfig,), env, overrides
    )
    status_page = parse_table(StatusPageConfig, page_t, "status_page")
    return Config(
        path=str(p),
        sources=sources,
        origin=origin,
        record=record,
        engine=engine,
        mavlink=mavlink,
        service=service,
        logging=logging_cfg,
        status_page=status_page,
    )
