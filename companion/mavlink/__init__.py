"""The MAVLink side of the bridge: navigation solutions in, MAVLink 2 to ArduSub out.

``MavlinkAdapter(config, origin)`` with ``poll(timeout_s)``, ``submit(solution)``,
``announce(severity, text)``, ``status()`` and ``close()``; see ``docs/mavlink.md``.
Built on pymavlink's generated dialect module (``pymavlink.dialects.v20.ardupilotmega``)
with one ``MAVLink`` object per link; mavutil and its module-level state are not used.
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
