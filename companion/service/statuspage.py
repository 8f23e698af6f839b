"""The live status page of ``companion run``: HTTP on a thread, fed by the service loop.

What the page shows is the service status (a
:class:`~companion.service.status_model.ServiceStatus`, collected once per tick by
:class:`~companion.service.status_collect.StatusCollector`: the same data as the status file,
with the page's extras: clock health, the local origin, the last solution, the vehicle panel)
plus what only the page keeps: the estimated track (bounded and thinned,
:class:`TrackHistory`), the last absolute fixes, per-source rates, the recent MAVLink counts,
the last STATUSTEXTs sent to and received from the vehicle and the headline's verdict. The page
reads nothing but that status and its own hooks; the snapshot is the model written by
:func:`~companion.service.status_model.to_json` (``View.PAGE``): the keys ``statuspage.js``
reads, checked against :func:`~companion.service.status_model.schema` by a test.

Threads and what they may do:

* the **service loop** (the tick thread) calls :meth:`StatusPage.on_frame`,
  :meth:`~StatusPage.on_solution` (from the bridge's hooks) and :meth:`~StatusPage.tick`. Every
  ``interval_s`` the tick takes the status and builds one snapshot (a new dict, never mutated
  afterwards) and swaps it in under a lock that the server threads hold only for a reference
  copy, so the loop never
  waits on a client. It also (re)opens the listening socket: a port in use is a logged,
  counted error, retried every ``RETRY_S``; navigation goes on;
* the **server thread** (:class:`http.server.ThreadingHTTPServer`) accepts connections, one
  daemon thread each, at most ``max_clients`` event streams, ``4 * max_clients`` connections
  and ``max_per_address`` from one IP address at once (:class:`ConnectionGuard`: when full, the
  connection that has been sending its request the longest gives its place to the new one,
  else the new one is refused; both counted). Each connection's socket has a
  ``CLIENT_TIMEOUT_S`` timeout and its request line and headers must be in within
  ``header_timeout_s`` of the connection (a client that trickles them, one byte every few
  seconds, is dropped and counted): a client that stops reading (a full send buffer) or never
  sends its request frees its thread; a client that goes away is counted. A request whose
  ``Host`` is not this machine's (:func:`host_allowed`) gets 421, counted, so that a foreign
  site's page cannot read this one by DNS rebinding. JSON encoding happens here, once per
  snapshot.

Endpoints (GET and HEAD): ``/`` the page, ``/static/NAME`` its bundled script and style (no
internet needed), ``/status`` the latest snapshot as JSON, ``/events`` server-sent events
(``event: status``, one per snapshot, a comment line as keep-alive).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import io
import ipaddress
import json
import logging
import math
import socket
import socketserver
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping, Sequence
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from companion import __version__
from companion.config import StatusPageConfig
from companion.service.headline import headline
from companion.service.status_model import (
    FixPoint,
    PageMessage,
    PageServerStatus,
    RecentCounts,
    ServiceStatus,
    StartingStatus,
    VehicleText,
    View,
    as_dict,
)
from drivers.frames import Frame, ReferenceFix, Rejection, SonarFix, UsblFix

log = logging.getLogger(__name__)

#: Seconds between two tries to open the listening socket after a failure (a port in use).
RETRY_S = 10.0
#: Socket timeout of every client connection (request read, every write), in seconds.
CLIENT_TIMEOUT_S = 5.0
#: When the page is full, the oldest connection that has not sent its whole request at least
#: this long after it opened gives its place to a new one (seconds). 0: any such connection,
#: oldest first: a real client sends its request at once, so it is done long before it would be
#: the oldest, while an attacker that reconnects in bursts never gets a window in which every
#: place is held by connections too young to close.
EVICT_AFTER_S = 0.0
#: Errors of one kind are logged at most once per this many seconds (all counted).
LOG_EVERY_S = 10.0
#: Error kinds that hostile or careless clients cause: logged at info, not warning.
_CLIENT_KINDS = frozenset(
    {"client_gone", "request_timeout", "evicted_slow", "refused_address", "foreign_host"}
)
#: An event stream with nothing new sends a comment this often (seconds), so proxies and
#: browsers keep it open and a vanished client is noticed.
KEEPALIVE_S = 10.0
#: The browser reconnects this long after a stream ends (``retry:``), in milliseconds.
SSE_RETRY_MS = 2000
#: How many sent / received STATUSTEXTs (and link events) the page lists.
MESSAGES_KEPT = 30
#: Rates are measured over this window of snapshots (seconds).
RATE_WINDOW_S = 5.0
#: Fixes of one source closer than this in validity time are thinned to one (seconds).
FIX_SPACING_S = 0.2
#: What the plot calls each kind of absolute fix.
_FIX_KINDS: dict[type, str] = {UsblFix: "usbl", SonarFix: "sonar", ReferenceFix: "reference"}

#: The bundled assets: URL path -> (file under ``static/``, content type).
ASSETS: dict[str, tuple[str, str]] = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/static/statuspage.js": ("statuspage.js", "text/javascript; charset=utf-8"),
    "/static/statuspage.css": ("statuspage.css", "text/css; charset=utf-8"),
}
#: Nothing from elsewhere: the page runs on a vehicle without internet.
CSP = "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'"


def load_assets() -> dict[str, tuple[bytes, str]]:
    """The page's files, read once from the package (``companion/service/static/``)."""
    base = resources.files("companion.service").joinpath("static")
    return {
        path: (base.joinpath(name).read_bytes(), ctype) for path, (name, ctype) in ASSETS.items()
    }


