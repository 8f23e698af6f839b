"""Dead reckoning: rotation conventions, hold rule, every step its own dt, stepper == predict,
model file."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.errors import EstimatorError
from models.base import BASE_FEATURES, PropagationModel, Stepper, feature_names
from models.dead_reckoning import (
    DeadReckoning,
    DeadReckoningSettings,
    load_parts,
    rotate_body_to_ne,
)
from models.registry import load_model

COL = {n: i for i, n in enumerate(BASE_FEATURES)}
DT = 0.05


def dts(n: int, dt: float = DT) -> np.ndarray:
    return np.full(n, dt)


def rows(
    n: int, heading: float = 0.0, vx: float = 0.0, vy: float = 0.0, vz: float = 0.0
) -> np.ndarray:
    x = np.zeros((n, len(BASE_FEATURES)))
    x[:, COL["heading_rad"]] = heading
    x[:, COL["dvl_vx_mps"]] = vx
    x[:, COL["dvl_vy_mps"]] = vy
    x[:, COL["dvl_vz_mps"]] = vz
    return x


def test_is_a_propagation_model() -> None:
    m = DeadReckoning()
    assert isinstance(m, PropagationModel)
    assert isinstance(m.stepper(), Stepper)
    assert m.kind == "dead_reckoning" and m.window == 1
    assert m.rate_hz is None  # integrates any step: no training rate
    for rate in (1.0, 10.0, 400.0):
        m.check_rate(rate)
    with pytest.raises(EstimatorError):
        m.check_rate(0.0)


@pytest.mark.parametrize(
    ("heading_deg", "vx", "vy", "expected"),
    [
        (0.0, 1.0, 0.0, (0.05, 0.0)),  # forward at heading north -> north
        (90.0, 1.0, 0.0, (0.0, 0.05)),  # forward at heading east -> east
        (0.0, 0.0, 1.0, (0.0, 0.05)),  # starboard at heading north -> east
        (90.0, 0.0, 1.0, (-0.05, 0.0)),  # starboard at heading east -> south
        (180.0, 2.0, 0.0, (-0.1, 0.0)),
    ],
)
def test_heading_rotation(
    heading_deg: float, vx: float, vy: float, expected: tuple[float, float]
) -> None:
    p = DeadReckoning().predict(rows(3, math.radians(heading_deg), vx, vy), dts(3))
    np.testing.assert_allclose(p.increment_m, np.tile(expected, (3, 1)), atol=1e-12)
    assert p.variance_m2 is not None
    np.testing.assert_allclose(p.variance_m2, (0.05 * 0.02) ** 2)


def test_full_rotation_pitch() -> None:
    theta = math.radians(30.0)
    x = rows(1, 0.0, 1.0, 0.0, 0.0)
    x[:, COL["pitch_rad"]] = theta
    full = DeadReckoning(settings=DeadReckoningSettings(full_rotation=True))
    np.testing.assert_allclose(
        full.predict(x, dts(1)).increment_m, [[0.05 * math.cos(theta), 0.0]], atol=1e-12
    )
    # nose up: the body's down axis tilts forward, so a downward DVL velocity moves north
    x = rows(1, 0.0, 0.0, 0.0, 1.0)
    x[:, COL["pitch_rad"]] = theta
    np.testing.assert_allclose(
        full.predict(x, dts(1)).increment_m, [[0.05 * math.sin(theta), 0.0]], atol=1e-12
    )


@given(
    st.floats(-math.pi, math.pi),
    st.floats(-2, 2),
    st.floats(-2, 2),
    st.floats(-1, 1),
)
@settings(max_examples=100, deadline=None)
def test_full_rotation_equals_heading_only_when_level(
    psi: float, vx: float, vy: float, vz: float
) -> None:
    v = np.array([[vx, vy, vz]])
    z = np.zeros(1)
    a = rotate_body_to_ne(np.array([psi]), z, z, v, full_rotation=True)
    b = rotate_body_to_ne(np.array([psi]), z, z, v, full_rotation=False)
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_hold_rule() -> None:
    s = DeadReckoningSettings(hold_s=0.5, velocity_sigma_mps=0.02, hold_accel_sigma_mps2=0.2)
    m = DeadReckoning(settings=s)
    x = rows(30, 0.0, 1.0, 0.0)
    x[:3, COL["dvl_vx_mps"]] = np.nan  # before the first valid row: nothing to hold
    x[10:25, COL["dvl_vx_mps"]] = np.nan  # 15 steps = 0.75 s of DVL dropout
    p = m.predict(x, dts(30))
    var = p.variance_m2
    assert var is not None
    assert np.all(np.isnan(p.increment_m[:3])) and np.all(np.isinf(var[:3]))
    # held for 10 steps (0.5 s) with the last valid velocity, variance growing with age
    np.testing.assert_allclose(p.increment_m[10:20], np.tile([0.05, 0.0], (10, 1)))
    age = 0.05 * np.arange(1, 11)
    np.testing.assert_allclose(var[10:20, 0], 0.05**2 * (0.02**2 + (0.2 * age) ** 2))
    assert np.all(np.diff(var[10:20, 0]) > 0)
    # past the hold: the model says it does not know
    assert np.all(np.isnan(p.increment_m[20:25])) and np.all(np.isinf(var[20:25]))
    # valid again
    np.testing.assert_allclose(p.increment_m[25:], np.tile([0.05, 0.0], (5, 1)))


def test_heading_held_separately_from_velocity() -> None:
    x = rows(6, math.radians(90.0), 1.0, 0.0)
    x[3:, COL["heading_rad"]] = np.nan
    p = DeadReckoning(settings=DeadReckoningSettings(hold_s=1.0)).predict(x, dts(6))
    np.testing.assert_allclose(p.increment_m, np.tile([0.0, 0.05], (6, 1)), atol=1e-12)


def test_default_holds_nothing() -> None:
    """The DVL hold is the row builder's (models.rows): by default a NaN row is a lost step."""
    x = rows(4, 0.0, 1.0, 0.0)
    x[2, COL["dvl_vx_mps"]] = np.nan
    p = DeadReckoning().predict(x, dts(4))
    assert np.all(np.isnan(p.increment_m[2])) and np.all(np.isfinite(p.increment_m[[0, 1, 3]]))


