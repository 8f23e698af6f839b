"""What the MAVLink tests share: an in-memory datagram link for the adapter."""

from __future__ import annotations

from typing import Any

from companion.mavlink.link import parse_connection


class MemoryLink:
    """An in-memory datagram link: what the test queues is what the adapter reads."""

    endpoint = parse_connection("udpin:127.0.0.1:0")
    is_open = True
    local_address = ("memory", 0)
    last_source = ("memory", 1)
    errors = 0
    opens = 1

    def __init__(self) -> None:
        self.inbox: list[bytes] = []
        self.outbox: list[bytes] = []

    def read(self, timeout_s: float) -> bytes:
        return self.inbox.pop(0) if self.inbox else b""

    def write(self, data: bytes) -> bool:
        self.outbox.append(data)
        return True

    def pin_peer(self, address: Any) -> None:
        pass

    def reconnect(self) -> None:
        pass

    def close(self) -> None:
        pass
