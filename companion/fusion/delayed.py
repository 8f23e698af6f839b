"""The one time-of-validity lookup of every estimator: which past step a late fix belongs to.

A USBL fix arrives 0.3-1 s after the ping it measured; the estimators that honour its time of
validity (the fusion estimator with latency compensation, the EKF, the GTSAM fixed-lag and batch
smoothers) attach it to the step whose end time is nearest to that time. One rule, here:

* ``tau`` not finite: :attr:`~calib.blend.FixReason.INVALID`;
* later than the newest step's end by more than half of that step: ``FUTURE`` (a fix cannot
  be valid after it arrived);
* earlier than the oldest step kept by more than half of that step: ``TOO_OLD`` (older than
  the estimator's history or window);
* otherwise the step whose end time is nearest to ``tau``; a tie (``tau`` exactly halfway)
  goes to the **later** step.

:func:`nearest_step` is the rule on a sorted sequence of step end times (whole-run arrays use
it on a slice); :class:`DelayedFixBuffer` keeps the last steps of an online estimator with a
payload each (its state there) and answers with the payload.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from collections.abc import Iterator, Sequence
from typing import Generic, TypeVar

from calib.blend import FixReason

T = TypeVar("T")


def nearest_step(
    times_s: Sequence[float], tau_s: float, half_first_s: float, half_last_s: float
) -> int | FixReason:
    """Index into ``times_s`` (step end times, ascending, not empty) of the step a fix valid at
    ``tau_s`` belongs to, or why there is none (module docstring). ``half_first_s`` /
    ``half_last_s``: half the duration of the oldest / newest step."""
    tau = float(tau_s)
    if not math.isfinite(tau):
        return FixReason.INVALID
    n = len(times_s)
    if n == 0:
        return FixReason.NO_STEP
    if tau > times_s[n - 1] + half_last_s:
        return FixReason.FUTURE
    if tau < times_s[0] - half_first_s:
        return FixReason.TOO_OLD
    k = bisect.bisect_left(times_s, tau)
    if k >= n:
        return n - 1
    if k == 0:
        return 0
    return k if times_s[k] - tau <= tau - times_s[k - 1] else k - 1


class DelayedFixBuffer(Generic[T]):
    """The last ``maxlen`` steps (end time, duration, payload) of an online estimator.

    :meth:`find` applies :func:`nearest_step`; :meth:`drop_through` forgets the steps an
    estimator can no longer change (a fixed-lag smoother's marginalised states). Step numbers
    are absolute: the first step pushed is ``first_step`` and they count up from there.
    """

    def __init__(self, maxlen: int | None = None, first_step: int = 0) -> None:
        if maxlen is not None and maxlen < 1:
            raise ValueError(f"DelayedFixBuffer: maxlen must be >= 1, got {maxlen}")
        self._t: deque[float] = deque(maxlen=maxlen)
        self._dt: deque[float] = deque(maxlen=maxlen)
        self._items: deque[T] = deque(maxlen=maxlen)
        self._next = first_step

    def __len__(self) -> int:
        return len(self._t)

    def __iter__(self) -> Iterator[T]:
        return iter(self._items)

    def __getitem__(self, i: int) -> T:
        return self._items[i]

    @property
    def first_step(self) -> int:
        """Step number of the oldest step kept."""
        return self._next - len(self._t)

    @property
    def newest(self) -> T:
        """The payload of the newest step (IndexError when empty)."""
        return self._items[-1]

    @property
    def times_s(self) -> tuple[float, ...]:
        """End times of the steps kept, oldest first."""
        return tuple(self._t)

    def push(self, t_s: float, dt_s: float, item: T) -> int:
        """Keep a new step ending at ``t_s`` after ``dt_s``; returns its step number. The oldest
        step is forgotten once ``maxlen`` are kept. ValueError if time does not advance or a
        value is not finite (a negative duration included)."""
        if not (math.isfinite(t_s) and math.isfinite(dt_s) and dt_s >= 0):
            raise ValueError(f"DelayedFixBuffer: step ({t_s}, {dt_s}) is not finite and >= 0")
        if self._t and not t_s > self._t[-1]:
            raise ValueError(f"DelayedFixBuffer: step time {t_s} does not advance")
        self._t.append(float(t_s))
        self._dt.append(float(dt_s))
        self._items.append(item)
        self._next += 1
        return self._next - 1

    def replace(self, i: int, item: T) -> None:
        """Replace the payload of the ``i``-th step kept (0 = oldest)."""
        self._items[i] = item

    def find(self, tau_s: float) -> tuple[int, T] | FixReason:
        """``(position, payload)`` of the step a fix valid at ``tau_s`` belongs to (position 0 =
        the oldest kept), or the reason there is none."""
        if not math.isfinite(tau_s):
            return FixReason.INVALID
        if not self._t:
            return FixReason.NO_STEP
        k = nearest_step(self._t, tau_s, 0.5 * self._dt[0], 0.5 * self._dt[-1])
        if isinstance(k, FixReason):
            return k
        return k, self._items[k]

    def position_of(self, step: int) -> int | FixReason:
        """Position of absolute step number ``step``, or TOO_OLD / FUTURE."""
        j = step - self.first_step
        if j < 0:
            return FixReason.TOO_OLD
        if j >= len(self._t):
            return FixReason.FUTURE
        return j

    def drop_through(self, t_s: float) -> int:
        """Forget the steps ending at or before ``t_s`` (the newest is always kept); returns
        how many were dropped."""
        dropped = 0
        while len(self._t) > 1 and self._t[0] <= t_s:
            self._t.popleft()
            self._dt.popleft()
            self._items.popleft()
            dropped += 1
        return dropped