def _r(x: float | None, nd: int) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, nd)


#: What BlueOS's service scanner reads (``GET /register_service``) to list the page in its
#: menu and proxy it under /extensionv2/NAME/; every URL of the page is relative for that.
REGISTER_SERVICE = json.dumps(
    {
        "name": "Companion navigation bridge",
        "description": "Sensor fusion (INS, DVL, USBL, sonar) into ArduSub: health, track, output",
        "icon": "mdi-map-marker-path",
        "company": "companion-nav",
        "version": __version__,
        "webpage": "",
        "api": "",
        "works_in_relative_paths": True,
    }
).encode("utf-8")


class TrackHistory:
    """The estimated track, bounded: at most ``max_points`` points, evenly thinned.

    A point is kept when at least ``spacing_s`` of validity time passed since the last kept
    one. When the history is full, every second point is dropped and the spacing doubles, so
    the whole run stays on the plot at a resolution that halves as it grows (memory and the
    page's payload stay bounded). Points: ``(t_valid_s, north_m, east_m, sigma_m)``.
    """

    def __init__(self, max_points: int, spacing_s: float = 0.25) -> None:
        if max_points < 2:
            raise ValueError("TrackHistory: max_points must be at least 2")
        self.max_points = max_points
        self.spacing_s = spacing_s
        self.points: list[tuple[float, float, float, float]] = []
        self._last_t = -math.inf

    def wants(self, t_s: float) -> bool:
        """Whether a point at ``t_s`` would be kept (cheap: one subtraction)."""
        return t_s - self._last_t >= self.spacing_s

    def add(self, t_s: float, north_m: float, east_m: float, sigma_m: float) -> bool:
        """Offer one point; True if it was kept."""
        if t_s - self._last_t < self.spacing_s:
            return False
        if len(self.points) >= self.max_points:
            self.points = self.points[::2]
            self.spacing_s *= 2.0
            if t_s - self.points[-1][0] < self.spacing_s:
                self._last_t = self.points[-1][0]
                return False
        self.points.append((t_s, north_m, east_m, sigma_m))
        self._last_t = t_s
        return True


class _Rates:
    """Per-source decoded and rejected inputs per second over the last ``RATE_WINDOW_S``."""

    def __init__(self) -> None:
        self._hist: dict[str, deque[tuple[float, int, int]]] = {}

    def update(self, now: float, name: str, decoded: int, rejected: int) -> tuple[float, float]:
        h = self._hist.setdefault(name, deque())
        h.append((now, decoded, rejected))
        while len(h) > 2 and now - h[1][0] >= RATE_WINDOW_S:
            h.popleft()
        t0, d0, r0 = h[0]
        dt = now - t0
        if dt <= 0:
            return 0.0, 0.0
        return (decoded - d0) / dt, (rejected - r0) / dt


class _RecentCounts:
    """How much each cumulative counter (``name -> count``) grew over the last
    ``RATE_WINDOW_S``: the MAVLink ``sent`` / ``skipped`` of now, not of the whole run."""

    def __init__(self) -> None:
        self._hist: deque[tuple[float, dict[str, int]]] = deque()

    def update(self, now: float, counts: Mapping[str, int]) -> tuple[float, dict[str, int]]:
        """``(span_s, growth)`` since the oldest snapshot in the window (span 0 at first)."""
        h = self._hist
        h.append((now, dict(counts)))
        while len(h) > 2 and now - h[1][0] >= RATE_WINDOW_S:
            h.popleft()
        t0, c0 = h[0]
        return now - t0, {k: v - c0.get(k, 0) for k, v in counts.items() if v != c0.get(k, 0)}


