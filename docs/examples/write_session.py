"""Write a valid companion session from your own data, with the standard library only.

Usage: python write_session.py OUT_DIR

It writes 10 s of a 20 Hz VectorNav $VNYMR stream (turning slowly) and a 1 Hz $PSONLLD USBL
fix. Replace the generators with your own logged data: what matters is the host receive time
and the exact bytes.
"""

import json
import math
import sys
from functools import reduce
from pathlib import Path


def nmea(body: str) -> bytes:
    """'$' + body + '*' + XOR checksum + CRLF."""
    ck = reduce(lambda a, b: a ^ b, body.encode(), 0)
    return f"${body}*{ck:02X}\r\n".encode()


def main(out: Path) -> None:
    out.mkdir(parents=True)
    manifest = {
        "format": "companion-session",
        "version": 1,
        "created_utc": "2026-06-01T10:00:00.000000Z",
        "monotonic_anchor_s": 100.0,
        "origin": {"latitude_deg": 28.8, "longitude_deg": -87.8, "altitude_m": 0.0},
        "sources": {
            "ins": {"kind": "bytes", "codec": "vectornav"},
            "usbl": {"kind": "bytes", "codec": "usbl"},
        },
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    with open(out / "ins.000.chunks", "w") as ins:
        for i in range(200):
            t = 100.0 + i * 0.05
            yaw = (10.0 + i * 0.2) % 360.0
            body = (
                f"VNYMR,{yaw:+08.3f},+000.500,-001.000,+00.2000,+00.0100,+00.4000,"
                f"+00.100,-00.050,-09.790,+00.000100,-00.000200,+00.003500"
            )
            ins.write(f"{t + 0.004:.6f} {nmea(body).hex()}\n")  # received 4 ms after the sample
    with open(out / "usbl.000.chunks", "w") as usbl:
        for k in range(10):
            t_valid = 100.0 + k
            hhmmss = f"1000{k:02d}.00"  # 10:00:0k UTC, as created_utc says
            lat = 28.8 + 1e-6 * k
            lon = -87.8 + 1e-6 * k * math.cos(math.radians(28.8))
            body = f"PSONLLD,{hhmmss},1,A,{lat:.8f},{lon:.8f},12.000,0.80,0.60,45.00,0.30,,,,"
            usbl.write(f"{t_valid + 0.7:.6f} {nmea(body).hex()}\n")  # 0.7 s acoustic latency


if __name__ == "__main__":
    main(Path(sys.argv[1]))
