"""``companion play --write-config``: the config that reads what play writes, for every kind."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.config import load_config
from companion.session.benchconfig import bench_config, reader_transport, toml_value
from companion.session.format import SessionReader
from companion.session.play import parse_output

from support import SessionFactory


@pytest.fixture(scope="module")
def session(simulated_session: SessionFactory) -> Path:
    """A shared 20 s dive (tests/conftest.py): read-only here."""
    return simulated_session(duration_s=20.0, seed=3)


@pytest.mark.parametrize(
    ("text", "path", "want"),
    [
        ("pty:/tmp/b/ins", None, {"type": "serial", "port": "/tmp/b/ins"}),
        ("pty", "/dev/pts/9", {"type": "serial", "port": "/dev/pts/9"}),
        ("slcan-pty:/tmp/b/dvl", None,
         {"type": "can", "interface": "slcan", "channel": "/tmp/b/dvl", "sleep_after_open": 0}),
        ("udp:127.0.0.1:10110", None, {"type": "udp", "host": "127.0.0.1", "port": 10110}),
        ("udp:[::1]:10110", None, {"type": "udp", "host": "::1", "port": 10110}),
        ("can:virtual:bench", None, {"type": "can", "interface": "virtual", "channel": "bench"}),
        ("serial:/dev/ttyUSB3,9600", None,
         {"type": "serial", "port": "/dev/ttyUSB3", "baudrate": 9600}),
    ],
)  # fmt: skip
def test_reader_side_of_each_output(text: str, path: str | None, want: dict[str, object]) -> None:
    spec = parse_output(text)
    transport, note = reader_transport(spec.kind, spec.table, path)
    assert transport == want and note


def test_the_written_config_loads_with_the_sessions_sources(session: Path, tmp_path: Path) -> None:
    specs = SessionReader(session).sources
    readers = {
        "ins": reader_transport("pty", {"link": "/tmp/x/ins"}, "/dev/pts/1"),
        "dvl": reader_transport("slcan-pty", {"link": None}, "/dev/pts/2"),
        "usbl": reader_transport("udp", {"send_to_host": "127.0.0.1", "send_to_port": 10110}, None),
        "sonar": reader_transport("udp", {"send_to_host": "::1", "send_to_port": 9092}, None),
        "rtk": reader_transport("pty", {"link": "/tmp/x/rtk"}, "/dev/pts/3"),
    }
    path = tmp_path / "bench.toml"
    path.write_text(bench_config(session, specs, readers), encoding="utf-8")
    cfg = load_config(path, env={})
    assert list(cfg.sources) == list(readers)
    for name, (transport, _) in readers.items():
        src, rec = cfg.sources[name], specs[name]
        assert src.codec == rec.codec and dict(src.clock) == dict(rec.clock), name
        assert dict(src.extra) == dict(rec.extra), name
        assert src.transport["type"] == transport["type"], name
    dbc = Path(cfg.sources["dvl"].codec_options["dbc"])
    assert dbc.is_absolute() and dbc.parent == session.resolve()


def test_toml_values() -> None:
    assert (
        toml_value({"a b": [1, 2.5, True], "c": 'q"x'}) == '{ "a b" = [1, 2.5, true], c = "q\\"x" }'
    )
    with pytest.raises(TypeError):
        toml_value(object())


@pytest.mark.slow
def test_play_then_record_with_the_written_config(session: Path, tmp_path: Path) -> None:
    """The bench loop as documented: play writes the config, record reads every link."""
    cfg = tmp_path / "bench.toml"
    play = subprocess.Popen(
        [sys.executable, "-m", "companion", "play", str(session), "--quiet",
         "--map", f"ins=pty:{tmp_path / 'ins'}", "--map", f"dvl=slcan-pty:{tmp_path / 'dvl'}",
         "--map", f"usbl=udp:127.0.0.1:{_free_udp_port()}",
         "--write-config", str(cfg), "--wait-ready", "2", "--end", "12"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        t_end = time.monotonic() + 30
        while not cfg.exists() and time.monotonic() < t_end and play.poll() is None:
            time.sleep(0.05)
        assert cfg.exists(), play.communicate(timeout=5)
        out = tmp_path / "rec"
        r = subprocess.run(
            [sys.executable, "-m", "companion", "record", "--config", str(cfg),
             "--out", str(out), "--duration", "6", "--quiet"],
            capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
        assert r.returncode == 0, r.stdout + r.stderr
        counts = {
            n: sum(1 for _ in SessionReader(out).iter_source(n)) for n in ("ins", "dvl", "usbl")
        }
        assert all(c > 0 for c in counts.values()), counts
    finally:
        play.terminate()
        play.wait(10)


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
