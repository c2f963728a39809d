"""Fixed-size scalar linear algebra against numpy (independent reference)."""

import numpy as np
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rtcontrol.core.smallmath import inv3, lstsq43, min_norm43, null_jt, sigma_min43, sigma_min_at_least43

mats = arrays(np.float64, (4, 3), elements=st.floats(-5, 5))


@settings(max_examples=300, deadline=None)
@given(mats, st.floats(0.0, 3.0))
@example(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]) + 1.5e-35, 0.0)
@example(np.diag([2.0, 2.0, 2.0, 0.0])[:, :3] + np.eye(4, 3) * 1e-9, 2.0)
def test_sigma_min_and_threshold_test(J, t):
    s = np.linalg.svd(J, compute_uv=False)[-1]
    # closed-form eigenvalue of J^T J: at a (near-)double smallest eigenvalue acos() is at its
    # branch point, so the error bound is a few sqrt(eps) ||J^T J|| in sigma^2 (eps ||.|| elsewhere)
    scale = 1 + float(np.sum(J * J))  # trace(J^T J) >= ||J^T J||
    tol = 4 * np.sqrt(np.finfo(float).eps) * scale
    assert abs(sigma_min43(J.tolist()) ** 2 - s ** 2) <= tol
    # Sylvester's minors of J^T J - t^2 I lose their sign within ~sqrt(eps) of a double root too
    assume(abs(s * s - t * t) > tol)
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
