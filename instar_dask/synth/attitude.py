"""Kinematic attitude and bank-angle guidance of the synthetic flight.

The vehicle (descent-stage, DS) attitude is a smooth function of time and the translational
state: during entry it is the trim attitude about the planet-relative velocity,

    C_b/M = R1(osc) R2(osc) R3(osc) . R2(alpha) R3(-beta) . R1(sigma) C_w0/M,    C_DS/M = C_b/DS^T C_b/M

with the wind frame w0 = [V_rel, lift-up x V_rel ..] (x along V_rel, z opposite the lift-up
direction), bank sigma(t) and angle of attack alpha(t) from smooth (quintic smoothstep)
schedules, and small attitude oscillations. Before entry the attitude slews from the initial
(Table 4.1 + draw) attitude to the entry attitude; after backshell separation it slews to a
nadir-pointing attitude (+z_DS down) for powered descent. Every blend is C2.

Parameters are packed in one float64 vector (indices ``G_*``) so the numba kernels can take it.
"""

import math

import numpy as np

from instar_dask.constants import MARS_OMEGA_RAD_S
from instar_dask.core.lowlevel import njit
from instar_dask.core.rotations import dcm_to_quat, matmul3, matrix3, quat_to_dcm, r1, r2, vector3

OMEGA = MARS_OMEGA_RAD_S

# guidance-parameter vector layout
G_QINIT = 0  # 4: initial attitude quaternion M -> DS
G_SLEW0, G_SLEW1 = 4, 5  # coast slew window [s]
G_ALPHA = 6  # trim angle of attack [rad]
G_SIG_PRE = 7  # bank before guidance start [rad]
G_SIG_RC = 8  # range-control bank magnitude [rad] (shooting parameter)
G_SIG_HA = 9  # heading-alignment bank [rad] (shooting parameter)
G_T_GUID = 10  # guidance start [s]
G_T_REV = 11  # 3: bank reversal times [s]
G_T_HA = 14  # heading alignment [s]
G_T_SUFR = 15  # straighten up and fly right [s]
G_T_CHUTE = 16  # parachute deploy [s]
G_T_BS = 17  # backshell separation [s]
G_TAU_REV = 18  # bank transition duration [s]
G_TAU_SUFR = 19  # SUFR duration [s]
G_TAU_NADIR = 20  # slew to nadir duration [s]
G_OSC_AMP = 21  # 3: entry oscillation amplitudes (roll, pitch, yaw) [rad]
G_OSC_FREQ = 24  # 3: entry oscillation frequencies [Hz]
G_PEND_AMP = 27  # 2: pendulum amplitudes (pitch, yaw) [rad]
G_PEND_FREQ = 29  # 2: pendulum frequencies [Hz]
G_T_OSC = 31  # oscillation onset [s]
G_LIFT_SIGN = 32  # +1 or -1: which side of the wind frame the lift is on at sigma = 0
G_NADIR_AZ = 33  # azimuth of +x_DS (from north toward east) in the nadir attitude [rad]
G_SIZE = 34