class ConnectionGuard:
    """Which connections the page takes: a pure policy (addresses and times in, decisions out).

    At most ``max_total`` connections at once and ``max_per_address`` from one IP address.
    When a limit is full, the oldest connection of that limit still reading its request (its
    line and headers) for at least ``evict_after_s`` is closed to make room (a slow-loris
    client gives its place; a real one sends its request at once and is never chosen); with
    none such the new connection is refused. Not thread-safe: the server holds a lock.
    """

    def __init__(self, max_total: int, max_per_address: int, evict_after_s: float) -> None:
        self.max_total = max_total
        self.max_per_address = max_per_address
        self.evict_after_s = evict_after_s
        self._next = 0
        #: token -> (address, opened at, still reading its request)
        self._open: dict[int, tuple[str, float, bool]] = {}
        self._per_address: Counter[str] = Counter()

    def __len__(self) -> int:
        return len(self._open)

    def __contains__(self, token: object) -> bool:
        return token in self._open

    def per_address(self, address: str) -> int:
        """How many connections ``address`` has open."""
        return self._per_address[address]

    def admit(self, address: str, now_s: float) -> tuple[int | None, list[int], str | None]:
        """A new connection from ``address``: ``(token, evicted, refusal)``. ``token`` is None
        when it is refused (``refusal``: ``"refused_address"`` or ``"refused_busy"``);
        ``evicted``: the tokens of the slow connections to close now (already released)."""
        evicted: list[int] = []
        for kind in ("refused_address", "refused_busy"):
            mine = kind == "refused_address"
            if mine and self._per_address[address] < self.max_per_address:
                continue
            if not mine and len(self._open) < self.max_total:
                continue
            victim = self._slowest(now_s, address if mine else None)
            if victim is None:
                return None, evicted, kind
            self.release(victim)
            evicted.append(victim)
        self._next += 1
        self._open[self._next] = (address, now_s, True)
        self._per_address[address] += 1
        return self._next, evicted, None

    def request_read(self, token: int) -> bool:
        """The connection's request is in: it can no longer be evicted. False when it was
        evicted (or released) meanwhile: it must end."""
        conn = self._open.get(token)
        if conn is None:
            return False
        self._open[token] = (conn[0], conn[1], False)
        return True

    def release(self, token: int) -> None:
        """The connection is closed (idempotent)."""
        conn = self._open.pop(token, None)
        if conn is not None:
            self._per_address[conn[0]] -= 1
            if not self._per_address[conn[0]]:
                del self._per_address[conn[0]]

    def _slowest(self, now_s: float, address: str | None) -> int | None:
        """The oldest connection (of ``address``, or any) still reading its request after
        ``evict_after_s``."""
        best: int | None = None
        best_t = now_s - self.evict_after_s
        for token, (addr, t_open, reading) in self._open.items():
            if not reading or (address is not None and addr != address):
                continue
            if t_open < best_t or (best is None and t_open == best_t):
                best, best_t = token, t_open
        return best


def allowed_names(cfg: StatusPageConfig, hostname: str | None = None) -> frozenset[str]:
    """The host names the page answers to (lower case, no trailing dot): ``localhost``, this
    machine's name (and its first label, each also with ``.local`` for mDNS) and
    ``cfg.allowed_hosts``. IP addresses are always allowed (:func:`host_allowed`)."""
    host = (socket.gethostname() if hostname is None else hostname).lower().rstrip(".")
    names = {"localhost", *(n.lower().rstrip(".") for n in cfg.allowed_hosts)}
    if host:
        short = host.split(".", 1)[0]
        names.update({host, short, f"{short}.local", f"{host}.local"})
    return frozenset(names)


def host_allowed(values: Sequence[str] | None, names: frozenset[str]) -> bool:
    """Whether a request's ``Host`` header(s) name this page: no header (HTTP/1.0, not a
    browser), an IP address (a browser sends the page's own origin, which DNS rebinding cannot
    forge), ``localhost`` or a name under ``.localhost``, or one of ``names`` (``"*"``: any).
    Two ``Host`` headers, a bad port or anything else: False."""
    if not values:
        return True
    if len(values) != 1:
        return False
    host = values[0].strip().lower()
    if host.startswith("["):  # [v6]:port
        end = host.find("]")
        if end < 0:
            return False
        name, rest = host[1:end], host[end + 1 :]
        if rest and not (rest.startswith(":") and rest[1:].isdigit()):
            return False
        try:
            return ipaddress.ip_address(name).version == 6
        except ValueError:
            return False
    name, colon, port = host.partition(":")
    if colon and not (port.isdigit() and len(port) <= 5):
        return False
    name = name.rstrip(".")
    if not name:
        return False
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        pass
    return "*" in names or name in names or name == "localhost" or name.endswith(".localhost")


