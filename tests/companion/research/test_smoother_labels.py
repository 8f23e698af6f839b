"""Labels from the post-mission smoother (``--labels smoother``): a dive's own track as the
training target, with no reference anywhere in the training sessions."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from companion.cli.main import main
from companion.research import pipeline
from companion.research.smooth import smooth_session
from companion.research.smoother_labels import cached_label_session, label_session
from companion.research.table import build_table
from companion.research.train import read_training_record
from companion.sim.strip import reference_sources, strip_dataset, strip_reference
from drivers.errors import ConfigError, EstimatorError
from models.trajectory import position_variances

from support import SessionFactory

#: A rate other than the simulator's default 20 Hz.
RATE = {"ins.rate_hz": 50.0}


def _stripped(simulated_session: SessionFactory, tmp_path: Path, **kw: object) -> Path:
    out = tmp_path / "stripped"
    strip_reference(simulated_session(**kw), out)  # type: ignore[arg-type]
    return out


def test_strip_reference_leaves_out_the_rtk_source_and_the_truth(
    simulated_session: SessionFactory, tmp_path: Path
) -> None:
    src = simulated_session(duration_s=20.0, seed=3)
    left = strip_reference(src, tmp_path / "s")
    m = json.loads((tmp_path / "s" / "manifest.json").read_text())
    assert reference_sources(json.loads((src / "manifest.json").read_text())) == ["rtk"]
    assert reference_sources(m) == []
    assert "rtk" not in m["sources"] and {"ins", "dvl", "usbl", "sonar"} <= set(m["sources"])
    assert {"truth.csv", "usbl_pings.csv", "sim.json"} <= set(left)
    assert any(n.startswith("rtk.") for n in left)
    assert not (tmp_path / "s" / "truth.csv").exists()
    assert m["extra"]["simulator"].keys().isdisjoint({"truth", "details"})
    traj, stats = build_table(tmp_path / "s")
    assert stats.rows_without_reference == traj.n_steps  # nothing left to label from
    with pytest.raises(ConfigError, match="exists"):
        strip_reference(src, tmp_path / "s")


def test_labels_are_the_smoothers_track_and_never_read_the_reference(
    simulated_session: SessionFactory, tmp_path: Path
) -> None:
    src = simulated_session(duration_s=30.0, seed=5, overrides=RATE)
    with_ref, info = label_session(src)
    stripped = _stripped(simulated_session, tmp_path, duration_s=30.0, seed=5, overrides=RATE)
    without, _ = label_session(stripped)
    assert with_ref.labels == "smoother" and with_ref.truth_var_m2 is not None
    for field in ("x", "dt_s", "truth_ne", "truth_var_m2", "p0_ne", "usbl_ne", "sonar_ne"):
        np.testing.assert_array_equal(getattr(with_ref, field), getattr(without, field))
    ok = np.all(np.isfinite(with_ref.truth_ne), axis=1)
    assert ok.all() and np.all(with_ref.truth_var_m2 > 0)
    assert info.fixes_used > 10 and info.labelled_rows == with_ref.n_steps
    # p0 is a start, not a label: the first target (from p0 to row 0) has no weight.
    var = position_variances(with_ref)
    assert var is not None and np.isnan(var[0]) and np.all(var[1:] > 0)
    # The same numbers as `companion smooth` of the session without its reference writes.
    out = smooth_session(stripped, tmp_path / "smooth", plot=False)
    rows = np.genfromtxt(out["files"]["csv"], delimiter=",", names=True)
    np.testing.assert_allclose(with_ref.truth_ne[:, 0], rows["north_m"], atol=1e-4)
    np.testing.assert_allclose(with_ref.truth_ne[:, 1], rows["east_m"], atol=1e-4)
    csv_var = 0.5 * (rows["cov_nn_m2"] + rows["cov_ee_m2"])
    np.testing.assert_allclose(with_ref.truth_var_m2, csv_var, rtol=1e-4)
    # And close to the RTK track they replace.
    ref, _ = build_table(src)
    off = with_ref.n_steps - ref.n_steps
    a, b = with_ref.truth_ne[off:], ref.truth_ne
    both = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(b), axis=1)
    assert float(np.sqrt(np.mean(np.sum((a[both] - b[both]) ** 2, axis=1)))) < 1.0


def test_a_session_without_fixes_cannot_be_labelled(
    simulated_session: SessionFactory, tmp_path: Path
) -> None:
    s = _stripped(simulated_session, tmp_path, duration_s=20.0, seed=3)
    m = json.loads((s / "manifest.json").read_text())
    for name in ("usbl", "sonar"):
        del m["sources"][name]
    (s / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(EstimatorError, match="no USBL or sonar fix"):
        label_session(s)


def test_labels_are_cached_in_a_data_set_and_never_written_into_a_recording(
    simulated_session: SessionFactory, tmp_path: Path
) -> None:
    s = _stripped(simulated_session, tmp_path, duration_s=20.0, seed=3)
    before = sorted(p.name for p in s.iterdir())
    first, info = cached_label_session(s, cache=False)
    assert sorted(p.name for p in s.iterdir()) == before and not info.cached
    first, info = cached_label_session(s)
    again, info2 = cached_label_session(s)
    assert not info.cached and info2.cached
    assert len(list(s.glob(".labels-*.npz"))) == 1
    np.testing.assert_array_equal(first.truth_ne, again.truth_ne)
    np.testing.assert_array_equal(first.truth_var_m2, again.truth_var_m2)
    assert again.labels == "smoother"


def test_test_sessions_are_never_smoothed_for_training(tmp_path: Path) -> None:
    e = pipeline.DatasetEntry("t", tmp_path, "s1", 0.3, "test", "model_comparison")
    with pytest.raises(ConfigError, match="never smoothed"):
        pipeline.with_labels([e], "smoother")
    with pytest.raises(EstimatorError, match="never smoothed"):
        pipeline.load_tables(
            [pipeline.DatasetEntry(**{**e.__dict__, "labels": "smoother"})], depth_aware=False
        )
    with pytest.raises(ConfigError, match="--labels"):
        pipeline.with_labels([e], "rtk")


@pytest.fixture(scope="module")
def field_dives(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of four recorded dives at 50 Hz, none with a reference (an operator's logs)."""
    from companion.sim.session_out import write_session
    from companion.sim.simulator import SimConfig, simulate, with_overrides

    root = tmp_path_factory.mktemp("field")
    raw = tmp_path_factory.mktemp("raw")
    for i, scenario in enumerate(("s1", "s2", "s1", "s2")):
        cfg = with_overrides(
            SimConfig(scenario=scenario, depth_m=0.3, duration_s=40.0, seed=40 + i), RATE
        )
        write_session(simulate(cfg), raw / f"dive{i}")
        strip_reference(raw / f"dive{i}", root / f"dive{i}")
    return root


