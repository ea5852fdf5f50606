"""Frames against scipy Rotation and closed forms (method.md §1)."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from instar_dask.constants import MARS_OMEGA_RAD_S, MARS_R_EQ_M
from instar_dask.core import frames

vec = st.lists(st.floats(-4e6, 4e6), min_size=3, max_size=3).map(np.array)


@settings(max_examples=100, deadline=None)
@given(vec, st.floats(-100, 2000))
def test_m_to_mcmf_is_frame_rotation_about_z(r, t):
    expected = Rotation.from_euler("z", MARS_OMEGA_RAD_S * t).as_matrix().T @ r
    np.testing.assert_allclose(frames.m_to_mcmf(r, t), expected, atol=1e-6)
    np.testing.assert_allclose(frames.mcmf_to_m(frames.m_to_mcmf(r, t), t), r, atol=1e-6)


def test_mcmf_equals_m_at_t0():
    r = np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(frames.m_to_mcmf(r, 0.0), r)


@settings(max_examples=100, deadline=None)
@given(vec, st.lists(st.floats(-6e3, 6e3), min_size=3, max_size=3).map(np.array), st.floats(0, 1000))
def test_planet_relative_velocity(r, v, t):
    om = np.array([0, 0, MARS_OMEGA_RAD_S])
    np.testing.assert_allclose(frames.v_rel_M(r, v), v - np.cross(om, r), atol=1e-9)
    # MCMF velocity is the time derivative of the MCMF position (4.28)
    h = 1e-3
    d = (frames.m_to_mcmf(r + v * h, t + h) - frames.m_to_mcmf(r - v * h, t - h)) / (2 * h)
    np.testing.assert_allclose(frames.v_rel_mcmf(r, v, t), d, rtol=1e-6, atol=1e-4)


@settings(max_examples=200, deadline=None)
@given(st.floats(-1.5, 1.5), st.floats(-3.14, 3.14), st.floats(3.3e6, 3.5e6))
def test_areocentric_round_trip(lat, lon, radius):
    x = frames.areocentric_to_cartesian(lat, lon, radius)
    la, lo, ra = frames.cartesian_to_areocentric(x)
    assert abs(la - lat) < 1e-12 and abs(lo - lon) < 1e-12 and abs(ra - radius) < 1e-6


def test_longitude_in_M_subtracts_rotation_and_wraps():
    t = 1000.0
    r_F = frames.areocentric_to_cartesian(0.1, math.radians(179.9), 3.4e6)
    r_M = frames.mcmf_to_m(r_F, t)
    lat, lon, rad = frames.areocentric_M(r_M, t)
    assert abs(lon - math.radians(179.9)) < 1e-12
    assert -math.pi < frames.wrap_pi(math.pi) <= math.pi and frames.wrap_pi(math.pi) == math.pi
    assert abs(frames.wrap_pi(-math.pi) - math.pi) < 1e-15


def test_altitude():
    assert frames.altitude(np.array([0.0, 0.0, MARS_R_EQ_M + 125e3])) == 125e3


def test_ds_to_body_is_minus_90_about_y():
    C = frames.ds_to_body_dcm()
    np.testing.assert_allclose(C, Rotation.from_euler("y", -math.pi / 2).as_matrix().T, atol=1e-15)
    np.testing.assert_allclose(C @ np.array([0, 0, 1.0]), [1, 0, 0])  # +z_DS (nose) -> +x_b


@settings(max_examples=200, deadline=None)
@given(st.floats(-1.5, 1.5), st.floats(-1.4, 1.4), st.floats(10, 7000))
def test_wind_angles_invert_the_definition(alpha, beta, V):
    # [u, v, w] = V [cos a cos b, sin b, sin a cos b] has alpha = atan2(w,u), beta = asin(v/V)
    vb = V * np.array([math.cos(alpha) * math.cos(beta), math.sin(beta), math.sin(alpha) * math.cos(beta)])
    a, b, at = frames.wind_angles(vb)
    assert abs(a - alpha) < 1e-12 and abs(b - beta) < 1e-12
    # alpha_T is the angle between the velocity and the body x axis
    assert abs(at - math.acos(vb[0] / V)) < 1e-7
