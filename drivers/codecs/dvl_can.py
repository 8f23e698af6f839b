"""DVL and depth over CAN: a codec driven by a DBC file (decoded with cantools).

No subsea DVL speaks CAN natively: a vehicle with a CAN backbone puts a gateway in front of a
serial/Ethernet DVL, and a DBC file describes the frames that gateway sends. This module turns
those frames into :class:`~drivers.frames.DvlFrame` / :class:`~drivers.frames.DepthFrame`
records and back (docs/dvl_can.md describes the default layout).

* :func:`load_dbc` reads a DBC (``None``: the packaged ``drivers/codecs/dbc/dvl_default.dbc``).
* A *mapping* ties our field names (:data:`FIELDS`) to ``"Message.Signal"`` names of that DBC,
  so another gateway's DBC works without code changes. Units come from the DBC's unit strings
  and are converted to SI here, once.
* :class:`DvlCanCodec` (a :class:`~drivers.codecs.base.CanCodec`) pairs the frames of one DVL sample
  by their rolling counter; :class:`DvlCanEncoder` writes frames for the simulator and tests.

``raw`` of every frame and rejection is the CAN frame as bytes (:func:`frame_bytes`): a 4-byte
big-endian identifier word in the SocketCAN ``can_id`` layout (bits 0-28 the identifier, bit 31
extended, bit 30 remote, bit 29 error frame) followed by the data bytes. A DVL sample's ``raw``
is the raws of its frames in the DBC's message order (by identifier), not in arrival order.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, ClassVar, Literal

from drivers.codecs.base import CanMessageLike, parse_options, rejection_from
from drivers.codecs.dbc_layout import (
    DEFAULT_DBC_NAME,
    DEFAULT_MAPPING,
    DEPTH_FIELDS,
    DVL_FIELDS,
    FIELDS,
    ID_MASK,
    STANDARD_GRAVITY_MPS2,
    VELOCITY_FIELDS,
    Decoded,
    DvlCanLayout,
    MessageLayout,
    default_dbc_path,
    load_dbc,
)
from drivers.codecs.dbc_plan import DecodePlan
from drivers.codecs.limits import Limit, Limits
from drivers.errors import ConfigError, InvalidMeasurementError, ParseError
from drivers.frames import (
    CanFrame,
    DepthFrame,
    DvlFrame,
    Frame,
    Rejection,
    RejectReason,
    frame_bytes,
)
from drivers.options import opt

__all__ = [
    "DEFAULT_DBC_NAME",
    "DEFAULT_MAPPING",
    "DEPTH_FIELDS",
    "DVL_FIELDS",
    "FIELDS",
    "STANDARD_GRAVITY_MPS2",
    "DvlCanCodec",
    "DvlCanEncoder",
    "DvlCanLayout",
    "default_dbc_path",
    "load_dbc",
]

#: What a DVL and its depth sensor can report; a sample outside is IMPLAUSIBLE
#: (``drivers/codecs/limits.py``). A velocity the DVL itself flags invalid is not checked.
LIMITS = Limits(
    "dvl_can",
    {
        "velocity_mps": Limit(-10.0, 10.0, "per axis; +-10 m/s is the range of common DVLs"),
        "altitude_m": Limit(0.0, 1000.0, "no DVL tracks the bottom from farther"),
        "depth_m": Limit(-20.0, 11_000.0, "surface (with its noise) to the deepest ocean"),
    },
)

#: Frames received so far for one DVL sample: message name -> (decoded, raw). A plain dict
#: (not a small class around one) because one is made per sample.
_Pending = dict[str, tuple[Decoded, bytes]]


def _positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise ConfigError(f"codec 'dvl_can': {name} must be a positive number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"codec 'dvl_can': {name} must be finite, got {value!r}")
    return float(value)


def _dbc_field(key: str, value: Any) -> str | None:
    """The reader of ``dbc``: a path (relative ones are resolved by whoever read the table:
    the config loader against the config's folder, replay inside the session)."""
    if value is None:
        return None
    if not isinstance(value, str | Path) or not str(value):
        raise ConfigError(f"{key}: must be a path, got {value!r}")
    return str(value)


def _mapping_field(key: str, value: Any) -> dict[str, str] | None:
    """The reader of ``mapping``: field = ``"Message.Signal"`` (a list of them for the
    counter, one per message)."""
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise ConfigError(f"{key}: must be a table of field = 'Msg.Sig'")
    mapping: dict[str, str] = {}
    for name, target in value.items():
        if isinstance(target, list | tuple) and all(isinstance(v, str) for v in target):
            target = ", ".join(target)
        if not isinstance(target, str):
            raise ConfigError(f"{key}.{name}: must be 'Message.Signal', got {target!r}")
        mapping[str(name)] = target
    return mapping


@dataclass(frozen=True)
class DvlCanOptions:
    """``codec_options`` of a ``dvl_can`` source (docs/dvl_can.md): the ``dbc`` file (default:
    the packaged one) and the ``mapping`` of our fields to its signals, the water density
    (``depth_density_kgpm3``) and ``atmospheric_pa`` for depth from pressure, ``max_pending``
    samples open at once, ``limits`` (``name = [lo, hi]`` over :data:`LIMITS`)."""

    dbc: str | None = opt(None, parse=_dbc_field)
    mapping: Mapping[str, str] | None = opt(None, parse=_mapping_field)
    depth_density_kgpm3: float = opt(1025.0, lo=0.0, lo_open=True)
    atmospheric_pa: float = opt(101325.0, lo=0.0)
    max_pending: int = opt(8, lo=1)
    limits: Limits = opt(LIMITS, parse=LIMITS.parse)  # noqa: RUF009 (a field)

    @cached_property
    def layout(self) -> DvlCanLayout:
        """The DBC read and the mapping bound to it: once per options object, shared by the
        codec built from them (a layout is read-only). ConfigError naming the DBC file."""
        return DvlCanLayout(self.dbc, self.mapping)

    def prepare(self) -> None:
        """Read what the options name (the DBC), so that a config's errors are found where it
        is loaded, with its file and line."""
        self.layout  # noqa: B018 (read for its checks; kept for the codec)


class DvlCanCodec:
    """Decode DVL samples and depth readings from CAN frames described by a DBC.

    A DVL sample spread over several messages is complete when every one of them has arrived
    with the same counter value, in any order; it is then yielded as one :class:`DvlFrame`
    whose ``t_host_s`` is the timestamp of the frame that completed it. Up to
    ``max_pending`` consecutive samples (at most half the counter range) may be open at once,
    so frames of neighbouring samples may interleave. A sample is reported INCOMPLETE once a
    frame ``max_pending`` or more counter steps newer arrives, or at :meth:`flush`; counter
    values skipped altogether are reported the same way. A frame older than every open
    sample is a DUPLICATE when its sample was delivered, INCOMPLETE (late) otherwise.

    A velocity the DVL flags as not valid (or sends as the DBC's Invalid value, decoded as
    NaN) is still delivered, with ``velocity_valid`` False. ``bottom_lock`` follows
    ``velocity_valid`` when the mapping has no bottom-lock signal. Depth comes from the depth
    signal, or from pressure as ``(p - atmospheric_pa) / (rho * g)`` when there is no valid
    depth signal.
    """

    kind: ClassVar[Literal["can"]] = "can"
    Options: ClassVar[type[DvlCanOptions]] = DvlCanOptions
    #: The option names (kept for callers that list them).
    OPTIONS = frozenset(DvlCanOptions.__dataclass_fields__)

    def __init__(
        self,
        source: str,
        *,
        dbc: str | Path | None = None,
        mapping: Mapping[str, str] | None = None,
        depth_density_kgpm3: float = 1025.0,
        atmospheric_pa: float = 101325.0,
        max_pending: int = 8,
        limits: Limits = LIMITS,
        layout: DvlCanLayout | None = None,
    ) -> None:
        """``layout``: the DBC and mapping already bound (:attr:`DvlCanOptions.layout`), in
        place of ``dbc`` and ``mapping``."""
        self.source = source
        self.limits = limits
        self.depth_density_kgpm3 = _positive("depth_density_kgpm3", depth_density_kgpm3)
        if isinstance(atmospheric_pa, bool) or not isinstance(atmospheric_pa, int | float):
            raise ConfigError(
                f"codec 'dvl_can': atmospheric_pa must be a number, got {atmospheric_pa!r}"
            )
        if not (math.isfinite(atmospheric_pa) and atmospheric_pa >= 0):
            raise ConfigError(
                f"codec 'dvl_can': atmospheric_pa must be >= 0, got {atmospheric_pa!r}"
            )
        self.atmospheric_pa = float(atmospheric_pa)
        if isinstance(max_pending, bool) or not isinstance(max_pending, int) or max_pending < 1:
            raise ConfigError(
                f"codec 'dvl_can': max_pending must be an integer >= 1, got {max_pending!r}"
            )
        self.layout = DvlCanLayout(dbc, mapping) if layout is None else layout
        modulus = self.layout.counter_modulus or 2
        self.window = max(1, min(max_pending, modulus // 2))
        depth_ml = self.layout.depth_message
        self._plans = {k: DecodePlan(ml, ml is depth_ml) for k, ml in self.layout.by_key.items()}
        self._dvl_names = tuple(m.name for m in self.layout.dvl_messages)
        self._modulus = self.layout.counter_modulus
        # For each counter value c, the counters that stay "delivered" once c is the newest:
        # (c - k) % modulus in 1 .. modulus // 2 - 1 (a table for the usual short counters).
        m = self._modulus
        self._keep_done: tuple[frozenset[int], ...] | None = (
            tuple(frozenset((c - j) % m for j in range(1, m // 2)) for c in range(m))
            if m is not None and m <= 1024
            else None
        )
        self._pending: dict[int, _Pending] = {}
        self._done: set[int] = set()
        self._newest: int | None = None

    @classmethod
    def from_config(cls, source: str, options: DvlCanOptions) -> DvlCanCodec:
        """Build from parsed options (reading the DBC unless :meth:`DvlCanOptions.prepare`
        did); ConfigError naming the DBC file for a file or mapping that does not fit."""
        return cls(
            source,
            depth_density_kgpm3=options.depth_density_kgpm3,
            atmospheric_pa=options.atmospheric_pa,
            max_pending=options.max_pending,
            limits=options.limits,
            layout=options.layout,
        )

    @classmethod
    def from_options(cls, source: str, options: Mapping[str, Any]) -> DvlCanCodec:
        """Build from a config table (:class:`DvlCanOptions`); ConfigError names an unknown or
        ill-typed option."""
        return cls.from_config(source, parse_options("dvl_can", DvlCanOptions, options))

    @property
    def can_filters(self) -> list[dict[str, int | bool]]:
        """python-can ``can_filters`` that pass exactly the frames this codec decodes."""
        return [
            {"can_id": fid, "can_mask": ID_MASK if ext else 0x7FF, "extended": ext}
            for fid, ext in self.layout.by_key
        ]

    @property
    def sensor_clock_wrap_s(self) -> float | None:
        """Period (s) after which the DBC's time-of-validity signal wraps; None if it has none.

        4294967.296 s (2**32 ms) with the default DBC; a user's DBC may differ.
        """
        f = self.layout.fields.get("time_of_validity")
        if f is None or f.signal.is_float or f.signal.is_signed:
            return None
        return float((1 << f.signal.length) * f.signal.scale * f.si_factor)

    def feed_message(self, msg: CanMessageLike) -> Iterator[Frame | Rejection]:
        """Decode one CAN message; yield the frames it completes and every rejection."""
        t = float(msg.timestamp)
        raw = frame_bytes(msg)
        if msg.is_error_frame or msg.is_remote_frame:
            yield self._special_frame(msg, t, raw)
            return
        plan = self._plans.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if plan is not None:
            data = raw[4:]
            n = len(data)
            if msg.dlc == n and n == plan.length:
                try:
                    values = plan.decode(data) if plan.usable else None
                    if values is None:
                        values = plan.layout.decode(data, raw)
                    if plan.is_depth:
                        yield self._depth_frame(values, raw, t)
                        return
                except ParseError as e:
                    yield rejection_from(e, self.source, t)
                    return
                yield from self._dvl_part(plan.name, values, raw, t)  # (a list)
                return
        yield self._rejected(msg, t, raw, plan)

    def _special_frame(self, msg: CanMessageLike, t: float, raw: bytes) -> Rejection:
        """The rejection of an error frame or a remote frame."""
        if msg.is_error_frame:
            return Rejection(self.source, t, RejectReason.ERROR_FRAME, "CAN error frame", raw)
        return Rejection(
            self.source,
            t,
            RejectReason.UNSUPPORTED,
            f"remote frame for ID 0x{msg.arbitration_id:X}",
            raw,
        )

    def _rejected(
        self, msg: CanMessageLike, t: float, raw: bytes, plan: DecodePlan | None
    ) -> Rejection:
        """The rejection of a data frame of an unmapped ID, or of one with the wrong length."""
        if plan is None:
            kind = "extended" if msg.is_extended_id else "standard"
            return Rejection(
                self.source,
                t,
                RejectReason.UNKNOWN_ID,
                f"{kind} ID 0x{msg.arbitration_id:X} is not in the mapped DBC messages",
                raw,
            )
        return Rejection(
            self.source,
            t,
            RejectReason.BAD_DLC,
            f"{plan.name}: DLC {msg.dlc} with {len(raw) - 4} data bytes, expected {plan.length}",
            raw,
        )

    def flush(self, t_host_s: float) -> Iterator[Frame | Rejection]:
        """End of stream: report every open DVL sample as INCOMPLETE and forget the counter."""
        if self._newest is not None:
            newest, modulus = self._newest, self.layout.counter_modulus or 1
            for k in sorted(self._pending, key=lambda k: -((newest - k) % modulus)):
                yield self._incomplete(k, self._pending[k], t_host_s, "at end of stream")
        self._pending.clear()
        self._done.clear()
        self._newest = None

    # -- DVL sample pairing -------------------------------------------------------------

    def _dvl_part(
        self, name: str, values: Decoded, raw: bytes, t: float
    ) -> list[Frame | Rejection]:
        """One decoded DVL message into its sample; what that completes or rejects, in order."""
        modulus = self._modulus
        if modulus is None:
            return [self._checked_frame({name: (values, raw)}, t, None)]
        out: list[Frame | Rejection] = []
        counter = int(values["counter"] or 0)
        newest = self._newest
        if newest is None:
            self._newest = counter
            self._pending[counter] = {}
        elif counter != newest:
            ahead = (counter - newest) % modulus
            if 1 <= ahead <= modulus // 2:
                out += self._advance(newest, counter, modulus, t)
        pending = self._pending.get(counter)
        if pending is None:
            if counter in self._done:
                out.append(
                    Rejection(
                        self.source,
                        t,
                        RejectReason.DUPLICATE,
                        f"{name} for DVL sample {counter}, which was already delivered",
                        raw,
                    )
                )
            else:
                out.append(
                    Rejection(
                        self.source,
                        t,
                        RejectReason.INCOMPLETE,
                        f"late {name} for DVL sample {counter}, already given up",
                        raw,
                    )
                )
            return out
        parts = pending
        if name in parts:
            same = parts[name][1] == raw
            out.append(
                Rejection(
                    self.source,
                    t,
                    RejectReason.DUPLICATE,
                    f"second {name} for DVL sample {counter} "
                    f"({'same data' if same else 'different data'}; the first is kept)",
                    raw,
                )
            )
            return out
        parts[name] = (values, raw)
        if len(parts) == len(self._dvl_names):
            del self._pending[counter]
            self._done.add(counter)
            out.append(self._checked_frame(parts, t, counter))
        return out

    def _checked_frame(
        self, parts: Mapping[str, tuple[Decoded, bytes]], t: float, counter: int | None
    ) -> Frame | Rejection:
        """The sample as a DvlFrame, or its IMPLAUSIBLE rejection (the whole sample's raw)."""
        try:
            return self._dvl_frame(parts, t, counter)
        except ParseError as e:
            return rejection_from(e, self.source, t)

    def _advance(self, newest: int, counter: int, modulus: int, t: float) -> list[Rejection]:
        """Open sample ``counter``, newer than ``newest``; close the samples that fall out."""
        out: list[Rejection] = []
        window = self.window
        step = (counter - newest) % modulus
        skipped = [(newest + k) % modulus for k in range(1, step)] if step > 1 else []
        self._newest = counter
        lost = [k for k in skipped if (counter - k) % modulus >= window] if skipped else []
        if lost:
            out.append(
                Rejection(
                    self.source,
                    t,
                    RejectReason.INCOMPLETE,
                    f"counter gap: {len(lost)} DVL sample(s) never seen "
                    f"(counter {lost[0]}..{lost[-1]})",
                )
            )
        pending = self._pending
        for k in [k for k in pending if (counter - k) % modulus >= window]:
            out.append(self._incomplete(k, pending.pop(k), t, f"counter is now {counter}"))
        for k in skipped:
            if k not in lost:
                pending[k] = {}
        pending[counter] = {}
        keep = self._keep_done
        if keep is not None and 0 <= counter < modulus:
            self._done = self._done & keep[counter]  # done counters are in range(modulus)
        else:
            half = modulus // 2
            self._done = {k for k in self._done if 0 < (counter - k) % modulus < half}
        return out

    def _incomplete(self, counter: int, pending: _Pending, t: float, why: str) -> Rejection:
        names = [m.name for m in self.layout.dvl_messages]
        got = [n for n in names if n in pending]
        missing = [n for n in names if n not in pending]
        raw = b"".join(pending[n][1] for n in got)
        if not got:
            detail = f"counter gap: no frame of DVL sample {counter} arrived ({why})"
        else:
            detail = (
                f"DVL sample {counter} incomplete ({why}): got {', '.join(got)}, "
                f"missing {', '.join(missing)}"
            )
        return Rejection(self.source, t, RejectReason.INCOMPLETE, detail, raw)

    def _dvl_frame(
        self, parts: Mapping[str, tuple[Decoded, bytes]], t: float, counter: int | None
    ) -> DvlFrame:
        values: Decoded = {}
        raws = []
        for name in self._dvl_names:
            decoded, frame_raw = parts[name]
            values.update(decoded)
            raws.append(frame_raw)
        vx = values["velocity_x"]
        vy = values["velocity_y"]
        vz = values["velocity_z"]
        velocity = (
            math.nan if vx is None else vx,
            math.nan if vy is None else vy,
            math.nan if vz is None else vz,
        )
        isfinite = math.isfinite
        valid = (
            values.get("velocity_valid", 1.0) == 1.0
            and isfinite(velocity[0])
            and isfinite(velocity[1])
            and isfinite(velocity[2])
        )
        lock = values["bottom_lock"] == 1.0 if "bottom_lock" in values else valid
        altitude = values.get("altitude")
        if valid or altitude is not None:
            raw = b"".join(raws)
            if valid:
                self.limits.check_all("velocity_mps", velocity, raw)
            if altitude is not None and isfinite(altitude):
                self.limits.check("altitude_m", altitude, raw)
        return DvlFrame(
            self.source,
            t,
            velocity,
            valid,
            lock,
            values.get("altitude"),
            values.get("figure_of_merit"),
            counter,
            t_sensor_s=values.get("time_of_validity"),
            raw=b"".join(raws),
        )

    def _depth_frame(self, values: Decoded, raw: bytes, t: float) -> DepthFrame:
        depth = values.get("depth")
        pressure = values.get("pressure")
        if depth is None:
            if pressure is None:
                raise InvalidMeasurementError(
                    "depth frame carries neither a valid depth nor a valid pressure", raw=raw
                )
            depth = (pressure - self.atmospheric_pa) / (
                self.depth_density_kgpm3 * STANDARD_GRAVITY_MPS2
            )
        if math.isfinite(depth):
            self.limits.check("depth_m", depth, raw)
        return DepthFrame(
            source=self.source,
            t_host_s=t,
            depth_m=depth,
            pressure_pa=pressure,
            temperature_c=values.get("temperature"),
            raw=raw,
        )


class DvlCanEncoder:
    """Write DVL samples and depth readings as CAN frames (simulator, tests, gateways).

    The inverse of :class:`DvlCanCodec` for the same DBC and mapping. Message timestamps are
    the frame's ``t_host_s``; time of validity is ``t_sensor_s`` (wrapped into the signal's
    range, as the sensor clock wraps). Raises ValueError for a frame the DBC cannot carry
    (a value out of range, a missing value with no Invalid value defined, valid but NaN).
    """

    def __init__(
        self,
        dbc: str | Path | None = None,
        mapping: Mapping[str, str] | None = None,
        *,
        depth_density_kgpm3: float = 1025.0,
        atmospheric_pa: float = 101325.0,
    ) -> None:
        self.layout = DvlCanLayout(dbc, mapping)
        self.depth_density_kgpm3 = _positive("depth_density_kgpm3", depth_density_kgpm3)
        self.atmospheric_pa = float(atmospheric_pa)

    def encode_dvl(
        self, frame: DvlFrame, counter: int, channel: str | None = None
    ) -> list[CanFrame]:
        """One DVL sample -> its CAN frames in DBC message order (``counter`` mod the range)."""
        if not self.layout.dvl_messages:
            raise ConfigError(f"{self.layout.dbc_name}: the mapping has no DVL message")
        velocity = frame.velocity_body_mps
        if frame.velocity_valid and not all(map(math.isfinite, velocity)):
            raise ValueError(f"DVL frame is valid but its velocity is not finite: {velocity}")
        values: dict[str, float | None] = {
            n: (v if math.isfinite(v) else None)
            for n, v in zip(VELOCITY_FIELDS, velocity, strict=True)
        }
        values.update(
            velocity_valid=float(frame.velocity_valid),
            bottom_lock=float(frame.bottom_lock),
            altitude=frame.altitude_m,
            figure_of_merit=frame.figure_of_merit_mps,
            time_of_validity=frame.t_sensor_s,
            counter=float(counter % (self.layout.counter_modulus or 1)),
        )
        if "time_of_validity" in self.layout.fields and frame.t_sensor_s is None:
            raise ValueError("DVL frame has no t_sensor_s but the DBC carries a time of validity")
        return [
            self._message(m, m.encode(values), frame.t_host_s, channel)
            for m in self.layout.dvl_messages
        ]

    def encode_depth(self, frame: DepthFrame, channel: str | None = None) -> CanFrame:
        """One depth reading -> its CAN frame. Pressure is derived from depth when absent."""
        ml = self.layout.depth_message
        if ml is None:
            raise ConfigError(f"{self.layout.dbc_name}: the mapping has no depth message")
        pressure = frame.pressure_pa
        if pressure is None and "depth" not in self.layout.fields:
            pressure = (
                frame.depth_m * self.depth_density_kgpm3 * STANDARD_GRAVITY_MPS2
                + self.atmospheric_pa
            )
        values = {"depth": frame.depth_m, "pressure": pressure, "temperature": frame.temperature_c}
        return self._message(ml, ml.encode(values), frame.t_host_s, channel)

    @staticmethod
    def _message(ml: MessageLayout, data: bytes, t_host_s: float, channel: str | None) -> CanFrame:
        frame_id, extended = ml.key
        return CanFrame(
            timestamp=t_host_s,
            arbitration_id=frame_id,
            is_extended_id=extended,
            dlc=len(data),
            data=bytes(data),
            channel=channel,
        )
