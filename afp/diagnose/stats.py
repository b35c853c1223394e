"""Means with 95% intervals, and the Wilson interval for success rates."""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import Sequence

import numpy as np


def mean_ci(values: Sequence[float], level: float = 0.95) -> dict[str, float]:
    """Mean and a Student-t confidence interval over finite values (NaN ones are left out and counted)."""
    from scipy import stats

    arr = np.asarray([v for v in values], dtype=np.float64)
    finite = arr[np.isfinite(arr)]
    n = int(finite.size)
    out = {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": n, "n_excluded": int(arr.size - n)}
    if n == 0:
        return out
    m = float(finite.mean())
    out["mean"] = m
    if n == 1:
        out["lo"] = out["hi"] = m
        return out
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * finite.std(ddof=1) / math.sqrt(n))
    out["lo"], out["hi"] = m - half, m + half
    return out


def wilson_interval(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval ``(lo, hi)`` for a binomial success rate, the one afp uses everywhere.

    Preferred over the normal approximation because evaluation runs are small (10-50 rollouts) and success
    rates sit near 0 or 1, where ``p +- z sqrt(p(1-p)/n)`` collapses to zero width. The ends are exact at
    0 and ``n`` successes (``lo == 0.0``, ``hi == 1.0``). ``n == 0`` raises ``ValueError``: zero trials carry
    no rate to bound, and a caller that reaches this with none has lost its trials, which NaN would hide.
    """
    if n <= 0:
        raise ValueError(f"need at least one trial, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, {n}], got {successes}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level}")
    z = NormalDist().inv_cdf(0.5 + level / 2)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact ends: rounding would leave 0.9999...
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi
