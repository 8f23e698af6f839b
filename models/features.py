"""The rules that turn frames into model inputs, shared by the training table and the service.

One copy, so the live navigation core (:mod:`companion.service.nav`) builds exactly the rows a
model was trained on (:mod:`companion.research.table`).
"""

from __future__ import annotations

import math

from drivers.frames import InsFrame, SonarFix, UsblFix


def ins_features(f: InsFrame) -> tuple[float, ...]:
    """The 9 INS columns of x_h: heading, pitch, roll, body rates, body specific force."""
    return (
        f.heading_rad,
        f.pitch_rad,
        f.roll_rad,
        *f.angular_rate_body_radps,
        *f.specific_force_body_mps2,
    )


def fix_variance_m2(fix: UsblFix | SonarFix) -> float:
    """Per-axis variance of a fix from its 1-sigma radial (DRMS) accuracy; NaN if unknown.

    A DRMS ``a`` of an isotropic 2-D error splits into two axes of variance ``a**2 / 2``.
    """
    acc = fix.horizontal_accuracy_m
    return acc * acc / 2.0 if acc is not None and acc > 0 else math.nan
