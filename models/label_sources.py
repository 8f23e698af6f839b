"""Where a table's training labels come from: the one vocabulary of ``--labels``.

Apart from :mod:`models.trajectory` (numpy) so that the command line can offer the choices
without importing numpy (``companion --help`` stays light).
"""

from __future__ import annotations

#: ``reference``: an RTK track, exact enough to weigh every row alike; ``smoother``: the
#: post-mission smoother's track of the run alone, weighted by its variance.
LABEL_SOURCES: tuple[str, ...] = ("reference", "smoother")
