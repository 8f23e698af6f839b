"""Foxglove MCAP export of sessions and replays, read back with the mcap reader; GeoJSON/CSV."""

from __future__ import annotations

import csv
import json
import shutil
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from companion.cli.main import main
from companion.config import EngineConfig
from companion.service.run import replay_to_mavlink, replay_track
from companion.session.export import export_mcap
from companion.session.replay import decode_session
from companion.sim.autopilot import BenchAutopilot
from companion.sim.session_out import write_session
from companion.sim.simulator import SimConfig, simulate
from drivers.frames import Rejection, frame_kind


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("exp") / "s"
    write_session(simulate(SimConfig(scenario="s1", duration_s=12.0, seed=3)), out)
    return out


def read_mcap(path: Path) -> tuple[dict[str, str], Counter[str], dict[str, list[dict]]]:
    """topic -> schema name, messages per topic, decoded messages per topic."""
    schemas: dict[str, str] = {}
    counts: Counter[str] = Counter()
    msgs: dict[str, list[dict]] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "json" and schema is not None
            assert schema.encoding == "jsonschema"
            json.loads(schema.data)
            schemas[channel.topic] = schema.name
            counts[channel.topic] += 1
            msgs.setdefault(channel.topic, []).append(json.loads(message.data))
    return schemas, counts, msgs


def test_session_export_has_every_frame_fix_and_health(session: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.mcap"
    written = export_mcap(session, out)
    schemas, counts, msgs = read_mcap(out)
    assert counts == written
    expected: Counter[str] = Counter()
    for item in decode_session(session):
        kind = "rejection" if isinstance(item, Rejection) else frame_kind(item)
        expected[f"/{item.source}/{kind}"] += 1
    for topic, n in expected.items():
        assert counts[topic] == n, topic
    assert counts["/usbl/fix"] == expected["/usbl/usbl"] > 0
    assert counts["/sonar/fix"] == expected["/sonar/sonar_fix"]
    assert counts["/rtk/fix"] == expected["/rtk/reference"]
    assert schemas["/usbl/fix"] == "foxglove.LocationFix"
    fix = msgs["/usbl/fix"][0]
    assert set(fix) == {
        "timestamp", "frame_id", "latitude", "longitude", "altitude",
        "position_covariance", "position_covariance_type",
    }  # fmt: skip
    assert fix["position_covariance_type"] == 2 and fix["position_covariance"][0] > 0
    assert 30.0 < fix["latitude"] < 31.0 and fix["timestamp"]["sec"] > 1.7e9
    assert 10 <= counts["/health"] <= 14  # once a second of a 12 s session
    assert set(msgs["/health"][-1]) == {"dvl", "ins", "usbl", "sonar", "rtk"}


def test_replay_export_adds_estimates_and_the_tlog(session: Path, tmp_path: Path) -> None:
    log = tmp_path / "field"
    shutil.copytree(session, log, ignore=shutil.ignore_patterns(".table-*"))
    ap = BenchAutopilot()
    try:
        bridge = replay_to_mavlink(
            log, f"udpout:127.0.0.1:{ap.port}", on_record=ap.pump, tlog_dir=log,
            engine_cfg=EngineConfig(alpha=0.8, beta=0.5),
        )  # fmt: skip
    finally:
        ap.close()
    estimates, _fixes = replay_track(log)
    assert estimates
    out = tmp_path / "r.mcap"
    export_mcap(log, out, estimates=estimates)
    schemas, counts, _ = read_mcap(out)
    assert counts["/estimate"] == len(estimates) and schemas["/estimate"] == "foxglove.LocationFix"
    sent = bridge.status()["mavlink"]["sent"]
    # The tlog holds what was sent and what the autopilot sent back (heartbeats of both).
    assert counts["/mavlink/VISION_POSITION_ESTIMATE"] == sent["VISION_POSITION_ESTIMATE"] > 10
    assert counts["/mavlink/HEARTBEAT"] > sent["HEARTBEAT"] > 0


def test_cli_export_and_replay_gis_outputs(
    session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["export", str(session), "--mcap", str(tmp_path / "a.mcap")]) == 0
    assert "channels" in capsys.readouterr().out
    gj, cv = tmp_path / "t.geojson", tmp_path / "t.csv"
    argv = ["replay", str(session), "--quiet", "--geojson", str(gj), "--csv", str(cv)]
    assert main(argv) == 0
    doc = json.loads(gj.read_text())
    assert doc["type"] == "FeatureCollection"
    lines = [f for f in doc["features"] if f["geometry"]["type"] == "LineString"]
    assert len(lines) == 1 and len(lines[0]["geometry"]["coordinates"]) > 100
    lon, lat = lines[0]["geometry"]["coordinates"][0]
    assert 30.0 < lat < 31.0 and 114.0 < lon < 115.0
    rows = list(csv.DictReader(cv.open()))
    kinds = Counter(r["kind"] for r in rows)
    assert kinds["estimate"] == lines[0]["properties"]["points"]
    assert kinds["fix"] == sum(1 for f in doc["features"] if f["properties"].get("kind") == "fix")
    assert {r["source"] for r in rows if r["kind"] == "fix"} == {"usbl", "sonar", "rtk"}
    assert main(["export", str(tmp_path / "nope"), "--mcap", str(tmp_path / "b.mcap")]) == 2
