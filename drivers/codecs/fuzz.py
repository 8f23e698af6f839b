"""Hostile inputs for every registered codec, and the check that nothing but frames and counted
rejections comes out of them.

One copy of the fuzzer, shared by ``tests/drivers/test_codec_fuzz.py`` (a few thousand inputs per codec,
seeded) and ``bench/bench_fuzz.py`` (>= 1e5 per codec). Pure: seeds are built with the codecs'
own encoders, every input comes from a seeded :class:`random.Random`, no I/O, no clock.

Each input is one valid record of the codec (a sentence, a JSON report, a PD6 ensemble, a
Ping360 message, a DVL sample's CAN frames) with one to four mutations: bit flips, byte
insertions and deletions, truncation, a number replaced by a hostile token (digit runs of
300-5000 digits, ``1e999``, ``NaN``, ``Infinity``), a JSON value replaced by a huge integer, a
wrong type or deeply nested arrays, and whole lines of nesting. Most mutated records get their
checksum recomputed, so the decoders behind the checksum are reached, and the bytes are fed in
random chunks. :func:`run` feeds them and sorts what comes out (:class:`Tally`): frames,
rejections, *raised* (a ParseError out of ``feed``: the contract says never), *escapes* (any
other exception: a crash of the service) and *non-finite* frames (a NaN or inf in a frame
field that a consumer would read). The last three must be zero.
"""

from __future__ import annotations

import dataclasses
import json
import math
import random
import re
import time
import typing
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from drivers.codecs.base import ByteCodec, CanCodec
from drivers.codecs.framing import crc16_xmodem, nmea_xor
from drivers.codecs.registry import CODECS, make_codec
from drivers.errors import ParseError
from drivers.frames import CanFrame, Frame, Rejection

