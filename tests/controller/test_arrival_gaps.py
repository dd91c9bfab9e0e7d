"""The controller's record of how far apart its feedback came (its stats, afrg up's summary)."""

from __future__ import annotations

import pytest

from afrg_controller.service import ArrivalGaps


def test_gaps_are_measured_between_arrivals_and_the_largest_is_reported():
    gaps = ArrivalGaps()
    assert gaps.figures() == {"count": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
    for t in (0.0, 0.010, 0.020, 0.065, 0.075):
        gaps.arrived(t)
    f = gaps.figures()
    assert f["count"] == 4
    assert f["max_ms"] == pytest.approx(45.0) and f["p50_ms"] == pytest.approx(10.0)
    assert 10.0 < f["p99_ms"] <= 45.0
