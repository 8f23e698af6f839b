"""Corrupt sessions never end in a traceback (issue 18): a bad manifest or a missing data file is
one line naming the file and key, exit 2; a bad record is a counted rejection and the good ones
are kept. Every command that reads a session is run in-process (``inspect``, ``replay`` with
every output, ``export``), as the console script runs it.

The cases are the issue's: numbers of 400 digits in the manifest (``float()`` raises
OverflowError, not ValueError), a renamed data file (was exit 0 with "0 records"), a field-log
session holding a DVL line with a 401-digit integer (the codec's crash replayed), a minimal
hand-written session; then time stamps of 5000 digits, binary garbage in chunk files, a field
log's ``estimates.csv`` and ``*.tlog`` in ruins, a manifest dated in the year 9999.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from companion.cli.main import main
from drivers.codecs import wl_dvl_json
from drivers.codecs.nmea import build_sentence
from drivers.frames import DvlFrame

HUGE = "9" * 400  # a 400-digit JSON integer
VNYMR = build_sentence(
    "VNYMR,+100.949,-007.330,+000.715,-00.0049,-00.2449,+00.5397,"
    "-01.258,-00.100,-09.701,-00.000018,+00.001122,-00.000551"
)
_FRAME = DvlFrame(
    "d", 0.0, (0.4, 0.0, 0.0), True, True, 2.0, 0.002, None, (0.0,) * 9, t_sensor_s=1.5
)
DVL_GOOD = wl_dvl_json.encode_velocity(_FRAME)
DVL_HUGE = DVL_GOOD.replace(b'"vx": 0.4', b'"vx": ' + HUGE.encode())


def _chunks(*records: tuple[float, bytes]) -> str:
    return "".join(f"{t:.6f} {data.hex()}\n" for t, data in records)


def _minimal(tmp_path: Path, sources: dict[str, Any] | None = None, **top: Any) -> Path:
    """The minimal hand-written session of docs/session-format.md: the required keys only."""
    d = tmp_path / "s"
    d.mkdir()
    manifest: dict[str, Any] = {
        "format": "companion-session",
        "version": 1,
        "created_utc": "2026-06-01T10:00:00Z",
        "monotonic_anchor_s": 0.0,
        "sources": sources or {"ins": {"kind": "bytes", "codec": "vectornav"}},
    }
    manifest.update(top)
    (d / "manifest.json").write_text(json.dumps(manifest))
    for name, spec in manifest["sources"].items():
        if spec.get("kind") == "bytes":
            (d / f"{name}.000.chunks").write_text(_chunks((1.0, VNYMR), (1.05, VNYMR)))
    return d


def _field_log(tmp_path: Path) -> Path:
    """A field-log session as ``companion run`` leaves it: the raw session with a WL DVL over
    TCP (one line holding a 401-digit integer between good ones), estimates.csv and a tlog."""
    d = _minimal(
        tmp_path,
        {
            "ins": {"kind": "bytes", "codec": "vectornav"},
            "dvl": {"kind": "bytes", "codec": "wl_dvl_json"},
        },
    )
    (d / "dvl.000.chunks").write_text(
        _chunks((1.0, DVL_GOOD), (1.1, DVL_HUGE), (1.2, DVL_GOOD.replace(b"1500000", b"1700000")))
    )
    return d


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err, cap.err
    return rc, cap.out, cap.err


def _commands(d: Path) -> dict[str, list[str]]:
    out = str(d.parent / "out")
    return {
        "inspect": ["inspect", str(d)],
        "replay": ["replay", str(d), "--quiet"],
        "replay_outputs": [
            "replay",
            str(d),
            "--quiet",
            "--dump",
            out + ".jsonl",
            "--csv",
            out + ".csv",
            "--geojson",
            out + ".geojson",
            "--mcap",
            out + ".replay.mcap",
        ],
        "export": ["export", str(d), "--mcap", out + ".mcap"],
    }


COMMANDS = ["inspect", "replay", "replay_outputs", "export"]


def _one_line_exit_2(capsys: pytest.CaptureFixture[str], argv: list[str], *needles: str) -> None:
    rc, _, err = _run(capsys, argv)
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]


def _raw_manifest_edit(old: str, new: str) -> Callable[[Path], None]:
    def edit(d: Path) -> None:
        text = (d / "manifest.json").read_text()
        assert old in text
        (d / "manifest.json").write_text(text.replace(old, new))

    return edit


def _manifest_edit(fn: Callable[[dict[str, Any]], Any]) -> Callable[[Path], None]:
    def edit(d: Path) -> None:
        m = json.loads((d / "manifest.json").read_text())
        fn(m)
        (d / "manifest.json").write_text(json.dumps(m))

    return edit


BAD_MANIFESTS: list[tuple[str, Callable[[Path], None], str]] = [
    ("anchor_400_digits", _raw_manifest_edit('"monotonic_anchor_s": 0.0', f'"monotonic_anchor_s": {HUGE}'), "'monotonic_anchor_s' must be a finite number, got <integer of"),
    ("origin_400_digits", _manifest_edit(lambda m: m.__setitem__("origin", {"latitude_deg": int(HUGE), "longitude_deg": 0})), "origin.latitude_deg: must be a finite number"),
    ("altitude_400_digits", _manifest_edit(lambda m: m.__setitem__("origin", {"latitude_deg": 1, "longitude_deg": 0, "altitude_m": -int(HUGE)})), "origin.altitude_m: must be a finite number"),
    ("latency_400_digits", _manifest_edit(lambda m: m["sources"]["ins"].__setitem__("latency_s", int(HUGE))), "latency_s must be a finite number"),
    ("limits_400_digits", _manifest_edit(lambda m: m["sources"]["ins"].__setitem__("codec_options", {"limits": {"yaw_deg": [0, int(HUGE)]}})), "limits.yaw_deg: must be [lo, hi], two finite numbers"),
    ("version_400_digits", _manifest_edit(lambda m: m.__setitem__("version", int(HUGE))), "unsupported session version <integer of"),
    ("truncated_manifest", lambda d: (d / "manifest.json").write_text((d / "manifest.json").read_text()[:40]), "unreadable manifest"),
    ("binary_manifest", lambda d: (d / "manifest.json").write_bytes(bytes(range(256))), "unreadable manifest"),
    ("renamed_data_file", lambda d: (d / "ins.000.chunks").rename(d / "ins.000.chunks.bak"), "ins.000.chunks: missing: source 'ins' of the manifest has no data file"),
    ("rotation_gap", lambda d: [(d / "ins.002.chunks").write_text(""), None][1], "ins.001.chunks: missing: source 'ins' of the manifest has files up to index 002"),
]  # fmt: skip


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize(
    ("edit", "needle"), [c[1:] for c in BAD_MANIFESTS], ids=[c[0] for c in BAD_MANIFESTS]
)
def test_bad_session_is_one_line_naming_the_file_and_exit_2(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    command: str,
    edit: Callable[[Path], None],
    needle: str,
) -> None:
    d = _minimal(tmp_path)
    edit(d)
    _one_line_exit_2(capsys, _commands(d)[command], str(d), needle)


def _rejections(capsys: pytest.CaptureFixture[str], d: Path) -> str:
    """Every command exits 0; the ``inspect`` report (what was delivered and rejected)."""
    for name in COMMANDS[1:]:
        rc, _, err = _run(capsys, _commands(d)[name])
        assert rc == 0, (name, err)
    rc, out, err = _run(capsys, _commands(d)["inspect"])
    assert rc == 0, err
    return out


def test_a_field_log_session_with_a_401_digit_dvl_line_replays_keeping_the_good_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = _field_log(tmp_path)
    (d / "estimates.csv").write_bytes(
        b"t_valid_s,north_m,east_m,var_north_m2,var_east_m2,source,health\n"
        + f"1.0,{HUGE},1,1,1,x,ok\n1.1,1e999,1,1,1,x,ok\n1.2,nan,1,-1,1,x,ok\n".encode()
        + b'"'
        + b"x" * 200_000
        + b'",1\n'
        + bytes(range(256)) * 4
        + b"\0" * 1000
    )
    (d / "run.tlog").write_bytes(
        struct.pack(">Q", 2**64 - 1) + bytes([0xFE, 9, 0, 1, 1, 0]) + bytes(11) + b"\x17" * 999
    )
    (d / "old.tlog").mkdir()  # not a file: not a tlog
    out = _rejections(capsys, d)
    assert "not_finite 1" in out
    assert "dvl [wl_dvl_json]: 3 records, 4 frames, 1 rejected" in out, out  # 2 DVL + 2 beams


def test_a_minimal_hand_written_session_with_a_huge_number_in_a_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = _minimal(tmp_path, {"dvl": {"kind": "bytes", "codec": "wl_dvl_json"}})
    (d / "dvl.000.chunks").write_text(_chunks((1.0, DVL_HUGE), (1.1, DVL_GOOD)))
    assert "not_finite 1" in _rejections(capsys, d)


@pytest.mark.parametrize(
    "bad_line",
    [
        "9" * 5000 + " 2456\n",  # a time of 5000 digits: float() gives inf
        "1e999 2456\n",
        HUGE + ".000000 2456\n",
        "1.000000 " + "zz" * 10 + "\n",
        "\0" * 300 + "\n",
    ],
    ids=["time_5000_digits", "time_1e999", "time_400_digits", "bad_hex", "nul"],
)
def test_a_bad_chunk_line_is_a_torn_line_and_the_rest_is_read(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], bad_line: str
) -> None:
    d = _minimal(tmp_path)
    good = _chunks((1.0, VNYMR), (1.05, VNYMR))
    (d / "ins.000.chunks").write_text(good + bad_line + _chunks((1.1, VNYMR)))
    out = _rejections(capsys, d)
    assert "torn_line 1" in out and "3 frames" in out, out


def test_binary_garbage_in_a_chunk_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = _minimal(tmp_path)
    with open(d / "ins.000.chunks", "ab") as fh:
        fh.write(bytes(range(256)) * 64 + b"\n" + b"\xff\xfe" * 1000)
    assert "torn_line" in _rejections(capsys, d)


def test_a_can_line_with_a_huge_time(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = _minimal(tmp_path, {"dvl": {"kind": "can", "codec": "dvl_can"}})
    (d / "dvl.000.log").write_text(
        f"({HUGE}.000000) can0 210#780070FED0070651\n(1e999) can0 210#78\n(1.000000) can0 123#R\n"
    )
    assert "torn_line 2" in _rejections(capsys, d)


def test_a_manifest_dated_in_the_year_9999_exports(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = _minimal(tmp_path, created_utc="9999-12-31T23:59:59Z")
    _rejections(capsys, d)


def test_a_rotation_that_cannot_create_its_file_leaves_no_gap(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A full disk when the writer rotates: the next file keeps the number it could not create,
    so the session it leaves reads whole (a gap is refused as a missing file)."""
    from companion.session import format as fmt
    from drivers.source import SourceSpec

    now = [0.0]
    real_open = fmt._RotatingFile._open
    failed: list[int] = []

    def open_once_failing(self: Any) -> None:
        if self.index == 1 and not failed:
            failed.append(self.index)
            raise OSError(28, "No space left on device")
        real_open(self)

    monkeypatch.setattr(fmt._RotatingFile, "_open", open_once_failing)
    spec = {"ins": SourceSpec("bytes", "vectornav")}
    w = fmt.SessionWriter(tmp_path / "s", spec, max_file_bytes=64, clock=lambda: now[0])
    for _ in range(20):
        now[0] += 0.5
        w.write_bytes("ins", now[0], VNYMR[:20])
    w.close()
    assert failed and w.failures == 1
    reader = fmt.SessionReader(tmp_path / "s")
    names = [p.name for p in reader.files("ins")]
    assert names[:3] == ["ins.000.chunks", "ins.001.chunks", "ins.002.chunks"], names
    assert len(list(reader.iter_source("ins"))) == w.counts["ins"]
