"""Where independent jobs run: local worker processes (the default) or a Ray cluster.

The research stages are lists of independent jobs (a table per session, a model per fold, a
calibration per model and method, an estimator per trajectory, a smoother per session). Each
stage hands its list to an :class:`Executor` and gets the results back *in the order given*,
whichever finished first, so the numbers never depend on where or in which order jobs ran:
the same seeds give the same report on one process, on local workers and on Ray.

- :class:`LocalExecutor`: ``workers`` processes of this machine (``ProcessPoolExecutor``); one
  worker, or a single job, runs inline. Jobs the standard ``pickle`` cannot carry (closures:
  ``portable=False``) run inline too, as they always did.
- :class:`RayExecutor`: one Ray task per job (``--ray local[:N]`` starts a Ray instance on this
  machine with N CPUs, ``--ray auto`` joins the cluster Ray finds, ``--ray ADDRESS`` a given
  head). Ray's serialiser carries closures, so every job is distributed; a large input shared
  by many jobs goes through the object store once (:meth:`RayExecutor.map`'s ``shared``). A
  task whose worker died (killed, out of memory, node lost) is submitted again, up to
  ``retries`` times, and named in the log; an exception raised by the job itself is the job's
  error and is raised here unchanged.

Ray is an optional extra (``pip install 'companion-nav[ray]'``); :func:`make_executor` says so
in one line when it is missing.
"""

from __future__ import annotations

import logging
import os
import re
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Protocol, TypeVar

from drivers.errors import ConfigError, require_extra

R = TypeVar("R")

log = logging.getLogger("companion.executor")

#: Called with the index of each job as it finishes (for progress bars).
OnDone = Callable[[int], None]


class Executor(Protocol):
    """Runs ``fn`` over ``items`` and returns the results in the order of ``items``."""

    @property
    def name(self) -> str: ...

    @property
    def workers(self) -> int: ...

    def map(
        self,
        fn: Callable[..., R],
        items: Sequence[Any],
        *,
        names: Sequence[str] | None = None,
        on_done: OnDone | None = None,
        portable: bool = True,
        shared: Any = None,
    ) -> list[R]:
        """``[fn(item) for item in items]`` (``fn(shared, item)`` when ``shared`` is given).
        ``names``: how the log names each job; ``portable``: ``fn`` and the items can be
        pickled by the standard library (module-level functions, plain data)."""
        ...

    def close(self) -> None: ...


def _call(fn: Callable[..., R], shared: Any, item: Any) -> R:
    return fn(item) if shared is None else fn(shared, item)


class _WorkerMemo:
    """The last ``(fn, shared)`` a Ray worker process fetched, by object id: every job of a
    stage reads the same large input (trajectories, models, predictions), which is fetched
    and rebuilt once per worker instead of once per job."""

    key: str | None = None
    value: Any = None


def _ray_call(box: list[Any], item: Any) -> Any:
    """A Ray task: ``box`` holds the object ref of ``(fn, shared)`` (boxed, so that Ray does
    not resolve it before the memo is consulted)."""
    import ray

    ref = box[0]
    key = ref.hex()
    if _WorkerMemo.key != key:
        _WorkerMemo.value = None  # let the previous stage's input go first
        _WorkerMemo.value = ray.get(ref)
        _WorkerMemo.key = key
    fn, shared = _WorkerMemo.value
    return _call(fn, shared, item)


class LocalExecutor:
    """``workers`` processes of this machine; inline for one worker or one job."""

    def __init__(self, workers: int = 1) -> None:
        if workers < 1:
            raise ConfigError(f"workers must be >= 1 (got {workers})")
        self._workers = workers

    @property
    def name(self) -> str:
        return f"local processes ({self._workers})"

    @property
    def workers(self) -> int:
        return self._workers

    def map(
        self,
        fn: Callable[..., R],
        items: Sequence[Any],
        *,
        names: Sequence[str] | None = None,
        on_done: OnDone | None = None,
        portable: bool = True,
        shared: Any = None,
    ) -> list[R]:
        del names  # local jobs fail with their own traceback
        if self._workers <= 1 or len(items) <= 1 or not portable:
            out: list[R] = []
            for i, item in enumerate(items):
                out.append(_call(fn, shared, item))
                if on_done is not None:
                    on_done(i)
            return out
        results: dict[int, R] = {}
        with ProcessPoolExecutor(max_workers=min(self._workers, len(items))) as pool:
            futures = {pool.submit(_call, fn, shared, item): i for i, item in enumerate(items)}
            for fut in as_completed(futures):
                i = futures[fut]
                results[i] = fut.result()
                if on_done is not None:
                    on_done(i)
        return [results[i] for i in range(len(items))]

    def close(self) -> None:
        return None


