"""One error hierarchy for the whole project.

Every error the bridge raises on purpose derives from :class:`CompanionError`, so callers can
tell our own, expected failures (bad bytes, bad config, a transport that went away) from bugs.
"""

from __future__ import annotations


class CompanionError(Exception):
    """Root of every error raised on purpose by this project."""


class ParseError(CompanionError):
    """Bytes that do not decode into a frame.

    ``raw`` keeps the offending bytes so the rejection can be logged and counted without
    losing data; ``reason`` is the machine-readable cause.
    """

    def __init__(self, message: str, *, raw: bytes = b"", reason: str = "malformed") -> None:
        super().__init__(message)
        self.raw = raw
        self.reason = reason


class ChecksumError(ParseError):
    """The frame's checksum or CRC does not match its content."""

    def __init__(self, message: str, *, raw: bytes = b"") -> None:
        super().__init__(message, raw=raw, reason="checksum")


class TruncatedError(ParseError):
    """The frame ended before all of its fields arrived."""

    def __init__(self, message: str, *, raw: bytes = b"") -> None:
        super().__init__(message, raw=raw, reason="truncated")


class InvalidMeasurementError(ParseError):
    """A well-formed frame whose sensor says the measurement is not valid (status V, NaN, ...)."""

    def __init__(self, message: str, *, raw: bytes = b"", reason: str = "invalid") -> None:
        super().__init__(message, raw=raw, reason=reason)


class ImplausibleError(ParseError):
    """A well-formed frame holding a value outside the sensor's physical range (yaw 540 deg, a
    DVL at 30 m/s): rejected, never wrapped or clipped (``drivers/codecs/limits.py``)."""

    def __init__(self, message: str, *, raw: bytes = b"") -> None:
        super().__init__(message, raw=raw, reason="implausible")


class UnsupportedError(ParseError):
    """A well-formed frame of a kind or variant this codec does not handle."""

    def __init__(self, message: str, *, raw: bytes = b"") -> None:
        super().__init__(message, raw=raw, reason="unsupported")


class TransportError(CompanionError):
    """A transport (serial port, CAN bus, socket, file) failed."""


class TransportTimeout(TransportError):
    """No data arrived within the requested time."""


class TransportClosed(TransportError):
    """The transport was closed or reached its end (end of a replay file)."""


class ConfigError(CompanionError):
    """The configuration is invalid; the message names the key (and file line when known)."""


class SessionError(CompanionError):
    """A session directory is missing, malformed or of an unsupported version."""


class EstimatorError(CompanionError):
    """An estimator was given inputs it cannot use (wrong shape, wrong order, untrained)."""


class MissingExtraError(ConfigError):
    """A feature needs an optional package that is not installed: the service installs without
    the ``research`` (torch) and ``smoother`` (gtsam) extras of ``companion-nav``.

    The message is one line that names what needs the package and how to install it:
    ``engine.estimator: "fixed_lag" needs gtsam: pip install 'companion-nav[smoother]'``.
    """

    def __init__(self, needed_by: str, package: str) -> None:
        extra = EXTRAS[package]
        super().__init__(f"{needed_by} needs {package}: pip install 'companion-nav[{extra}]'")
        self.needed_by = needed_by
        self.package = package
        self.extra = extra


#: The optional packages and the extra of ``companion-nav`` that installs each (pyproject.toml).
EXTRAS: dict[str, str] = {"torch": "research", "gtsam": "smoother", "ray": "ray"}


def require_extra(package: str, needed_by: str) -> None:
    """Raise :class:`MissingExtraError` when ``package`` (a key of :data:`EXTRAS`) is not
    installed. Finds the package without importing it, so a check costs no start-up time."""
    from importlib.util import find_spec

    if find_spec(package) is None:
        raise MissingExtraError(needed_by, package)
