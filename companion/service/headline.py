"""What the status page's headline says: a pure rule (a status dict in, a level and reason out).

The headline is green (``ok``) only when positions are **sent and accepted**: the service runs,
the engine has a healthy estimate, the MAVLink link is up, the vehicle's EKF origin is
established, position messages went out recently with none skipped, and the vehicle's
``EKF_STATUS_REPORT`` says its EKF has a horizontal position (``position_accepted = "yes"``).
Anything else is amber (``warn``: degraded or not yet confirmed) or red (``bad``: the vehicle
gets no usable position), with the reason first. ``engine: ok`` and ``MAVLink: up`` alone are
not enough: with the origin ``failed`` every VISION_POSITION_ESTIMATE is skipped
(``no_vehicle_origin``) and the vehicle gets nothing.

The input is the service status (:meth:`companion.service.bridge.Bridge.status`, the status
file) or the page's snapshot, which adds ``mavlink.recent``: the ``sent`` and ``skipped``
counts of the last ``s`` seconds. Without ``recent`` the cumulative counts are judged.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

#: The MAVLink messages that carry a position to the vehicle (``sent`` is keyed by name).
POSITION_MESSAGES = ("VISION_POSITION_ESTIMATE", "GPS_INPUT")
#: The adapter outputs that carry a position (``skipped`` is keyed ``"<output>:<reason>"``).
POSITION_OUTPUTS = ("vision_position_estimate", "gps_input")
#: Skip keys that are no loss (a solution handed over twice is not sent twice).
_BENIGN_SKIPS = ("submit:",)
#: Source states that make the headline amber.
_BAD_SOURCE_STATES = ("stale", "rejecting", "degraded")


class Level(enum.Enum):
    """How the headline looks: green, amber, red."""

    OK = "ok"
    WARN = "warn"
    BAD = "bad"

    @property
    def label(self) -> str:
        """What people read (the page's statuspage.js shows the same words)."""
        return {"ok": "OK", "warn": "CHECK", "bad": "NOT OK"}[self.value]


_RANK = {Level.OK: 0, Level.WARN: 1, Level.BAD: 2}


@dataclass(frozen=True, slots=True)
class Headline:
    """The verdict: its ``level``, the ``reason`` shown (the first of the worst problems) and
    every problem found (``reasons``, worst first)."""

    level: Level
    reason: str
    reasons: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, Any]:
        """The snapshot's ``headline`` entry."""
        return {"level": self.level.value, "reason": self.reason, "reasons": list(self.reasons)}


def _positive(counts: Any) -> dict[str, int]:
    if not isinstance(counts, Mapping):
        return {}
    return {str(k): int(v) for k, v in counts.items() if isinstance(v, int | float) and v > 0}


def _skips_text(skips: Mapping[str, int]) -> str:
    top = sorted(skips.items(), key=lambda kv: -kv[1])[:2]
    return ", ".join(f"{k.split(':', 1)[0]} {n} ({k.split(':', 1)[-1]})" for k, n in top)


def _engine_problem(engine: Mapping[str, Any]) -> tuple[Level, str] | None:
    state = engine.get("state")
    if state == "ok":
        return None
    if state == "propagation_lost":
        return Level.BAD, "estimator lost (propagation_lost): no trustworthy position"
    if state == "rate_unsupported":
        why = engine.get("rate_error")
        return Level.BAD, "engine cannot run at this INS rate" + (f": {why}" if why else "")
    if state == "waiting_for_fix":
        return Level.WARN, "engine waiting for a first absolute fix"
    if state == "dvl_stale":
        return Level.WARN, "DVL stale: dead reckoning without velocity"
    if state == "no_recent_fix":
        return Level.WARN, "no recent absolute fix: uncertainty growing"
    return Level.WARN, f"engine {state or 'unknown'}"


def _mavlink_problems(
    m: Mapping[str, Any], engine: tuple[Level, str] | None
) -> list[tuple[Level, str]]:
    out: list[tuple[Level, str]] = []
    if not m.get("link_up"):
        out.append((Level.BAD, "MAVLink link down: no autopilot heartbeat"))
    origin = m.get("origin")
    if origin != "established":
        level = Level.BAD if origin == "failed" or m.get("link_up") is False else Level.WARN
        src = m.get("origin_source")
        out.append((level, f"vehicle EKF origin {origin}" + (f" ({src})" if src else "")))
    recent = m.get("recent")
    if isinstance(recent, Mapping):
        sent, skipped = _positive(recent.get("sent")), _positive(recent.get("skipped"))
        window = f" in the last {float(recent.get('s', 0.0)):.0f} s"
    else:
        sent, skipped = _positive(m.get("sent")), _positive(m.get("skipped"))
        window = " so far"
    skipped = {k: n for k, n in skipped.items() if not k.startswith(_BENIGN_SKIPS)}
    positions = sum(sent.get(name, 0) for name in POSITION_MESSAGES)
    pos_skips = {k: n for k, n in skipped.items() if k.split(":", 1)[0] in POSITION_OUTPUTS}
    if positions == 0:
        why = _skips_text(pos_skips or skipped)
        why = f"skipped {why}" if why else "" if engine is None else engine[1]
        out.append((Level.BAD, f"no position sent{window}" + (f": {why}" if why else "")))
    elif pos_skips:
        out.append((Level.WARN, f"positions skipped{window}: {_skips_text(pos_skips)}"))
    if positions and skipped and not pos_skips:
        out.append((Level.WARN, f"skipped{window}: {_skips_text(skipped)}"))
    if positions:
        accepted = m.get("position_accepted")
        flags = m.get("ekf_flags")
        shown = "" if not isinstance(flags, int) else f" (EKF_STATUS_REPORT flags 0x{flags:04x})"
        if accepted == "no":
            out.append((Level.BAD, f"vehicle EKF is not using our position{shown}"))
        elif accepted != "yes":
            why = "no recent EKF_STATUS_REPORT"
            out.append(
                (Level.WARN, f"sending; whether the vehicle's EKF uses it is unknown ({why})")
            )
    return out


def headline(status: Mapping[str, Any]) -> Headline:
    """The headline for one status dict (see the module doc); never raises on odd input."""
    if not status or status.get("starting"):
        return Headline(Level.WARN, "starting: no status yet", ("starting: no status yet",))
    problems: list[tuple[Level, str]] = []
    if status.get("stopped"):
        problems.append((Level.BAD, "service stopped"))
    engine = status.get("engine")
    eng = _engine_problem(engine if isinstance(engine, Mapping) else {})
    if eng is not None:
        problems.append(eng)
    m = status.get("mavlink")
    if isinstance(m, Mapping):
        problems.extend(_mavlink_problems(m, eng))
    else:
        problems.append((Level.WARN, "MAVLink not configured: no position goes to the vehicle"))
    sources = status.get("sources")
    if isinstance(sources, Mapping):
        for name, src in sources.items():
            state = src.get("state") if isinstance(src, Mapping) else None
            if state in _BAD_SOURCE_STATES:
                problems.append((Level.WARN, f"source {name} {state}"))
    if not problems:
        return Headline(Level.OK, "positions sent and used by the vehicle's EKF")
    problems.sort(key=lambda p: -_RANK[p[0]])  # stable: the order above within a level
    reasons = tuple(dict.fromkeys(text for _, text in problems))  # each reason once
    return Headline(problems[0][0], problems[0][1], reasons)
