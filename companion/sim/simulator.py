"""One simulated run, in memory: configuration in, exact motion and every sensor's output out.

:func:`simulate` draws everything from one seed (:mod:`companion.sim.rng`), in this order:
plan, current, waves, seabed, vehicle, then each sensor from its own stream, so the same
:class:`SimConfig` always gives the same :class:`SimResult` (and byte-identical sessions).
:mod:`companion.sim.session_out` writes a result as a session directory.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.sim.environment import CurrentConfig, Seabed, SeabedConfig, current_series
from companion.sim.rng import Streams
from companion.sim.scenarios import SCENARIOS, Plan, make_plan
from companion.sim.sensors import (
    DepthConfig,
    DepthSamples,
    DvlConfig,
    DvlSamples,
    InsConfig,
    InsSamples,
    RtkConfig,
    RtkSamples,
    UsblConfig,
    UsblSamples,
    simulate_depth,
    simulate_dvl,
    simulate_ins,
    simulate_rtk,
    simulate_usbl,
)
from companion.sim.sonar import Landmark, SonarConfig, SonarSamples, place_landmark, simulate_sonar
from companion.sim.timing import HostConfig, TimeBase, WireConfig
from companion.sim.vehicle import Trajectory, VehicleConfig, simulate_trajectory
from companion.sim.waves import WaveConfig, WaveField
from drivers.errors import ConfigError

#: 2: the INS's residual hard iron is the vehicle's (fixed phase, small per-session jitter);
#: long DVL outages (``dvl.outage_per_h``).
SIMULATOR_VERSION = 2


@dataclass(frozen=True)
class SimConfig:
    """Everything that defines one simulated session (SI units; see docs/simulator.md)."""

    scenario: str = "s1"
    depth_m: float = 0.3
    duration_s: float = 180.0
    speed_mps: float = 1.0
    seed: int = 0
    created_utc: str = "2026-06-01T10:00:00Z"
    monotonic_anchor_s: float = 1000.0
    lead_in_s: float = 1.0
    origin_latitude_deg: float = 30.5
    origin_longitude_deg: float = 114.35
    origin_altitude_m: float = 21.3
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    waves: WaveConfig = field(default_factory=WaveConfig)
    current: CurrentConfig = field(default_factory=CurrentConfig)
    seabed: SeabedConfig = field(default_factory=SeabedConfig)
    ins: InsConfig = field(default_factory=InsConfig)
    dvl: DvlConfig = field(default_factory=DvlConfig)
    pressure: DepthConfig = field(default_factory=DepthConfig)
    usbl: UsblConfig = field(default_factory=UsblConfig)
    sonar: SonarConfig = field(default_factory=SonarConfig)
    rtk: RtkConfig = field(default_factory=RtkConfig)
    host: HostConfig = field(default_factory=HostConfig)
    wire: WireConfig = field(default_factory=WireConfig)

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ConfigError(
                f"simulate: unknown scenario {self.scenario!r}; known: {', '.join(SCENARIOS)}"
            )
        if not 0.05 <= self.depth_m <= 100.0:
            raise ConfigError(f"simulate: depth {self.depth_m} m outside 0.05..100 m")
        if not 1.0 <= self.duration_s <= 24 * 3600.0:
            raise ConfigError(f"simulate: duration {self.duration_s} s outside 1 s..24 h")
        if not 0.3 <= self.speed_mps <= 2.0:
            raise ConfigError(f"simulate: speed {self.speed_mps} m/s outside 0.3..2 m/s")
        if self.seed < 0:
            raise ConfigError(f"simulate: seed must be >= 0, got {self.seed}")
        if self.seabed.min_depth_m <= self.depth_m + 0.3:
            object.__setattr__(
                self, "seabed", dataclasses.replace(self.seabed, min_depth_m=self.depth_m + 0.5)
            )

    def to_json(self) -> dict[str, Any]:
        """The config as a JSON-ready dict (tuples as lists)."""
        return dataclasses.asdict(self)


def with_overrides(cfg: SimConfig, overrides: dict[str, Any]) -> SimConfig:
    """A copy of ``cfg`` with dotted keys replaced (``{"dvl.noise_rel": 0.01}``).

    The keys of one group are replaced together, so settings that are only valid together
    (``ins.rate_hz`` with the ``ins.baudrate`` that carries it) may be given in any order.
    Raises ConfigError naming an unknown key or the settings a group refuses.
    """
    tree: dict[str, Any] = {}
    for key, value in overrides.items():
        node = tree
        parts = key.split(".")
        for p in parts[:-1]:
            sub = node.setdefault(p, {})
            if not isinstance(sub, dict):
                raise ConfigError(f"simulate: setting {key!r}: {p!r} is a value, not a group")
            node = sub
        if isinstance(node.get(parts[-1]), dict):
            raise ConfigError(f"simulate: setting {key!r} is a group; name one of its fields")
        node[parts[-1]] = _Leaf(key, value)
    result: SimConfig = _apply(cfg, tree)
    return result


def _check_leaf(key: str, current: Any, value: Any, integer: bool) -> None:
    """A ``--set`` value of the setting's own type, finite: NaN, 1e400, true for a rate or a
    string for a number reached the simulator and ended in a traceback or a riddle."""

    def number(v: Any) -> bool:
        return isinstance(v, int | float) and not isinstance(v, bool)

    def check(v: Any, like: Any) -> None:
        if isinstance(like, bool):
            if not isinstance(v, bool):
                raise ConfigError(f"simulate: setting {key!r} must be true or false, got {v!r}")
        elif number(like) or (like is None and number(v)):
            if not number(v):
                raise ConfigError(f"simulate: setting {key!r} must be a number, got {v!r}")
            if integer and not isinstance(v, int):
                raise ConfigError(f"simulate: setting {key!r} must be an integer, got {v!r}")
            if not math.isfinite(float(v)):
                raise ConfigError(f"simulate: setting {key!r} must be finite, got {v!r}")
        elif isinstance(like, str) and not isinstance(v, str):
            raise ConfigError(f"simulate: setting {key!r} must be a string, got {v!r}")

    if isinstance(current, tuple):
        for i, v in enumerate(value):
            check(v, current[i] if i < len(current) else (current[0] if current else None))
    else:
        check(value, current)


@dataclass(frozen=True)
class _Leaf:
    key: str
    value: Any


def _apply(obj: Any, tree: dict[str, Any]) -> Any:
    names = {f.name for f in dataclasses.fields(obj)}
    changes: dict[str, Any] = {}
    keys: list[str] = []
    for name, sub in tree.items():
        key = sub.key if isinstance(sub, _Leaf) else f"{name}.*"
        if name not in names:
            raise ConfigError(
                f"simulate: unknown setting {key!r} (no {name!r} in {type(obj).__name__})"
            )
        current = getattr(obj, name)
        if isinstance(sub, _Leaf):
            if dataclasses.is_dataclass(current):
                raise ConfigError(f"simulate: setting {key!r} is a group; name one of its fields")
            value = tuple(sub.value) if isinstance(current, tuple) else sub.value
            _check_leaf(sub.key, current, value, typing.get_type_hints(type(obj)).get(name) is int)
            changes[name] = value
            keys.append(sub.key)
        else:
            if not dataclasses.is_dataclass(current):
                raise ConfigError(f"simulate: setting {key!r}: {name!r} has no fields")
            changes[name] = _apply(current, sub)
    try:
        return dataclasses.replace(obj, **changes)
    except (TypeError, ValueError) as e:
        which = ", ".join(repr(k) for k in keys) or type(obj).__name__
        raise ConfigError(f"simulate: setting {which}: {e}") from None


@dataclass(frozen=True)
class SimResult:
    """The exact run and every sensor's output (arrays; see the sensor modules)."""

    config: SimConfig
    plan: Plan
    timebase: TimeBase
    trajectory: Trajectory
    waves: WaveField
    seabed: Seabed
    current_direction_rad: float
    landmark: Landmark
    ins: InsSamples
    dvl: DvlSamples
    pressure: DepthSamples
    usbl: UsblSamples
    sonar: SonarSamples
    rtk: RtkSamples


def simulate(cfg: SimConfig) -> SimResult:
    """Run the simulation of ``cfg`` (deterministic in ``cfg.seed``)."""
    st = Streams(cfg.seed)
    try:
        plan = make_plan(cfg.scenario, st["scenario"], cfg.speed_mps, cfg.duration_s)
    except ValueError as e:
        raise ConfigError(f"simulate: {e}") from None
    dt = cfg.vehicle.dt_s
    n = round(cfg.duration_s / dt) + 1
    current, cur_dir = current_series(cfg.current, st["current"], n, dt)
    waves = WaveField(cfg.waves, st["waves"])
    seabed = Seabed(cfg.seabed, st["seabed"])
    traj = simulate_trajectory(
        plan,
        cfg.vehicle,
        depth_m=cfg.depth_m,
        duration_s=cfg.duration_s,
        current_ne_mps=current,
        waves=waves,
        rng=st["vehicle"],
    )
    host_rng = st["host"]
    skew_ppm = float(host_rng.normal(0.0, cfg.host.host_skew_ppm))
    host_start = cfg.monotonic_anchor_s + cfg.lead_in_s
    tb = TimeBase(cfg.created_utc, cfg.monotonic_anchor_s, host_start, skew_ppm)
    start_ne = np.zeros(2)
    landmark = place_landmark(
        cfg.sonar, plan, st["sonar"], cfg.speed_mps * cfg.duration_s, seabed, cfg.depth_m
    )
    return SimResult(
        config=cfg,
        plan=plan,
        timebase=tb,
        trajectory=traj,
        waves=waves,
        seabed=seabed,
        current_direction_rad=cur_dir,
        landmark=landmark,
        ins=simulate_ins(traj, cfg.ins, st["ins"], host_start),
        dvl=simulate_dvl(traj, cfg.dvl, st["dvl"], seabed, host_start, st["dvl_outage"]),
        pressure=simulate_depth(traj, cfg.pressure, st["depth"], host_start),
        usbl=simulate_usbl(traj, cfg.usbl, st["usbl"], tb, start_ne),
        sonar=simulate_sonar(
            traj, cfg.sonar, st["sonar"], seabed, landmark, waves.surface_rms_m(), host_start
        ),
        rtk=simulate_rtk(traj, cfg.rtk, st["rtk"], tb),
    )


def wrap_sod(sod: float) -> float:
    """UTC seconds of the day wrapped into [0, 86400)."""
    return math.fmod(sod, 86400.0) if sod >= 0 else math.fmod(sod, 86400.0) + 86400.0
