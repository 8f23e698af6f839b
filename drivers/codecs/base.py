"""The two codec shapes every driver implements, and helpers they share.

A codec is pure: it is *pushed* data (bytes with the host time of their arrival, or CAN
messages carrying their own host timestamp) and yields typed frames or :class:`Rejection`
records. It owns no port and reads no clock, so the same code runs on a live serial port, on a
pseudo-terminal in a test and on a recorded session.

A codec *class* (:class:`CodecClass`) says what it reads (``kind``), declares its settings as a
frozen dataclass (``Options``, read by :func:`drivers.options.parse_table` like every other
settings table) and is built from a parsed one (``from_config``): the registry and plugins
rely on nothing else.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator, Mapping
from typing import Any, ClassVar, Literal, Protocol, TypeVar, runtime_checkable

from drivers.errors import ConfigError, ParseError
from drivers.frames import Frame, Rejection, RejectReason
from drivers.options import parse_table

T = TypeVar("T")


@runtime_checkable
class ByteCodec(Protocol):
    """A codec for a byte stream (serial port, UDP datagrams)."""

    source: str

    def feed(self, data: bytes, t_host_s: float) -> Iterator[Frame | Rejection]:
        """Push bytes received at ``t_host_s``; yield every frame completed and every rejection."""
        ...

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: report whatever is buffered and can never complete."""
        ...


class CanMessageLike(Protocol):
    """The parts of a CAN frame a CAN codec reads: a :class:`~drivers.frames.CanFrame` or a
    python-can ``Message`` (``timestamp`` is host monotonic seconds)."""

    @property
    def timestamp(self) -> float: ...
    @property
    def arbitration_id(self) -> int: ...
    @property
    def is_extended_id(self) -> bool: ...
    @property
    def is_error_frame(self) -> bool: ...
    @property
    def is_remote_frame(self) -> bool: ...
    @property
    def dlc(self) -> int: ...
    @property
    def data(self) -> bytes | bytearray: ...


@runtime_checkable
class CanCodec(Protocol):
    """A codec for CAN frames (python-can ``Message`` objects)."""

    source: str

    def feed_message(self, msg: CanMessageLike) -> Iterator[Frame | Rejection]:
        """Push one received CAN message; yield frames completed and rejections."""
        ...

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: report incomplete multi-frame samples."""
        ...


class CodecClass(Protocol):
    """What the registry needs of a codec class (a built-in or a plugin's)."""

    #: ``"bytes"`` (a :class:`ByteCodec`) or ``"can"`` (a :class:`CanCodec`).
    kind: ClassVar[Literal["bytes", "can"]]
    #: The frozen dataclass of its ``codec_options``.
    Options: ClassVar[type[Any]]

    @classmethod
    def from_config(cls, source: str, options: Any) -> ByteCodec | CanCodec:
        """A codec for ``source`` from parsed ``Options`` (ConfigError for what parsing alone
        cannot check, such as a DBC file)."""
        ...


def rejection_from(err: ParseError, source: str, t_host_s: float) -> Rejection:
    """Turn a raised :class:`ParseError` into a counted :class:`Rejection` record."""
    try:
        reason = RejectReason(err.reason)
    except ValueError:
        reason = RejectReason.MALFORMED
    return Rejection(source, t_host_s, reason, str(err), err.raw)


def check_options(codec: str, options: Mapping[str, Any], allowed: set[str]) -> None:
    """Raise :class:`ConfigError` naming any option key the codec does not know."""
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise ConfigError(
            f"codec {codec!r}: unknown option(s) {', '.join(unknown)}; "
            f"known: {', '.join(sorted(allowed)) or '(none)'}"
        )


def parse_options(codec: str, cls: type[T], table: Mapping[str, Any], key: str | None = None) -> T:
    """A codec's ``Options`` dataclass ``cls`` from its ``codec_options`` table.

    ``key`` is where the table sits in its file (``sources.ins.codec_options``), so that an error
    names the option's own key and line; without it errors name the codec. Raises ConfigError:
    unknown options (as :func:`check_options` words it), then any wrong type or range.
    """
    where = key or f"codec {codec!r}: codec_options"
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: must be a table, got {table!r}")
    if key is None:  # no file to point into: the codec's own wording
        check_options(codec, table, {f.name for f in dataclasses.fields(cls)})  # type: ignore[arg-type]
    # In a file, an unknown option is an unknown key like any other: named, so its line is found.
    return parse_table(cls, table, where)
