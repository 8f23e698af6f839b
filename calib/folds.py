"""Trajectory-level K-fold splits: a trajectory is never split across folds.

Every calibration and tuning step of the project (alpha/beta, the adaptive weight's noise
scales, the EKF's noise, the models' selection fold) uses this one split, so methods are
compared on the same folds for the same names, K and seed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.errors import ConfigError


@dataclass(frozen=True)
class Fold:
    """One cross-validation fold: trajectories to fit on and trajectories held out."""

    index: int
    fit: tuple[str, ...]
    validation: tuple[str, ...]


def kfold_trajectories(names: Sequence[str], k: int, seed: int) -> tuple[Fold, ...]:
    """Split trajectory names into ``k`` folds; a trajectory is never split across folds.

    Every name is in exactly one fold's ``validation`` and in the ``fit`` of every other fold.
    The split depends only on (names, k, seed). Raises ConfigError if names repeat or
    ``not 2 <= k <= len(names)``.
    """
    names = list(names)
    if len(set(names)) != len(names):
        raise ConfigError("kfold_trajectories: trajectory names must be unique")
    if not 2 <= k <= len(names):
        raise ConfigError(
            f"kfold_trajectories: need 2 <= k <= {len(names)} trajectories, got k={k}"
        )
    order = np.random.default_rng(seed).permutation(len(names))
    folds = []
    for i, chunk in enumerate(np.array_split(order, k)):
        held = set(chunk.tolist())
        folds.append(
            Fold(
                index=i,
                fit=tuple(n for j, n in enumerate(names) if j not in held),
                validation=tuple(names[j] for j in sorted(held)),
            )
        )
    return tuple(folds)