@njit(inline="always")
def smoothstep(x):
    """Quintic smoothstep: 0 for x <= 0, 1 for x >= 1, C2 in between."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x * x * x * (10.0 - 15.0 * x + 6.0 * x * x)


@njit
def bank_angle(t, g):
    """Bank angle sigma(t) [rad]: pre-guidance, range control with three reversals, heading
    alignment, and zero after SUFR; every change a smoothstep of duration tau_rev."""
    tau = g[G_TAU_REV]
    s_rc = g[G_SIG_RC]
    sig = g[G_SIG_PRE]
    sig += (s_rc - g[G_SIG_PRE]) * smoothstep((t - g[G_T_GUID]) / tau)
    sign = 1.0
    for j in range(3):
        sig += -2.0 * sign * s_rc * smoothstep((t - g[G_T_REV + j]) / tau)
        sign = -sign
    # after three reversals the bank is -s_rc; heading alignment takes it to sig_ha
    sig += (g[G_SIG_HA] + s_rc) * smoothstep((t - g[G_T_HA]) / tau)
    sig += -g[G_SIG_HA] * smoothstep((t - g[G_T_SUFR]) / g[G_TAU_SUFR])
    return sig


@njit
def angle_of_attack(t, g):
    """Trim angle of attack alpha(t) [rad], straightened to zero at SUFR."""
    return g[G_ALPHA] * (1.0 - smoothstep((t - g[G_T_SUFR]) / g[G_TAU_SUFR]))


@njit
def _small_rotation(d1, d2, d3):
    """R1(d1) R2(d2) R3(d3) (3x3)."""
    c1, s1 = math.cos(d1), math.sin(d1)
    c2, s2 = math.cos(d2), math.sin(d2)
    c3, s3 = math.cos(d3), math.sin(d3)
    R = np.empty((3, 3))
    R[0, 0] = c2 * c3
    R[0, 1] = c2 * s3
    R[0, 2] = -s2
    R[1, 0] = s1 * s2 * c3 - c1 * s3
    R[1, 1] = s1 * s2 * s3 + c1 * c3
    R[1, 2] = s1 * c2
    R[2, 0] = c1 * s2 * c3 + s1 * s3
    R[2, 1] = c1 * s2 * s3 - s1 * c3
    R[2, 2] = c1 * c2
    return R


@njit
def oscillation(t, g):
    """Small attitude oscillation angles (roll, pitch, yaw) [rad]: entry oscillations from the
    onset time, replaced by a parachute pendulum after deploy, faded out for powered descent."""
    on = smoothstep((t - g[G_T_OSC]) / 20.0)
    chute = smoothstep((t - g[G_T_CHUTE]) / 2.0)
    off = 1.0 - smoothstep((t - g[G_T_BS]) / g[G_TAU_NADIR])
    tw = 2.0 * math.pi * t
    d = np.empty(3)
    for k in range(3):
        d[k] = on * (1.0 - chute) * g[G_OSC_AMP + k] * math.sin(tw * g[G_OSC_FREQ + k] + 0.7 * k)
    d[1] += chute * off * g[G_PEND_AMP] * math.sin(tw * g[G_PEND_FREQ])
    d[2] += chute * off * g[G_PEND_AMP + 1] * math.sin(tw * g[G_PEND_FREQ + 1] + 1.3)
    return d


@njit
def wind_frame(r, v_rel, lift_sign):
    """C_w0/M (3x3): rows x_w = V_rel/|V_rel|, y_w, z_w = -lift_sign * (lift-up direction)."""
    V = math.sqrt(v_rel[0] ** 2 + v_rel[1] ** 2 + v_rel[2] ** 2)
    x0, x1, x2 = v_rel[0] / V, v_rel[1] / V, v_rel[2] / V
    rn = math.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2)
    u0, u1, u2 = r[0] / rn, r[1] / rn, r[2] / rn
    d = u0 * x0 + u1 * x1 + u2 * x2
    u0, u1, u2 = u0 - d * x0, u1 - d * x1, u2 - d * x2
    n = math.sqrt(u0 ** 2 + u1 ** 2 + u2 ** 2)
    u0, u1, u2 = u0 / n, u1 / n, u2 / n
    z0, z1, z2 = -lift_sign * u0, -lift_sign * u1, -lift_sign * u2
    return matrix3(x0, x1, x2, z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0, z0, z1, z2)


C_B_DS = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
C_DS_B = np.ascontiguousarray(C_B_DS.T)


@njit
def nadir_attitude(r, azimuth):
    """C_DS/M (3x3) with +z_DS toward the planet centre and +x_DS horizontal at ``azimuth``
    (from local north toward east)."""
    rn = math.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2)
    z0, z1, z2 = -r[0] / rn, -r[1] / rn, -r[2] / rn
    n0, n1, n2 = 0.0 + z2 * z0, 0.0 + z2 * z1, 1.0 + z2 * z2  # spin axis minus its radial part (z = -up)
    nn = math.sqrt(n0 ** 2 + n1 ** 2 + n2 ** 2)
    n0, n1, n2 = n0 / nn, n1 / nn, n2 / nn
    e0, e1, e2 = n1 * z2 - n2 * z1, n2 * z0 - n0 * z2, n0 * z1 - n1 * z0  # north x down = east
    ca, sa = math.cos(azimuth), math.sin(azimuth)
    x0, x1, x2 = ca * n0 + sa * e0, ca * n1 + sa * e1, ca * n2 + sa * e2
    return matrix3(x0, x1, x2, z1 * x2 - z2 * x1, z2 * x0 - z0 * x2, z0 * x1 - z1 * x0, z0, z1, z2)


def azimuth_of(C_DS_M, r):
    """Azimuth [rad] of the horizontal projection of +x_DS at position r (numpy helper)."""
    up = r / np.linalg.norm(r)
    north = np.array([0.0, 0.0, 1.0]) - up[2] * up
    north /= np.linalg.norm(north)
    east = np.cross(north, -up)
    x = C_DS_M[0] - (C_DS_M[0] @ up) * up
    return math.atan2(x @ east, x @ north)


@njit
def slerp(q0, q1, s):
    """Spherical interpolation between unit quaternions (shorter arc), s in [0, 1]."""
    d = q0[0] * q1[0] + q0[1] * q1[1] + q0[2] * q1[2] + q0[3] * q1[3]
    qb = q1.copy()
    if d < 0.0:
        d = -d
        for i in range(4):
            qb[i] = -qb[i]
    if s <= 0.0:
        return q0.copy()
    if s >= 1.0:
        return qb
    out = np.empty(4)
    if d > 0.9999999999:
        for i in range(4):
            out[i] = (1.0 - s) * q0[i] + s * qb[i]
    else:
        th = math.acos(d)
        a, b, c = math.sin((1.0 - s) * th), math.sin(s * th), math.sin(th)
        for i in range(4):
            out[i] = (a * q0[i] + b * qb[i]) / c
    n = math.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2 + out[3] ** 2)
    for i in range(4):
        out[i] = out[i] / n
    return out


@njit
def guidance_dcm(t, r, v, g):
    """C_DS/M (3x3) of the entry trim attitude at time t for state (r, v) in M."""
    v_rel = vector3(v[0] + OMEGA * r[1], v[1] - OMEGA * r[0], v[2])
    Cw = matmul3(r1(bank_angle(t, g)), wind_frame(r, v_rel, g[G_LIFT_SIGN]))
    Cb = matmul3(r2(angle_of_attack(t, g)), Cw)  # C_b/w = R2(alpha) (no sideslip)
    d = oscillation(t, g)
    Cb = matmul3(_small_rotation(d[0], d[1], d[2]), Cb)
    return matmul3(C_DS_B, Cb)


@njit
def attitude(t, r, v, g):
    """Truth quaternion M -> DS (4,), scalar last, at time t for state (r, v)."""
    if t > g[G_T_BS]:
        s = smoothstep((t - g[G_T_BS]) / g[G_TAU_NADIR])
        q_n = dcm_to_quat(nadir_attitude(r, g[G_NADIR_AZ]))
        if s >= 1.0:
            return q_n
        return slerp(dcm_to_quat(guidance_dcm(t, r, v, g)), q_n, s)
    q_g = dcm_to_quat(guidance_dcm(t, r, v, g))
    if t < g[G_SLEW1]:
        s = smoothstep((t - g[G_SLEW0]) / (g[G_SLEW1] - g[G_SLEW0]))
        return slerp(g[G_QINIT:G_QINIT + 4], q_g, s)
    return q_g


def attitude_dcm(t, r, v, g):
    """A(q) (3x3) of :func:`attitude` (numpy convenience)."""
    return quat_to_dcm(attitude(t, np.asarray(r, float), np.asarray(v, float), g))
