"""Rotations against scipy.spatial.transform.Rotation (an independent oracle).

scipy's matrix is the *active* rotation R; our attitude matrix A(q) is passive (maps M ->
vehicle), so A(q) = R(q)^T for the same scalar-last quaternion.
"""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from instar_dask.core import rotations as rot

quats = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1).map(lambda q: np.array(q) / np.linalg.norm(q))
angles = st.floats(-np.pi, np.pi)


def test_element_12_of_A_is_2_q1q2_plus_q3q4():
    q = np.array([0.1, -0.5, 0.3, 0.8])
    q /= np.linalg.norm(q)
    A = rot.quat_to_dcm(q)
    assert A[0, 1] == 2 * (q[0] * q[1] + q[2] * q[3])


@settings(max_examples=200, deadline=None)
@given(quats)
def test_quat_to_dcm_matches_scipy(q):
    np.testing.assert_allclose(rot.quat_to_dcm(q), Rotation.from_quat(q).as_matrix().T, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(quats)
def test_dcm_quat_round_trip(q):
    q2 = rot.dcm_to_quat(rot.quat_to_dcm(q))
    assert q2[3] >= 0
    q = q if np.dot(q, q2) >= 0 else -q  # q and -q are the same rotation
    np.testing.assert_allclose(q2, q, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(angles, st.floats(-1.5, 1.5), angles)
def test_euler321_matches_scipy_and_round_trips(phi, theta, psi):
    A = rot.euler321_to_dcm(phi, theta, psi)
    R = Rotation.from_euler("ZYX", [psi, theta, phi]).as_matrix()
    np.testing.assert_allclose(A, R.T, atol=1e-12)
    # angles compared modulo 2 pi: psi = pi may come back as -pi, the same attitude
    wrapped = lambda got: np.angle(np.exp(1j * (np.asarray(got) - [phi, theta, psi])))  # noqa: E731
    np.testing.assert_allclose(wrapped(rot.dcm_to_euler321(A)), 0.0, atol=1e-12)
    q = rot.euler321_to_quat(phi, theta, psi)
    np.testing.assert_allclose(wrapped(rot.quat_to_euler321(q)), 0.0, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(angles)
def test_elementary_rotations_are_frame_rotations(a):
    for fn, axis in ((rot.r1, "x"), (rot.r2, "y"), (rot.r3, "z")):
        np.testing.assert_allclose(fn(a), Rotation.from_euler(axis, a).as_matrix().T, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(quats, quats)
def test_product_composes_attitude_matrices(q, p):
    qp = rot.quat_multiply(q, p)
    np.testing.assert_allclose(rot.quat_to_dcm(qp), rot.quat_to_dcm(q) @ rot.quat_to_dcm(p), atol=1e-12)
    # scipy: A(q (x) p) = A(q) A(p) = R(q)^T R(p)^T = (R(p) R(q))^T, i.e. scipy's p * q
    np.testing.assert_allclose(rot.quat_to_dcm(qp), (Rotation.from_quat(p) * Rotation.from_quat(q)).as_matrix().T, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(quats, st.lists(st.floats(-2, 2), min_size=3, max_size=3))
def test_kinematics_matrix_matches_constant_rate_rotation(q, w):
    """dq/dt = 0.5 Omega(w) q: the body turns at w (body axes) relative to M."""
    w = np.array(w)
    Om = rot.omega_matrix(w)
    np.testing.assert_allclose(Om, -Om.T, atol=0)
    np.testing.assert_allclose(rot.quat_derivative(q, w), 0.5 * Om @ q, atol=1e-15)
    # exact: after h seconds, A(t+h) = A_step(w h) A(t), with A_step the frame rotation of angle w h
    h = 1e-3
    q_exact = rot.quat_multiply(Rotation.from_rotvec(w * h).as_quat(), q)  # A_step = exp(-[w h x]) = R(w h)^T
    q_exact = q_exact if np.dot(q_exact, q) > 0 else -q_exact
    deriv_fd = (q_exact - q) / h
    np.testing.assert_allclose(rot.quat_derivative(q, w), deriv_fd, atol=5 * h * np.dot(w, w) + 1e-9)


def test_skew_is_cross_product():
    a, b = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.7, -1.1])
    np.testing.assert_allclose(rot.skew(a) @ b, np.cross(a, b), atol=1e-15)


@settings(max_examples=50, deadline=None)
@given(quats, quats)
def test_3x3_products_are_numpys_and_the_same_bits_as_a_fixed_sum_order(q, p):
    A, B, v = rot.quat_to_dcm(q), rot.quat_to_dcm(p), np.asarray(p[:3])
    np.testing.assert_allclose(rot.matmul3(A, B), A @ B, rtol=0, atol=1e-15)
    np.testing.assert_allclose(rot.matvec3(A, v), A @ v, rtol=0, atol=1e-15)
    np.testing.assert_allclose(rot.tmatvec3(A, v), A.T @ v, rtol=0, atol=1e-15)
    # the sum k = 0, 1, 2 in order, with no fused multiply-add: reproducible on every CPU
    i, j = 1, 2
    assert rot.matmul3(A, B)[i, j] == (A[i, 0] * B[0, j] + A[i, 1] * B[1, j]) + A[i, 2] * B[2, j]
