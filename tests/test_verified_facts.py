"""The two verified facts of method.md §1, with scipy solve_ivp as the integrator."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from instar_dask.constants import MARS_R_EQ_M
from instar_dask.core import frames, rotations
from instar_dask.core.gravity import gravity_j2


@pytest.fixture(scope="module")
def entry_interface(msl):
    st = msl.initial_state
    y0 = np.concatenate([st.position_M, st.velocity_M])

    def rhs(t, y):
        return np.concatenate([y[3:], gravity_j2(y[:3])])

    def h125(t, y):
        return np.linalg.norm(y[:3]) - MARS_R_EQ_M - 125e3

    h125.terminal, h125.direction = True, -1
    sol = solve_ivp(rhs, (st.epoch_s, 2000.0), y0, method="DOP853", rtol=1e-12, atol=1e-6, events=h125)
    t = float(sol.t_events[0][0])
    return t, sol.y_events[0][0], st


def test_entry_interface_time_speed_and_flight_path_angle(entry_interface):
    t, y, _ = entry_interface
    r, v = y[:3], y[3:]
    vr = frames.v_rel_M(r, v)
    assert abs(t - 540.6) <= 0.2
    assert abs(np.linalg.norm(vr) - 5840.0) <= 10.0
    assert abs(math.degrees(frames.flight_path_angle(r, vr)) + 16.1) <= 0.1


def test_entry_interface_position(entry_interface):
    t, y, _ = entry_interface
    lat, lon, _ = frames.areocentric_M(y[:3], t)
    assert abs(math.degrees(lon) - 126.8) <= 0.1
    assert abs(math.degrees(lat) + 3.9) <= 0.1


def test_table_4_1_euler_angles_are_the_ds_attitude(entry_interface):
    """C_DS/M = R1(theta_X) R2(theta_Y) R3(theta_Z) puts +z_DS about 21 deg from V_rel at EI."""
    t, y, st = entry_interface
    A = rotations.euler321_to_dcm(*st.euler_321)  # M -> DS, inertially fixed without rates
    nose_M = A.T @ np.array([0.0, 0.0, 1.0])
    vr = frames.v_rel_M(y[:3], y[3:])
    angle = math.degrees(math.acos(np.dot(nose_M, vr) / np.linalg.norm(vr)))
    assert abs(angle - 21.0) <= 1.0
