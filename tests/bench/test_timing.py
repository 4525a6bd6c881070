"""The convex bench's timed calls: how many, and which figures, on a fake clock."""

import pytest

from torchikkt.bench.timing import SLOW_S, timed
from torchikkt.errors import ConfigError


def clock_of(walls):
    """A clock whose i-th call pair (start, end) is ``walls[i]`` seconds apart."""
    ticks, now = [], 0.0
    for w in walls:
        ticks += [now, now + w]
        now += w + 1.0  # time between calls is not timed
    it = iter(ticks)
    return lambda: next(it)


def test_fast_calls_repeat_until_the_time_is_covered():
    calls = []
    t = timed(lambda: calls.append(1) or len(calls), clock=clock_of([0.01] * 30))
    # 20 calls of 10 ms reach 0.2 s (up to float rounding, the 21st may be needed)
    assert t.calls in (20, 21) and len(calls) == t.calls
    assert t.fastest == pytest.approx(0.01) and t.median == pytest.approx(0.01)


def test_fastest_median_and_its_result():
    walls = [0.3, 0.1, 0.2, 0.5, 0.4]
    t = timed(iter(range(5)).__next__, min_calls=5, clock=clock_of(walls))
    assert t.calls == 5
    assert t.fastest == pytest.approx(0.1) and t.result == 1  # the fastest call's result
    assert t.median == pytest.approx(0.3)


def test_slow_calls_take_min_calls_and_a_very_slow_one_ends_it():
    assert timed(lambda: 0, min_calls=3, clock=clock_of([1.0] * 5)).calls == 3
    assert timed(lambda: 0, min_calls=3, clock=clock_of([SLOW_S + 1, 1.0, 1.0])).calls == 1
    assert timed(lambda: 0, max_calls=4, clock=clock_of([1e-6] * 10)).calls == 4
    with pytest.raises(ConfigError, match="min_calls"):
        timed(lambda: 0, min_calls=0)
