"""A DSO's site limit on the setpoints: met exactly, by the least change, nobody's battery drained for it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cpo_agent.algorithms.site_limit import SiteLimit, cap_site_kw

powers = st.lists(st.floats(-11.0, 11.0, allow_nan=False), min_size=1, max_size=40).map(np.array)
limits = st.floats(0.0, 300.0, allow_nan=False)
TOLERANCE_KW = 1e-6  # the bisection stops 1e-9 kW apart; a sum of 40 such clips is within 40 of them


@settings(max_examples=300, deadline=None)
@given(powers, limits, limits)
def test_the_capped_site_is_within_both_limits_and_nobody_discharges_more_than_asked(
    power: np.ndarray, import_kw: float, export_kw: float
) -> None:
    capped = cap_site_kw(power, SiteLimit(import_kw, export_kw))
    assert capped.sum() <= import_kw + TOLERANCE_KW
    assert -capped.sum() <= export_kw + TOLERANCE_KW
    # Each charger moves towards zero only: a cut never turns charging into discharging or the reverse.
    assert np.all(np.abs(capped) <= np.abs(power) + 1e-12)
    assert np.all(capped * power >= -1e-12)
    if -export_kw <= power.sum() <= import_kw:
        np.testing.assert_array_equal(capped, power)


@settings(max_examples=200, deadline=None)
@given(powers, limits)
def test_the_cut_is_the_least_squares_change_that_meets_the_import_limit(power: np.ndarray, import_kw: float) -> None:
    """Against a brute force over the common cut: no other cut of the same form meets the limit closer."""
    capped = cap_site_kw(power, SiteLimit(import_kw))
    if power.sum() <= import_kw:
        return
    assert capped.sum() == pytest.approx(import_kw, abs=TOLERANCE_KW) or capped.clip(min=0).sum() == 0
    lower = np.minimum(power, 0.0)
    for t in np.linspace(0.0, 11.0, 221):
        other = np.clip(power - t, lower, power)
        if other.sum() <= import_kw + TOLERANCE_KW:
            assert np.sum((capped - power) ** 2) <= np.sum((other - power) ** 2) + 1e-6


CASES = [
    # (setpoints, limit, expected)
    ([10.0, 10.0, 10.0], SiteLimit(15.0), [5.0, 5.0, 5.0]),
    ([10.0, 2.0, 10.0], SiteLimit(12.0), [6.0, 0.0, 6.0]),  # the 2 kW one reaches 0: the others give 4 kW each
    ([10.0, -4.0], SiteLimit(0.0), [4.0, -4.0]),  # an all-zero limit: net import 0, the V2G kept
    ([-10.0, -10.0, 3.0], SiteLimit(100.0, 7.0), [-5.0, -5.0, 3.0]),
    ([5.0, 5.0], None, [5.0, 5.0]),
]


@pytest.mark.parametrize(("power", "limit", "expected"), CASES)
def test_cases(power: list[float], limit: SiteLimit | None, expected: list[float]) -> None:
    capped = cap_site_kw(np.array(power), limit)
    np.testing.assert_allclose(capped, expected, atol=1e-6)


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_a_limit_must_be_finite_and_not_negative(bad: float) -> None:
    with pytest.raises(ValueError, match="finite number >= 0"):
        SiteLimit(bad)
