"""Evaluation's statistics and seeds: the Wilson interval against known values, held-out seeds."""

from __future__ import annotations

import math

import pytest

from lerobot_dagger.collection import collection_seed
from lerobot_dagger.evaluate import EVAL_SEED_OFFSET, eval_seeds, wilson_interval


@pytest.mark.parametrize("k, n, low, high", [
    # Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score without continuity correction)
    (81, 263, 0.2553, 0.3662),
    (15, 148, 0.0624, 0.1605),
    (0, 20, 0.0, 0.1611),
    (1, 29, 0.0061, 0.1718),
])
def test_wilson_interval_known_values(k, n, low, high):
    lo, hi = wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=5e-5) and hi == pytest.approx(high, abs=5e-5)


def test_wilson_interval_contains_the_rate_and_narrows():
    for n in (1, 7, 40, 200):
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            assert 0 <= lo <= k / n <= hi <= 1
    widths = [math.fsum((-a, b)) for a, b in (wilson_interval(n // 2, n) for n in (10, 40, 160, 640))]
    assert widths == sorted(widths, reverse=True)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes=3, n=2"):
        wilson_interval(3, 2)


def test_eval_seeds_are_held_out():
    seeds = eval_seeds(2, 200)
    assert len(set(seeds)) == 200 and min(seeds) >= EVAL_SEED_OFFSET
    collected = {collection_seed(b, r, i) for b in range(10) for r in range(10) for i in range(0, 1000, 7)}
    assert collected.isdisjoint(seeds)
    assert eval_seeds(2, 5) == seeds[:5]
