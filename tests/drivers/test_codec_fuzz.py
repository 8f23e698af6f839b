"""Nothing a peer sends escapes a codec (issue 18): every registered codec, fed mutated valid
inputs (bit flips, insertions, deletions, truncation, digit runs of 300-5000 digits, ``1e999``,
NaN/Infinity, deeply nested JSON), yields only frames and counted rejections.

The mutation engine is ``drivers/codecs/fuzz.py`` (``bench/bench_fuzz.py`` runs >= 1e5 inputs
per codec with it); here a few thousand per codec, seeded, so a failure is reproducible. Then
the issue's own escapes, each as the exact input that ended ``companion run``.
"""

from __future__ import annotations

import json
import typing

import pytest

from drivers.codecs import fuzz, wl_dvl_json, wl_dvl_serial, wl_ugps
from drivers.codecs.numbers import finite_int, finite_number, finite_text, show
from drivers.codecs.registry import CODECS, make_codec
from drivers.errors import InvalidMeasurementError, ParseError
from drivers.frames import DvlFrame, Frame, Rejection, RejectReason

N_PER_CODEC = 3000


@pytest.mark.parametrize("codec", fuzz.codecs())
def test_mutated_inputs_give_only_frames_and_rejections(codec: str) -> None:
    t = fuzz.run(codec, N_PER_CODEC, seed=18)
    assert (t.escapes, t.raised, t.non_finite) == (0, 0, 0), t.examples
    assert t.inputs == N_PER_CODEC
    assert t.frames > 0 and t.rejections > 0  # the mutations reach both sides of the decoder


def test_every_registered_codec_is_fuzzed() -> None:
    assert set(fuzz.codecs()) == set(CODECS)
    byte_codecs = {n for n, i in CODECS.items() if i.kind == "bytes"}
    assert byte_codecs == set(fuzz.SEEDS)


def test_the_mutations_are_deterministic() -> None:
    a, b = fuzz.run("wl_ugps", 50, seed=3), fuzz.run("wl_ugps", 50, seed=3)
    assert (a.frames, a.rejections) == (b.frames, b.rejections)


def _feed(codec: str, data: bytes) -> list[Frame | Rejection]:
    c = make_codec(codec, "s", fuzz.OPTIONS.get(codec, {}))
    out: list[Frame | Rejection] = []
    out += c.feed(data, 1.0)  # type: ignore[union-attr]
    out += c.flush(2.0)
    for item in out:
        assert isinstance(item, (Rejection, *typing.get_args(Frame)))
    return out


def _velocity(**changes: object) -> bytes:
    f = DvlFrame(
        "d", 0.0, (0.4, 0.0, 0.0), True, True, 2.0, 0.002, None, (0.0,) * 9, t_sensor_s=1.7e9
    )
    obj = json.loads(wl_dvl_json.encode_velocity(f))
    obj.update(changes)
    return json.dumps(obj).encode() + b"\n"


HUGE = 10**400  # a JSON integer of 401 digits: float() and math.isfinite() raise OverflowError


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        (_velocity(vx=HUGE), "not_finite"),
        (_velocity(fom=-HUGE), "not_finite"),
        (_velocity(altitude=HUGE), "not_finite"),
        (_velocity(time_of_validity=HUGE), "not_finite"),
        (_velocity(covariance=[[HUGE, 0, 0], [0, 0, 0], [0, 0, 0]]), "not_finite"),
        (_velocity(vx=1e300), "implausible"),
        (_velocity(vx=30.0), "implausible"),
        (_velocity(status=HUGE), "not_finite"),
        (_velocity().replace(b'"vx": 0.4', b'"vx": 1e999'), "not_finite"),
        (_velocity().replace(b'"vx": 0.4', b'"vx": -Infinity'), "not_finite"),
        (_velocity().replace(b'"vx": 0.4', b'"vx": NaN'), "not_finite"),
        (_velocity().replace(b'"vx": 0.4', b'"vx": ' + b"9" * 5000), "malformed"),
        (b"[" * 8000 + b"]" * 8000 + b"\n", "malformed"),  # nesting under the line cap
        (
            wl_dvl_json.encode_response("get_config", True, [HUGE]).replace(b"true", b"false"),
            "refused",
        ),
    ],
)
def test_the_issues_json_dvl_inputs_are_rejections(line: bytes, reason: str) -> None:
    items = _feed("wl_dvl_json", line)
    kinds = [i.reason.value if isinstance(i, Rejection) else "dvl" for i in items]
    assert kinds[0] == reason, items