class _RequestReader(io.RawIOBase):
    """A connection's bytes, with a deadline on the request: until :meth:`done`, every read
    waits at most until ``deadline`` (then TimeoutError, counted as ``request_timeout``), so
    that a client sending one byte every few seconds cannot hold its thread for long."""

    def __init__(
        self,
        sock: socket.socket,
        deadline_s: float,
        timeout_s: float | None,
        on_timeout: Callable[[], None],
    ) -> None:
        super().__init__()
        self._sock = sock
        #: Monotonic time by which the request must be in; None once it is.
        self.deadline_s: float | None = deadline_s
        self._timeout = timeout_s
        self._on_timeout = on_timeout
        self.evicted = False

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        if self.evicted:
            raise _Evicted("closed to make room for another connection")
        if self.deadline_s is not None:
            left = self.deadline_s - time.monotonic()
            if left <= 0:
                self._on_timeout()
                raise _RequestTimeout("request not received in time")
            self._sock.settimeout(left if self._timeout is None else min(left, self._timeout))
        try:
            n = self._sock.recv_into(b)
        except OSError as e:
            if self.evicted:  # its socket was shut down under it
                raise _Evicted("closed to make room for another connection") from None
            if self.deadline_s is not None and isinstance(e, TimeoutError):
                self._on_timeout()
                raise _RequestTimeout("request not received in time") from None
            raise
        if self.evicted:
            raise _Evicted("closed to make room for another connection")
        return n

    def done(self) -> None:
        """The request is in: from now on only the socket timeout applies."""
        if self.deadline_s is not None:
            self.deadline_s = None
            self._sock.settimeout(self._timeout)


class _RequestTimeout(TimeoutError):
    """A request's line and headers did not arrive within ``header_timeout_s``."""


class _Evicted(TimeoutError):
    """A slow connection closed by :class:`ConnectionGuard` to make room."""


class _Server(ThreadingHTTPServer):
    """A threading HTTP server that never looks names up and bounds its connections."""

    daemon_threads = True
    #: Connections the kernel holds before they are accepted: a burst larger than this drops
    #: SYNs, which the client retries only after 1 s.
    request_queue_size = 128

    def __init__(self, page: StatusPage, address: tuple[str, int]) -> None:
        self.page = page
        self.address_family = (
            socket.AF_INET6 if ipaddress.ip_address(address[0]).version == 6 else socket.AF_INET
        )
        cfg = page.cfg
        self.guard = ConnectionGuard(4 * cfg.max_clients, cfg.max_per_address, EVICT_AFTER_S)
        #: Held for the guard's decisions and for every shutdown or close of a connection's
        #: socket (so that an eviction never touches a closed, reused descriptor).
        self._guard_lock = threading.Lock()
        #: request socket -> [token, opened at, its reader once its thread has one, socket]
        self._conns: dict[Any, list[Any]] = {}
        super().__init__(address, _Handler)

    def server_bind(self) -> None:
        # HTTPServer.server_bind resolves the host's FQDN (a DNS query that can stall the
        # service loop where there is no network): bind only.
        socketserver.TCPServer.server_bind(self)
        host, port = self.server_address[:2]
        self.server_name = str(host)
        self.server_port = int(port)

    def process_request(self, request: Any, client_address: Any) -> None:
        address = str(client_address[0])
        now = time.monotonic()
        with self._guard_lock:
            token, evicted, refusal = self.guard.admit(address, now)
            dropped = [c for c in self._conns.values() if c[0] in evicted]
            for conn in dropped:
                self._drop(conn)
            if token is not None:
                self._conns[request] = [token, now, None, request]
        for _ in dropped:
            self.page.count("evicted_slow", f"{address}: a connection slow to send its "
                            "request was closed to make room")  # fmt: skip
        if token is None:
            why = (
                f"{address}: more than {self.guard.max_per_address} connections from it"
                if refusal == "refused_address"
                else f"{address}: more than {self.guard.max_total} connections"
            )
            self.page.count(refusal or "refused_busy", why)
            self.shutdown_request(request)
            return
        # A thread that cannot be started: socketserver calls handle_error, shutdown_request.
        super().process_request(request, client_address)

    def connections(self) -> int:
        """How many connections are open now."""
        with self._guard_lock:
            return len(self.guard)

    def attach(self, request: Any, reader: _RequestReader) -> float:
        """A connection's thread has its reader: when the connection opened (monotonic s).
        An already evicted connection's reader is told so at once."""
        with self._guard_lock:
            conn = self._conns.get(request)
            if conn is None or conn[0] not in self.guard:
                reader.evicted = True
                return time.monotonic()
            conn[2] = reader
            return float(conn[1])

    def request_read(self, request: Any) -> bool:
        """The connection's request is in; False when it was evicted meanwhile."""
        with self._guard_lock:
            conn = self._conns.get(request)
            return conn is not None and self.guard.request_read(conn[0])

    def shutdown_request(self, request: Any) -> None:
        with self._guard_lock:
            conn = self._conns.pop(request, None)
            if conn is not None:
                self.guard.release(conn[0])
            super().shutdown_request(request)

    def server_close(self) -> None:
        # Every connection ends now (a slow one would hold close() up to its deadline).
        with self._guard_lock:
            for conn in self._conns.values():
                self._drop(conn)
        super().server_close()

    @staticmethod
    def _drop(conn: list[Any]) -> None:
        """Wake and end one connection's thread (guard lock held)."""
        if conn[2] is not None:
            conn[2].evicted = True
        with contextlib.suppress(OSError):
            conn[3].shutdown(socket.SHUT_RDWR)

    def handle_error(self, request: Any, client_address: Any) -> None:
        # Instead of socketserver's traceback on stderr: one counted, logged line.
        err = sys.exc_info()[1]
        self.page.count(_error_kind(err), f"{client_address}: {err!r}")


