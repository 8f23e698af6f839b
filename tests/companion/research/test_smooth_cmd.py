"""``companion smooth`` as a user runs it: a simulated dive, real subprocesses, real files."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

#: Processes and a simulated dive: the slow lane.
pytestmark = pytest.mark.slow


def companion(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "companion", *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=check,
    )


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate

    out = tmp_path_factory.mktemp("smooth") / "session"
    write_session(simulate(SimConfig(scenario="s2", depth_m=0.3, duration_s=70.0, seed=7)), out)
    return out


@pytest.fixture(scope="module")
def smoothed(session: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("smooth_out")
    r = companion("smooth", str(session), "--out", str(out))
    return out, r.stdout


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, encoding="utf-8", newline="") as fh:
        return list(csv.DictReader(fh))


def test_writes_every_file_consistently(session: Path, smoothed: tuple[Path, str]) -> None:
    out, stdout = smoothed
    summary = json.loads((out / "summary.json").read_text())
    assert "RMSE vs RTK reference" in stdout and "rejected as outliers" in stdout
    epochs = _rows(out / "smoothed.csv")
    assert len(epochs) == summary["steps"] > 1000
    t = np.array([float(r["t_valid_s"]) for r in epochs])
    assert np.all(np.diff(t) > 0)
    for r in epochs[:: len(epochs) // 7]:
        nn, ne, ee = (float(r[k]) for k in ("cov_nn_m2", "cov_ne_m2", "cov_ee_m2"))
        assert nn > 0 and ee > 0 and nn * ee - ne * ne > 0
        assert float(r["sigma_north_m"]) == pytest.approx(math.sqrt(nn), abs=1e-4)
        assert float(r["drms_m"]) == pytest.approx(math.sqrt(nn + ee), abs=1e-4)
        assert math.isfinite(float(r["latitude_deg"])) and math.isfinite(float(r["longitude_deg"]))
    fixes = _rows(out / "fixes.csv")
    counted: dict[str, int] = {}
    for f in fixes:
        key = f"{f['kind']}_{f['status']}"
        counted[key] = counted.get(key, 0) + 1
    assert counted == {k: v for k, v in summary["fix_counts"].items() if "downweighted" not in k}
    assert len(fixes) == summary["usbl_fixes"] + summary["sonar_fixes"]
    geo = json.loads((out / "smoothed.geojson").read_text())
    line = geo["features"][0]
    assert line["geometry"]["type"] == "LineString"
    assert len(line["geometry"]["coordinates"]) == len(epochs)
    kinds = [f["properties"]["kind"] for f in geo["features"][1:]]
    assert kinds.count("estimate") == len(epochs) and kinds.count("fix") <= len(fixes)
    # The one GeoJSON schema (replay --geojson's): kind, source, t_s, sigma_m on every point,
    # t_s on the clock the collection names (the simulated session has its UTC anchor).
    assert geo["clock"] == "utc"
    for f in geo["features"][1:]:
        assert {"kind", "source", "t_s", "sigma_m"} <= set(f["properties"])
    first = geo["features"][1]["properties"]
    assert first["source"] == "smoothed" and first["t_s"] > 1e9
    assert first["t_s"] - float(epochs[0]["t_valid_s"]) == pytest.approx(
        geo["features"][2]["properties"]["t_s"] - float(epochs[1]["t_valid_s"]), abs=1e-5
    )
    lon0, lat0 = geo["features"][1]["geometry"]["coordinates"]
    assert (lat0, lon0) == pytest.approx(
        (float(epochs[0]["latitude_deg"]), float(epochs[0]["longitude_deg"])), abs=1e-8
    )
    png = (out / "smoothed.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def _online_rmse(session: Path, *, fixed_lag: bool) -> dict[str, float]:
    """RMSE of the online estimators on ``session`` (bundled parameters, dead reckoning)."""
    import dataclasses

    from calib.calibration import load_calibration
    from calib.metrics import rmse
    from companion.config import BUNDLED_CALIBRATION
    from companion.fusion.ekf import run_ekf
    from companion.fusion.fusion_estimator import replay_trajectory
    from companion.fusion.gtsam_smoother import default_prediction, load_params, run_fixed_lag
    from companion.research.smooth import BUNDLED_SMOOTHER
    from companion.research.table import build_table

    traj, _ = build_table(session)
    pred = default_prediction(traj)
    if fixed_lag:
        run = run_fixed_lag(traj, load_params(BUNDLED_SMOOTHER), pred, covariance=False)
        return {"fixed-lag": rmse(run.positions_ne_m, traj.truth_ne)}
    cal = load_calibration(BUNDLED_CALIBRATION)
    opts = dataclasses.replace(cal.options, latency_compensation=True)
    return {
        "engine adaptive+gating+latency": rmse(
            replay_trajectory(traj, pred, cal.params, opts).positions_ne_m, traj.truth_ne
        ),
        "ekf": rmse(run_ekf(traj).positions_ne_m, traj.truth_ne),
    }


def test_beats_the_ekf_its_own_online_output_and_dead_reckoning(
    session: Path, smoothed: tuple[Path, str]
) -> None:
    """On this dive (s2, close to the transceiver) the batch beats every estimator but one.

    The exception, the fusion estimator (0.260 m against the batch's 0.266 m, a tie), is part of
    the known gap below.
    """
    summary = json.loads((smoothed[0] / "summary.json").read_text())
    assert summary["has_reference"]
    online = _online_rmse(session, fixed_lag=False) | _online_rmse(session, fixed_lag=True)
    for name in ("ekf", "fixed-lag"):
        assert summary["rmse_m"] < online[name], name
    assert summary["rmse_m"] < 0.85 * summary["propagation_rmse_m"]
    assert summary["consistency"]["rows"] == summary["reference_rows"]


@pytest.fixture(scope="module")
def demo_dive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    """The dive of ``companion demo`` (s1, 120 s, seed 1), far from the transceiver, smoothed."""
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate

    root = tmp_path_factory.mktemp("smooth_demo")
    write_session(simulate(SimConfig(scenario="s1", depth_m=0.3, duration_s=120.0, seed=1)),
                  root / "session")  # fmt: skip
    companion("smooth", str(root / "session"), "--out", str(root / "out"), "--no-plot")
    return root / "session", json.loads((root / "out" / "summary.json").read_text())


@pytest.mark.xfail(
    strict=True,
    reason="known gap (docs/fusion.md): with the bundled parameters the batch track is worse "
    "than the online estimators, its own fixed-lag output included (0.55 against 0.28 m), "
    "on the demo dive, far from the USBL transceiver (suspected: the unmodelled USBL "
    "bearing bias)",
)
def test_beats_every_online_estimator_far_from_the_transceiver(
    demo_dive: tuple[Path, dict[str, object]],
) -> None:
    session, summary = demo_dive
    online = _online_rmse(session, fixed_lag=False) | _online_rmse(session, fixed_lag=True)
    losses = {k: v for k, v in online.items() if not summary["rmse_m"] < v}  # type: ignore[operator]
    assert not losses, (summary["rmse_m"], losses)


def test_the_band_is_honest_on_the_demo_dive(
    demo_dive: tuple[Path, dict[str, object]],
) -> None:
    # Simulator version 2's demo dive: mean NEES 3.35, none beyond 3 sigma (docs/fusion.md;
    # on version 1's it was 9.0 with 52 % beyond 3 sigma, the unmodelled USBL bearing bias).
    _, summary = demo_dive
    nees = summary["consistency"]["mean_nees"]  # type: ignore[index]
    assert 1.0 <= nees <= 4.0, nees
    assert summary["consistency"]["beyond_3_sigma"] <= 0.05  # type: ignore[index]


def test_model_file_gives_the_same_track_as_dead_reckoning(
    session: Path, smoothed: tuple[Path, str], tmp_path: Path
) -> None:
    from models.dead_reckoning import DeadReckoning

    model = tmp_path / "dr.npz"
    DeadReckoning().save(model)
    out = tmp_path / "with_model"
    companion("smooth", str(session), "--out", str(out), "--model", str(model), "--no-plot")
    assert not (out / "smoothed.png").exists()
    a = _rows(smoothed[0] / "smoothed.csv")
    b = _rows(out / "smoothed.csv")
    assert [r["north_m"] for r in a] == [r["north_m"] for r in b]
    assert json.loads((out / "summary.json").read_text())["model_kind"] == "dead_reckoning"


def test_bad_input_is_one_line_and_exit_2(session: Path, tmp_path: Path) -> None:
    bad_params = tmp_path / "p.json"
    bad_params.write_text(
        '{"format": "companion-smoother-params", "version": 1, "params": {"lag": 1}}'
    )
    cases = [
        (["smooth", str(tmp_path / "nope"), "--out", str(tmp_path / "o")], "not a session"),
        (["smooth", str(session), "--out", str(session)], "session itself"),
        (["smooth", str(session), "--out", str(tmp_path / "o"), "--params", str(bad_params)],
         "unknown keys"),
        (["smooth", str(session), "--out", str(tmp_path / "o"), "--model", str(bad_params)], ""),
    ]  # fmt: skip
    for args, message in cases:
        r = companion(*args, check=False)
        assert r.returncode == 2, (args, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert message in r.stderr
    assert not any(p.name.startswith("smoothed") for p in session.iterdir())
