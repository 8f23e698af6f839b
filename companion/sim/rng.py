"""One seed, one independent random stream per part of the simulation.

Every random draw of a simulated session comes from ``numpy.random.SeedSequence(seed)``; each
part (scenario, vehicle, waves, each sensor, ...) gets its own child generator, spawned in the
fixed order of :data:`STREAMS`. New parts are **appended** to that tuple, so adding a sensor
never changes the draws of the others (and an old seed still gives the old vehicle track).
"""

from __future__ import annotations

import numpy as np

#: Stream names in spawn order. Append only: reordering changes every existing data set.
STREAMS: tuple[str, ...] = (
    "scenario",
    "vehicle",
    "current",
    "waves",
    "seabed",
    "ins",
    "dvl",
    "depth",
    "usbl",
    "sonar",
    "rtk",
    "host",
    "wire",
    "dvl_outage",
)


class Streams:
    """The child generators of one seed, looked up by name (``streams["dvl"]``)."""

    def __init__(self, seed: int) -> None:
        if seed < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.seed = seed
        children = np.random.SeedSequence(seed).spawn(len(STREAMS))
        self._gens = {
            name: np.random.Generator(np.random.PCG64(child))
            for name, child in zip(STREAMS, children, strict=True)
        }

    def __getitem__(self, name: str) -> np.random.Generator:
        try:
            return self._gens[name]
        except KeyError:
            raise KeyError(f"no random stream {name!r}; known: {', '.join(STREAMS)}") from None
