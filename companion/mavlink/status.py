"""The MAVLink adapter's status: one frozen snapshot, built by
:meth:`~companion.mavlink.adapter.MavlinkAdapter.status` from its policy objects."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from companion.mavlink.autopilot import Acceptance, AutopilotState, StatusText
from companion.mavlink.config import Output
from companion.mavlink.latency import LatencyStats
from companion.mavlink.origin import OriginStatus
from companion.mavlink.statustext import StatusTextStats


@dataclass(frozen=True)
class MavlinkStatus:
    """A frozen snapshot of the adapter (see ``docs/mavlink.md``).

    ``link_up``: the autopilot's heartbeat arrived within ``heartbeat_timeout_s``.
    ``sent``/``received``: packets per message name. ``skipped``: ``"<output>:<reason>"`` ->
    number of solutions not sent for that reason (``stale``, ``fix_invalid``, ``link_down``,
    ``no_vehicle_origin``, ``no_depth``, ...; each solution counted once per reason).
    ``latency_s`` (last, min, max): age of a fresh solution when it was sent, any output;
    ``latency``: per output, min / median / p95 / max over the recent sends
    (:class:`~companion.mavlink.latency.LatencyStats`); ``recommended_params``: the ArduPilot
    delay parameters that follow (``VISO_DELAY_MS``, ``GPS1_DELAY_MS``: the minimum latency,
    see :mod:`companion.mavlink.latency`).
    ``origin_refused``: new origins beyond ``origin_max_jump_m``; ``reboot_claims_ignored``:
    boot clocks that went back (or ahead) with no heartbeat gap; ``heartbeats_coalesced``:
    repeated heartbeats handled on the cheap path and not written to the tlog;
    ``receive_budget_hits``: polls that stopped reading at the receive budget
    (:data:`companion.mavlink.adapter.RECEIVE_BUDGET_S`);
    ``statustext``: the STATUSTEXT limit's counters.
    """

    connection: str
    local_address: str
    link_open: bool
    link_up: bool
    link_errors: int
    link_opens: int
    system_id: int
    component_id: int
    autopilot_system_id: int
    autopilot_component_id: int
    heartbeat_age_s: float | None
    origin: OriginStatus
    position_accepted: Acceptance
    ekf_flags: int | None
    outputs: tuple[Output, ...]
    sent: Mapping[str, int]
    received: Mapping[str, int]
    skipped: Mapping[str, int]
    message_intervals: Mapping[str, str]
    ignored_foreign: int
    autopilot_address: str | None
    impostors: Mapping[str, int]
    origin_rejected: int
    origin_refused: int
    reboot_claims_ignored: int
    heartbeats_coalesced: int
    receive_budget_hits: int
    statustext: StatusTextStats
    own_echoes: int
    bad_data: int
    signature_rejected: int
    send_failures: int
    stale: bool
    solution_age_s: float | None
    reset_counter: int
    latency_s: float | None
    min_latency_s: float | None
    max_latency_s: float | None
    latency: Mapping[str, LatencyStats]
    recommended_params: Mapping[str, int]
    last_statustext: StatusText | None
    autopilot: AutopilotState
    signing: bool
    tlog_path: str | None
    tlog_dropped: int
    tlog_error: str | None
