"""The companion command as a user runs it: real subprocesses, real files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from support import ROOT

#: The command as a user runs it, in subprocesses (slow lane).
pytestmark = pytest.mark.slow

EXAMPLE = ROOT / "docs" / "examples" / "write_session.py"


def companion(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=check,
    )


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "s"
    subprocess.run([sys.executable, str(EXAMPLE), str(out)], check=True)
    # Add noise a real line would have: garbage, a bad checksum and a torn last line.
    with open(out / "ins.000.chunks", "a") as fh:
        fh.write("110.000000 " + b"\xff\xfegarbage\r\n".hex() + "\n")
        fh.write("110.050000 " + b"$VNYMR,+1*00\r\n".hex() + "\n")
        fh.write("110.1000")
    return out


def test_replay_dump_is_deterministic_and_complete(session: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    r1 = companion("replay", str(session), "--dump", str(a))
    companion("replay", str(session), "--dump", str(b), "--quiet")
    assert a.read_bytes() == b.read_bytes()
    rows = [json.loads(ln) for ln in a.read_text().splitlines()]
    kinds = [r["kind"] for r in rows]
    assert kinds.count("ins") == 200 and kinds.count("usbl") == 10
    reasons = sorted(r["reason"] for r in rows if r["kind"] == "rejection")
    assert reasons == ["checksum", "garbage", "torn_line"]
    assert "rejected: checksum 1, garbage 1, torn_line 1" in r1.stdout


def test_inspect_json_is_stable_and_machine_readable(session: Path) -> None:
    rep = json.loads(companion("inspect", str(session), "--json").stdout)
    assert rep["schema"] == 1
    ins = rep["sources"]["ins"]
    assert ins["decoded"] == {"ins": 200}
    assert ins["rejected"] == {"checksum": 1, "garbage": 1, "torn_line": 1}
    assert set(ins["kinds"]["ins"]) >= {"frames", "rate_hz", "span_s", "gaps", "first_s", "last_s"}
    assert json.loads(companion("inspect", str(session), "--json").stdout) == rep
    text = companion("inspect", str(session)).stdout
    assert "ins [vectornav]" in text and "usbl [usbl]" in text


def test_errors_are_one_line_without_traceback(tmp_path: Path) -> None:
    r = companion("inspect", str(tmp_path), check=False)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "not a session directory" in r.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text('version = 1\n[sources.ins]\ncodec = "vectornav"\ntransprt = {}\n')
    r = companion("record", "--config", str(bad), "--out", str(tmp_path / "o"), check=False)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "bad.toml:4: sources.ins.transprt: unknown key" in r.stderr