def _error_kind(err: BaseException | None) -> str:
    if isinstance(err, BrokenPipeError | ConnectionResetError | ConnectionAbortedError):
        return "client_gone"
    if isinstance(err, TimeoutError):
        return "client_timeout"
    if isinstance(err, OSError):
        return "socket"
    return "handler"


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    timeout = CLIENT_TIMEOUT_S
    server_version = "companion-status"
    protocol_version = "HTTP/1.0"

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("status page %s: " + format, self.client_address[0], *args)

    def setup(self) -> None:
        super().setup()
        self.rfile.close()  # read through the deadline instead
        page = self.server.page
        reader = _RequestReader(self.connection, math.inf, self.timeout, self._timed_out)
        opened = self.server.attach(self.request, reader)
        reader.deadline_s = opened + page.cfg.header_timeout_s
        self._reader = reader
        self.rfile = io.BufferedReader(reader)

    def _timed_out(self) -> None:
        self.server.page.count(
            "request_timeout",
            f"{self.client_address[0]}: request not received within "
            f"{self.server.page.cfg.header_timeout_s:g} s",
        )

    def parse_request(self) -> bool:
        ok = super().parse_request()  # reads the headers
        if not self.server.request_read(self.request):
            raise _Evicted("closed to make room for another connection")
        self._reader.done()
        return ok

    def do_HEAD(self) -> None:
        self._route(head=True)

    def do_GET(self) -> None:
        self._route(head=False)

    def _route(self, *, head: bool) -> None:
        page = self.server.page
        hosts = self.headers.get_all("Host")
        if not host_allowed(hosts, page.allowed_names):
            page.count("foreign_host", f"{self.client_address[0]}: Host {hosts!r} refused")
            self._send(
                HTTPStatus.MISDIRECTED_REQUEST,
                "text/plain; charset=utf-8",
                b"this page answers only to this machine's names and addresses\n",
                head,
            )
            return
        path = self.path.split("?", 1)[0]
        if path == "/events" and not head:
            self._events(page)
            return
        if path == "/status":
            body = page.encoded()[1]
            self._send(HTTPStatus.OK, "application/json", body, head)
            return
        if path == "/register_service":
            self._send(HTTPStatus.OK, "application/json", REGISTER_SERVICE, head)
            return
        asset = page.assets.get(path)
        if asset is None:
            self._send(HTTPStatus.NOT_FOUND, "text/plain; charset=utf-8", b"not found\n", head)
            return
        self._send(HTTPStatus.OK, asset[1], asset[0], head)

    def _send(self, code: HTTPStatus, ctype: str, body: bytes, head: bool) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-cache")
        self.send_header("Content-Security-Policy", CSP)
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _events(self, page: StatusPage) -> None:
        if not page.open_stream():
            self._send(
                HTTPStatus.SERVICE_UNAVAILABLE,
                "text/plain; charset=utf-8",
                b"too many status page clients\n",
                False,
            )
            return
        try:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-cache")
            self.send_header("X-Accel-Buffering", "no")
            self.end_headers()
            self.wfile.write(f"retry: {SSE_RETRY_MS}\n\n".encode())
            seen = -1
            while not page.closing.is_set():
                got = page.wait_newer(seen, KEEPALIVE_S)
                if got is None:
                    self.wfile.write(b": keep-alive\n\n")
                    continue
                seen, body = got
                self.wfile.write(b"id: %d\nevent: status\ndata: %s\n\n" % (seen, body))
        except OSError as e:  # gone, stalled (timeout) or reset: this stream ends, others go on
            page.count(_error_kind(e), f"{self.client_address[0]}: event stream: {e!r}")
        finally:
            page.close_stream()