#: ``--ray`` values: ``local`` / ``local:N`` (a Ray instance started here), ``auto`` (the
#: cluster Ray finds: RAY_ADDRESS, or a ``ray start`` on this machine), or a head address.
_LOCAL = re.compile(r"^local(?::(\d+))?$")


#: Ray's switch (read at import) that keeps a single-machine instance on 127.0.0.1.
LOOPBACK_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"

#: Seconds to wait for a Ray head's port before saying it cannot be reached (Ray itself would
#: retry for minutes).
PROBE_S = 5.0


#: The HTTP/2 connection preface and an empty SETTINGS frame: what a gRPC client sends first.
_H2_HELLO = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def probe_head(address: str) -> None:
    """Raise ConfigError unless the head of ``address`` (``auto`` with ``RAY_ADDRESS``,
    ``HOST:PORT`` or ``ray://HOST:PORT``) accepts a connection and answers as a gRPC server
    (an HTTP/2 SETTINGS frame) within :data:`PROBE_S` each; ``auto`` without ``RAY_ADDRESS``
    is left to Ray, which answers at once."""
    import socket

    target = os.environ.get("RAY_ADDRESS", "") if address == "auto" else address
    if not target or target == "auto":
        return
    client = target.startswith("ray://")
    hostport = target.split("://", 1)[-1].rstrip("/")
    host, _, port = hostport.rpartition(":")
    if not host:
        host, port = hostport, ("10001" if client else "6379")
    where = f"--ray {address}: cannot reach a Ray cluster at {host}:{port}"
    hint = "start one with ray start --head, or use --ray local[:N]"
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=PROBE_S) as conn:
            # Ray's head (and its client server) speak gRPC: an HTTP/2 server answers the
            # connection preface with a SETTINGS frame. Anything else at that port (a web
            # server, another service) would keep ray.init retrying for minutes.
            conn.settimeout(PROBE_S)
            conn.sendall(_H2_HELLO)
            head = b""
            while len(head) < 9:
                chunk = conn.recv(9 - len(head))
                if not chunk:
                    break
                head += chunk
    except (OSError, ValueError) as e:
        why = e.strerror if isinstance(e, OSError) and e.strerror else type(e).__name__
        raise ConfigError(f"{where} ({why}); {hint}") from None
    if len(head) < 9 or head[3] != 0x04:
        raise ConfigError(f"{where} (something answers there, but not Ray's gRPC); {hint}")