_FRAME_TYPES = typing.get_args(Frame)
_NUMBER = re.compile(rb"[-+]?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
#: Fields a frame may hold as NaN by design (``t_valid_s`` before the clock sets it).
_NAN_ALLOWED = frozenset({"t_valid_s"})


def _digits(rnd: random.Random) -> str:
    n = rnd.choice((300, 309, 310, 311, 401, 1000, 4300, 4301, 5000, rnd.randint(300, 5000)))
    head = rnd.choice(("", "-", "+", "0.", "-0.", "1."))
    return head + "".join(rnd.choice("0123456789") for _ in range(min(n, 40))) + "9" * (n - 40)


def hostile_token(rnd: random.Random) -> str:
    """A number-shaped text a peer might send: huge, non-finite, or barely a number."""
    r = rnd.random()
    if r < 0.35:
        return _digits(rnd)
    return rnd.choice(
        (
            "1e999",
            "-1e999",
            "1e-999",
            "1E+308",
            "1.8e308",
            "-1.7976931348623157e309",
            "4.9e-324",
            "NaN",
            "nan",
            "-NaN",
            "Infinity",
            "-Infinity",
            "inf",
            "-inf",
            "1_000",
            "0x1F",
            "",
            "-",
            ".",
            "+.",
            "1e",
            "-0",
            "1" + "0" * 400,
            "0." + "0" * 400 + "1",
            "1e" + "9" * 400,
            "99999",
            "-32768",
            "18446744073709551616",
        )
    )


def hostile_json(rnd: random.Random) -> str:
    """A JSON value text a peer might send in place of a number or a field."""
    r = rnd.random()
    if r < 0.3:
        return _digits(rnd).lstrip("+")
    if r < 0.45:
        depth = rnd.choice((10, 100, 1000, 1000, 10000, 10000, 100000))
        return "[" * depth + "]" * depth
    return rnd.choice(
        (
            "1e999",
            "-1e999",
            "1e308",
            "1e300",
            "-1e300",
            "NaN",
            "Infinity",
            "-Infinity",
            "null",
            "true",
            "false",
            '"1.0"',
            '"\\ud800"',
            '"\\udfff\\u0000\\u001b[2J"',
            '"' + "x" * 1000 + '"',
            "[]",
            "{}",
            "[1, 2, 3]",
            '{"a": 1}',
            "-0.0",
            "0",
            "-1",
            "30.0",
            "1" + "0" * 400,
            "-" + "9" * 401,
        )
    )


# --- checksum repair: a mutated record with a good checksum reaches the decoder -------------------


def _fix_nmea(line: bytes) -> bytes:
    """Recompute an NMEA XOR (``*HH``) or VectorNav CRC-16 (``*HHHH``) over ``$...*``."""
    start, star = line.find(b"$"), line.rfind(b"*")
    if start < 0 or star < start:
        return line
    body = line[start + 1 : star]
    tail = line[star + 1 :]
    width = 4 if re.match(rb"[0-9A-Fa-f]{4}(?![0-9A-Fa-f])", tail) else 2
    cs = crc16_xmodem(body) if width == 4 else nmea_xor(body)
    end = star + 1 + width
    return line[: star + 1] + f"{cs:0{width}X}".encode() + line[end:]


def _fix_wl_serial(line: bytes) -> bytes:
    from drivers.codecs.wl_dvl_serial import crc8_07

    star = line.rfind(b"*")
    if star < 0:
        return line
    return line[: star + 1] + f"{crc8_07(line[:star]):02x}".encode() + line[star + 3 :]


def _fix_ping360(msg: bytes) -> bytes:
    """Set the payload length to what is there and recompute the byte-sum checksum."""
    if len(msg) < 10 or not msg.startswith(b"BR"):
        return msg
    body = bytearray(msg[:-2])
    if len(body) >= 4:
        body[2:4] = (len(body) - 8).to_bytes(2, "little")
    return bytes(body) + (sum(body) & 0xFFFF).to_bytes(2, "little")


def _fix_lines(fix: Callable[[bytes], bytes]) -> Callable[[bytes], bytes]:
    def fixed(data: bytes) -> bytes:
        return b"\n".join(fix(line) for line in data.split(b"\n"))

    return fixed


# --- seeds: one valid record each, written by the codecs' own encoders -------------------------


def _seeds_vectornav() -> list[bytes]:
    from drivers.codecs.vectornav import encode_vnymr
    from drivers.frames import InsFrame

    out = []
    for i, cs in enumerate(("xor", "crc16", "xor")):
        f = InsFrame(
            "ins",
            0.0,
            0.1 + i,
            0.02,
            -0.03,
            (0.001, 0.002, 0.01),
            (0.1, -0.05, -9.79),
            (0.2, 0, 0.4),
        )
        out.append(encode_vnymr(f, cs))  # type: ignore[arg-type]
    return out


def _seeds_gga() -> list[bytes]:
    from drivers.codecs.gga import encode_gga
    from drivers.frames import ReferenceFix

    return [
        encode_gga(
            ReferenceFix("rtk", 0.0, 30.7 + i, 114.35, 10.0, 4, 12, 0.7, t_sensor_s=36000.0 + i)
        )
        for i in range(3)
    ]


def _seeds_usbl() -> list[bytes]:
    from drivers.codecs.usbl import encode_psimssb, encode_psonlld
    from drivers.frames import UsblFix
    from drivers.geodesy import GeoPoint

    fix = UsblFix("usbl", 0.0, 28.8114807, -87.80925696, 12.0, 0.8, "1", t_sensor_s=61200.5)
    out = [encode_psonlld(fix, 1.5, 1.0, 30.0, 0.2)]
    here = GeoPoint(28.81, -87.81)
    out.append(encode_psimssb(fix, transceiver=here))
    out.append(encode_psimssb(fix, transceiver=here, coordinate_system="U", utm_zone="16N"))
    out.append(encode_psimssb(fix, transceiver=here, coordinate_system="R"))
    return out


def _seeds_ping360() -> list[bytes]:
    from drivers.codecs.ping360 import encode_device_data
    from drivers.frames import SonarPing

    return [
        encode_device_data(
            SonarPing(
                "sonar", 0.0, k * math.tau / 400, 1, 1, 32e-6, 2e-6, 750e3, bytes(range(n % 256))
            )
        )
        for k, n in ((0, 40), (100, 200), (399, 1))
    ]


def _seeds_wl_dvl_json() -> list[bytes]:
    from drivers.codecs import wl_dvl_json as m
    from drivers.frames import DvlBeam, DvlBeams, DvlDeadReckoning, DvlFrame

    f = DvlFrame(
        "dvl", 0.0, (0.4, -0.03, 0.01), True, True, 2.5, 0.002, None, (1e-6,) * 9, t_sensor_s=1.7e9
    )
    beams = DvlBeams("dvl", 0.0, tuple(DvlBeam(i, 0.1, 2.5, -30.0, -90.0, True) for i in range(4)))
    dr = DvlDeadReckoning("dvl", 0.0, (1.0, -2.0, 0.5), 0.3, 0.01, -0.02, 1.5, True)
    return [
        m.encode_velocity(f, beams),
        m.encode_position(dr),
        m.encode_response("set_config", True, result={"speed_of_sound": 1475}),
        m.encode_response("set_config", False, "bad parameter"),
    ]


def _seeds_wl_dvl_serial() -> list[bytes]:
    from drivers.codecs import wl_dvl_serial as m
    from drivers.frames import DvlFrame

    f = DvlFrame(
        "dvl",
        0.0,
        (0.412, -0.031, 0.008),
        True,
        True,
        2.57,
        0.002,
        None,
        (4e-6,) * 9,
        t_sensor_s=1.7e9,
    )
    wrp = {
        "time_stamp": 1.7e9,
        "x": 1.25,
        "y": -0.5,
        "z": 0.2,
        "pos_std": 0.31,
        "roll": 0.0,
        "pitch": 0.0,
        "yaw": 28.6,
        "status": 0,
    }
    wru = {"id": 0, "velocity": 0.7, "distance": 1.2, "rssi": -30.0, "nsd": -90.0}
    return [
        m.encode_wrz(f),
        m.encode("wrp", wrp),
        m.encode("wru", wru),
        m.build("wra"),
        m.build("wrn,1"),
    ]


def _seeds_nortek_dvl() -> list[bytes]:
    from drivers.codecs import nortek_dvl as m
    from drivers.frames import DvlFrame

    f = DvlFrame("dvl", 0.0, (0.5, -0.1, 0.02), True, True, 3.2, 0.004, t_sensor_s=1.7e9)
    bad = DvlFrame("dvl", 0.0, (0.0,) * 3, False, False, None, None, t_sensor_s=1.7e9)
    return [m.encode_frame(f), m.encode_frame(f, "PNORBT9", 0.1), m.encode_frame(bad)]


def _seeds_pd6() -> list[bytes]:
    from drivers.codecs import pd6 as m
    from drivers.frames import DvlFrame

    f = DvlFrame("dvl", 0.0, (0.5, -0.1, 0.02), True, True, 3.2, 0.004, t_sensor_s=45000.25)
    bad = DvlFrame("dvl", 0.0, (0.0,) * 3, False, False, None, None, t_sensor_s=100.0)
    return [m.encode_ensemble(f), m.encode_ensemble(bad)]


def _seeds_wl_ugps() -> list[bytes]:
    from drivers.codecs import wl_ugps as m

    acoustic = {"x": 10.5, "y": -3.2, "z": 12.0, "std": 0.4, "position_valid": True}
    master = {"lat": 43.1, "lon": -70.7, "orientation": 45.0, "numsats": 9, "hdop": 0.9}
    return [m.encode_poll(1.0 + i, dict(acoustic, x=10.5 + i), master) for i in range(3)]


SEEDS: dict[str, Callable[[], list[bytes]]] = {
    "vectornav": _seeds_vectornav,
    "gga": _seeds_gga,
    "usbl": _seeds_usbl,
    "ping360": _seeds_ping360,
    "wl_dvl_json": _seeds_wl_dvl_json,
    "wl_dvl_serial": _seeds_wl_dvl_serial,
    "nortek_dvl": _seeds_nortek_dvl,
    "pd6": _seeds_pd6,
    "wl_ugps": _seeds_wl_ugps,
}
_FIX: dict[str, Callable[[bytes], bytes]] = {
    "vectornav": _fix_lines(_fix_nmea),
    "gga": _fix_lines(_fix_nmea),
    "usbl": _fix_lines(_fix_nmea),
    "nortek_dvl": _fix_lines(_fix_nmea),
    "wl_dvl_serial": _fix_lines(_fix_wl_serial),
    "ping360": _fix_ping360,
}
_JSON = frozenset({"wl_dvl_json", "wl_ugps"})
#: Codec options for the fuzz run (the USBL's cartesian sentence needs a transceiver).
OPTIONS: dict[str, dict[str, Any]] = {
    "usbl": {
        "transceiver_latitude_deg": 28.81,
        "transceiver_longitude_deg": -87.81,
        "utm_zone": "16N",
    },
}


# --- mutations --------------------------------------------------------------------------------


def mutate_bytes(data: bytes, rnd: random.Random) -> bytes:
    """One blind byte-level mutation: flip, set, insert, delete, truncate, duplicate."""
    if not data:
        return bytes(rnd.randrange(256) for _ in range(rnd.randint(1, 8)))
    b = bytearray(data)
    i = rnd.randrange(len(b))
    op = rnd.randrange(7)
    if op == 0:
        b[i] ^= 1 << rnd.randrange(8)
    elif op == 1:
        b[i] = rnd.randrange(256)
    elif op == 2:
        ins = rnd.choice((b"\n", b"\r", b"$", b"*", b",", b":", b"{", b"}", b'"', b"\x00", b"BR"))
        b[i:i] = ins if rnd.random() < 0.7 else bytes(rnd.randrange(256) for _ in range(8))
    elif op == 3:
        del b[i : i + rnd.randint(1, 16)]
    elif op == 4:
        del b[i:]
    elif op == 5:
        j = rnd.randrange(len(b))
        b[i:i] = b[min(i, j) : max(i, j)]
    else:
        b = b * 2
    return bytes(b)


def mutate_number(data: bytes, rnd: random.Random, token: Callable[[random.Random], str]) -> bytes:
    """One number of ``data`` replaced by a hostile token (or the token inserted somewhere)."""
    spans = [m.span() for m in _NUMBER.finditer(data)]
    text = token(rnd).encode()
    if not spans:
        i = rnd.randrange(len(data) + 1)
        return data[:i] + text + data[i:]
    a, z = rnd.choice(spans)
    return data[:a] + text + data[z:]


_PLACEHOLDER = "\x00hostile\x00"


def _leaves(obj: Any, path: tuple[Any, ...] = ()) -> Iterable[tuple[Any, ...]]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield path + (k,)
            yield from _leaves(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield path + (i,)
            yield from _leaves(v, path + (i,))


def _replace(obj: Any, path: tuple[Any, ...], value: Any) -> None:
    for key in path[:-1]:
        obj = obj[key]
    obj[path[-1]] = value


def mutate_json(data: bytes, rnd: random.Random) -> bytes:
    """A JSON line with one value (or the body of a nested JSON answer, as UGPS polls hold)
    replaced by hostile JSON text, written back as JSON so it reaches the decoder."""
    try:
        obj = json.loads(data)
        json.dumps(obj)  # can it be written back (nesting the decoder took but dumps won't)?
    except (ValueError, RecursionError):
        return mutate_number(data, rnd, hostile_json)
    token = hostile_json(rnd)
    bodies = [p for p in _leaves(obj) if p[-1] == "body"]
    inner: Any = None
    if bodies and rnd.random() < 0.8:  # a UGPS answer: mutate inside the inner document
        path = rnd.choice(bodies)
        inner = obj
        for k in path:
            inner = inner[k]
    if isinstance(inner, str):
        inner_text = (
            mutate_json(inner.encode("utf-8", "surrogatepass"), rnd)
            .decode("utf-8", "replace")
            .rstrip("\n")
        )
        _replace(obj, path, inner_text)
        return json.dumps(obj).encode() + b"\n"
    paths = list(_leaves(obj))
    if not paths or rnd.random() < 0.1:
        return token.encode() + b"\n"
    _replace(obj, rnd.choice(paths), _PLACEHOLDER)
    text = json.dumps(obj).replace(json.dumps(_PLACEHOLDER), token)
    return text.encode() + b"\n"


def mutate(codec: str, seed: bytes, rnd: random.Random) -> bytes:
    """``seed`` with one to four mutations, its checksum (if any) recomputed 80 % of the time."""
    data = seed
    for _ in range(rnd.choice((1, 1, 2, 3, 4))):
        r = rnd.random()
        if codec in _JSON and r < 0.6:
            data = mutate_json(data, rnd)
        elif codec not in _JSON and codec != "ping360" and r < 0.5:
            data = mutate_number(data, rnd, hostile_token)
        else:
            data = mutate_bytes(data, rnd)
    fix = _FIX.get(codec)
    if fix is not None and rnd.random() < 0.8:
        data = fix(data)
    return data


def mutate_can(frames: Sequence[CanFrame], rnd: random.Random) -> list[CanFrame]:
    """A DVL sample's CAN frames with one to four mutations of ids, DLCs, data and flags."""
    out = list(frames)
    for _ in range(rnd.choice((1, 1, 2, 3, 4))):
        if not out:
            break
        i = rnd.randrange(len(out))
        f = out[i]
        op = rnd.randrange(8)
        data = bytearray(f.data)
        if op == 0 and data:
            data[rnd.randrange(len(data))] ^= 1 << rnd.randrange(8)
            out[i] = dataclasses.replace(f, data=bytes(data))
        elif op == 1:
            data = bytearray(rnd.randrange(256) for _ in range(len(data)))
            out[i] = dataclasses.replace(f, data=bytes(data))
        elif op == 2:
            n = rnd.randint(0, 15)
            out[i] = dataclasses.replace(
                f, dlc=n, data=bytes(data[:n]) + bytes(max(0, n - len(data)))
            )
        elif op == 3:
            out[i] = dataclasses.replace(f, data=bytes(data[: rnd.randint(0, len(data))]))
        elif op == 4:
            out[i] = dataclasses.replace(
                f, arbitration_id=rnd.choice((0, 0x7FF, f.arbitration_id ^ 1, rnd.randrange(2**29)))
            )
        elif op == 5:
            out[i] = dataclasses.replace(
                f, is_error_frame=rnd.random() < 0.5, is_remote_frame=rnd.random() < 0.5
            )
        elif op == 6:
            out[i] = dataclasses.replace(f, data=b"\xff" * len(data))
        else:
            del out[i]
    return out


# --- the run ----------------------------------------------------------------------------------


@dataclass
class Tally:
    """What came out of one codec's fuzz run."""

    codec: str
    inputs: int = 0
    frames: int = 0
    rejections: int = 0
    raised: int = 0
    escapes: int = 0
    non_finite: int = 0
    seconds: float = 0.0
    examples: list[str] = field(default_factory=list)

    def note(self, what: str, data: Any) -> None:
        if len(self.examples) < 5:
            self.examples.append(f"{what}: {data!r}"[:300])


def non_finite_field(frame: Any) -> str | None:
    """The name of a float field of ``frame`` (or inside one of its tuples) that is NaN or
    inf, or None when every number is finite."""
    for f in dataclasses.fields(frame):
        if f.name in _NAN_ALLOWED:
            continue
        v = getattr(frame, f.name)
        values = v if isinstance(v, tuple) else (v,)
        for x in values:
            if dataclasses.is_dataclass(x) and not isinstance(x, type):
                inner = non_finite_field(x)
                if inner:
                    return f"{f.name}.{inner}"
            elif isinstance(x, float) and not math.isfinite(x):
                return f.name
    return None


def _sort(tally: Tally, items: Iterable[Any], data: Any) -> None:
    for item in items:
        if isinstance(item, Rejection):
            tally.rejections += 1
        elif isinstance(item, _FRAME_TYPES):
            tally.frames += 1
            bad = non_finite_field(item)
            if bad is not None:
                tally.non_finite += 1
                tally.note(f"non-finite {type(item).__name__}.{bad}", data)
        else:
            tally.escapes += 1
            tally.note(f"yielded a {type(item).__name__}", data)


def _feed_bytes(codec: ByteCodec, data: bytes, rnd: random.Random, tally: Tally, t: float) -> None:
    step = rnd.choice((len(data) or 1, 1, 7, 64, rnd.randint(1, 200)))
    if len(data) > 4096:  # a long input byte by byte tests the framer, not the decoder
        step = max(step, 1024)
    for i in range(0, len(data), step):
        _sort(tally, codec.feed(data[i : i + step], t), data)
    _sort(tally, codec.flush(t), data)


def _guarded(tally: Tally, data: Any, fn: Callable[[], None]) -> None:
    try:
        fn()
    except ParseError as e:
        tally.raised += 1
        tally.note(f"raised {type(e).__name__}: {e}"[:120], data)
    except Exception as e:  # the point of the fuzzer: every other exception is an escape
        tally.escapes += 1
        tally.note(f"escaped {type(e).__name__}: {str(e)[:80]}", data)


def run(codec_name: str, n: int, seed: int = 0) -> Tally:
    """Feed ``n`` mutated inputs to codec ``codec_name`` (one instance, flushed after each
    input) and sort what comes out."""
    rnd = random.Random(f"{codec_name}:{seed}")
    tally = Tally(codec_name)
    codec = make_codec(codec_name, "fuzz", OPTIONS.get(codec_name, {}))
    t0 = time.perf_counter()
    if CODECS[codec_name].kind == "can":
        assert isinstance(codec, CanCodec)
        samples = _can_seeds()
        for k in range(n):
            msgs = mutate_can(rnd.choice(samples), rnd)
            t = 1.0 + k * 0.05

            def feed_can(msgs: list[CanFrame] = msgs, t: float = t) -> None:
                for m in msgs:
                    _sort(tally, codec.feed_message(dataclasses.replace(m, timestamp=t)), msgs)
                _sort(tally, codec.flush(t), msgs)

            _guarded(tally, msgs, feed_can)
            tally.inputs += 1
    else:
        assert isinstance(codec, ByteCodec)
        seeds = SEEDS[codec_name]()
        for k in range(n):
            data = mutate(codec_name, rnd.choice(seeds), rnd)
            t = 1.0 + k * 0.05

            def feed(data: bytes = data, t: float = t) -> None:
                _feed_bytes(codec, data, rnd, tally, t)

            _guarded(tally, data, feed)
            tally.inputs += 1
    tally.seconds = time.perf_counter() - t0
    return tally


def _can_seeds() -> list[list[CanFrame]]:
    from drivers.codecs.dvl_can import DvlCanEncoder
    from drivers.frames import DepthFrame, DvlFrame

    enc = DvlCanEncoder()
    out = []
    for i in range(4):
        f = DvlFrame("dvl", 0.0, (0.5, 0.01, -0.02), i != 3, True, 3.0, 0.004, t_sensor_s=i * 0.05)
        out.append(enc.encode_dvl(f, counter=i))
    out.append([enc.encode_depth(DepthFrame("dvl", 0.0, 12.5))])
    return out


def codecs() -> list[str]:
    """Every registered codec, in registry order."""
    return list(CODECS)
