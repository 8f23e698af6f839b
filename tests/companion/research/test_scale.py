"""The executor seam (companion.research.executor): local processes and Ray give the same
results; fleet smoothing (companion smooth DIR... --out DIR) equals smoothing one by one.

The Ray tests start a local Ray instance on loopback (``ray.init(num_cpus=2)``), once for the
module; they skip only where Ray is not installed (scripts/setup.sh installs the extra).
"""

from __future__ import annotations

import csv
import importlib.util
import json
import logging
import math
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from companion.cli.main import main
from companion.research import evaluate, pipeline
from companion.research.executor import (
    LOOPBACK_SWITCH,
    LocalExecutor,
    RayExecutor,
    make_executor,
    probe_head,
    run_one,
)
from companion.research.fleet import INDEX_COLUMNS, find_sessions
from companion.sim.dataset import build_dataset, paper_specs
from drivers.errors import ConfigError, MissingExtraError

HAVE_RAY = importlib.util.find_spec("ray") is not None
# The Ray instance of these tests listens on 127.0.0.1 only (Ray reads this when imported).
os.environ.setdefault(LOOPBACK_SWITCH, "0")
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason="ray not installed (companion-nav[ray])")


def _square(x: int) -> int:
    return x * x


def _offset(base: int, x: int) -> int:
    return base + x


def _fails_on_two(x: int) -> int:
    if x == 2:
        raise ValueError("item 2 is bad")
    return x


def _dies_once(flag: str) -> str:
    """Kills its own worker process the first time (as the OOM killer would), then works."""
    if not os.path.exists(flag):
        Path(flag).write_text("died")
        os._exit(3)
    return "survived"


# -- local back end --------------------------------------------------------------------------
@pytest.mark.parametrize("workers", [1, 2])
def test_local_executor_keeps_the_order_given(workers: int) -> None:
    ex = LocalExecutor(workers)
    done: list[int] = []
    assert ex.map(_square, list(range(7)), on_done=done.append) == [i * i for i in range(7)]
    assert sorted(done) == list(range(7))
    assert ex.map(_offset, [1, 2], shared=10) == [11, 12]
    k = 3  # a closure: not portable, so it runs inline whatever the worker count
    assert ex.map(lambda x: k * x, [1, 2], portable=False) == [3, 6]
    assert run_one(ex, lambda: "one", "a single job") == "one"


def test_local_executor_raises_the_jobs_own_error() -> None:
    with pytest.raises(ValueError, match="item 2 is bad"):
        LocalExecutor(2).map(_fails_on_two, [1, 2, 3])


def test_bad_executor_settings_are_one_line_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ConfigError, match="workers must be >= 1"):
        make_executor(None, 0)
    with pytest.raises(ConfigError, match="--ray needs"):
        make_executor("  ")
    if HAVE_RAY:
        # a head that is not there: one line at once, not Ray's minutes of retries
        import socket

        with socket.socket() as sock:  # a loopback port nothing listens on
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        with pytest.raises(ConfigError, match=rf"cannot reach a Ray cluster at 127.0.0.1:{port}"):
            probe_head(f"127.0.0.1:{port}")
        with pytest.raises(ConfigError, match="cannot reach a Ray cluster"):
            probe_head(f"ray://127.0.0.1:{port}")
    # Where Ray is not installed, --ray says how to install it (the only mock here: the
    # package's absence, which cannot be arranged on a machine that has it).
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a)
    )
    with pytest.raises(MissingExtraError, match=r"pip install 'companion-nav\[ray\]'"):
        make_executor("local:2")


