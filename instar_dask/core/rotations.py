"""Quaternions, direction-cosine matrices and 3-2-1 Euler angles (method.md §1).

Convention: quaternions are scalar last, ``q = [q1, q2, q3, q4]`` with ``e = q[:3]``; ``q``
describes the rotation from frame M to the vehicle frame, and its attitude matrix (3.34)

    A(q) = (q4^2 - e.e) I + 2 e e^T - 2 q4 [e x]

maps vectors: ``x_vehicle = A(q) x_M``. The product follows Shuster's order,
``A(q (x) p) = A(q) A(p)``. Elementary rotations R1, R2, R3 are *frame* rotations.
Every function is a numba kernel that is also callable from Python with numpy arrays.
"""

import math

import numpy as np

from instar_dask.core.lowlevel import njit


@njit
def skew(v):
    """Cross-product matrix [v x] (3x3) of a 3-vector, so that [v x] w = v x w."""
    out = np.empty((3, 3))
    out[0, 0] = 0.0
    out[0, 1] = -v[2]
    out[0, 2] = v[1]
    out[1, 0] = v[2]
    out[1, 1] = 0.0
    out[1, 2] = -v[0]
    out[2, 0] = -v[1]
    out[2, 1] = v[0]
    out[2, 2] = 0.0
    return out


@njit(inline="always")
def vector3(a, b, c):
    """The array [a, b, c] (numba compiles and runs a list literal's ``np.array`` slowly)."""
    out = np.empty(3)
    out[0], out[1], out[2] = a, b, c
    return out


@njit(inline="always")
def matrix3(a00, a01, a02, a10, a11, a12, a20, a21, a22):
    """The 3x3 array of nine values, row by row (numba builds a nested list literal slowly)."""
    A = np.empty((3, 3))
    A[0, 0], A[0, 1], A[0, 2] = a00, a01, a02
    A[1, 0], A[1, 1], A[1, 2] = a10, a11, a12
    A[2, 0], A[2, 1], A[2, 2] = a20, a21, a22
    return A


@njit(inline="always")
def matmul3(A, B):
    """A B (3x3 by 3x3) in plain float64 arithmetic, each element summed over k = 0, 1, 2 in
    order: numba's ``@`` calls BLAS, whose call costs ~0.5 us per 3x3 product and whose kernels
    (and so the last bits) differ from one CPU to another."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return out


@njit(inline="always")
def matvec3(A, v):
    """A v (3x3 by 3), as :func:`matmul3`."""
    out = np.empty(3)
    for i in range(3):
        out[i] = A[i, 0] * v[0] + A[i, 1] * v[1] + A[i, 2] * v[2]
    return out


@njit(inline="always")
def tmatvec3(A, v):
    """A^T v (3x3 by 3), as :func:`matmul3`."""
    out = np.empty(3)
    for i in range(3):
        out[i] = A[0, i] * v[0] + A[1, i] * v[1] + A[2, i] * v[2]
    return out


@njit
def quat_to_dcm(q):
    """Attitude matrix A(q) (3x3) of a scalar-last quaternion (3.34); maps M -> vehicle."""
    q1, q2, q3, q4 = q[0], q[1], q[2], q[3]
    out = np.empty((3, 3))
    out[0, 0] = q1 * q1 - q2 * q2 - q3 * q3 + q4 * q4
    out[0, 1] = 2.0 * (q1 * q2 + q3 * q4)
    out[0, 2] = 2.0 * (q1 * q3 - q2 * q4)
    out[1, 0] = 2.0 * (q1 * q2 - q3 * q4)
    out[1, 1] = -q1 * q1 + q2 * q2 - q3 * q3 + q4 * q4
    out[1, 2] = 2.0 * (q2 * q3 + q1 * q4)
    out[2, 0] = 2.0 * (q1 * q3 + q2 * q4)
    out[2, 1] = 2.0 * (q2 * q3 - q1 * q4)
    out[2, 2] = -q1 * q1 - q2 * q2 + q3 * q3 + q4 * q4
    return out


@njit
def dcm_to_quat(A):
    """Scalar-last unit quaternion (4,) of an attitude matrix, with q4 >= 0.

    Shepperd's method: pick the largest of (q4, q1, q2, q3) to avoid cancellation.
    """
    tr = A[0, 0] + A[1, 1] + A[2, 2]
    q = np.empty(4)
    if tr >= A[0, 0] and tr >= A[1, 1] and tr >= A[2, 2]:
        q[3] = 0.5 * math.sqrt(1.0 + tr)
        f = 0.25 / q[3]
        q[0] = (A[1, 2] - A[2, 1]) * f
        q[1] = (A[2, 0] - A[0, 2]) * f
        q[2] = (A[0, 1] - A[1, 0]) * f
    elif A[0, 0] >= A[1, 1] and A[0, 0] >= A[2, 2]:
        q[0] = 0.5 * math.sqrt(1.0 + 2.0 * A[0, 0] - tr)
        f = 0.25 / q[0]
        q[1] = (A[0, 1] + A[1, 0]) * f
        q[2] = (A[0, 2] + A[2, 0]) * f
        q[3] = (A[1, 2] - A[2, 1]) * f
    elif A[1, 1] >= A[2, 2]:
        q[1] = 0.5 * math.sqrt(1.0 + 2.0 * A[1, 1] - tr)
        f = 0.25 / q[1]
        q[0] = (A[0, 1] + A[1, 0]) * f
        q[2] = (A[1, 2] + A[2, 1]) * f
        q[3] = (A[2, 0] - A[0, 2]) * f
    else:
        q[2] = 0.5 * math.sqrt(1.0 + 2.0 * A[2, 2] - tr)
        f = 0.25 / q[2]
        q[0] = (A[0, 2] + A[2, 0]) * f
        q[1] = (A[1, 2] + A[2, 1]) * f
        q[3] = (A[0, 1] - A[1, 0]) * f
    if q[3] < 0.0:
        for i in range(4):
            q[i] = -q[i]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for i in range(4):
        q[i] /= n
    return q


@njit
def quat_multiply(q, p):
    """Quaternion product q (x) p (4,), scalar last, with A(q (x) p) = A(q) A(p)."""
    out = np.empty(4)
    out[0] = q[3] * p[0] + p[3] * q[0] - (q[1] * p[2] - q[2] * p[1])
    out[1] = q[3] * p[1] + p[3] * q[1] - (q[2] * p[0] - q[0] * p[2])
    out[2] = q[3] * p[2] + p[3] * q[2] - (q[0] * p[1] - q[1] * p[0])
    out[3] = q[3] * p[3] - (q[0] * p[0] + q[1] * p[1] + q[2] * p[2])
    return out


@njit
def quat_conjugate(q):
    """Inverse rotation of a unit quaternion (4,): [-e, q4]."""
    out = np.empty(4)
    out[0] = -q[0]
    out[1] = -q[1]
    out[2] = -q[2]
    out[3] = q[3]
    return out


@njit
def quat_normalize(q):
    """Unit quaternion (4,) with the direction of q."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    out = np.empty(4)
    for i in range(4):
        out[i] = q[i] / n
    return out


