"""Fixed-size scalar linear algebra against numpy (independent reference)."""

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rtcontrol.core.smallmath import (inv3, lstsq43, min_norm43, null_jt, sigma_min43,
                                      sigma_min_at_least43)

mats = arrays(np.float64, (4, 3), elements=st.floats(-5, 5))


@settings(max_examples=300, deadline=None)
@given(mats, st.floats(0.0, 3.0))
def test_sigma_min_and_threshold_test(J, t):
    s = np.linalg.svd(J, compute_uv=False)[-1]
    # closed-form eigenvalue of J^T J: accurate to rounding of ||J^T J|| in sigma^2
    scale = 1 + np.abs(J).max() ** 2
    assert abs(sigma_min43(J.tolist()) ** 2 - s ** 2) <= 1e-9 * scale
    assume(abs(s * s - t * t) > 1e-9 * scale)
    assert sigma_min_at_least43(J.tolist(), t) == (s >= t)


@settings(max_examples=200, deadline=None)
@given(mats, arrays(np.float64, (4,), elements=st.floats(-1, 1)))
def test_least_squares_min_norm_and_null_space(J, v):
    assume(np.linalg.svd(J, compute_uv=False)[-1] > 1e-2)
    np.testing.assert_allclose(lstsq43(J.tolist(), v.tolist()), np.linalg.lstsq(J, v, rcond=None)[0],
                               atol=1e-8)
    F = J.T @ v
    np.testing.assert_allclose(min_norm43(J.tolist(), F.tolist()), np.linalg.pinv(J.T) @ F, atol=1e-8)
    n = np.array(null_jt(J.tolist()))
    np.testing.assert_allclose(J.T @ n, 0.0, atol=1e-9)
    assert abs(np.linalg.norm(n) - 1.0) < 1e-12
    A = J.T @ J
    np.testing.assert_allclose(np.array(inv3(A.tolist())) @ A, np.eye(3), atol=1e-7)