class StatusPage:
    """Collects what the page shows (on the service loop) and serves it (on its own threads).

    ``collect`` (given to :meth:`start`): the service status with the page's extras
    (:meth:`companion.service.status_collect.StatusCollector.current`), called on the service
    loop every ``cfg.interval_s``; the page reads nothing else of the service.
    """

    def __init__(
        self,
        cfg: StatusPageConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.cfg = cfg
        self._clock = clock
        self._wall = wall_clock
        self.assets = load_assets()
        #: The ``Host`` names the page answers to (:func:`host_allowed`).
        self.allowed_names = allowed_names(cfg)
        self.track = TrackHistory(cfg.track_points)
        #: Per source, its absolute fixes (``sigma_m``: the fix's accuracy, NaN when unknown),
        #: bounded and thinned like the track, so a 20 Hz reference never pushes out the
        #: 1 Hz acoustic fixes.
        self.fixes: dict[str, TrackHistory] = {}
        self.fix_kinds: dict[str, str] = {}
        self.messages: deque[PageMessage] = deque(maxlen=MESSAGES_KEPT)
        self._last_received_t = -math.inf
        self._rates = _Rates()
        self._sent_recent = _RecentCounts()
        self._skipped_recent = _RecentCounts()
        self._collect: Callable[[], ServiceStatus] | None = None
        #: Whether the last status had MAVLink: health changes then go out as STATUSTEXTs.
        self._link = False
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None
        self._next_publish = -math.inf
        self._next_bind = -math.inf
        self._bind_failures = 0
        self.closing = threading.Event()
        # Shared with the server threads: the latest snapshot (lock held for a swap only).
        self._cond = threading.Condition()
        self._seq = 0
        self._snap: dict[str, Any] = {"starting": True}
        self._enc_lock = threading.Lock()
        self._enc: tuple[int, bytes] = (-1, b"")
        self._counts_lock = threading.Lock()
        self._errors: Counter[str] = Counter()
        self._last_error: str | None = None
        self._logged_at: dict[str, float] = {}
        self._streams = 0
        self._requests_served = 0

    # -- the service loop's side -------------------------------------------------------------
    @property
    def url(self) -> str | None:
        """``http://HOST:PORT/`` while listening (the port chosen when ``port = 0``)."""
        if self._server is None:
            return None
        host, port = self._server.server_address[:2]
        host = str(host)
        return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"

    def start(self, collect: Callable[[], ServiceStatus]) -> None:
        """Attach the status source, open the socket, publish a first snapshot. Never raises
        for a socket that cannot be opened (logged, counted, retried)."""
        self._collect = collect
        now = self._clock()
        self._try_listen(now)
        self._publish(now)

    def on_frame(self, item: Frame | Rejection) -> None:
        """The bridge's frame hook: keep absolute fixes (USBL, sonar, reference) for the plot."""
        tp = type(item)
        if tp is UsblFix or tp is SonarFix or tp is ReferenceFix:
            fix: Any = item
            if fix.north_m is None or fix.east_m is None:
                return
            hist = self.fixes.get(fix.source)
            if hist is None:
                hist = self.fixes[fix.source] = TrackHistory(self.cfg.fix_points, FIX_SPACING_S)
                self.fix_kinds[fix.source] = _FIX_KINDS[tp]
            acc = getattr(fix, "horizontal_accuracy_m", None)
            hist.add(fix.t_valid_s, fix.north_m, fix.east_m, math.nan if acc is None else acc)

    def on_solution(self, sol: Any) -> None:
        """The bridge's solution hook: offer the solution to the track history."""
        t = sol.t_valid_s
        if not self.track.wants(t):
            return  # the common case, cheap
        try:
            cov = sol.covariance_ned_m2
            sigma = math.sqrt(max(cov[0][0], cov[1][1], 0.0))
            self.track.add(t, sol.north_m, sol.east_m, sigma)
        except Exception as e:  # never into the service loop
            self.count("hook", f"track point not kept: {e!r}")

    def tick(self, changes: Sequence[str] = ()) -> None:
        """Once per service loop: note health changes; every ``interval_s`` a new snapshot;
        after a failed listen, another try every ``RETRY_S``."""
        if changes:
            wall = self._wall()
            for text in changes:
                kind = "sent" if self._link and text.startswith("companion:") else "event"
                self.messages.append(PageMessage(wall, kind, None, text))
        now = self._clock()
        if self._server is None and now >= self._next_bind and not self.closing.is_set():
            self._try_listen(now)
        if now >= self._next_publish:
            self._publish(now)

    def status(self) -> dict[str, Any]:
        """The server's own state as the status file writes it (:meth:`server_status`)."""
        return as_dict(self.server_status())

    def server_status(self) -> PageServerStatus:
        """The server's own state, for the status file and the page: URL, clients, errors."""
        srv = self._server
        connections = 0 if srv is None else srv.connections()
        with self._counts_lock:
            return PageServerStatus(
                enabled=True,
                url=self.url,
                listening=srv is not None,
                interval_s=self.cfg.interval_s,
                connections=connections,
                streams=self._streams,
                snapshots_sent=self._requests_served,
                errors=dict(self._errors),
                last_error=self._last_error,
            )

    def close(self) -> None:
        """Stop serving: streams end, the socket closes (waits at most ~0.5 s)."""
        self.closing.set()
        with self._cond:
            self._cond.notify_all()
        srv, self._server = self._server, None
        if srv is not None:
            srv.shutdown()
            srv.server_close()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def _try_listen(self, now: float) -> None:
        address = (self.cfg.bind, self.cfg.port)
        try:
            srv = _Server(self, address)
        except OSError as e:
            self._next_bind = now + RETRY_S
            self._bind_failures += 1
            self.count(
                "listen",
                f"cannot listen on {self.cfg.bind}:{self.cfg.port}: {e.strerror or e}; "
                f"retrying every {RETRY_S:g} s (navigation goes on)",
                quiet=self._bind_failures > 1,
            )
            return
        thread = threading.Thread(
            target=srv.serve_forever, kwargs={"poll_interval": 0.25}, name="status-page"
        )
        thread.daemon = True
        try:
            thread.start()
        except RuntimeError as e:  # no thread to be had: try again later
            srv.server_close()
            self._next_bind = now + RETRY_S
            self.count("listen", f"cannot start the server thread: {e}")
            return
        self._server, self._thread = srv, thread
        log.info("status page: %s", self.url)
        if self._bind_failures:
            log.warning("status page: listening at %s after %d failed tries",
                        self.url, self._bind_failures)  # fmt: skip

    def _publish(self, now: float) -> None:
        self._next_publish = now + self.cfg.interval_s
        try:
            snap = self._snapshot(now)
        except Exception as e:  # a page must never end the service loop
            self.count("snapshot", f"building the page's data failed: {e!r}")
            return
        with self._cond:
            self._seq += 1
            self._snap = snap
            self._cond.notify_all()

    def _snapshot(self, now: float) -> dict[str, Any]:
        """The collected status with what the page keeps, written once (``View.PAGE``)."""
        if self._collect is None:
            return as_dict(StartingStatus(), View.PAGE)
        status = self._collect()
        self._link = status.mavlink is not None
        sources = {}
        for name, src in status.sources.items():
            rate, rej_rate = self._rates.update(now, name, src.decoded, src.rejected)
            sources[name] = dataclasses.replace(
                src, rate_hz=round(rate, 2), rejected_rate_hz=round(rej_rate, 2)
            )
        mav = status.mavlink
        if mav is not None:
            span, sent = self._sent_recent.update(now, mav.sent)
            _, skipped = self._skipped_recent.update(now, mav.skipped)
            if span > 0:
                mav = dataclasses.replace(mav, recent=RecentCounts(round(span, 2), sent, skipped))
        self._take_received(now, status.received_texts)
        snap = dataclasses.replace(
            status,
            sources=sources,
            mavlink=mav,
            status_page=self.server_status(),
            t_monotonic_s=now,
            updated_utc=_dt.datetime.fromtimestamp(self._wall(), _dt.UTC).isoformat(),
        )
        verdict = headline(as_dict(snap, View.PAGE))  # the rule reads the status as written
        fixes: list[FixPoint] = [
            (round(t, 3), src, round(n, 3), round(e, 3), _r(acc, 3), self.fix_kinds[src])
            for src, hist in self.fixes.items()
            for t, n, e, acc in hist.points
        ]
        snap = dataclasses.replace(
            snap,
            headline=verdict,
            track=tuple(
                (round(t, 3), round(n, 3), round(e, 3), round(s, 3))
                for t, n, e, s in self.track.points
            ),
            track_spacing_s=self.track.spacing_s,
            fixes=tuple(fixes),
            messages=tuple(self.messages),
        )
        return as_dict(snap, View.PAGE)

    def _take_received(self, now: float, texts: Sequence[VehicleText]) -> None:
        """STATUSTEXTs the vehicle sent since the last snapshot, into the message list."""
        wall = self._wall()
        for st in texts:
            if st.t_s <= self._last_received_t:
                continue
            self._last_received_t = st.t_s
            self.messages.append(
                PageMessage(wall - (now - st.t_s), "received", st.severity, st.text)
            )

    # -- the server threads' side ------------------------------------------------------------
    def count(self, kind: str, text: str, *, quiet: bool = False) -> None:
        """Count one server error by kind and log it (what a client did: a client that went
        away, timed out sending its request, was evicted or refused, a foreign Host: info; a
        repeated listen failure: debug; the rest: warning). Each kind is logged at most once
        per ``LOG_EVERY_S`` (the rest at debug), so a flood of clients never floods the log;
        every one is counted."""
        now = time.monotonic()
        with self._counts_lock:
            self._errors[kind] += 1
            self._last_error = f"{kind}: {text}"
            last = self._logged_at.get(kind, -math.inf)
            if now - last < LOG_EVERY_S:
                quiet = True
            elif not quiet:
                self._logged_at[kind] = now
        level = logging.INFO if kind in _CLIENT_KINDS else logging.WARNING
        log.log(logging.DEBUG if quiet else level, "status page: %s: %s", kind, text)

    def encoded(self) -> tuple[int, bytes]:
        """The latest snapshot as JSON bytes (encoded once per snapshot, on a server thread)."""
        with self._cond:
            seq, snap = self._seq, self._snap
        with self._enc_lock:
            if self._enc[0] != seq:
                self._enc = (seq, encode_snapshot(snap))
            with self._counts_lock:
                self._requests_served += 1
            return self._enc

    def wait_newer(self, seen: int, timeout_s: float) -> tuple[int, bytes] | None:
        """Block (a server thread) until a snapshot newer than ``seen``; None on timeout or
        when closing."""
        with self._cond:
            if self._seq == seen and not self.closing.is_set():
                self._cond.wait(timeout_s)
            if self._seq == seen or self.closing.is_set():
                return None
        return self.encoded()

    def open_stream(self) -> bool:
        with self._counts_lock:
            if self._streams >= self.cfg.max_clients:
                full = True
            else:
                self._streams += 1
                full = False
        if full:
            self.count("refused_busy", f"more than {self.cfg.max_clients} event streams")
        return not full

    def close_stream(self) -> None:
        with self._counts_lock:
            self._streams -= 1


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def encode_snapshot(snap: Mapping[str, Any]) -> bytes:
    """One line of JSON (no NaN: a non-finite number is null; odd types as strings)."""
    try:
        text = json.dumps(snap, separators=(",", ":"), allow_nan=False, default=str)
    except ValueError:
        text = json.dumps(_finite(snap), separators=(",", ":"), allow_nan=False, default=str)
    return text.encode()


def open_status_page(
    cfg: StatusPageConfig, *, clock: Callable[[], float] = time.monotonic
) -> StatusPage | None:
    """A :class:`StatusPage` for the config, or None when ``status_page.enabled`` is false or
    its bundled files cannot be read (a broken install: logged; the service runs without it)."""
    if not cfg.enabled:
        return None
    try:
        return StatusPage(cfg, clock=clock)
    except OSError as e:
        log.error("status page: its bundled files cannot be read (%s); running without it", e)
        return None
