"""The session-format doc promises a short stdlib script can write a valid session: prove it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from companion.session.inspect import inspect_session

from support import ROOT

EXAMPLE = ROOT / "docs" / "examples" / "write_session.py"


def test_stdlib_example_writes_a_session_that_inspects_clean(tmp_path: Path) -> None:
    out = tmp_path / "mine"
    subprocess.run([sys.executable, str(EXAMPLE), str(out)], check=True, timeout=60)
    rep = inspect_session(out)
    ins, usbl = rep["sources"]["ins"], rep["sources"]["usbl"]
    assert ins["decoded"] == {"ins": 200} and ins["rejected_total"] == 0
    assert abs(ins["kinds"]["ins"]["rate_hz"] - 20.0) < 0.01
    assert usbl["decoded"] == {"usbl": 10} and usbl["rejected_total"] == 0
    # The example's fixes arrive 0.7 s after they were valid; the first sets the clock floor.
    assert rep["origin"] == {"latitude_deg": 28.8, "longitude_deg": -87.8, "altitude_m": 0.0}
