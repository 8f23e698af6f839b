"""The ``run``/``record`` config that reads what ``companion play`` writes (``--write-config``).

Every ``--map`` link had to be matched by hand in a config: the pty's link or slave path, the
UDP port, the SLCAN channel, and the source's codec, DBC, clock and lever arm from the
session. This writes that config from the session's manifest and the opened outputs, so a
bench run is ``play --write-config bench.toml`` then ``run --config bench.toml``.

Pure: the manifest's sources and where each output can be read from in, TOML text out.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from drivers.source import SourceSpec

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def toml_value(v: Any) -> str:
    """One TOML value (inline tables for mappings); TypeError for what TOML cannot hold."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k)


def reader_transport(
    kind: str, table: Mapping[str, Any], path: str | None
) -> tuple[dict[str, Any], str]:
    """The transport a reader opens to receive what a play output of ``kind`` (with its
    opened ``table``; ``path``: a new pty's slave path) writes, and a note for the config."""
    if kind in ("pty", "slcan-pty"):
        port = table.get("link") or path
        if kind == "pty":
            return {"type": "serial", "port": port}, "the pty companion play made"
        return (
            {"type": "can", "interface": "slcan", "channel": port, "sleep_after_open": 0},
            "SLCAN over the pty companion play made",
        )
    if kind == "udp":
        host = table["send_to_host"]
        return (
            {"type": "udp", "host": host, "port": table["send_to_port"]},
            "the datagrams companion play sends",
        )
    if kind == "can":
        out = {"type": "can", "interface": table["interface"], "channel": table["channel"]}
        note = "the CAN bus companion play writes"
        if table["interface"] == "virtual":
            note += " (a virtual bus joins buses in one process only)"
        return out, note
    # serial / slcan onto an existing port: the reader is at the other end of that line.
    port = table["port"]
    t: dict[str, Any] = (
        {"type": "serial", "port": port}
        if kind == "serial"
        else {"type": "can", "interface": "slcan", "channel": port}
    )
    for k in ("baudrate",):
        if k in table:
            t["baudrate" if kind == "serial" else "tty_baudrate"] = table[k]
    return t, f"companion play writes to {port}: set the port at the other end of that line"


def bench_config(
    session: str | Path,
    sources: Mapping[str, SourceSpec],
    readers: Mapping[str, tuple[dict[str, Any], str]],
) -> str:
    """The config text: every played source with its reader transport and the session's codec,
    codec options (a DBC file in the session by its absolute path), clock, latency and extra."""
    root = Path(session).resolve()
    lines = [
        f"# companion run / record config for what `companion play {session}` writes",
        "# (written by --write-config; the codec, clock and lever arms are the session's)",
        "version = 1",
    ]
    for name, (transport, note) in readers.items():
        spec = sources[name]
        options = dict(spec.codec_options)
        dbc = options.get("dbc")
        if isinstance(dbc, str) and not Path(dbc).is_absolute() and (root / dbc).exists():
            options["dbc"] = str(root / dbc)
        lines += ["", f"[sources.{toml_key(name)}]", f"# {note}"]
        lines.append(f"codec = {toml_value(spec.codec)}")
        lines.append(f"transport = {toml_value(transport)}")
        for key, value in (
            ("codec_options", options),
            ("clock", dict(spec.clock)),
            ("extra", dict(spec.extra)),
        ):
            if value:
                lines.append(f"{key} = {toml_value(value)}")
        if spec.latency_s:
            lines.append(f"latency_s = {toml_value(float(spec.latency_s))}")
    return "\n".join(lines) + "\n"