def random_rows(rng: np.random.Generator, n: int, names: tuple[str, ...]) -> np.ndarray:
    x = rng.normal(size=(n, len(names)))
    x[rng.random((n, len(names))) < 0.2] = np.nan
    return x


@given(st.integers(0, 2**32 - 1), st.booleans(), st.floats(0.002, 1.0))
@settings(max_examples=60, deadline=None)
def test_stepper_equals_predict(seed: int, full: bool, dt_max: float) -> None:
    m = DeadReckoning(BASE_FEATURES, DeadReckoningSettings(full_rotation=full, hold_s=0.15))
    rng = np.random.default_rng(seed)
    x = random_rows(rng, 40, BASE_FEATURES)
    dt = rng.uniform(0.001, dt_max, 40)
    batch = m.predict(x, dt)
    stepper = m.stepper()
    got = [stepper.step(row, d) for row, d in zip(x, dt, strict=True)]
    inc = np.array([g[0] for g in got])
    var = np.array([g[1] for g in got])
    np.testing.assert_array_equal(inc, batch.increment_m)
    np.testing.assert_array_equal(var, batch.variance_m2)


@pytest.mark.parametrize("rate_hz", [10.0, 20.0, 50.0, 100.0, 200.0, 400.0])
def test_every_rate_covers_the_same_distance(rate_hz: float) -> None:
    """1 m/s north for 2 s is 2 m at every INS rate (the bug of a fixed 20 Hz step)."""
    n = round(2.0 * rate_hz)
    p = DeadReckoning().predict(rows(n, 0.0, 1.0), dts(n, 1.0 / rate_hz))
    np.testing.assert_allclose(p.increment_m.sum(axis=0), [2.0, 0.0], atol=1e-9)


