"""The status file is written by its own thread: a stuck or failing file system never holds up
or breaks the caller (the navigation loop)."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

from companion.service.statusfile import StatusFileWriter


def test_the_newest_status_wins_and_the_final_one_is_written(tmp_path: Path) -> None:
    w = StatusFileWriter(tmp_path / "status.json")
    for i in range(200):
        w.submit({"i": i})
    w.close(final={"stopped": True})
    assert json.loads((tmp_path / "status.json").read_text()) == {"stopped": True}
    st = w.stats()
    assert st["submitted"] == 201 and st["errors"] == 0
    assert st["written"] + st["superseded"] == 201 and st["written"] >= 1


def test_a_stuck_file_system_does_not_block_submit(tmp_path: Path) -> None:
    path = tmp_path / "status.json"
    os.mkfifo(tmp_path / "status.json.tmp")  # opening it to write blocks until a reader comes
    w = StatusFileWriter(path)
    w.submit({"i": 0})
    time.sleep(0.1)  # the writer thread is now stuck in open()
    t0 = time.perf_counter()
    for i in range(1, 100):
        w.submit({"i": i})
    assert time.perf_counter() - t0 < 0.5
    assert w.stats()["superseded"] == 98  # only the newest waits
    # Unstick it: read the FIFO (the first status), then the writer goes on with the newest.
    reader = threading.Thread(target=lambda: (tmp_path / "status.json.tmp").read_text())
    reader.start()
    reader.join(5)
    w.close(final={"done": True})
    assert json.loads(path.read_text()) == {"done": True}


def test_write_errors_are_counted_not_raised(tmp_path: Path) -> None:
    w = StatusFileWriter(tmp_path / "gone" / "status.json")
    w.submit({"i": 1})
    w.close()
    st = w.stats()
    assert st["errors"] == 1 and st["written"] == 0
    assert "FileNotFoundError" in st["last_error"]
