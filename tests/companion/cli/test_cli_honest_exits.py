"""The bench commands say what happened: ``replay --speed`` paces, ``replay --mavlink`` into
nothing and ``record`` of a silent UDP source exit 3, every command has a description, the
demo's ``--quiet`` is quiet and its plot shows the bridge's estimate."""

from __future__ import annotations

import argparse
import socket
from pathlib import Path

import pytest

from companion.cli.main import build_parser, main

from support import SessionFactory


@pytest.fixture(scope="module")
def dive(simulated_session: SessionFactory) -> Path:
    """A shared 20 s dive (tests/conftest.py): read-only here."""
    return simulated_session(duration_s=20.0, seed=3)


def _closed_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_speed_implies_realtime_and_must_be_positive(
    dive: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from companion.cli.session_cmds import _pace

    args = argparse.Namespace(speed=4.0, realtime=False)
    _pace(args)
    assert args.realtime and args.speed == 4.0  # it used to be ignored without --realtime
    args = argparse.Namespace(speed=None, realtime=False)
    _pace(args)
    assert not args.realtime and args.speed == 1.0
    assert main(["replay", str(dive), "--speed", "0", "--quiet"]) == 2
    assert "--speed 0: must be in 0.001 .. 1e6" in capsys.readouterr().err


def test_replay_into_nothing_exits_3_and_counts_the_refusals(
    dive: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["replay", str(dive), "--mavlink", f"udpout:127.0.0.1:{_closed_udp_port()}", "-q"])
    captured = capsys.readouterr()
    assert rc == 3, captured
    assert "nothing was received from udpout:127.0.0.1:" in captured.err
    # On 127.0.0.1 a datagram to a closed port comes back as ECONNREFUSED on a later call.
    assert "link errors: " in captured.err and "connection refused" in captured.err


def test_record_flags_a_udp_source_that_never_delivered(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "udp.toml"
    cfg.write_text(
        'version = 1\n[sources.usbl]\ncodec = "usbl"\n'
        f'transport = {{ type = "udp", host = "127.0.0.1", port = {_closed_udp_port()} }}\n'
    )
    argv = ["record", "--config", str(cfg), "--out", str(tmp_path / "s"), "--duration", "0.5"]
    assert main([*argv, "--quiet"]) == 3
    out = capsys.readouterr().out
    assert "lost: usbl: opened but never delivered a record" in out


@pytest.mark.parametrize("command", ["demo", "inspect", "run", "status", "replay", "export"])
def test_every_command_has_a_description(command: str) -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    sp = sub.choices[command]
    assert sp.description and len(sp.description) > 60, command


def test_demo_quiet_is_quiet_and_plots_the_estimate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    import companion.sim.plot as plot

    drawn: dict[str, object] = {}
    real = plot.plot_session

    def spy(session: object, out_png: object = None, **kw: object) -> Path:
        drawn.update(kw)
        return real(session, out_png, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(plot, "plot_session", spy)
    assert main(["demo", "--out", str(tmp_path / "d"), "--quiet"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) <= 3 and all(line.startswith("demo: ") for line in lines), lines
    assert "RMSE" in lines[0] and "trajectory.png" in lines[-1]
    track = drawn["estimate_ne"]
    assert getattr(track, "shape", (0, 0))[1] == 2 and len(track) > 100  # type: ignore[arg-type]
    assert (tmp_path / "d" / "trajectory.png").read_bytes()[:4] == b"\x89PNG"


def test_demo_hint_is_one_command_per_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Not quiet: the next commands each on a line of its own (no `a; b` that reads as a
    pipeline)."""
    import companion.cli.demo as demo

    monkeypatch.setattr(demo, "bridge_to_autopilot", _fake_bridge)
    monkeypatch.setattr("companion.sim.plot.plot_session", lambda s, o=None, **k: Path(o))
    assert main(["demo", "--out", str(tmp_path / "d")]) == 0
    out = capsys.readouterr().out
    hint = out[out.index("next") :].splitlines()[1:]
    assert [h.split()[:2] for h in hint] == [["companion", "inspect"], ["companion", "replay"]]
    assert not any(";" in h or "|" in h for h in hint)


def _fake_bridge(session: Path, out: Path, *, estimator: str | None = None) -> dict[str, object]:
    import numpy as np

    return {
        "port": 1,
        "engine": "e",
        "received": {},
        "origin": "o",
        "errors": {},
        "status": {},
        "track_ne": np.zeros((0, 2)),
    }


@pytest.mark.parametrize("speed", ["1e-300", "1e9", "nan"])
def test_a_speed_that_would_never_end_is_refused(
    dive: Path, speed: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["replay", str(dive), "--speed", speed]) == 2
    assert "must be in 0.001 .. 1e6" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["replay", "{dive}", "--quiet", "--geojson", "/dev/full"],
        ["replay", "{dive}", "--quiet", "--dump", "/dev/full"],
        ["export", "{dive}", "--mcap", "/dev/full"],
    ],
)
def test_a_disk_that_refuses_the_write_is_one_line(
    dive: Path, argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    """/dev/full answers every write with ENOSPC, as a full SD card does: exit 2, one line."""
    rc = main([a.format(dive=dive) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2 and "No space left on device" in err
    assert len(err.strip().splitlines()) == 1


def test_a_config_integer_past_pythons_limit_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "bridge.toml"
    cfg.write_text(
        'version = 1\n[sources.usbl]\ncodec = "usbl"\n'
        f'transport = {{ type = "udp", host = "127.0.0.1", port = 1{"0" * 5000} }}\n'
    )
    assert main(["run", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert f"{cfg}:4: not a usable number" in err and len(err) < 300


@pytest.mark.parametrize("value", ["NaN", "1e400", "true", '"50"', "abc"])
def test_simulate_set_values_of_the_wrong_kind_are_one_line(
    tmp_path: Path, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["simulate", "--duration", "2", "--set", f"ins.rate_hz={value}",
               "--out", str(tmp_path / "s"), "--quiet"])  # fmt: skip
    assert rc == 2
    assert "setting 'ins.rate_hz' must be" in capsys.readouterr().err