class RayExecutor:
    """One Ray task per job (module docstring). ``address``: ``local[:N]``, ``auto`` or an
    address for ``ray.init``; an already initialised Ray (a test's ``ray.init``) is used as
    it is and left running by :meth:`close`."""

    def __init__(self, address: str, *, retries: int = 2) -> None:
        local = _LOCAL.match(address)
        bad_cpus = local is not None and local[1] is not None and int(local[1]) < 1
        if (local is None and address.startswith("local")) or bad_cpus:
            raise ConfigError(f"--ray {address}: local or local:N, N a whole number of CPUs >= 1")
        require_extra("ray", f"--ray {address}")
        if local and "ray" not in sys.modules:
            # A local instance listens on loopback only: Ray otherwise binds its head to the
            # machine's network address (it reads this switch when it is imported).
            os.environ.setdefault(LOOPBACK_SWITCH, "0")
        import ray

        self._ray = ray
        self.retries = retries
        self._owned = False
        self._address = address
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {
                "include_dashboard": False,
                "log_to_driver": False,
                "logging_level": logging.WARNING,
                "configure_logging": False,
            }
            try:
                if local is not None:
                    cpus = int(local[1]) if local[1] else (os.cpu_count() or 1)
                    ray.init(num_cpus=cpus, _node_ip_address="127.0.0.1", **kwargs)
                else:
                    probe_head(address)
                    ray.init(address=address, **kwargs)
            except ConfigError:
                raise
            except (ConnectionError, RuntimeError, ValueError) as e:
                if address == "auto" and "Could not find any running Ray instance" in str(e):
                    raise ConfigError(
                        "--ray auto: no running Ray cluster found here (start one with ray "
                        "start --head, set RAY_ADDRESS to its head, or use --ray local[:N])"
                    ) from None
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise ConfigError(f"--ray {address}: cannot reach a Ray cluster: {first}") from e
            self._owned = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self._workers = max(1, cpus)
        self._task = ray.remote(num_cpus=1, max_retries=0)(_ray_call)

    @property
    def name(self) -> str:
        return f"Ray ({self._address}, {self._workers} CPU)"

    @property
    def workers(self) -> int:
        return self._workers

    def map(
        self,
        fn: Callable[..., R],
        items: Sequence[Any],
        *,
        names: Sequence[str] | None = None,
        on_done: OnDone | None = None,
        portable: bool = True,
        shared: Any = None,
    ) -> list[R]:
        del portable  # Ray's serialiser carries closures
        ray = self._ray
        if not items:
            return []
        labels = list(names) if names is not None else [f"job {i}" for i in range(len(items))]
        box = [ray.put((fn, shared))]
        lost: tuple[type[BaseException], ...] = (
            ray.exceptions.WorkerCrashedError,
            ray.exceptions.NodeDiedError,
            ray.exceptions.ObjectLostError,
            ray.exceptions.OwnerDiedError,
        )

        def submit(i: int) -> Any:
            return self._task.remote(box, items[i])

        pending = {submit(i): i for i in range(len(items))}
        tries = dict.fromkeys(range(len(items)), 0)
        results: dict[int, R] = {}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            i = pending.pop(ref)
            try:
                results[i] = ray.get(ref)
            except lost as e:
                tries[i] += 1
                if tries[i] > self.retries:
                    raise ConfigError(
                        f"ray: {labels[i]} lost its worker {tries[i]} times: {type(e).__name__}"
                    ) from e
                log.warning(
                    "ray: %s lost its worker (%s); retry %d of %d",
                    labels[i], type(e).__name__, tries[i], self.retries,
                )  # fmt: skip
                pending[submit(i)] = i
                continue
            except ray.exceptions.RayTaskError as e:
                # The job's own exception: raise it as the job raised it (its traceback in
                # the worker is kept as the note).
                cause = getattr(e, "cause", None)
                if isinstance(cause, BaseException):
                    raise cause from e
                raise
            if on_done is not None:
                on_done(i)
        return [results[i] for i in range(len(items))]

    def close(self) -> None:
        if self._owned and self._ray.is_initialized():
            self._ray.shutdown()
        self._owned = False


def _invoke(call: Callable[[], R]) -> R:
    return call()


def run_one(executor: Executor, call: Callable[[], R], name: str) -> R:
    """``call()`` as one job of ``executor`` (inline locally; one Ray task on a cluster, so
    a single training or calibration runs where the cluster has room for it)."""
    return executor.map(_invoke, [call], names=[name])[0]


def make_executor(ray: str | None, workers: int = 1) -> LocalExecutor | RayExecutor:
    """The executor a command's ``--ray`` / ``--workers`` ask for: Ray when ``ray`` is given
    (``local[:N]``, ``auto`` or an address), else ``workers`` local processes. Raises
    MissingExtraError (one line: how to install it) when Ray is not installed, ConfigError
    when the cluster cannot be reached."""
    if ray is None:
        return LocalExecutor(workers)
    if not ray.strip():
        raise ConfigError("--ray needs local, local:N, auto or a cluster address")
    return RayExecutor(ray.strip())
