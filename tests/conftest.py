"""Fixtures shared by every layer's tests (``tests/support.py`` has the plain helpers).

Simulated dives are written once per test session (per xdist worker) and shared read-only:
a test that changes a session copies it first (``copy_session``).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from support import SessionFactory


@pytest.fixture(scope="session")
def simulated_session(tmp_path_factory: pytest.TempPathFactory) -> SessionFactory:
    """``simulated_session(duration_s=20.0, seed=3, scenario="s1", depth_m=0.3, overrides=None)``:
    the recorded session of that simulated dive, written on first use and shared after.

    ``overrides``: :func:`companion.sim.simulator.with_overrides` dotted keys
    (``{"ins.rate_hz": 50.0}``). Treat the directory as read-only."""
    made: dict[tuple[object, ...], Path] = {}

    def make(
        duration_s: float = 20.0,
        seed: int = 3,
        scenario: str = "s1",
        depth_m: float = 0.3,
        overrides: dict[str, object] | None = None,
    ) -> Path:
        key = (duration_s, seed, scenario, depth_m, tuple(sorted((overrides or {}).items())))
        if key not in made:
            from companion.sim.session_out import write_session
            from companion.sim.simulator import SimConfig, simulate, with_overrides

            cfg = SimConfig(scenario=scenario, depth_m=depth_m, duration_s=duration_s, seed=seed)
            if overrides:
                cfg = with_overrides(cfg, overrides)
            out = tmp_path_factory.mktemp(f"dive_{scenario}_{duration_s:g}s_seed{seed}") / "s"
            write_session(simulate(cfg), out)
            made[key] = out
        return made[key]

    return make


@pytest.fixture
def copy_session(tmp_path: Path) -> Callable[[Path], Path]:
    """A writable copy of a shared session, for tests that change one."""

    def copy(session: Path) -> Path:
        dest = tmp_path / session.name
        shutil.copytree(session, dest)
        return dest

    return copy