def test_the_cli_says_how_to_install_ray(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a)
    )
    session = tmp_path / "s"
    session.mkdir()
    (session / "manifest.json").write_text("{}")
    rc = main(["smooth", str(session), "--out", str(tmp_path / "o"), "--ray", "auto"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "companion-nav[ray]" in err[0], err


# -- Ray back end ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[None]:
    if not HAVE_RAY:
        pytest.skip("ray not installed (companion-nav[ray])")
    import ray
    import ray.cloudpickle

    # This module's job functions go to the workers by value: the workers do not have the
    # tests folder on their path (the project's own jobs are importable there).
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        _node_ip_address="127.0.0.1",
        logging_level=logging.WARNING,
    )
    try:
        yield
    finally:
        ray.shutdown()


@pytest.mark.slow
@needs_ray
def test_ray_executor_matches_local(ray_cluster: None, tmp_path: Path) -> None:
    ex = RayExecutor("auto")  # the running instance: used as it is, left running
    assert ex.workers == 2 and "Ray" in ex.name
    done: list[int] = []
    assert ex.map(_square, list(range(9)), on_done=done.append) == [i * i for i in range(9)]
    assert sorted(done) == list(range(9))
    assert ex.map(_offset, [1, 2, 3], shared=100) == [101, 102, 103]
    k = 5
    assert ex.map(lambda x: k * x, [1, 2], portable=False) == [5, 10]
    with pytest.raises(ValueError, match="item 2 is bad"):
        ex.map(_fails_on_two, [1, 2, 3])
    ex.close()
    import ray

    assert ray.is_initialized()


@pytest.mark.slow
@needs_ray
def test_a_job_whose_worker_dies_is_retried_and_named(
    ray_cluster: None, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    ex = RayExecutor("auto")
    with caplog.at_level(logging.WARNING, logger="companion.executor"):
        out = ex.map(_dies_once, [str(tmp_path / "flag")], names=["smooth dive_07"])
    assert out == ["survived"]
    assert any("smooth dive_07 lost its worker" in r.getMessage() for r in caplog.records)
    ex.retries = 0
    with pytest.raises(ConfigError, match="smooth dive_08 lost its worker"):
        ex.map(_dies_once, [str(tmp_path / "flag2")], names=["smooth dive_08"])


# -- the small preset: evaluate and fleet smoothing on both back ends ------------------------
@pytest.fixture(scope="module")
def small(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("scale_small")
    build_dataset(root, paper_specs(small=True), preset="paper", small=True, workers=2)
    return root


#: Keys whose values are timings or paths, not results.
_NOT_RESULTS = {
    "wall_time_s", "stages", "machine", "created_utc", "seconds", "job_seconds", "command",
    "config", "table5", "smoother_seconds", "engine_files", "load_average", "fit_seconds",
    "timing", "orderings", "reuse",
}  # fmt: skip


def _diffs(a: Any, b: Any, path: str = "") -> list[str]:
    if isinstance(a, dict):
        out = []
        for k in a:
            if k in _NOT_RESULTS:
                continue
            if k not in b:
                out.append(f"{path}{k} missing")
            else:
                out += _diffs(a[k], b[k], f"{path}{k}.")
        return out
    if isinstance(a, list):
        if len(a) != len(b):
            return [f"{path} length"]
        return [
            d
            for i, (u, v) in enumerate(zip(a, b, strict=True))
            for d in _diffs(u, v, f"{path}{i}.")
        ]
    if isinstance(a, float) and isinstance(b, float):
        same = (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
        return [] if same else [f"{path} {a} != {b}"]
    return [] if a == b else [f"{path} {a!r} != {b!r}"]


@pytest.mark.slow
@needs_ray
def test_evaluate_on_ray_gives_the_local_report(
    ray_cluster: None, small: Path, tmp_path: Path
) -> None:
    fast = pipeline.TrainSettings(folds=2, max_epochs=3, patience=2, bsmslnn_max_iter=10)
    base = evaluate.EvalConfig(
        train=fast, protocol="kfold", workers=2, ekf_maxiter=2, ekf_popsize=2,
        timing_steps=100, progress=False, figures=False,
    )  # fmt: skip
    local = evaluate.run_evaluation(small, tmp_path / "local", base).to_json()
    on_ray = evaluate.run_evaluation(
        small, tmp_path / "ray", evaluate.EvalConfig(**{**base.__dict__, "ray": "auto"})
    ).to_json()
    assert local["config"]["executor"].startswith("local")
    assert on_ray["config"]["executor"].startswith("Ray")
    # Results only: every number of the report, to 1e-9 (timings and paths left out).
    assert _diffs(local, on_ray) == []
    assert local["tables"]["estimators"]["rows"], "the estimator table is empty"


def _csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
@needs_ray
def test_fleet_smooth_on_ray_equals_one_by_one(
    ray_cluster: None, small: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sessions = find_sessions([small])
    assert len(sessions) == 12
    # one broken session among them: a failed row, the others still written
    broken = tmp_path / "broken_dive"
    broken.mkdir()
    (broken / "manifest.json").write_text("{not json")
    out = tmp_path / "fleet"
    rc = main(
        [
            "smooth",
            str(small),
            str(broken),
            "--out",
            str(out),
            "--ray",
            "auto",
            "--no-plot",
            "--quiet",
        ]
    )
    text = capsys.readouterr().out
    assert rc == 1 and "smoothed 12 of 13 sessions on Ray" in text, text
    index = _csv(out / "index.csv")
    assert [r["session"] for r in index] == [s.name for s in sessions] + ["broken_dive"]
    assert list(index[0]) == list(INDEX_COLUMNS)
    assert index[-1]["status"] == "failed" and index[-1]["error"]
    for s in sessions:
        one = tmp_path / "one" / s.name
        assert main(["smooth", str(s), "--out", str(one), "--no-plot"]) == 0
        assert (one / "smoothed.csv").read_bytes() == (out / s.name / "smoothed.csv").read_bytes()
        assert (one / "fixes.csv").read_bytes() == (out / s.name / "fixes.csv").read_bytes()
        row = next(r for r in index if r["session"] == s.name)
        summary = json.loads((one / "summary.json").read_text())
        assert row["status"] == "ok"
        assert float(row["rmse_m"]) == pytest.approx(summary["rmse_m"], rel=1e-9)
    geo = json.loads((out / "index.geojson").read_text())
    lines = [f for f in geo["features"] if f["geometry"] is not None]
    assert len(geo["features"]) == 13 and len(lines) == 12
    assert all(f["geometry"]["type"] == "LineString" for f in lines)
    # local processes: the same files
    out2 = tmp_path / "fleet_local"
    assert (
        main(["smooth", str(small), "--out", str(out2), "--workers", "2", "--no-plot", "--quiet"])
        == 0
    )
    for s in sessions:
        assert (out2 / s.name / "smoothed.csv").read_bytes() == (
            out / s.name / "smoothed.csv"
        ).read_bytes()


def test_find_sessions_names_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not a session"):
        find_sessions([tmp_path / "nope"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ConfigError, match="neither a session"):
        find_sessions([tmp_path / "empty"])
    for parent in ("a", "b"):
        (tmp_path / parent / "dive").mkdir(parents=True)
        (tmp_path / parent / "dive" / "manifest.json").write_text("{}")
    with pytest.raises(ConfigError, match="two sessions named dive"):
        find_sessions([tmp_path / "a", tmp_path / "b"])
    assert find_sessions([tmp_path / "a", tmp_path / "a" / "dive"]) == [tmp_path / "a" / "dive"]


def _fake_session(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "manifest.json").write_text("{}")
    return path


def test_fleet_refuses_to_write_into_recordings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _fake_session(tmp_path / "fleet" / "a")
    b = _fake_session(tmp_path / "fleet" / "b")
    other = _fake_session(tmp_path / "other_session")
    for out, message in (
        (other, "is a recorded session"),
        (tmp_path / "fleet", "holds the session a itself"),
    ):
        before = sorted(p.name for p in out.rglob("*"))
        assert main(["smooth", str(a), str(b), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], err
        assert sorted(p.name for p in out.rglob("*")) == before  # nothing written
    # the single-session form too
    assert main(["smooth", str(a), "--out", str(other)]) == 2
    assert "is a recorded session" in capsys.readouterr().err


def test_fleet_checks_its_shared_files_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = _fake_session(tmp_path / "fleet" / "a")
    b = _fake_session(tmp_path / "fleet" / "b")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a model")
    out = tmp_path / "out"
    assert main(["smooth", str(a), str(b), "--out", str(out), "--model", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.npz" in err[0], err
    assert not out.exists()  # refused before anything was made


@pytest.mark.skipif(not HAVE_RAY, reason="ray not installed (companion-nav[ray])")
def test_an_address_that_is_not_ray_is_refused_at_once(tmp_path: Path) -> None:
    import http.server
    import threading

    server = http.server.HTTPServer(("127.0.0.1", 0), http.server.SimpleHTTPRequestHandler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        port = server.server_address[1]
        with pytest.raises(ConfigError, match="not Ray's gRPC"):
            probe_head(f"127.0.0.1:{port}")
    finally:
        server.shutdown()
        server.server_close()
    for bad in ("local:abc", "local:", "local:-2"):
        with pytest.raises(ConfigError, match="whole number of CPUs"):
            make_executor(bad)


@pytest.mark.slow
def test_a_dive_smoothed_again_starts_clean(small: Path, tmp_path: Path) -> None:
    import shutil

    fleet = tmp_path / "fleet"
    for name in ("s1_d03_00", "s2_d03_00"):
        shutil.copytree(small / name, fleet / name)
    out = tmp_path / "out"
    args = ["smooth", str(fleet), "--out", str(out), "--workers", "1", "--no-plot", "--quiet"]
    assert main(args) == 0
    assert (out / "s1_d03_00" / "smoothed.csv").is_file()
    (fleet / "s1_d03_00" / "manifest.json").write_text("")  # the recording is damaged since
    assert main(args) == 1
    rows = {r["session"]: r for r in _csv(out / "index.csv")}
    assert rows["s1_d03_00"]["status"] == "failed" and rows["s2_d03_00"]["status"] == "ok"
    assert not any((out / "s1_d03_00").iterdir())  # no stale track beside the failed row
