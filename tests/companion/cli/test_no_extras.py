"""The service without the extras: torch (``research``) and gtsam (``smoother``) are optional.

The fast tests hide one package (``sys.modules[name] = None`` makes both ``import name`` and
``find_spec(name)`` fail, as in an environment without it) and check that every feature needing
it stops with one line naming the extra, never an ImportError. The slow test installs the
project into a fresh virtual environment without either extra and runs ``record``,
``replay --mavlink`` and ``run`` from it; where pip cannot fetch the dependencies it skips.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.cli.main import main as companion_main
from companion.config import EngineConfig
from companion.service.bridge import load_engine
from companion.session.format import SessionReader
from companion.sim.autopilot import BenchAutopilot
from drivers.errors import MissingExtraError

from support import ROOT, SessionFactory, eventually

SMOOTHER = "pip install 'companion-nav[smoother]'"
RESEARCH = "pip install 'companion-nav[research]'"
#: Modules that import gtsam / torch when they are imported (dropped so the import is redone).
GTSAM_MODULES = (
    "companion.fusion.gtsam_smoother",
    "companion.fusion.gtsam_batch",
    "companion.fusion.fixed_lag",
    "companion.research.smooth",
    "companion.research.estimators",
)
TORCH_MODULES = ("models.train_torch",)
USBL_LINE = (
    b"$PSONLLD,170004.53,ALVIN 914,A,28.8114807,-87.80925696,1951.156,13.96,"
    b"13.96,0.00,2.62,,,,*6F\r\n"
)


def _hide(monkeypatch: pytest.MonkeyPatch, package: str, modules: tuple[str, ...]) -> None:
    monkeypatch.setitem(sys.modules, package, None)
    for name in modules:
        monkeypatch.delitem(sys.modules, name, raising=False)


@pytest.fixture
def no_gtsam(monkeypatch: pytest.MonkeyPatch) -> None:
    _hide(monkeypatch, "gtsam", GTSAM_MODULES)


@pytest.fixture
def no_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    _hide(monkeypatch, "torch", TORCH_MODULES)


def _one_line(err: str, wanted: str) -> str:
    """The one error line of a command's stderr (log lines above it are allowed)."""
    errors = [line for line in err.strip().splitlines() if ": error: " in line]
    assert len(errors) == 1, err
    assert wanted in errors[0], err
    assert "Traceback" not in err and "ImportError" not in err, err
    return errors[0]


@pytest.mark.usefixtures("no_gtsam")
def test_fixed_lag_without_gtsam_is_one_config_error() -> None:
    with pytest.raises(MissingExtraError) as e:
        load_engine(EngineConfig(estimator="fixed_lag"))
    assert str(e.value) == f'engine.estimator: "fixed_lag" needs gtsam: {SMOOTHER}'
    assert e.value.extra == "smoother"
    # the fusion estimator and the EKF do not need it
    for name in ("fusion", "ekf"):
        spec = load_engine(EngineConfig(estimator=name)).spec
        assert spec is not None and spec.name == name


@pytest.mark.usefixtures("no_gtsam")
@pytest.mark.parametrize("module", GTSAM_MODULES)
def test_every_gtsam_module_names_the_extra(module: str) -> None:
    with pytest.raises(MissingExtraError, match=r"needs gtsam: pip install 'companion-nav\["):
        importlib.import_module(module)


@pytest.mark.usefixtures("no_torch")
def test_training_module_names_the_extra() -> None:
    with pytest.raises(MissingExtraError, match=r"needs torch: pip install 'companion-nav\["):
        importlib.import_module("models.train_torch")


def test_inference_of_learned_models_does_not_need_torch() -> None:
    """In a fresh process with torch hidden: the models the service loads, and the service."""
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import models.registry, models.dnn, models.lstm, models.bsmslnn, models.residual\n"
        "import companion.service.run, companion.service.bridge\n"
        "print('ok')\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
    )
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


@pytest.fixture(scope="module")
def short_dive(simulated_session: SessionFactory) -> Path:
    """A shared 20 s dive (tests/conftest.py): read-only here."""
    return simulated_session(duration_s=20.0, seed=3)


@pytest.mark.usefixtures("no_gtsam")
def test_cli_smooth_and_replay_fixed_lag_without_gtsam(
    short_dive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert companion_main(["smooth", str(short_dive), "--out", str(tmp_path / "s")]) == 2
    _one_line(capsys.readouterr().err, f"companion smooth needs gtsam: {SMOOTHER}")
    track = str(tmp_path / "track.csv")  # an output that runs the engine
    argv = ["replay", str(short_dive), "--estimator", "fixed_lag", "--csv", track, "--quiet"]
    assert companion_main(argv) == 2
    _one_line(capsys.readouterr().err, f"needs gtsam: {SMOOTHER}")


@pytest.mark.usefixtures("no_torch")
@pytest.mark.parametrize("model", ["dnn", "lstm"])
def test_cli_train_without_torch(
    model: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["train", "--data", str(tmp_path), "--model", model, "--out", str(tmp_path / "m.npz")]
    assert companion_main(argv) == 2
    _one_line(capsys.readouterr().err, f"companion train --model {model} needs torch: {RESEARCH}")


@pytest.mark.usefixtures("no_torch")
def test_cli_evaluate_without_torch(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["evaluate", "--data", str(tmp_path), "--report", str(tmp_path / "r"), "--quiet"]
    assert companion_main(argv) == 2
    _one_line(capsys.readouterr().err, f"needs torch: {RESEARCH}")


def _free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _service_config(tmp: Path, usbl_port: int, extra: str = "") -> Path:
    cfg = tmp / "bridge.toml"
    cfg.write_text(
        "version = 1\n"
        "[sources.usbl]\n"
        'codec = "usbl"\n'
        f'transport = {{ type = "udp", host = "127.0.0.1", port = {usbl_port} }}\n'
        "[service]\n"
        f'status_file = "{tmp / "status.json"}"\n'
        "status_interval_s = 0.2\n"
        "[logging]\n"
        f'dir = "{tmp / "logs"}"\n'
        "[status_page]\n"
        'bind = "127.0.0.1"\n'
        "port = 0\n" + extra
    )
    return cfg


def test_run_with_fixed_lag_without_gtsam_exits_2_in_one_line(tmp_path: Path) -> None:
    """In a process of its own (a check that failed to fire would leave the service running)."""
    cfg = _service_config(tmp_path, _free_port())
    code = (
        "import sys; sys.modules['gtsam'] = None\n"
        "from companion.cli.main import main\n"
        f"sys.exit(main(['run', '--config', {str(cfg)!r}, '--estimator', 'fixed_lag']))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False
    )
    assert r.returncode == 2, r.stderr
    _one_line(r.stderr, f'engine.estimator: "fixed_lag" needs gtsam: {SMOOTHER}')


# --- a fresh environment without the extras ----------------------------------------------------

#: What pip prints when it cannot reach the packages (offline CI, no index): skip, not fail.
_OFFLINE = (
    "No matching distribution found",
    "Could not find a version that satisfies",
    "NewConnectionError",
    "Network is unreachable",
    "Temporary failure in name resolution",
    "Max retries exceeded",
    "ConnectTimeout",
    "ReadTimeout",
    "Connection refused",
)
#: pip gets this long to install the dependencies (measured: ~35 s with a warm index).
PIP_LIMIT_S = 240.0


def _dir_mib(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


@pytest.fixture(scope="module")
def bare_venv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A venv holding the project and its required dependencies only (no torch, no gtsam):
    the project's wheel, built here from a copy of the tree, installed with ``pip``."""
    base = tmp_path_factory.mktemp("bare")
    src = base / "src"
    shutil.copytree(
        ROOT,
        src,
        ignore=shutil.ignore_patterns(
            ".venv",
            ".git",
            "out",
            "tests",
            "bench",
            "__pycache__",
            "*.egg-info",
            ".*_cache",
            ".hypothesis",
            "build",
        ),
    )
    wheels = base / "wheels"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            str(src),
            "-w",
            str(wheels),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    wheel = next(wheels.glob("companion_nav-*.whl"))
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    t0 = time.monotonic()
    try:
        r = subprocess.run(
            [
                str(venv / "bin" / "python"),
                "-m",
                "pip",
                "install",
                "-q",
                "--disable-pip-version-check",
                "--timeout",
                "30",
                "--retries",
                "1",
                str(wheel),
            ],
            capture_output=True,
            text=True,
            timeout=PIP_LIMIT_S,
            check=False,
        )
    except subprocess.TimeoutExpired:
        pytest.skip(f"pip could not install the dependencies within {PIP_LIMIT_S:.0f} s")
    seconds = time.monotonic() - t0
    if r.returncode != 0:
        out = r.stdout + r.stderr
        if any(s in out for s in _OFFLINE):
            last = out.strip().splitlines()[-1] if out.strip() else ""
            pytest.skip(f"pip cannot reach the dependencies here: {last}")
        pytest.fail(f"pip install of the wheel failed:\n{out}")
    print(f"\nbare venv: installed in {seconds:.1f} s, {_dir_mib(venv):.0f} MiB", file=sys.stderr)
    yield venv


def _bare(venv: Path, *argv: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    return subprocess.run(
        [str(venv / "bin" / "companion"), *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        env=env,
        cwd=venv,  # not the repository: nothing may be imported from the source tree
    )


def _pump(peer: BenchAutopilot, stop: threading.Event) -> None:
    last = 0.0
    while not stop.is_set():
        now = time.monotonic()
        if peer.addr is not None and now - last >= 0.1:
            peer.heartbeat()
            last = now
        peer.pump(timeout_s=0.01)


@contextlib.contextmanager
def _autopilot() -> Iterator[BenchAutopilot]:
    peer = BenchAutopilot()
    stop = threading.Event()
    th = threading.Thread(target=_pump, args=(peer, stop), daemon=True)
    th.start()
    try:
        yield peer
    finally:
        stop.set()
        th.join(5.0)
        peer.close()


@pytest.mark.slow
def test_bare_install_records_replays_and_runs(bare_venv: Path, tmp_path: Path) -> None:
    py = str(bare_venv / "bin" / "python")
    # 1. Neither extra came in, and nothing else pulled them.
    for package in ("torch", "gtsam"):
        r = subprocess.run([py, "-c", f"import {package}"], capture_output=True, text=True)
        assert r.returncode != 0 and f"No module named '{package}'" in r.stderr
    loc = subprocess.run(
        [py, "-c", "import companion; print(companion.__file__)"],
        capture_output=True,
        text=True,
        check=True,
        cwd=bare_venv,
    )
    assert str(bare_venv) in loc.stdout, "companion was imported from outside the venv"

    # 2. record: a UDP source on 127.0.0.1 for 2 s.
    usbl_port = _free_port()
    rec_cfg = tmp_path / "rec.toml"
    rec_cfg.write_text(
        'version = 1\n[sources.usbl]\ncodec = "usbl"\n'
        f'transport = {{ type = "udp", host = "127.0.0.1", port = {usbl_port} }}\n'
    )
    session = tmp_path / "recorded"
    rec = subprocess.Popen(
        [
            str(bare_venv / "bin" / "companion"),
            "record",
            "--config",
            str(rec_cfg),
            "--out",
            str(session),
            "--duration",
            "2",
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=bare_venv,
    )
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
        for _ in range(12):
            tx.sendto(USBL_LINE, ("127.0.0.1", usbl_port))
            time.sleep(0.1)
    out, err = rec.communicate(timeout=60)
    assert rec.returncode == 0, out + err
    assert sum(1 for _ in SessionReader(session).iter_source("usbl")) > 0

    # 3. replay --mavlink into the bench autopilot (a simulated dive, made by the bare venv).
    dive = tmp_path / "dive"
    r = _bare(bare_venv, "simulate", "--duration", "40", "--out", str(dive), "--quiet")
    assert r.returncode == 0, r.stderr
    with _autopilot() as peer:
        r = _bare(
            bare_venv,
            "replay",
            str(dive),
            "--mavlink",
            f"udpout:127.0.0.1:{peer.port}",
            "--realtime",
            "--speed",
            "8",
            "--quiet",
        )
    assert r.returncode == 0, r.stdout + r.stderr
    assert peer.counts["VISION_POSITION_ESTIMATE"] > 0, r.stdout

    # 4. run: started, serving, SIGTERM'd, exit 0.
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    cfg = _service_config(run_dir, _free_port())
    proc = subprocess.Popen(
        [str(bare_venv / "bin" / "companion"), "run", "--config", str(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=bare_venv,
    )
    status_file = run_dir / "status.json"

    def page_url() -> str | None:
        try:
            status: dict[str, Any] = json.loads(status_file.read_text())
        except (OSError, ValueError):
            return None
        page = status.get("status_page") or {}
        return page.get("url") if page.get("listening") else None

    try:
        assert eventually(lambda: page_url() is not None, 30.0), "the page never listened"
        # the page's files came with the wheel (package data)
        with urllib.request.urlopen(str(page_url()), timeout=5) as resp:
            assert resp.status == 200 and b"<html" in resp.read().lower()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out + err
    assert json.loads(status_file.read_text())["stopped"] is True

    # 5. fixed_lag there: one line naming the extra, exit 2.
    r = _bare(bare_venv, "run", "--config", str(cfg), "--estimator", "fixed_lag", timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    _one_line(r.stderr, f'engine.estimator: "fixed_lag" needs gtsam: {SMOOTHER}')
    r = _bare(bare_venv, "smooth", str(dive), "--out", str(tmp_path / "sm"), timeout=60)
    assert r.returncode == 2
    _one_line(r.stderr, SMOOTHER)
