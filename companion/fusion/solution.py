"""The navigation solution: what every online estimator hands to the MAVLink adapter.

One small frozen dataclass, validated once at construction (finite values, a symmetric PSD
covariance), so the adapter's builders can trust every field.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
Vector3 = tuple[float, float, float]

#: Relative tolerance on covariance symmetry / positive semi-definiteness checks.
_COV_RTOL = 1e-9


def _finite(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value)):
        raise ValueError(f"NavSolution.{name}: {value!r} is not a finite number")


@dataclass(frozen=True, slots=True)
class NavSolution:
    """One navigation solution from the estimator, in the bridge's local frame.

    * ``t_valid_s``: host monotonic time (s) at which the solution was valid (not when computed);
    * ``north_m``/``east_m``: metres from the bridge's local origin; ``down_m`` metres below the
      origin's altitude (the depth when the origin is at the surface) or None when not known;
    * ``covariance_ned_m2``: 3x3 NED position covariance (m^2), symmetric, PSD; when ``down_m``
      is None its third row and column are ignored (may be NaN);
    * ``heading_rad`` (true north, clockwise) with ``heading_variance_rad2``, or both None;
    * ``velocity_ned_mps`` with ``velocity_variance_ned_m2s2`` (per axis), or both None;
    * ``fix_valid``: False means "do not use" (nothing is sent);
    * ``reset``: the estimate jumped on purpose (large correction): VISION_POSITION_ESTIMATE's
      reset_counter is incremented.

    Raises ValueError on non-finite values, a non-symmetric or negative covariance, or a
    heading / velocity given without its variance.
    """

    t_valid_s: float
    north_m: float
    east_m: float
    down_m: float | None
    covariance_ned_m2: Matrix3
    heading_rad: float | None = None
    heading_variance_rad2: float | None = None
    velocity_ned_mps: Vector3 | None = None
    velocity_variance_ned_m2s2: Vector3 | None = None
    fix_valid: bool = True
    reset: bool = False

    def __post_init__(self) -> None:
        for name in ("t_valid_s", "north_m", "east_m"):
            _finite(name, getattr(self, name))
        if self.down_m is not None:
            _finite("down_m", self.down_m)
        cov = tuple(tuple(float(v) for v in row) for row in self.covariance_ned_m2)
        if len(cov) != 3 or any(len(r) != 3 for r in cov):
            raise ValueError("NavSolution.covariance_ned_m2: must be 3x3")
        n = 3 if self.down_m is not None else 2
        for i in range(n):
            for j in range(n):
                _finite(f"covariance_ned_m2[{i}][{j}]", cov[i][j])
        for i in range(n):
            if cov[i][i] < 0.0:
                raise ValueError(f"NavSolution.covariance_ned_m2[{i}][{i}]: negative variance")
            for j in range(i + 1, n):
                scale = max(abs(cov[i][j]), abs(cov[j][i]), 1e-300)
                if abs(cov[i][j] - cov[j][i]) > _COV_RTOL * scale:
                    raise ValueError(f"NavSolution.covariance_ned_m2: not symmetric at [{i}][{j}]")
                if cov[i][j] ** 2 > cov[i][i] * cov[j][j] * (1.0 + 1e-6) + 1e-18:
                    raise ValueError(
                        f"NavSolution.covariance_ned_m2: |cov[{i}][{j}]| exceeds sqrt(var*var)"
                    )
        object.__setattr__(self, "covariance_ned_m2", cov)
        if (self.heading_rad is None) != (self.heading_variance_rad2 is None):
            raise ValueError("NavSolution: heading_rad and heading_variance_rad2 go together")
        if self.heading_rad is not None:
            _finite("heading_rad", self.heading_rad)
            assert self.heading_variance_rad2 is not None
            _finite("heading_variance_rad2", self.heading_variance_rad2)
            if self.heading_variance_rad2 < 0.0:
                raise ValueError("NavSolution.heading_variance_rad2: negative")
        if (self.velocity_ned_mps is None) != (self.velocity_variance_ned_m2s2 is None):
            raise ValueError(
                "NavSolution: velocity_ned_mps and velocity_variance_ned_m2s2 go together"
            )
        if self.velocity_ned_mps is not None:
            assert self.velocity_variance_ned_m2s2 is not None
            vel = tuple(float(v) for v in self.velocity_ned_mps)
            var = tuple(float(v) for v in self.velocity_variance_ned_m2s2)
            if len(vel) != 3 or len(var) != 3:
                raise ValueError("NavSolution: velocity and its variance need 3 components")
            for k in range(3):
                _finite(f"velocity_ned_mps[{k}]", vel[k])
                _finite(f"velocity_variance_ned_m2s2[{k}]", var[k])
                if var[k] < 0.0:
                    raise ValueError(f"NavSolution.velocity_variance_ned_m2s2[{k}]: negative")
            object.__setattr__(self, "velocity_ned_mps", vel)
            object.__setattr__(self, "velocity_variance_ned_m2s2", var)

    @classmethod
    def trusted(
        cls,
        t_valid_s: float,
        north_m: float,
        east_m: float,
        down_m: float | None,
        covariance_ned_m2: Matrix3,
        heading_rad: float | None = None,
        heading_variance_rad2: float | None = None,
        velocity_ned_mps: Vector3 | None = None,
        velocity_variance_ned_m2s2: Vector3 | None = None,
        fix_valid: bool = True,
        reset: bool = False,
    ) -> NavSolution:
        """The constructor for a solution the navigation core has just built, once per tick.

        Its numbers pass the constructor's checks in a few operations when they hold
        stricter conditions: float values whose sum is finite, an exactly symmetric
        covariance with each cross term at most the geometric mean of its variances,
        variances >= 0. Anything else goes through the constructor, which gives the same
        solution or raises the same ValueError: the result never differs, only the cost
        (the full checks were ~7 % of a tick in ``bench/profile_tick.py``).
        """
        args = (
            t_valid_s,
            north_m,
            east_m,
            down_m,
            covariance_ned_m2,
            heading_rad,
            heading_variance_rad2,
            velocity_ned_mps,
            velocity_variance_ned_m2s2,
            fix_valid,
            reset,
        )
        try:
            (a, b, c), (d, e, f), (g, h, i) = covariance_ned_m2
            cov = (
                (float(a), float(b), float(c)),
                (float(d), float(e), float(f)),
                (float(g), float(h), float(i)),
            )
            ok = (
                isinstance(t_valid_s, float)
                and isinstance(north_m, float)
                and isinstance(east_m, float)
                and isinstance(a, float)
                and isinstance(b, float)
                and isinstance(d, float)
                and isinstance(e, float)
                and b == d
                and a >= 0.0
                and e >= 0.0
                and b * b <= a * e
            )
            total = t_valid_s + north_m + east_m + a + b + e + a * e  # a * e: no overflow
            if down_m is not None:
                ok = (
                    ok
                    and isinstance(down_m, float)
                    and isinstance(c, float)
                    and isinstance(f, float)
                    and isinstance(i, float)
                    and c == g
                    and f == h
                    and i >= 0.0
                    and c * c <= a * i
                    and f * f <= e * i
                )
                total += down_m + c + f + i + a * i + e * i
            if heading_rad is not None or heading_variance_rad2 is not None:
                ok = (
                    ok
                    and isinstance(heading_rad, float)
                    and isinstance(heading_variance_rad2, float)
                    and heading_variance_rad2 >= 0.0
                )
                total += heading_rad + heading_variance_rad2  # type: ignore[operator]
            vel = var = None
            if velocity_ned_mps is not None or velocity_variance_ned_m2s2 is not None:
                vx, vy, vz = velocity_ned_mps  # type: ignore[misc]
                wx, wy, wz = velocity_variance_ned_m2s2  # type: ignore[misc]
                vel = (float(vx), float(vy), float(vz))
                var = (float(wx), float(wy), float(wz))
                ok = (
                    ok
                    and all(isinstance(v, float) for v in (vx, vy, vz, wx, wy, wz))
                    and wx >= 0.0
                    and wy >= 0.0
                    and wz >= 0.0
                )
                total += vx + vy + vz + wx + wy + wz
            ok = ok and math.isfinite(total)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            return cls(*args)
        sol = object.__new__(cls)
        put = object.__setattr__
        put(sol, "t_valid_s", t_valid_s)
        put(sol, "north_m", north_m)
        put(sol, "east_m", east_m)
        put(sol, "down_m", down_m)
        put(sol, "covariance_ned_m2", cov)
        put(sol, "heading_rad", heading_rad)
        put(sol, "heading_variance_rad2", heading_variance_rad2)
        put(sol, "velocity_ned_mps", vel)
        put(sol, "velocity_variance_ned_m2s2", var)
        put(sol, "fix_valid", fix_valid)
        put(sol, "reset", reset)
        return sol

    @classmethod
    def from_variances(
        cls,
        t_valid_s: float,
        north_m: float,
        east_m: float,
        down_m: float | None,
        variance_ned_m2: Sequence[float],
        **kwargs: object,
    ) -> NavSolution:
        """A solution with a diagonal covariance (per-axis variances, m^2)."""
        vn, ve, vd = (float(v) for v in variance_ned_m2)
        cov: Matrix3 = ((vn, 0.0, 0.0), (0.0, ve, 0.0), (0.0, 0.0, vd))
        return cls(t_valid_s, north_m, east_m, down_m, cov, **kwargs)  # type: ignore[arg-type]

    @property
    def horizontal_sigma_m(self) -> float:
        """Standard deviation (m) along the worst horizontal axis: sqrt of the largest
        eigenvalue of the north/east covariance block."""
        a = self.covariance_ned_m2[0][0]
        b = self.covariance_ned_m2[0][1]
        d = self.covariance_ned_m2[1][1]
        half_trace = (a + d) / 2.0
        root = math.sqrt(max(0.0, ((a - d) / 2.0) ** 2 + b * b))
        return math.sqrt(max(0.0, half_trace + root))

    @property
    def down_variance_m2(self) -> float | None:
        """Variance of ``down_m`` (m^2), or None when the depth is not known."""
        return None if self.down_m is None else self.covariance_ned_m2[2][2]
