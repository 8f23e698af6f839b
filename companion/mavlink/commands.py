"""The command queue: MAVLink commands to the autopilot with retries, as pure policy.

The MAVLink command protocol allows one command of a kind in flight at a time. Each is sent,
and resent with an incremented ``confirmation`` every ``timeout_s`` until a COMMAND_ACK for it
comes back or it was sent ``retries`` times (then it is given up as ``no_ack``). The queue
hands out the messages to send (:meth:`CommandQueue.due`) and takes the acknowledgements
(:meth:`~CommandQueue.on_ack`); the adapter sends, and only while the autopilot's heartbeat is
there. What each command came to is kept by name (:attr:`~CommandQueue.results`: ``pending``,
``accepted``, ``denied``, ..., ``no_ack``); the adapter's commands are the
SET_MESSAGE_INTERVAL requests of ``request_rates_hz``, queued again each time the link comes up.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.mavlink.config import message_id
from companion.mavlink.events import EventKind, MavlinkEvent
from companion.mavlink.messages import build_set_message_interval


@dataclass
class _Command:
    name: str
    command: int
    build: Callable[[int], Any]  # confirmation -> message
    tries: int = 0
    deadline: float = 0.0


class CommandQueue:
    """See the module doc. ``system_id``: ours (an ACK for another system is not ours)."""

    def __init__(self, *, retries: int, timeout_s: float, system_id: int) -> None:
        self._retries = retries
        self._timeout_s = timeout_s
        self._system_id = system_id
        self._queue: deque[_Command] = deque()
        self._inflight: _Command | None = None
        self._results: dict[str, str] = {}

    @property
    def results(self) -> Mapping[str, str]:
        """Command name -> what it came to so far."""
        return self._results

    def clear(self) -> None:
        """Drop what is queued and in flight (the link went down); results stay."""
        self._queue.clear()
        self._inflight = None

    def request_intervals(self, target: tuple[int, int], rates_hz: Mapping[str, float]) -> None:
        """Queue SET_MESSAGE_INTERVAL for each message name in ``rates_hz`` (after a
        :meth:`clear`), each ``pending`` until acknowledged."""
        self.clear()
        ap_sys, ap_comp = target
        for name, rate in rates_hz.items():
            msg_id = message_id(name)

            def build(conf: int, msg_id: int = msg_id, rate: float = rate) -> Any:
                return build_set_message_interval(ap_sys, ap_comp, msg_id, rate, conf)

            self._queue.append(_Command(name, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, build))
            self._results[name] = "pending"

    def due(self, now: float) -> list[Any]:
        """The messages to send at ``now``: the command in flight again once its time is up
        (or it is given up after ``retries``), then the next queued one if none is in flight."""
        out: list[Any] = []
        cmd = self._inflight
        if cmd is not None and now >= cmd.deadline:
            if cmd.tries >= self._retries:
                self._results[cmd.name] = "no_ack"
                cmd = self._inflight = None
            else:
                out.append(self._try(cmd, now))
        if cmd is None and self._queue:
            self._inflight = self._queue.popleft()
            out.append(self._try(self._inflight, now))
        return out

    def _try(self, cmd: _Command, now: float) -> Any:
        msg = cmd.build(cmd.tries)
        cmd.tries += 1
        cmd.deadline = now + self._timeout_s
        return msg

    def on_ack(
        self, target_system: int, command: int, result: int, now: float
    ) -> MavlinkEvent | None:
        """A COMMAND_ACK: the COMMAND_RESULT event when it answers the command in flight (the
        next one may then go: call :meth:`due`), else None."""
        if target_system not in (0, self._system_id):
            return None
        cmd = self._inflight
        if cmd is None or command != cmd.command:
            return None
        entry = mav2.enums["MAV_RESULT"].get(result)
        name = entry.name if entry is not None else str(result)
        self._results[cmd.name] = name.removeprefix("MAV_RESULT_").lower()
        self._inflight = None
        return MavlinkEvent(
            EventKind.COMMAND_RESULT, now, f"SET_MESSAGE_INTERVAL {cmd.name}: {name}"
        )
