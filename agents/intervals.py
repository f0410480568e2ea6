"""Confidence intervals for navigation results that do not overstate certainty on few episodes.

- a **rate** (k successes of n episodes): the Wilson score interval (0 of 16 is [0.00, 0.19],
  not the percentile bootstrap's [0.00, 0.00]);
- a **mean** (time to goal, path length, ...): the BCa bootstrap of ``scipy.stats.bootstrap``,
  seeded; a sample of one value, or of identical values, has no spread to resample and gets the
  degenerate [x, x] only when every value is the same;
- a **paired difference of rates** (policy a vs b on the same episodes): Tango's score interval
  for paired proportions (Statistics in Medicine 1998), which stays wide when the pairs agree
  (16 agreeing pairs: [-0.19, +0.19], not the bootstrap's [0, 0]; Newcombe's hybrid interval
  also collapses to [0, 0] there when half the episodes succeed);
- a **difference of rates on independent episodes** (e.g. two policies' successes pooled over
  their training seeds, each seed scored on the same manifest): Newcombe's hybrid score interval
  from the two Wilson intervals (Statistics in Medicine 1998, method 10). It treats the samples as
  independent, so it is wider than a paired interval would be on episodes that are shared.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy import optimize, stats


def _z(level: float) -> float:
    if not 0.0 < level < 1.0:
        raise ValueError(f"confidence level must be in (0, 1), got {level}")
    return float(stats.norm.ppf(0.5 + level / 2.0))


def wilson_interval(successes: int, n: int, level: float = 0.95) -> list[float] | None:
    """Wilson score interval [lo, hi] of a proportion ``successes / n``; None for n = 0."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        return None
    z = _z(level)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    # exact at the edges: 0 of n has lower bound 0, n of n upper bound 1 (no rounding past them)
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return [lo, hi]


def mean_interval(
    values: Sequence[float], level: float = 0.95, seed: int = 0, n_boot: int = 2000
) -> list[float] | None:
    """BCa bootstrap interval [lo, hi] of the mean of ``values`` (seeded); None for no values."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return None
    mean = float(x.mean())
    if x.size == 1 or np.all(x == x[0]):
        return [mean, mean]
    res = stats.bootstrap(
        (x,), np.mean, confidence_level=level, n_resamples=n_boot, method="BCa", random_state=seed
    )
    lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (math.isfinite(lo) and math.isfinite(hi)):  # BCa undefined (e.g. two distinct values)
        res = stats.bootstrap(
            (x,), np.mean, confidence_level=level, n_resamples=n_boot, method="percentile", random_state=seed
        )
        lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return [min(lo, mean), max(hi, mean)]


def paired_rate_difference(
    a: Sequence[bool], b: Sequence[bool], level: float = 0.95
) -> tuple[float, list[float]] | None:
    """(p_a - p_b, Tango's score interval) for two binary outcomes on the same episodes; None if none.

    The interval is every difference the paired score test does not reject (Tango, Statistics in
    Medicine 1998): it depends on the discordant pairs and n, and keeps a width of about
    ``z^2 / (n + z^2)`` a side when all pairs agree, where a bootstrap of the differences gives 0.
    """
    x = np.asarray(a, dtype=bool)
    y = np.asarray(b, dtype=bool)
    if x.shape != y.shape:
        raise ValueError(f"paired outcomes need equal lengths, got {x.size} and {y.size}")
    n = x.size
    if n == 0:
        return None
    only_a, only_b = int((x & ~y).sum()), int((~x & y).sum())
    z = _z(level)
    diff = (only_a - only_b) / n

    def score(delta: float) -> float:
        # restricted maximum-likelihood P(b only) under the difference delta
        big_a, big_b = 2 * n, -only_a - only_b + (2 * n - only_a + only_b) * delta
        big_c = -only_b * delta * (1 - delta)
        q = (math.sqrt(max(big_b * big_b - 4 * big_a * big_c, 0.0)) - big_b) / (2 * big_a)
        var = n * (2 * q + delta * (1 - delta))
        return (only_a - only_b - n * delta) / math.sqrt(max(var, 1e-300))

    eps = 1e-12
    lo = -1.0 if score(-1 + eps) <= z else optimize.brentq(lambda d: score(d) - z, -1 + eps, diff)
    hi = 1.0 if score(1 - eps) >= -z else optimize.brentq(lambda d: score(d) + z, diff, 1 - eps)
    return diff, [min(float(lo), diff), max(float(hi), diff)]


def rate_difference(
    successes_a: int, n_a: int, successes_b: int, n_b: int, level: float = 0.95
) -> tuple[float, list[float]] | None:
    """(p_a - p_b, Newcombe's hybrid score interval) for two independent proportions; None if a
    sample is empty."""
    wa, wb = wilson_interval(successes_a, n_a, level), wilson_interval(successes_b, n_b, level)
    if wa is None or wb is None:
        return None
    pa, pb = successes_a / n_a, successes_b / n_b
    diff = pa - pb
    lo = diff - math.sqrt((pa - wa[0]) ** 2 + (wb[1] - pb) ** 2)
    hi = diff + math.sqrt((wa[1] - pa) ** 2 + (pb - wb[0]) ** 2)
    return diff, [max(-1.0, lo), min(1.0, hi)]
