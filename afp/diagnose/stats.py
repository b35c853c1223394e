"""Means with 95% intervals, the Wilson interval for success rates, and episode/seed-level resampling."""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import Any, Sequence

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


# -- episode-level statistics ------------------------------------------------------------------------
# Frames of one episode are not independent (same layout, neighbouring states): every interval below
# resamples whole episodes (or scene seeds), never frames.
N_BOOT = 2000
MIN_UNITS = 3
"""Fewer resampled units (episodes, seeds) than this give an interval but never a claimed difference."""


def decides(d: dict[str, Any] | None) -> bool:
    """Whether a paired difference ``d`` (from :func:`paired_bootstrap` / :func:`paired_success`) shows a
    difference: enough pairs, and a 95% interval that excludes 0."""
    if not d or d.get("pairs", 0) < MIN_UNITS or d["lo"] != d["lo"]:
        return False
    return d["lo"] > 0 or d["hi"] < 0


def episode_means(values: Sequence[float], episodes: Sequence[Any]) -> dict[Any, float]:
    """Mean of the finite values of each episode (episodes with none are left out)."""
    sums: dict[Any, list[float]] = {}
    for v, e in zip(values, episodes):
        if math.isfinite(float(v)):
            sums.setdefault(e, []).append(float(v))
    return {e: float(np.mean(vs)) for e, vs in sums.items()}


def _percentile(boot: np.ndarray, level: float) -> tuple[float, float]:
    a = (1 - level) / 2
    return float(np.quantile(boot, a)), float(np.quantile(boot, 1 - a))


def _fill_bootstrap_mean(out: dict[str, Any], x: np.ndarray, *, level: float, n_boot: int,
                         seed: int) -> dict[str, Any]:
    """Put ``x``'s mean and its resampled interval into ``out`` (one value: the interval is that point)."""
    out["mean"] = float(x.mean())
    if x.size == 1:
        out["lo"] = out["hi"] = out["mean"]
        return out
    rng = np.random.default_rng(seed)
    boot = x[rng.integers(0, x.size, size=(n_boot, x.size))].mean(axis=1)
    out["lo"], out["hi"] = _percentile(boot, level)
    return out


def episode_bootstrap(values: Sequence[float], episodes: Sequence[Any], *, level: float = 0.95, n_boot: int = N_BOOT,
                      seed: int = 0) -> dict[str, Any]:
    """Mean over episodes of each episode's mean, with a percentile-bootstrap interval resampling episodes.

    Keys as :func:`mean_ci` (``mean, lo, hi, n`` frames, ``n_excluded``) plus ``episodes``. With one
    episode the interval has zero width: there is nothing to resample, say so by reading ``episodes``.
    """
    if len(values) != len(episodes):
        raise ValueError(f"{len(values)} values but {len(episodes)} episode labels")
    arr = np.asarray(values, dtype=np.float64)
    n = int(np.isfinite(arr).sum())
    per = episode_means(values, episodes)
    out: dict[str, Any] = {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": n,
                           "n_excluded": int(arr.size - n), "episodes": len(per), "method": "episode bootstrap"}
    if not per:
        return out
    return _fill_bootstrap_mean(out, np.asarray(list(per.values())), level=level, n_boot=n_boot, seed=seed)


def paired_bootstrap(a: dict[Any, float], b: dict[Any, float], *, level: float = 0.95, n_boot: int = N_BOOT,
                     seed: int = 0) -> dict[str, Any]:
    """``b - a`` over the keys both share (episodes or scene seeds), mean and a paired bootstrap interval.

    Pairing removes what the two share (the same layout in ID and OOD, the same scene seed for two
    policies), so the interval is that of the difference, narrower than two separate ones would suggest.
    """
    keys = sorted(set(a) & set(b), key=str)
    out: dict[str, Any] = {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "pairs": len(keys),
                           "method": "paired bootstrap over shared episodes/seeds"}
    if not keys:
        return out
    d = np.asarray([float(b[k]) - float(a[k]) for k in keys])
    return _fill_bootstrap_mean(out, d, level=level, n_boot=n_boot, seed=seed)


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: a binomial test of the discordant pairs against 1/2."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return float(min(1.0, 2 * tail))


def paired_success(a: dict[Any, bool], b: dict[Any, bool], *, level: float = 0.95, n_boot: int = N_BOOT,
                   seed: int = 0) -> dict[str, Any]:
    """Success of ``b`` minus ``a`` on the scene seeds both were rolled out on: the difference in rates
    with a paired bootstrap interval, the discordant counts and the exact McNemar p-value."""
    keys = sorted(set(a) & set(b), key=str)
    only_a = sum(1 for k in keys if a[k] and not b[k])
    only_b = sum(1 for k in keys if b[k] and not a[k])
    diff = paired_bootstrap({k: float(a[k]) for k in keys}, {k: float(b[k]) for k in keys}, level=level,
                            n_boot=n_boot, seed=seed)
    return {"diff": diff["mean"], "lo": diff["lo"], "hi": diff["hi"], "pairs": len(keys), "only_a": only_a,
            "only_b": only_b, "both": sum(1 for k in keys if a[k] and b[k]), "mcnemar_p": mcnemar_exact(only_a, only_b),
            "method": "paired bootstrap over shared scene seeds; exact McNemar on discordant pairs"}
