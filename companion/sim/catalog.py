"""The names and ranges the simulator accepts (light: the command line reads them)."""

from __future__ import annotations

#: Track shapes (docs/simulator.md): the paper's two scenarios and two survey patterns.
SCENARIOS: tuple[str, ...] = ("s1", "s2", "lawnmower", "random")
MIN_SPEED_MPS = 0.3
MAX_SPEED_MPS = 2.0
