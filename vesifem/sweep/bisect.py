"""Bracketing a threshold by bisection, as a pure function of the results so far.

A criterion maps a finished case's row (:mod:`vesifem.sweep.cases`) to True (above the
threshold: e.g. the run transitioned), False (below) or None (no answer: the case failed
before it could say).
The threshold x_c of a monotone criterion is bracketed by the largest value known below and
the smallest known above; :func:`next_values` says what to run next, given every result so far,
so that a sweep that is stopped and restarted continues the same bisection.

A lower end that fails (e.g. at very small Ca a vesicle near the wall tumbles into it) does not
end the bisection: the search moves up from the highest failure below every answer, in the
same rounds, until a value answers below the threshold (then it bisects as usual), or the
failures reach the lowest value above it to within ``width`` (status "failed", the bracket
(highest failure, lowest value above)).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass


def transitioned(row: dict) -> bool | None:
    """Criterion "transition": β crossed 0 (oblate to prolate) before the horizon.

    A completed case answers True or False. A failed case whose β had crossed 0 before the
    fault (a transition time recorded: e.g. the mesh fell below the angle floor while the
    new prolate tank-treaded) answers True, since the transition had happened; a failed case
    without one gives no answer (None).
    """
    t = row.get("t_tr")
    try:
        crossed = t is not None and math.isfinite(float(t))
    except (TypeError, ValueError):  # "" in a results table: no transition
        crossed = False
    if row.get("status") == "completed":
        return crossed
    return True if crossed else None


#: criteria by name (the ``[bisect] criterion`` of a sweep file)
CRITERIA: dict[str, Callable[[dict], bool | None]] = {"transition": transitioned}


@dataclass(frozen=True)
class Bracket:
    """Where a bisection stands.

    Attributes:
        status: "running", "converged" (high - low <= width), "below_range" (the lower end
            is already above the threshold), "above_range" (the upper end is still below),
            "non_monotone" (a value below the threshold lies above one that is above),
            "failed" (a needed case gave no answer: the upper end, one inside the
            bracket, or every value tried below the lowest one above).
        low, high: the bracket (largest value below, smallest above; None where unknown).
        pending: the values to run next (empty unless running).
    """

    status: str
    low: float | None
    high: float | None
    pending: tuple[float, ...] = ()


def next_values(results: dict[float, bool | None], low: float, high: float,
                width: float, log: bool = False, parallel: int = 1) -> Bracket:
    """The state of the bisection of [low, high] to ``width`` given ``results``
    (value -> criterion answer, for every case that has finished). With ``log`` the
    midpoints are geometric and ``width`` is relative: converged when high/low <= 1 + width
    (a threshold known to the same relative accuracy over decades). ``parallel`` > 1 runs
    that many values per round, dividing the bracket into ``parallel + 1`` equal parts (for
    idle workers: each round shrinks it (parallel + 1)-fold instead of 2-fold)."""
    ends = [v for v in (low, high) if v not in results]
    if ends:
        return Bracket("running", None, None, tuple(ends))
    k = max(1, int(parallel))
    if results[high] is None:
        return Bracket("failed", None, None)
    if results[low]:
        return Bracket("below_range", None, low)
    if results[high] is False:
        return Bracket("above_range", high, None)
    below = [v for v, r in results.items() if r is False]
    above = [v for v, r in results.items() if r is True]
    if not below:  # the lower end failed: search upwards from the failures
        top = min(above)
        floor = max(v for v, r in results.items() if r is None and v < top)
        if _span(floor, top, log) <= _span_limit(width, log):
            return Bracket("failed", floor, top)
        return Bracket("running", floor, top, _divide(floor, top, k, log))
    lo, hi = max(below), min(above)
    if lo > hi:
        return Bracket("non_monotone", lo, hi)
    inside = {v: r for v, r in results.items() if lo < v < hi}
    if any(r is None for r in inside.values()):
        return Bracket("failed", lo, hi)
    if _span(lo, hi, log) <= _span_limit(width, log):
        return Bracket("converged", lo, hi)
    return Bracket("running", lo, hi, _divide(lo, hi, k, log))


def _divide(lo: float, hi: float, k: int, log: bool) -> tuple[float, ...]:
    """The k values that divide (lo, hi) into k + 1 equal parts (geometric with ``log``)."""
    fr = [i / (k + 1) for i in range(1, k + 1)]
    return tuple(lo * (hi / lo) ** f for f in fr) if log else tuple(lo + (hi - lo) * f
                                                                   for f in fr)


def _span(lo: float, hi: float, log: bool) -> float:
    return math.log(hi / lo) if log else hi - lo


def _span_limit(width: float, log: bool) -> float:
    return (math.log1p(width) if log else width) * (1 + 1e-9)


def max_cases(low: float, high: float, width: float, log: bool = False,
              parallel: int = 1) -> int:
    """Cases one bisection needs at most: both ends and ``parallel`` per round until the
    bracket is as narrow as ``width``."""
    k = max(1, int(parallel))
    n, span = 2, _span(low, high, log)
    while span > _span_limit(width, log):
        span /= k + 1
        n += k
    return n