def test_train_and_calibrate_end_to_end_without_any_reference(
    field_dives: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The field flow on recorded dives with no reference source: train -> calibrate -> replay."""
    before = {p: sorted(q.name for q in p.iterdir()) for p in field_dives.iterdir()}
    model = tmp_path / "m.npz"
    rc = main(
        [
            "train", "--data", str(field_dives), "--model", "bsmslnn", "--form", "residual",
            "--labels", "smoother", "--folds", "2", "--bsmslnn-max-iter", "20", "--quiet",
            "--out", str(model),
        ]
    )  # fmt: skip
    assert rc == 0
    assert "on smoother labels on 2 trajectories" in capsys.readouterr().out
    record = read_training_record(model)
    assert record is not None and record["labels"] == "smoother"
    assert sorted(record["label_sessions"]) == sorted(record["training"])
    assert all(v["fixes_used"] > 0 for v in record["label_sessions"].values())
    fusion = tmp_path / "f.json"
    rc = main(
        [
            "calibrate", "--data", str(field_dives), "--model", str(model), "--folds", "2",
            "--method", "adaptive_gated", "--out", str(fusion),
        ]
    )  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out
    assert "(smoother labels)" in out and "CV RMSE" in out
    rc = main(
        ["replay", str(field_dives / "dive0"), "--model", str(model), "--fusion", str(fusion)]
    )
    assert rc == 0
    assert "no RTK reference in this session" in capsys.readouterr().out
    # Recorded sessions are never written to (no table or label cache in them).
    assert {p: sorted(q.name for q in p.iterdir()) for p in field_dives.iterdir()} == before


def test_reference_labels_on_sessions_without_one_say_so(
    field_dives: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(
        [
            "train", "--data", str(field_dives), "--model", "dnn", "--folds", "2", "--quiet",
            "--out", str(tmp_path / "m.npz"),
        ]
    )  # fmt: skip
    assert rc != 0
    assert "no reference" in capsys.readouterr().err


def test_strip_dataset_keeps_the_test_references(
    tmp_path: Path, simulated_session: SessionFactory
) -> None:
    src = tmp_path / "ds"
    src.mkdir()
    for name in ("a", "b"):
        shutil.copytree(simulated_session(duration_s=20.0, seed=3), src / name)
    (src / "dataset.json").write_text(
        json.dumps(
            {
                "format": "companion-dataset",
                "trajectories": [
                    {"session": "a", "scenario": "s1", "depth_m": 0.3, "split": "train", "purpose": "model_comparison"},
                    {"session": "b", "scenario": "s1", "depth_m": 0.3, "split": "test", "purpose": "model_comparison"},
                ],
            }
        )
    )  # fmt: skip
    left = strip_dataset(src, tmp_path / "out")
    assert list(left) == ["a"]
    assert not (tmp_path / "out" / "a" / "truth.csv").exists()
    assert (tmp_path / "out" / "b" / "truth.csv").exists()
    manifest = json.loads((tmp_path / "out" / "dataset.json").read_text())
    assert manifest["stripped_reference"] == {"split": "train", "sessions": ["a"]}


def test_calibrating_reference_free_dives_against_a_reference_says_what_to_do(
    field_dives: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = tmp_path / "dr.npz"
    assert main(["train", "--data", str(field_dives), "--model", "dead_reckoning", "--folds", "2", "--quiet", "--out", str(model)]) == 0  # fmt: skip
    capsys.readouterr()
    rc = main(["calibrate", "--data", str(field_dives), "--model", str(model), "--folds", "2", "--quiet", "--out", str(tmp_path / "f.json")])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert "use --labels smoother" in err and "Traceback" not in err
    rc = main(["evaluate", "--data", str(field_dives), "--report", str(tmp_path / "r")])
    assert rc == 2 and "no test split" in capsys.readouterr().err
    (tmp_path / "nothing").mkdir()
    rc = main(["train", "--data", str(tmp_path / "nothing"), "--model", "dnn", "--out", str(tmp_path / "x.npz")])  # fmt: skip
    assert rc == 2 and "nor a folder of recorded sessions" in capsys.readouterr().err


def test_a_damaged_label_cache_is_rebuilt(
    simulated_session: SessionFactory, tmp_path: Path
) -> None:
    s = _stripped(simulated_session, tmp_path, duration_s=20.0, seed=3)
    first, _ = cached_label_session(s)
    (cache,) = s.glob(".labels-*.npz")
    for damaged in (cache.read_bytes()[:200], b""):  # a write cut short, an empty file
        (cache,) = s.glob(".labels-*.npz")
        cache.write_bytes(damaged)
        again, info = cached_label_session(s)
        assert not info.cached
        np.testing.assert_array_equal(first.truth_ne, again.truth_ne)
    assert not list(s.glob("*.tmp"))


def test_simulate_no_reference_writes_what_a_vehicle_without_rtk_records(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "dive"
    rc = main(["simulate", "--no-reference", "--duration", "20", "--seed", "4", "--set", "ins.rate_hz=100", "--set", "ins.baudrate=230400", "--out", str(out)])  # fmt: skip
    assert rc == 0 and "no reference" in capsys.readouterr().out
    names = {p.name for p in out.iterdir()}
    assert "manifest.json" in names and not names & {"truth.csv", "usbl_pings.csv", "sim.json"}
    assert not any(n.startswith("rtk.") for n in names)
    assert not list(tmp_path.glob(".sim-*"))  # the full session was a temporary
    traj, _ = label_session(out)
    assert traj.n_steps > 1500  # 100 Hz rows
    assert main(["simulate", "--no-reference", "--plot", "--out", str(tmp_path / "p")]) == 2
    assert main(["simulate", "--no-reference", "--duration", "5", "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err


def test_labels_do_not_depend_on_where_the_local_origin_is(
    simulated_session: SessionFactory, tmp_path: Path
) -> None:
    """A field log's origin is its first geodetic fix (or a configured point), not where the
    vehicle was at its first row: the fixes place the start. The same dive with its origin 40 m
    away gives the same track, moved by the origin's offset (USBL fixes only: the sonar's
    landmark is given in the local frame, so it moves with the origin)."""
    dives = []
    for shift in (0.0, 0.0003):
        s = tmp_path / f"o{shift}"
        strip_reference(simulated_session(duration_s=40.0, seed=8, overrides=RATE), s)
        m = json.loads((s / "manifest.json").read_text())
        del m["sources"]["sonar"]
        m["origin"]["latitude_deg"] += shift
        m["origin"]["longitude_deg"] += shift
        (s / "manifest.json").write_text(json.dumps(m))
        dives.append(label_session(s))
    (a, ia), (b, ib) = dives
    offset = b.truth_ne - a.truth_ne
    assert np.linalg.norm(np.mean(offset, axis=0)) > 30.0
    assert float(np.max(np.std(offset, axis=0))) < 0.01
    assert ia.fixes_used == ib.fixes_used and ia.fixes_rejected == ib.fixes_rejected
