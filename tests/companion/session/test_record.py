"""Record from a real pseudo-terminal and a python-can virtual bus, then read it back exactly."""

from __future__ import annotations

import os
import threading
import time
import tty
import uuid
from pathlib import Path

import can
import pytest

from companion.config import load_config
from companion.session.acquire import Acquisition
from companion.session.format import SessionReader
from companion.session.inspect import inspect_session
from companion.session.record import open_transports, session_writer, stats_of
from companion.session.replay import SessionDecoder
from drivers.frames import DvlFrame, InsFrame, Rejection

from support import wait_until

VNYMR = b"$VNYMR,+100.949,-007.330,+000.715,-00.0049,-00.2449,+00.5397,-01.258,-00.100,-09.701,-00.000018,+00.001122,-00.000551*69\r\n"


@pytest.fixture
def pty_pair() -> tuple[int, str]:
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    yield master, name
    os.close(master)
    os.close(slave)


def _config(tmp_path: Path, port: str, channel: str) -> Path:
    p = tmp_path / "rec.toml"
    p.write_text(f"""
version = 1
[sources.ins]
codec = "vectornav"
transport = {{ type = "serial", port = "{port}", baudrate = 115200 }}
[sources.dvl]
codec = "dvl_can"
transport = {{ type = "can", interface = "virtual", channel = "{channel}" }}
[record]
flush_interval_s = 0.2
""")
    return p


@pytest.mark.slow
def test_record_pty_and_virtual_can_then_replay_exactly(
    tmp_path: Path, pty_pair: tuple[int, str]
) -> None:
    from drivers.codecs.dvl_can import DvlCanEncoder

    master, port = pty_pair
    channel = f"rec-{uuid.uuid4().hex}"
    cfg = load_config(_config(tmp_path, port, channel), env={})
    writer_ = session_writer(cfg, tmp_path / "session", monotonic_anchor_s=time.monotonic())
    acq = Acquisition(open_transports(cfg), writer=writer_)
    acq.start()
    assert acq.wait_ready(5.0)
    done = threading.Event()
    seen = {"ins_bytes": 0, "can_frames": 0}

    def consume() -> None:
        while not done.is_set():
            for rec in acq.poll(0.05):
                if rec.can is not None:
                    seen["can_frames"] += 1
                else:
                    seen["ins_bytes"] += len(rec.data)
        acq.stop()

    writer = threading.Thread(target=consume)
    writer.start()

    enc = DvlCanEncoder()
    sent_can: list[can.Message] = []
    written = bytearray()
    with can.Bus(interface="virtual", channel=channel) as bus:
        time.sleep(0.1)
        for i in range(40):
            chunk = VNYMR if i % 7 else b"\xff\x00garbage" + VNYMR[:20]  # noise + a cut line
            os.write(master, chunk)
            written += chunk
            frame = DvlFrame(
                "dvl",
                0.0,
                (0.5, 0.01 * i, -0.02),
                True,
                True,
                3.2,
                0.004,
                t_sensor_s=10.0 + i * 0.05,
            )
            for f in enc.encode_dvl(frame, counter=i % 16):
                m = can.Message(
                    arbitration_id=f.arbitration_id, data=f.data, is_extended_id=f.is_extended_id
                )
                bus.send(m)
                sent_can.append(m)
            time.sleep(0.01)
        wait_until(
            lambda: seen["ins_bytes"] >= len(written) and seen["can_frames"] >= len(sent_can), 5.0
        )
    done.set()
    writer.join(5.0)

    reader = SessionReader(tmp_path / "session")
    got_bytes = b"".join(r.data for r in reader.iter_source("ins"))
    assert got_bytes == bytes(written)  # lossless: every byte, in order
    got_can = list(reader.iter_source("dvl"))
    assert [(r.can.arbitration_id, r.can.data) for r in got_can if r.can] == [
        (m.arbitration_id, bytes(m.data)) for m in sent_can
    ]
    times = [r.t_host_s for r in reader.iter_merged()]
    assert times == sorted(times)

    items = list(SessionDecoder(tmp_path / "session"))
    ins = [i for i in items if isinstance(i, InsFrame)]
    dvl = [i for i in items if isinstance(i, DvlFrame)]
    rejected = [i for i in items if isinstance(i, Rejection)]
    assert len(ins) == sum(1 for i in range(40) if i % 7)
    assert len(dvl) == 40
    assert rejected  # the garbage and the cut line are counted, not fatal
    rep = inspect_session(tmp_path / "session")
    assert rep["sources"]["ins"]["decoded"] == {"ins": len(ins)}
    assert rep["sources"]["dvl"]["decoded"] == {"dvl": 40}
    assert (tmp_path / "session" / "dvl.dbc").is_file()  # the DBC travels with the session


@pytest.mark.slow
def test_unplugged_serial_port_is_retried_not_fatal(tmp_path: Path) -> None:
    cfg_path = tmp_path / "rec.toml"
    cfg_path.write_text("""
version = 1
[sources.ins]
codec = "vectornav"
transport = { type = "serial", port = "/dev/does-not-exist-companion", baudrate = 115200 }
""")
    cfg = load_config(cfg_path, env={})
    acq = Acquisition(open_transports(cfg))
    acq.start()
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        acq.poll(0.05)
    acq.stop()
    stats = stats_of(acq)
    assert stats.transport_errors["ins"] >= 2
    assert stats.reconnects["ins"] >= 1
