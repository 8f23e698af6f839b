"""Every output path is checked before the work starts: made, or refused in one line (exit 2)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from companion.cli.outputs import prepare_dir, prepare_file
from drivers.errors import ConfigError


def test_a_missing_folder_is_made(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "track.geojson"
    assert prepare_file(target, "--geojson") == target
    assert target.parent.is_dir() and not target.exists()  # nothing written yet
    assert prepare_dir(tmp_path / "x" / "y", "--out") == tmp_path / "x" / "y"
    assert (tmp_path / "x" / "y").is_dir()
    assert prepare_file(None, "--csv") is None


def test_impossible_paths_are_one_line_naming_the_option(tmp_path: Path) -> None:
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    with pytest.raises(ConfigError, match=r"^--out .*file.txt: is a file"):
        prepare_dir(a_file, "--out")  # `smooth --out` on a file was a traceback
    with pytest.raises(ConfigError, match=r"^--mcap .*: is a folder"):
        prepare_file(tmp_path, "--mcap")
    with pytest.raises(ConfigError, match=r"^--csv .*: a file is in the way"):
        prepare_file(a_file / "sub" / "x.csv", "--csv")


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_an_unwritable_folder_is_refused(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir(mode=0o500)
    with pytest.raises(ConfigError, match="not writable"):
        prepare_file(ro / "x.csv", "--csv")


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate

    root = tmp_path_factory.mktemp("outpaths")
    write_session(simulate(SimConfig(scenario="s1", duration_s=5.0, seed=3)), root / "s")
    return root / "s"


def _companion(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion", *argv],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_commands_write_into_a_missing_folder(session: Path, tmp_path: Path) -> None:
    """The issue's cases: `replay --geojson/--csv/--dump/--mcap` and `export --mcap` into a
    folder that does not exist yet."""
    out = tmp_path / "new" / "deeper"
    r = _companion(
        "replay", str(session), "--quiet", "--dump", str(out / "d.jsonl"),
        "--geojson", str(out / "t.geojson"), "--csv", str(out / "t.csv"),
        "--mcap", str(out / "t.mcap"),
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    for name in ("d.jsonl", "t.geojson", "t.csv", "t.mcap"):
        assert (out / name).stat().st_size > 0, name
    r = _companion("export", str(session), "--mcap", str(tmp_path / "other" / "s.mcap"))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "other" / "s.mcap").stat().st_size > 0


def test_commands_refuse_an_impossible_path_before_the_work(session: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    cases = [
        ("replay", str(session), "--csv", str(blocker / "t.csv")),
        ("export", str(session), "--mcap", str(tmp_path)),
        ("smooth", str(session), "--out", str(blocker), "--no-plot"),
    ]
    for argv in cases:
        r = _companion(*argv)
        assert r.returncode == 2, (argv, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in r.stderr, (argv, r.stderr)
        assert "--" in lines[0], lines[0]
