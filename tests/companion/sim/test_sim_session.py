"""A simulated session decodes back through the real codecs with the configured rates and counts."""

from __future__ import annotations

import csv
import json
import math
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.session.format import SessionReader
from companion.session.inspect import inspect_session
from companion.session.replay import decode_session
from companion.sim.session_out import TRUTH_COLUMNS, write_session
from companion.sim.simulator import SimConfig, SimResult, simulate, with_overrides
from drivers.frames import DvlFrame, Frame, Rejection, SonarFix, UsblFix, frame_kind

DURATION_S = 40.0


@pytest.fixture(scope="module")
def session(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[SimResult, Path, list[Frame | Rejection]]:
    cfg = with_overrides(
        SimConfig(scenario="s2", depth_m=0.6, duration_s=DURATION_S, seed=31),
        {"wire.corrupt_prob": 0.01, "wire.truncate_prob": 0.005},
    )
    res = simulate(cfg)
    path = write_session(res, tmp_path_factory.mktemp("sim") / "session")
    return res, path, list(decode_session(path))


def _counts(path: Path) -> dict[str, dict[str, int]]:
    counts: dict[str, dict[str, int]] = json.loads((path / "sim.json").read_text())["counts"]
    return counts


def test_every_injected_wire_fault_is_one_counted_rejection(
    session: tuple[SimResult, Path, list[Frame | Rejection]],
) -> None:
    _, path, items = session
    frames = Counter((i.source, frame_kind(i)) for i in items if not isinstance(i, Rejection))
    rejected = Counter((i.source, i.reason.value) for i in items if isinstance(i, Rejection))
    c = _counts(path)
    for source, kind, total in (
        ("ins", "ins", c["ins"]["samples"]),
        ("rtk", "reference", c["rtk"]["samples"]),
        ("usbl", "usbl", c["usbl"]["fixes_sent"]),
        ("sonar", "sonar_ping", c["sonar"]["pings"]),
    ):
        faults = c[source]["corrupted"] + c[source]["truncated"]
        assert frames[(source, kind)] == total - faults, source
        assert rejected[(source, "checksum")] == c[source]["corrupted"], source
        assert rejected[(source, "truncated")] == c[source]["truncated"], source
    assert sum(c[s]["corrupted"] for s in ("ins", "rtk", "sonar")) > 0
    assert frames[("dvl", "dvl")] == c["dvl"]["samples"]
    assert frames[("dvl", "depth")] == c["dvl"]["depth_samples"]
    assert not any(src == "dvl" for src, _ in rejected)
    invalid = sum(1 for i in items if isinstance(i, DvlFrame) and not i.velocity_valid)
    assert invalid == c["dvl"]["invalid"]


def test_inspect_reports_the_configured_rates(
    session: tuple[SimResult, Path, list[Frame | Rejection]],
) -> None:
    res, path, _ = session
    rep = inspect_session(path)
    src = rep["sources"]
    c = _counts(path)
    for source, kind in (("ins", "ins"), ("dvl", "dvl"), ("dvl", "depth"), ("rtk", "reference")):
        lost = c[source].get("corrupted", 0) + c[source].get("truncated", 0)
        expect = 20.0 * (1.0 - lost / c[source]["samples"])  # lines lost to wire faults
        assert src[source]["kinds"][kind]["rate_hz"] == pytest.approx(expect, abs=0.1), kind
    usbl_rate = src["usbl"]["kinds"]["usbl"]["rate_hz"]
    sent = res.usbl.sent.mean()
    assert usbl_rate == pytest.approx(sent / res.config.usbl.interval_s, rel=0.15)
    assert src["sonar"]["kinds"]["sonar_ping"]["rate_hz"] == pytest.approx(
        1.0 / res.config.sonar.ping_period_s(), rel=0.02
    )
    assert rep["duration_s"] == pytest.approx(DURATION_S, abs=0.5)
    # The DVL's own ms clock: an offset and a few ppm of skew, no jumps or wraps.
    clock = src["dvl"]["clock"]
    assert clock["jumps"] == 0 and clock["duplicates"] == 0 and clock["out_of_order"] == 0
    assert abs(clock["skew_ppm"]) < 100


def test_decoded_values_match_the_model_within_wire_resolution(
    session: tuple[SimResult, Path, list[Frame | Rejection]],
) -> None:
    res, _, items = session
    dvl = [i for i in items if isinstance(i, DvlFrame)]
    d = res.dvl
    v = np.array([f.velocity_body_mps for f in dvl])
    ok = d.valid
    np.testing.assert_allclose(v[ok], d.velocity_mps[ok], atol=0.0005 + 1e-9)
    # Time of validity from the DVL's ms clock lands within a few ms of the truth.
    tv = np.array([f.t_valid_s for f in dvl])
    assert np.abs(tv - d.t_valid_s).max() < 0.01
    # USBL: time of validity precedes arrival by range / c + processing.
    u = res.usbl
    fixes = [i for i in items if isinstance(i, UsblFix)]
    by_t = {round(float(t), 2): k for k, t in enumerate(u.t_valid_s)}
    assert len(fixes) > 20
    # The transponder's lever arm (in the manifest) moves each fix to the vehicle's reference
    # point, with the heading at the fix's time of validity.
    fwd, right = res.config.usbl.transponder_lever_arm_m[:2]
    t_sim = u.t_valid_s - res.timebase.host_start_s
    tr = res.trajectory
    near = np.clip(np.searchsorted(tr.t_s, t_sim), 0, len(tr.t_s) - 1)
    psi = tr.att_rad[near, 0]  # heading, pitch, roll: the nearest sample (no wrap to mind)
    arm_n = np.cos(psi) * fwd - np.sin(psi) * right
    arm_e = np.sin(psi) * fwd + np.cos(psi) * right
    for f in fixes:
        k = min(by_t.items(), key=lambda kv: abs(kv[0] - f.t_valid_s))[1]
        assert abs(f.t_valid_s - u.t_valid_s[k]) < 0.015
        latency = f.t_host_s - f.t_valid_s
        assert latency >= u.slant_range_m[k] / 1500.0 + res.config.usbl.processing_latency_s - 0.01
        assert f.north_m is not None and f.east_m is not None
        n_veh, e_veh = u.meas_ned_m[k, 0] - arm_n[k], u.meas_ned_m[k, 1] - arm_e[k]
        # The bridge turns the arm with the INS heading, whose own error (a few degrees of
        # AHRS heading error) moves the arm's end by |arm| x that angle.
        assert math.hypot(f.north_m - n_veh, f.east_m - e_veh) < 0.01 + math.hypot(fwd, right) * 0.1


def test_sonar_fixes_come_out_of_replay(
    session: tuple[SimResult, Path, list[Frame | Rejection]],
) -> None:
    res, _, items = session
    fixes = [i for i in items if isinstance(i, SonarFix)]
    assert len(fixes) >= 5
    tr, hs = res.trajectory, res.timebase.host_start_s
    err = [
        math.hypot(f.north_m - p[0], f.east_m - p[1])
        for f in fixes
        for p in [tr.sample("pos_ned_m", np.array([f.t_valid_s - hs]))[0]]
    ]
    assert np.median(err) < 0.8


def test_truth_file_and_manifest(session: tuple[SimResult, Path, list[Frame | Rejection]]) -> None:
    res, path, _ = session
    with open(path / "truth.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == TRUTH_COLUMNS
    data = np.array(rows[1:], dtype=float)
    assert data.shape[0] == round(DURATION_S * 20) + 1
    assert np.diff(data[:, 0]) == pytest.approx(0.05, abs=1e-6)
    assert data[0, 0] == pytest.approx(res.timebase.host_start_s)
    speed = np.hypot(data[:, 9], data[:, 10])
    assert 0.3 < np.median(speed) < 2.0
    reader = SessionReader(path)
    assert {n: s.codec for n, s in reader.sources.items()} == {
        "ins": "vectornav",
        "dvl": "dvl_can",
        "usbl": "usbl",
        "sonar": "ping360",
        "rtk": "gga",
    }
    assert "sonar_fix" in reader.sources["sonar"].extra
    assert (path / "dvl.dbc").is_file()
    assert reader.manifest["extra"]["simulator"]["seed"] == 31
    with open(path / "usbl_pings.csv", newline="") as fh:
        pings = list(csv.DictReader(fh))
    assert len(pings) == res.usbl.t_valid_s.size
    sent = [p for p in pings if p["sent"] == "1"]
    assert all(float(p["t_arrival_s"]) > float(p["t_valid_s"]) for p in sent)


@settings(max_examples=12, deadline=None)
@given(
    scenario=st.sampled_from(["s1", "s2", "lawnmower", "random"]),
    depth=st.sampled_from([0.1, 0.3, 0.9, 5.0]),
    speed=st.floats(0.3, 2.0),
    seed=st.integers(0, 2**31),
)
@pytest.mark.slow
def test_any_configuration_writes_a_session_that_decodes_cleanly(
    scenario: str, depth: float, speed: float, seed: int
) -> None:
    """No configuration makes a frame the encoders refuse or the decoders reject."""
    cfg = SimConfig(scenario=scenario, depth_m=depth, duration_s=3.0, speed_mps=speed, seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        path = write_session(simulate(cfg), Path(tmp) / "session")
        c = _counts(path)
        injected = sum(c[s].get("corrupted", 0) + c[s].get("truncated", 0) for s in c)
        rejections = [
            i
            for i in decode_session(path)
            if isinstance(i, Rejection) and i.reason.value != "no_fix"
        ]
    assert len(rejections) == injected
