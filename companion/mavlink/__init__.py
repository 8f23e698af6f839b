"""The MAVLink side of the bridge: navigation solutions in, MAVLink 2 to ArduSub out.

``MavlinkAdapter(config, origin)`` with ``poll(timeout_s)``, ``submit(solution)``,
``announce(severity, text)``, ``status()`` and ``close()``; see ``docs/mavlink.md``.
Built on pymavlink's generated dialect module (``pymavlink.dialects.v20.ardupilotmega``)
with one ``MAVLink`` object per link; mavutil and its module-level state are not used.

The adapter is a thin I/O shell (link, parser, tlog) over pure policy objects, one module
each: ``schedule`` (outputs due, early-send window, stale policy, latency), ``peer`` (ids,
pinning, impostors, signatures), ``liveness`` (heartbeats, link loss), ``commands`` (retries),
``origin`` (the EKF-origin handshake); ``wire`` is the one place touching pymavlink's private
parser state. The simulated ArduSub for demo, tests and benches is
:mod:`companion.sim.autopilot`.
"""

from companion.mavlink.adapter import (
    EventKind,
    MavlinkAdapter,
    MavlinkEvent,
    MavlinkStatus,
    signing_timestamp,
)
from companion.mavlink.autopilot import Acceptance, AutopilotState, StatusText
from companion.mavlink.config import MavlinkConfig, Output, StalePolicy, load_signing_key
from companion.mavlink.gpstime import gps_week_time
from companion.mavlink.link import Endpoint, LinkKind, open_link, parse_connection
from companion.mavlink.messages import GpsQualityMap
from companion.mavlink.origin import OriginPhase, OriginStatus
from companion.mavlink.tlog import TlogWriter, iter_tlog_records

__all__ = [
    "Acceptance",
    "AutopilotState",
    "Endpoint",
    "EventKind",
    "GpsQualityMap",
    "LinkKind",
    "MavlinkAdapter",
    "MavlinkConfig",
    "MavlinkEvent",
    "MavlinkStatus",
    "OriginPhase",
    "OriginStatus",
    "Output",
    "StalePolicy",
    "StatusText",
    "TlogWriter",
    "gps_week_time",
    "iter_tlog_records",
    "load_signing_key",
    "open_link",
    "parse_connection",
    "signing_timestamp",
]