def test_a_401_digit_integer_in_a_ugps_answer_is_a_rejection() -> None:
    acoustic = {"x": HUGE, "y": 1.0, "z": 5.0, "std": 0.5, "position_valid": True}
    master = {"lat": 43.1, "lon": -70.7, "orientation": 45.0}
    for key in ("x", "z", "std"):
        (item,) = _feed(
            "wl_ugps", wl_ugps.encode_poll(1.0, {**acoustic, "x": 1.0, key: HUGE}, master)
        )
        assert isinstance(item, Rejection) and item.reason is RejectReason.NOT_FINITE, item
    (item,) = _feed("wl_ugps", wl_ugps.encode_poll(1.0, acoustic, {**master, "lat": -HUGE}))
    assert isinstance(item, Rejection) and item.reason is RejectReason.NOT_FINITE
    env = json.loads(wl_ugps.encode_poll(1.0, {**acoustic, "x": 1.0}, master))
    env["t_request_s"] = HUGE
    (item,) = _feed("wl_ugps", json.dumps(env).encode() + b"\n")
    assert isinstance(item, Rejection) and item.reason is RejectReason.NOT_FINITE
    env["t_request_s"], env["responses"][wl_ugps.ACOUSTIC_PATH]["status"] = 1.0, HUGE
    (item,) = _feed("wl_ugps", json.dumps(env).encode() + b"\n")
    assert isinstance(item, Rejection) and "digits" in item.detail


@pytest.mark.parametrize("field", ["time_of_validity", "time_of_transmission", "status", "vx"])
def test_a_310_digit_wrz_field_is_a_rejection(field: str) -> None:
    values = {
        "vx": 0.1,
        "vy": 0.0,
        "vz": 0.0,
        "valid": "y",
        "altitude": 1.0,
        "fom": 0.01,
        "covariance": (0.0,) * 9,
        "time_of_validity": 7,
        "time_of_transmission": 14,
        "time": 1.0,
        "status": 0,
    }
    line = wl_dvl_serial.encode("wrz", values)
    digits = "9" * 310
    i = [n for n, _ in wl_dvl_serial.WRZ_LAYOUT].index(field)
    parts = line.split(b"*")[0].decode().split(",")
    parts[1 + i] = digits
    (item,) = _feed("wl_dvl_serial", wl_dvl_serial.build(",".join(parts)))
    assert isinstance(item, Rejection), item
    assert item.reason in (RejectReason.NOT_FINITE, RejectReason.MALFORMED)
    assert len(item.detail) < 200  # the message names the field, it does not quote 310 digits


def test_the_guarded_helpers() -> None:
    assert finite_number(3, "x") == 3.0 and finite_int(5, "t") == 5
    for bad in (HUGE, float("inf"), float("nan")):
        with pytest.raises(InvalidMeasurementError, match="not finite"):
            finite_number(bad, "x")
    for bad in (True, "1", None, [1]):
        with pytest.raises(ParseError, match="must be a number"):
            finite_number(bad, "x")
    with pytest.raises(InvalidMeasurementError):
        finite_int(HUGE, "t")
    with pytest.raises(ParseError):
        finite_int(1.5, "t")
    with pytest.raises(InvalidMeasurementError):
        finite_text("9" * 400, "f")
    with pytest.raises(InvalidMeasurementError):
        finite_text("1e999", "f")
    with pytest.raises(ParseError):
        finite_text("x", "f")
    assert "digits" in show(10**5000) and show([10**5000]).startswith("<list")
    assert len(show("x" * 1000)) == 40


def test_a_ugps_body_that_is_a_lone_surrogate_is_a_rejection() -> None:
    """``"body": "\\ud800"`` is legal JSON; encoding it back to UTF-8 raised UnicodeEncodeError."""
    master = {"lat": 43.1, "lon": -70.7, "orientation": 45.0}
    env = json.loads(wl_ugps.encode_poll(1.0, {"x": 1.0}, master))
    env["responses"][wl_ugps.ACOUSTIC_PATH]["body"] = "\ud800"
    (item,) = _feed("wl_ugps", json.dumps(env).encode() + b"\n")
    assert isinstance(item, Rejection) and item.reason is RejectReason.MALFORMED


def test_a_refusal_message_cannot_put_control_characters_in_the_log() -> None:
    line = wl_dvl_json.encode_response("set_config", False, "bad\x1b[2J\ud800\n")
    (item,) = _feed("wl_dvl_json", line)
    assert isinstance(item, Rejection) and item.reason is RejectReason.REFUSED
    assert item.detail.isprintable() and "\\x1b" in item.detail


def test_a_body_the_poller_did_not_read_is_named_as_such() -> None:
    """The HTTP poller caps bodies (max_body_bytes): the rejection says why, not "not UTF-8"."""
    import json as _json

    from drivers.codecs import wl_ugps

    env = {
        "t_request_s": 1.0,
        "responses": {
            wl_ugps.ACOUSTIC_PATH: {
                "status": 200,
                "body_omitted": "Content-Length 52428800 is over max_body_bytes 65536",
                "body_bytes": 52428800,
            },
            wl_ugps.MASTER_PATH: {"status": 200, "body": "{}"},
        },
    }
    codec = wl_ugps.WlUgpsCodec.from_options("ugps", {})
    out = list(codec.feed((_json.dumps(env) + "\n").encode(), 1.0))
    assert len(out) == 1 and "body not read: Content-Length 52428800" in out[0].detail