def test_each_row_uses_its_own_dt() -> None:
    x = np.zeros((2, len(BASE_FEATURES)))
    x[:, COL["dvl_vx_mps"]] = 1.0
    np.testing.assert_allclose(
        DeadReckoning().predict(x, np.array([0.1, 0.2])).increment_m, [[0.1, 0.0], [0.2, 0.0]]
    )
    for bad in (0.0, -0.1, math.nan, math.inf):
        with pytest.raises(EstimatorError, match="dt_s"):
            DeadReckoning().predict(x, np.array([0.1, bad]))
        with pytest.raises(EstimatorError, match="dt_s"):
            DeadReckoning().stepper().step(x[0], bad)
    with pytest.raises(EstimatorError, match="dt_s"):
        DeadReckoning().predict(x, np.array([0.1]))


def test_missing_column_and_bad_shape() -> None:
    with pytest.raises(EstimatorError, match="dvl_vx_mps"):
        DeadReckoning(("heading_rad", "dvl_vy_mps"))
    with pytest.raises(EstimatorError):
        DeadReckoning().predict(np.zeros((3, 5)), dts(3))
    with pytest.raises(EstimatorError):
        DeadReckoning().stepper().step(np.zeros(5), DT)
    with pytest.raises(EstimatorError):
        DeadReckoningSettings(hold_s=-1.0)


def test_model_file_round_trip(tmp_path: Path) -> None:
    names = feature_names(depth_aware=True)
    m = DeadReckoning(names, DeadReckoningSettings(full_rotation=True, hold_s=2.5))
    path = tmp_path / "dr.npz"
    m.save(path)
    loaded = load_model(path)
    assert isinstance(loaded, DeadReckoning)
    assert loaded.feature_names == names and loaded.settings == m.settings
    x = random_rows(np.random.default_rng(3), 50, names)
    np.testing.assert_array_equal(
        loaded.predict(x, dts(50)).increment_m, m.predict(x, dts(50)).increment_m
    )


def test_older_files_with_a_fixed_dt_still_load() -> None:
    """Files of releases that stored a fixed 20 Hz step: the setting is dropped (the step
    now comes with every row), nothing else changes."""
    meta = DeadReckoning().to_meta()
    meta["settings"] = {**meta["settings"], "dt_s": 0.05}
    loaded = load_parts(meta, {})
    x = rows(3, 0.0, 1.0)
    np.testing.assert_allclose(loaded.predict(x, dts(3, 0.02)).increment_m[:, 0], 0.02)


def test_load_parts_rejects_bad_meta() -> None:
    good = DeadReckoning().to_meta()
    with pytest.raises(EstimatorError, match="layout"):
        load_parts({**good, "layout_version": 99}, {})
    with pytest.raises(EstimatorError, match="unknown keys"):
        load_parts({**good, "settings": {**good["settings"], "bogus": 1}}, {})
    with pytest.raises(EstimatorError, match="feature_names"):
        load_parts({k: v for k, v in good.items() if k != "feature_names"}, {})


@pytest.mark.parametrize("rate_hz", [10.0, 50.0, 200.0])
def test_variance_per_second_is_the_same_at_every_rate(rate_hz: float) -> None:
    """The increment variance grows linearly with each step, so what accumulates over a
    second (what weighs the fixes) does not depend on the INS rate."""
    n = round(rate_hz)
    p = DeadReckoning().predict(rows(n, 0.0, 1.0), dts(n, 1.0 / rate_hz))
    ref = DeadReckoning().predict(rows(20, 0.0, 1.0), dts(20))
    assert p.variance_m2 is not None and ref.variance_m2 is not None
    np.testing.assert_allclose(p.variance_m2.sum(axis=0), ref.variance_m2.sum(axis=0), rtol=1e-9)