@njit
def omega_matrix(w):
    """Kinematics matrix Omega(w) (4x4) of eq. 4.4: dq/dt = 0.5 Omega(w) q, w in vehicle axes [rad/s]."""
    out = np.zeros((4, 4))
    out[0, 1] = w[2]
    out[0, 2] = -w[1]
    out[0, 3] = w[0]
    out[1, 0] = -w[2]
    out[1, 2] = w[0]
    out[1, 3] = w[1]
    out[2, 0] = w[1]
    out[2, 1] = -w[0]
    out[2, 3] = w[2]
    out[3, 0] = -w[0]
    out[3, 1] = -w[1]
    out[3, 2] = -w[2]
    return out


@njit
def quat_derivative(q, w):
    """dq/dt = 0.5 Omega(w) q (4,) for body rate w [rad/s] in vehicle axes (4.4)."""
    out = np.empty(4)
    out[0] = 0.5 * (w[2] * q[1] - w[1] * q[2] + w[0] * q[3])
    out[1] = 0.5 * (-w[2] * q[0] + w[0] * q[2] + w[1] * q[3])
    out[2] = 0.5 * (w[1] * q[0] - w[0] * q[1] + w[2] * q[3])
    out[3] = 0.5 * (-w[0] * q[0] - w[1] * q[1] - w[2] * q[2])
    return out


@njit
def r1(angle):
    """Elementary frame rotation about x by ``angle`` [rad] (3x3)."""
    c, s = math.cos(angle), math.sin(angle)
    out = np.zeros((3, 3))
    out[0, 0] = 1.0
    out[1, 1] = c
    out[1, 2] = s
    out[2, 1] = -s
    out[2, 2] = c
    return out


@njit
def r2(angle):
    """Elementary frame rotation about y by ``angle`` [rad] (3x3)."""
    c, s = math.cos(angle), math.sin(angle)
    out = np.zeros((3, 3))
    out[0, 0] = c
    out[0, 2] = -s
    out[1, 1] = 1.0
    out[2, 0] = s
    out[2, 2] = c
    return out


@njit
def r3(angle):
    """Elementary frame rotation about z by ``angle`` [rad] (3x3), as in eq. 4.27."""
    c, s = math.cos(angle), math.sin(angle)
    out = np.zeros((3, 3))
    out[0, 0] = c
    out[0, 1] = s
    out[1, 0] = -s
    out[1, 1] = c
    out[2, 2] = 1.0
    return out


@njit
def euler321_to_dcm(phi, theta, psi):
    """A = R1(phi) R2(theta) R3(psi) (3x3), angles [rad] (3.35)."""
    return r1(phi) @ (r2(theta) @ r3(psi))


@njit
def dcm_to_euler321(A):
    """3-2-1 Euler angles (phi, theta, psi) [rad] of A = R1(phi) R2(theta) R3(psi) (3.36)."""
    psi = math.atan2(A[0, 1], A[0, 0])
    s = -A[0, 2]
    s = min(1.0, max(-1.0, s))
    theta = math.asin(s)
    phi = math.atan2(A[1, 2], A[2, 2])
    out = np.empty(3)
    out[0] = phi
    out[1] = theta
    out[2] = psi
    return out


@njit
def euler321_to_quat(phi, theta, psi):
    """Scalar-last quaternion (4,) of the 3-2-1 Euler angles [rad]."""
    return dcm_to_quat(euler321_to_dcm(phi, theta, psi))


@njit
def quat_to_euler321(q):
    """3-2-1 Euler angles (phi, theta, psi) [rad] of a quaternion."""
    return dcm_to_euler321(quat_to_dcm(q))
