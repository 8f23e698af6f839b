"""``companion status`` on a live, a stopped, a killed and a hung bridge."""

from __future__ import annotations

import datetime as _dt
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from companion.cli.main import main
from companion.service.liveness import assess, pid_exists

NOW = _dt.datetime(2026, 12, 24, 12, 0, 0, tzinfo=_dt.UTC)


def _status(age_s: float, **extra: Any) -> dict[str, Any]:
    return {
        "updated_utc": (NOW - _dt.timedelta(seconds=age_s)).isoformat(),
        "status_interval_s": 1.0,
        "pid": 12345,
        **extra,
    }


def test_fresh_file_of_a_live_process_is_running() -> None:
    live = assess(_status(0.8), NOW, alive=True)
    assert live.running and live.age_s == pytest.approx(0.8)


def test_a_clean_stop_is_stopped_whatever_the_age() -> None:
    assert assess(_status(0.1, stopped=True), NOW, alive=False).state == "stopped"


def test_a_killed_process_is_gone_even_with_a_fresh_file() -> None:
    """kill -9 leaves the last snapshot: its pid is what tells."""
    assert assess(_status(0.5), NOW, alive=False).state == "gone"


def test_an_old_file_is_stale() -> None:
    """A hung writer (or a file from another host): not rewritten for > 3 intervals, >= 5 s."""
    assert assess(_status(4.0), NOW, alive=True).running  # under the 5 s floor
    assert assess(_status(6.0), NOW, alive=True).state == "stale"
    assert assess(_status(30.0, status_interval_s=10.0), NOW, alive=True).running
    assert assess(_status(2.0), NOW, alive=True, max_age_s=1.0).state == "stale"


def test_a_file_without_a_time_is_not_taken_as_live() -> None:
    assert assess({"pid": 1}, NOW, alive=True).state == "stale"
    assert assess({"updated_utc": "yesterday"}, NOW, alive=None).state == "stale"


def test_pid_exists() -> None:
    assert pid_exists(os.getpid())
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    assert not pid_exists(child.pid)
    assert not pid_exists(0) and not pid_exists(-1)


def _write(tmp_path: Path, status: dict[str, Any]) -> Path:
    path = tmp_path / "status.json"
    path.write_text(json.dumps(status), encoding="utf-8")
    return path


def _file_status(pid: int, age_s: float) -> dict[str, Any]:
    now = _dt.datetime.now(_dt.UTC)
    return {
        "updated_utc": (now - _dt.timedelta(seconds=age_s)).isoformat(),
        "status_interval_s": 1.0,
        "pid": pid,
        "sources": {"ins": {"state": "waiting", "decoded": 0, "rejected": 0, "age_s": None}},
        "transports": {"ins": {"open": False, "last_error": "could not open port /dev/ttyUSB7"}},
        "engine": {"state": "waiting", "sigma_m": None, "steps": 0, "fixes": 0},
    }


def test_cli_live_shows_the_transport_error_and_waiting(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path, _file_status(os.getpid(), 0.2))
    assert main(["status", "--file", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("running")
    assert "last error: could not open port /dev/ttyUSB7" in out  # was just "ins waiting"
    assert "sigma waiting" in out and "None" not in out
    assert "verdict  NOT OK" in out or "verdict  CHECK" in out  # nothing reaches a vehicle


def test_cli_killed_bridge_exits_3(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    path = _write(tmp_path, _file_status(child.pid, 0.2))
    assert main(["status", "--file", str(path)]) == 3
    cap = capsys.readouterr()
    assert cap.out.startswith("its process") and "(waiting)" in cap.out
    assert "gone" in cap.err


def test_cli_stale_file_exits_3_also_as_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path, _file_status(os.getpid(), 60.0))
    assert main(["status", "--file", str(path), "--json"]) == 3
    assert json.loads(capsys.readouterr().out)["liveness"] == "stale"


def test_a_start_in_progress_and_a_failed_start() -> None:
    """The file `run` writes before its sources are open: starting while its pid lives, gone
    once a start failed (exit 2 leaves it behind)."""
    st = _status(1.0, starting=True)
    assert assess(st, NOW, alive=True).state == "starting"
    assert assess(st, NOW, alive=False).state == "gone"
    assert assess(_status(120.0, starting=True), NOW, alive=True).state == "stale"
