"""The bracket update shared by region's and tune's impulse searches
(cam_push/studies/search.py)."""

from __future__ import annotations

import numpy as np
import pytest

from cam_push.studies.search import first_failure_bracket, interior_points


def test_first_failure_bracket_cases():
    lo, hi = np.array([0.0, 0.0, 0.0, 0.0]), np.array([4.0, 4.0, 4.0, 4.0])
    pts = interior_points(lo, hi, 3)
    np.testing.assert_allclose(pts, [[1.0, 2.0, 3.0]] * 4)
    ok = np.array(
        [
            [True, True, True],  # all recover: [3, hi]
            [False, False, False],  # none: [lo, 1]
            [True, False, True],  # first failure counts, not the recovered island after it
            [True, True, False],
        ]
    )
    new_lo, new_hi = first_failure_bracket(pts, ok, lo, hi)
    np.testing.assert_allclose(new_lo, [3.0, 0.0, 1.0, 2.0])
    np.testing.assert_allclose(new_hi, [4.0, 1.0, 2.0, 3.0])
    same = first_failure_bracket(pts[:, :0], ok[:, :0], lo, hi)
    assert same[0] is lo and same[1] is hi


@pytest.mark.parametrize("points", [1, 2, 5])
def test_rounds_converge_on_a_monotone_boundary(points):
    """Each round keeps the boundary inside and shrinks the width by points + 1."""
    rng = np.random.default_rng(points)
    istar = rng.uniform(1.0, 63.0, 50)
    lo, hi = np.zeros(50), np.full(50, 64.0)
    for r in range(1, 6):
        x = interior_points(lo, hi, points)
        lo, hi = first_failure_bracket(x, x <= istar[:, None], lo, hi)
        assert np.all((lo <= istar) & (istar < hi))
        np.testing.assert_allclose(hi - lo, 64.0 / (points + 1) ** r)
