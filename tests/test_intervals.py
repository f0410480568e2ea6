"""Intervals: Wilson for rates, BCa for means, Tango's score interval for paired rate differences."""

from __future__ import annotations

import numpy as np
import pytest

from agents.intervals import mean_interval, paired_rate_difference, rate_difference, wilson_interval


def test_wilson_known_values_and_edges() -> None:
    # Wilson (1927) / Newcombe (1998) table: 0 of 16 -> [0, 0.194]; 16 of 16 -> [0.806, 1]
    assert wilson_interval(0, 16) == pytest.approx([0.0, 0.1936], abs=1e-4)
    assert wilson_interval(16, 16) == pytest.approx([0.8064, 1.0], abs=1e-4)
    assert wilson_interval(81, 263) == pytest.approx([0.2553, 0.3662], abs=1e-4)  # Newcombe's example
    assert wilson_interval(0, 0) is None
    with pytest.raises(ValueError, match="0 <= successes <= n"):
        wilson_interval(5, 4)


def test_mean_interval_is_seeded_contains_the_mean_and_narrows_with_n() -> None:
    rng = np.random.default_rng(0)
    small, large = rng.normal(10, 2, 30), rng.normal(10, 2, 300)
    a = mean_interval(small, seed=3)
    assert a == mean_interval(small, seed=3)
    assert a[0] < small.mean() < a[1]
    b = mean_interval(large, seed=3)
    assert b[1] - b[0] < a[1] - a[0]
    assert mean_interval([]) is None and mean_interval([4.0, 4.0]) == [4.0, 4.0]


def test_paired_difference_is_honest_when_pairs_agree() -> None:
    same = [True] * 8 + [False] * 8
    delta, ci = paired_rate_difference(same, same)
    z2 = 1.959964**2
    assert delta == 0.0 and ci == pytest.approx([-z2 / (16 + z2), z2 / (16 + z2)], abs=1e-6)


def test_paired_difference_covers_and_reflects_discordant_pairs() -> None:
    rng = np.random.default_rng(2)
    a, b = rng.random(60) < 0.8, rng.random(60) < 0.6
    delta, (lo, hi) = paired_rate_difference(a, b)
    assert delta == pytest.approx(a.mean() - b.mean()) and lo < delta < hi and -1 <= lo and hi <= 1
    # swapping the policies mirrors the interval
    d2, (lo2, hi2) = paired_rate_difference(b, a)
    assert d2 == pytest.approx(-delta) and lo2 == pytest.approx(-hi) and hi2 == pytest.approx(-lo)
    # coverage: over many simulated pairs with a true difference of 0.2, ~95 % of intervals hold it
    hits = 0
    for seed in range(300):
        r = np.random.default_rng(seed)
        u = r.random(80)
        x, y = u < 0.7, u < 0.5  # correlated outcomes, p_x - p_y = 0.2
        _, (low, high) = paired_rate_difference(x, y)
        hits += low <= 0.2 <= high
    assert 0.90 <= hits / 300 <= 0.99
    with pytest.raises(ValueError, match="equal lengths"):
        paired_rate_difference([True], [True, False])


def test_independent_rate_difference_matches_newcombe_and_stays_wide_when_equal() -> None:
    # Newcombe (1998), Table II, example (a): 56/70 - 48/80, method 10 gives [0.0524, 0.3339]
    diff, (lo, hi) = rate_difference(56, 70, 48, 80)
    assert diff == pytest.approx(0.2)
    assert (lo, hi) == (pytest.approx(0.0524, abs=1e-4), pytest.approx(0.3339, abs=1e-4))
    # two equal rates: centred on 0, not degenerate; and more episodes narrow it
    d0, (l0, h0) = rate_difference(60, 123, 60, 123)
    h1 = rate_difference(180, 369, 180, 369)[1][1]
    assert d0 == 0 and l0 == pytest.approx(-h0) and h0 > h1 > 0.05
    # at the edges the interval stays within [-1, 1]
    assert rate_difference(10, 10, 0, 10)[1][1] <= 1.0 and rate_difference(0, 5, 5, 5)[1][0] >= -1.0
    assert rate_difference(0, 0, 1, 2) is None
