"""docs/sources.md: every TOML block loads with the config loader and builds its codec."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest

from companion.config import load_config
from drivers.codecs.registry import CODECS, make_codec
from drivers.frontend import Frontend

from support import ROOT

DOC = ROOT / "docs" / "sources.md"
BLOCKS = re.findall(r"```toml\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)


def test_every_codec_has_a_block() -> None:
    shown = {m for b in BLOCKS for m in re.findall(r'^codec = "(\w+)"', b, flags=re.M)}
    assert shown == set(CODECS)


@pytest.mark.parametrize("block", BLOCKS, ids=[re.search(r'codec = "(\w+)"', b)[1] for b in BLOCKS])  # type: ignore[index]
def test_block_is_accepted_as_written(block: str, tmp_path: Path) -> None:
    path = tmp_path / "bridge.toml"
    origin = "[origin]\nlatitude_deg = 28.8\nlongitude_deg = -87.8\n"
    path.write_text("version = 1\n" + origin + block, encoding="utf-8")
    cfg = load_config(path, env={})
    assert len(cfg.sources) == 1
    for name, src in cfg.sources.items():
        make_codec(src.codec, name, src.codec_options)
    # The sonar fixer, lever arms and clock settings are checked here (as `run` builds it).
    Frontend(cfg.sources, cfg.origin, utc_anchor=(time.time(), time.monotonic()))
