"""An HTTP poller: GET a device's JSON endpoints at a fixed rate (the Water Linked Underwater
GPS API), one record per poll.

Each poll GETs every path in ``paths`` over one keep-alive connection and delivers ONE record,
a line of JSON (an envelope the ``wl_ugps`` codec reads)::

    {"t_request_s": <host monotonic s when the poll began>,
     "responses": {"<path>": {"status": 200, "body": "<the body text, exactly>"}, ...}}

so a session stores exactly what the device answered, and when (the codec derives the time of
validity from these times). A refused connection or a timeout is an ordinary failure: counted,
reconnected after the base's back-off. HTTP errors (404, 500) are data, passed on in the
envelope for the codec to count.

A body is never read past ``max_body_bytes`` (64 KiB; a UGPS answer is a few hundred bytes):
one whose ``Content-Length`` says more is not read at all, a streamed (chunked, or
close-delimited) one is read up to the cap; either way the connection is closed (the rest is
never read; the next poll reconnects) and the envelope carries ``"body_omitted"`` (why) and
``"body_bytes"`` (the announced or read size) instead of ``"body"``, which the codec counts as
a rejection. A body must also arrive within ``timeout_s`` in all (a server that drips one byte
per second is a timeout, not a poll that lasts hours).
"""

from __future__ import annotations

import http.client
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from drivers.frames import Received
from drivers.options import opt
from drivers.transports.base import Backoff, Transport


@dataclass(frozen=True)
class HttpPollOptions:
    """``transport = { type = "http_poll", host = "192.168.2.94", port = 80, rate_hz = 4.0,
    paths = ["/api/v1/position/acoustic/filtered", "/api/v1/position/master"] }``."""

    host: str = opt()
    port: int = opt(80, lo=1, hi=65535)
    paths: tuple[str, ...] = (
        "/api/v1/position/acoustic/filtered",
        "/api/v1/position/master",
    )
    rate_hz: float = opt(4.0, lo=0.0, lo_open=True, hi=50.0)
    timeout_s: float = opt(1.0, lo=0.0, lo_open=True, hi=30.0)
    max_body_bytes: int = opt(64 * 1024, lo=1024, hi=16 * 1024 * 1024)

    def __post_init__(self) -> None:
        if not self.paths or not all(p.startswith("/") for p in self.paths):
            raise ValueError("paths must be a non-empty list of paths starting with '/'")


class HttpPollTransport(Transport):
    """Poll ``paths`` at ``rate_hz``; never busy-waits (sleeps until the next poll is due)."""

    kind = "bytes"
    Options = HttpPollOptions

    def __init__(
        self,
        source: str,
        options: HttpPollOptions,
        *,
        clock: Callable[[], float] | None = None,
        backoff: Backoff | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__(source, clock=clock, backoff=backoff)
        self.options = options
        self._conn: http.client.HTTPConnection | None = None
        self._next_poll: float | None = None
        self._sleep = sleep

    def describe(self) -> str:
        return f"http {self.options.host}:{self.options.port}"

    def _open(self) -> None:
        o = self.options
        conn = http.client.HTTPConnection(o.host, o.port, timeout=o.timeout_s)
        conn.connect()
        self._conn = conn

    def _get(self, path: str) -> dict[str, Any]:
        conn = self._conn
        assert conn is not None
        conn.request("GET", path, headers={"Accept": "application/json"})
        resp = conn.getresponse()
        cap = self.options.max_body_bytes
        if resp.length is not None and resp.length > cap:
            self._abandon(resp)
            return {
                "status": resp.status,
                "body_omitted": f"Content-Length {resp.length} is over max_body_bytes {cap}",
                "body_bytes": resp.length,
            }
        deadline = time.monotonic() + self.options.timeout_s
        body = bytearray()
        while len(body) <= cap and resp.length != 0:
            if time.monotonic() > deadline:
                self._abandon(resp)
                raise TimeoutError(f"{path}: the body took longer than {self.options.timeout_s} s")
            piece = resp.read1(min(16384, cap + 1 - len(body)))
            if not piece:
                break
            body += piece
        if len(body) > cap:
            self._abandon(resp)
            return {
                "status": resp.status,
                "body_omitted": f"a streamed body over max_body_bytes {cap}",
                "body_bytes": len(body),
            }
        resp.read()  # at the end of the body: completes the response (the connection stays)
        try:
            return {"status": resp.status, "body": body.decode("utf-8")}
        except UnicodeDecodeError:
            return {"status": resp.status, "body_hex": body.hex()}

    def _abandon(self, resp: http.client.HTTPResponse) -> None:
        """Leave the rest of a body unread: close the response and the connection (the next
        request reconnects)."""
        resp.close()
        if self._conn is not None:
            self._conn.close()

    def _read(self, timeout_s: float) -> Received | None:
        now = self.clock()
        due = now if self._next_poll is None else self._next_poll
        if due - now > timeout_s:
            if timeout_s > 0:
                self._sleep(timeout_s)
            return None
        if due > now:
            self._sleep(due - now)
        period = 1.0 / self.options.rate_hz
        t_request = self.clock()
        # The next poll keeps the rate; a poll that fell behind (a slow device) starts afresh.
        self._next_poll = max(due + period, t_request)
        responses = {p: self._get(p) for p in self.options.paths}
        line = json.dumps(
            {"t_request_s": round(t_request, 6), "responses": responses}, separators=(",", ":")
        )
        return self._received(line.encode("utf-8") + b"\n")

    def _close(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            conn.close()
