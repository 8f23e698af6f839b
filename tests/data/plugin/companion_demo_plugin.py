"""A plugin package for tests/drivers/test_plugins.py: one codec and one transport, registered by the
entry points the test writes beside it (``companion.codecs``, ``companion.transports``).

The codec reads ``D,<depth in metres>`` lines into depth frames; the transport reads a text
file line by line. Both use only what the registries document for plugins.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, ClassVar, Literal

from drivers.errors import TransportClosed
from drivers.frames import DepthFrame, Frame, Received, Rejection, RejectReason
from drivers.options import opt
from drivers.transports.base import Transport


@dataclass(frozen=True)
class DemoDepthOptions:
    """``codec_options`` of ``demo_depth``: ``scale`` multiplies every depth."""

    scale: float = opt(1.0, lo=0.0, lo_open=True)


class DemoDepthCodec:
    """Demo depth lines ``D,<metres>`` (a test plugin)."""

    kind: ClassVar[Literal["bytes"]] = "bytes"
    Options: ClassVar[type[DemoDepthOptions]] = DemoDepthOptions

    def __init__(self, source: str, scale: float) -> None:
        self.source = source
        self.scale = scale
        self._buf = b""

    @classmethod
    def from_config(cls, source: str, options: DemoDepthOptions) -> DemoDepthCodec:
        return cls(source, options.scale)

    def feed(self, data: bytes, t_host_s: float) -> Iterator[Frame | Rejection]:
        self._buf += data
        out: list[Frame | Rejection] = []
        while b"\n" in self._buf:
            line, self._buf = self._buf.split(b"\n", 1)
            head, _, value = line.partition(b",")
            try:
                depth_m = float(value) * self.scale
            except ValueError:
                depth_m = None
            if head != b"D" or depth_m is None:
                out.append(
                    Rejection(self.source, t_host_s, RejectReason.MALFORMED, "not D,x", line)
                )
            else:
                out.append(DepthFrame(self.source, t_host_s, depth_m, raw=line))
        return iter(out)

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        return iter(())



class DemoBuggyCodec(DemoDepthCodec):
    """A codec with a bug: a ``boom`` line raises (what the frontend must survive)."""

    def feed(self, data: bytes, t_host_s: float) -> Iterator[Frame | Rejection]:
        if b"boom" in data:
            raise ZeroDivisionError("division by zero")
        return super().feed(data, t_host_s)


class DemoBadBuildCodec(DemoDepthCodec):
    """A codec whose construction fails with an error of its own."""

    @classmethod
    def from_config(cls, source: str, options: DemoDepthOptions) -> DemoDepthCodec:
        raise KeyError("calibration_table")

@dataclass(frozen=True)
class DemoFileOptions:
    """``transport = { type = "demo_file", path = "..." }``."""

    path: str = opt()


class DemoFileTransport(Transport):
    """A text file, one line per record (a test plugin)."""

    kind = "bytes"
    Options = DemoFileOptions

    def __init__(
        self, source: str, options: DemoFileOptions, *, clock: Callable[[], float] | None = None
    ) -> None:
        super().__init__(source, clock=clock)
        self.options = options
        self._file: IO[bytes] | None = None

    def _open(self) -> None:
        self._file = Path(self.options.path).open("rb")  # noqa: SIM115 (closed in _close)

    def _read(self, timeout_s: float) -> Received | None:
        assert self._file is not None
        line = self._file.readline()
        if not line:
            raise TransportClosed(f"{self.options.path}: end of file")
        return self._received(line)

    def _close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
