"""The loops' constant-memory histogram (ros/realtime.py): its two-level percentiles equal a full cumulative sum."""

from __future__ import annotations

import numpy as np
import pytest

from dual_space_controller.ros.realtime import Histogram


def _reference_percentile(h: Histogram, q: float) -> float:
    """The plain definition: cumulative sum over every 1 us bin."""
    rank = q / 100.0 * (h.count - 1)
    i = int(np.searchsorted(np.cumsum(h.bins), rank, side='right'))
    if i >= len(h.bins):
        return h.max_ns * 1e-6
    return min((i + 0.5) * 1e-3, h.max_ns * 1e-6)


@pytest.mark.parametrize('seed', range(5))
def test_percentiles_and_shares_equal_the_full_sum(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h = Histogram(5_000_000)                         # 5,001 bins: the last block is partial
    samples = np.concatenate([rng.exponential(300_000, 3000), rng.uniform(0, 6_000_000, 200),
                              rng.normal(999_500, 300, 100), [0, -5, 4_999_999, 5_000_000, 5_000_999]])
    for ns in samples:
        h.add(int(ns))
    assert h.count == len(samples) and sum(h.blocks) + h.overflow == h.count
    for q in (0, 0.1, 1, 10, 25, 50, 75, 90, 95, 99, 99.5, 99.9, 100):
        assert h.percentile(q) == _reference_percentile(h, q), q
    for ns in (0, 999, 1000, 250_000, 999_000, 1_000_000, 1_234_567, 4_998_000, 4_999_999, 5_000_000, 9e6):
        full = (sum(h.bins[int(ns) // 1000 + 1:]) + h.overflow) / h.count
        assert h.share_above(int(ns)) == pytest.approx(full, abs=0), ns


def test_empty_and_overflow() -> None:
    h = Histogram(1_000_000)
    assert h.percentile(50) is None and h.share_above(0) is None
    h.add(5_000_000)
    assert h.overflow == 1 and h.percentile(50) == 5.0 and h.share_above(10_000) == 1.0
