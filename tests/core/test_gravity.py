"""J2 gravity against a finite-difference gradient of the J2 potential (method.md §2)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from instar_dask.constants import MARS_GM_M3_S2 as MU
from instar_dask.constants import MARS_J2 as J2
from instar_dask.constants import MARS_R_EQ_M as R
from instar_dask.core.gravity import gravity_j2


def potential(r):
    """U = mu/r [1 - J2 (R/r)^2 P2(sin lat)], g = grad U (independent oracle)."""
    rn = np.linalg.norm(r)
    s = r[2] / rn
    return MU / rn * (1.0 - J2 * (R / rn) ** 2 * 0.5 * (3 * s * s - 1))


def grad_fd(r, h=1.0):
    g = np.empty(3)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        # 4th-order central difference
        g[i] = (-potential(r + 2 * e) + 8 * potential(r + e) - 8 * potential(r - e) + potential(r - 2 * e)) / (12 * h)
    return g


@settings(max_examples=100, deadline=None)
@given(st.floats(-1.5, 1.5), st.floats(-3.1, 3.1), st.floats(R, R + 2e5))
def test_gravity_is_gradient_of_j2_potential(lat, lon, radius):
    r = radius * np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    # FD round-off: eps * U / h ~ 3e-9 m/s2 for U ~ 1.3e7 m2/s2 and h = 1 m
    np.testing.assert_allclose(gravity_j2(r), grad_fd(r), rtol=1e-8, atol=2e-8)


def test_point_mass_limit_and_j2_sign():
    r = np.array([R, 0.0, 0.0])
    g = gravity_j2(r)
    # equator: |g| = mu/R^2 (1 + 1.5 J2)
    assert abs(-g[0] - MU / R**2 * (1 + 1.5 * J2)) < 1e-12
    gp = gravity_j2(np.array([0.0, 0.0, R]))
    assert abs(-gp[2] - MU / R**2 * (1 - 3 * J2)) < 1e-12
