"""Truth equations of motion of the synthetic flight and their fixed-step RK4 integrator.

Translational dynamics in M with J2 gravity, the truth atmosphere, the truth (deviated)
Newtonian aerodynamics of the 70 deg sphere-cone about the kinematic attitude of
:mod:`~instar_dask.synth.attitude`, the parachute (smooth inflation), the mass schedule with
smooth jettisons, and the descent-stage drag after backshell separation. Powered descent is
kinematic (:func:`powered_descent`). Everything is C1 or smoother in time, so the sensed
acceleration has no step.

Vehicle parameters are one float64 vector (indices ``V_*``); the aerodynamic and atmosphere
tables are uniform-grid Hermite tables.
"""

import math

import numpy as np

from instar_dask.constants import MARS_OMEGA_RAD_S, MARS_R_SPECIFIC_J_KG_K
from instar_dask.core.frames import wind_angles
from instar_dask.core.gravity import j2_components
from instar_dask.core.lowlevel import njit
from instar_dask.core.rotations import matmul3, matvec3, quat_to_dcm, tmatvec3, vector3
from instar_dask.synth.atmosphere import _hermite, atmosphere_at
from instar_dask.synth.attitude import C_B_DS, attitude, smoothstep

OMEGA = MARS_OMEGA_RAD_S

V_SREF = 0  # reference area [m2]
V_GAMMA = 1
V_M0, V_M1 = 2, 3  # mass at/before t_ei, and at t_sufr before the jettison [kg]
V_T_EI, V_T_SUFR = 4, 5
V_DM_SUFR = 6  # entry balance masses [kg]
V_T_HS, V_DM_HS = 7, 8  # heat-shield separation time [s], mass [kg]
V_T_BS, V_M_DS = 9, 10  # backshell separation time [s], descent stage + rover mass [kg]
V_T_CHUTE, V_CDA_CHUTE, V_TAU_CHUTE = 11, 12, 13  # deploy [s], C_D A [m2], inflation [s]
V_TAU_SEP = 14  # jettison / separation ramp duration [s]
V_KAPPA_DS = 15  # aero scale of the descent stage alone (vs the capsule)
V_DCA_HYP, V_DCA_SUP = 16, 17  # truth C_A deviation above Mach 10 / below Mach 5 (relative)
V_ALPHA0, V_DALPHA = 18, 19  # alpha_T table grid [rad]
V_MACH0, V_DMACH = 20, 21  # Mach table grid
V_SIZE = 22

# diagnostics layout (evaluate)
D_ACC = 0  # 3 inertial acceleration, M
D_SF = 3  # 3 specific force (non-gravitational), M
D_VREL = 6  # 3
D_RHO, D_P, D_T, D_MACH, D_QBAR, D_CA, D_MASS, D_ALPHA, D_BETA, D_ALPHAT = 9, 10, 11, 12, 13, 14, 15, 16, 17, 18
D_Q = 19  # 4 attitude quaternion M -> DS
D_SIZE = 23


@njit
def mass_at(t, vp):
    """Truth mass [kg]: linear RCS use from entry to SUFR, smooth jettisons (ramp tau_sep)."""
    tau = vp[V_TAU_SEP]
    u = (t - vp[V_T_EI]) / (vp[V_T_SUFR] - vp[V_T_EI])
    u = min(1.0, max(0.0, u))
    m = vp[V_M0] + (vp[V_M1] - vp[V_M0]) * u
    m -= vp[V_DM_SUFR] * smoothstep((t - vp[V_T_SUFR]) / tau)
    m -= vp[V_DM_HS] * smoothstep((t - vp[V_T_HS]) / tau)
    m_before_bs = vp[V_M1] - vp[V_DM_SUFR] - vp[V_DM_HS]
    m += (vp[V_M_DS] - m_before_bs) * smoothstep((t - vp[V_T_BS]) / tau)
    return m


@njit
def ca_deviation(mach, vp):
    """Truth / model C_A - 1: +dCA_hyp above Mach 10, dCA_sup below Mach 5, smooth between."""
    return vp[V_DCA_SUP] + (vp[V_DCA_HYP] - vp[V_DCA_SUP]) * smoothstep((mach - 5.0) / 5.0)


@njit
def aero_coefficients(mach, alpha_t, vp, atab, mtab):
    """Truth (C_A, C_NT) at (Mach, alpha_T): Newtonian integrals x Cp_max + base, x deviation."""
    xa = (alpha_t - vp[V_ALPHA0]) / vp[V_DALPHA]
    ia = min(max(int(xa), 0), atab.shape[0] - 2)
    sa = xa - ia
    IA = _hermite(atab[ia, 0], atab[ia, 1], atab[ia + 1, 0], atab[ia + 1, 1], sa, vp[V_DALPHA])
    IN = _hermite(atab[ia, 2], atab[ia, 3], atab[ia + 1, 2], atab[ia + 1, 3], sa, vp[V_DALPHA])
    xm = (mach - vp[V_MACH0]) / vp[V_DMACH]
    im = min(max(int(xm), 0), mtab.shape[0] - 2)
    sm = min(max(xm - im, 0.0), 1.0)
    cpm = _hermite(mtab[im, 0], mtab[im, 1], mtab[im + 1, 0], mtab[im + 1, 1], sm, vp[V_DMACH])
    base = _hermite(mtab[im, 2], mtab[im, 3], mtab[im + 1, 2], mtab[im + 1, 3], sm, vp[V_DMACH])
    ca = (cpm * IA + base) * (1.0 + ca_deviation(mach, vp))
    return ca, cpm * IN


@njit
def evaluate(t, r, v, vp, gp, atab, mtab, aparams, atable):
    """All truth quantities at (t, r, v): acceleration, specific force, atmosphere, aero (D_*)."""
    out = np.zeros(D_SIZE)
    gx, gy, gz = j2_components(r[0], r[1], r[2])
    q = attitude(t, r, v, gp)
    out[D_Q:D_Q + 4] = q
    vrel = vector3(v[0] + OMEGA * r[1], v[1] - OMEGA * r[0], v[2])
    out[D_VREL:D_VREL + 3] = vrel
    rn = math.sqrt(r[0] ** 2 + r[1] ** 2 + r[2] ** 2)
    rho, P, T = atmosphere_at(rn, aparams, atable)
    V = math.sqrt(vrel[0] ** 2 + vrel[1] ** 2 + vrel[2] ** 2)
    mach = V / math.sqrt(vp[V_GAMMA] * MARS_R_SPECIFIC_J_KG_K * T)
    qbar = 0.5 * rho * V * V
    m = mass_at(t, vp)
    A_ds = quat_to_dcm(q)
    C_bM = matmul3(C_B_DS, A_ds)
    vb = matvec3(C_bM, vrel)
    alpha, beta, alpha_t = wind_angles(vb)
    ca, cnt = aero_coefficients(mach, alpha_t, vp, atab, mtab)
    # normal force along the crossflow direction (c_y, c_z) of the body velocity
    cross = math.sqrt(vb[1] ** 2 + vb[2] ** 2)
    cy_dir = vb[1] / cross if cross > 0.0 else 0.0
    cz_dir = vb[2] / cross if cross > 0.0 else 0.0
    kappa = 1.0 + (vp[V_KAPPA_DS] - 1.0) * smoothstep((t - vp[V_T_BS]) / vp[V_TAU_SEP])
    qs = qbar * vp[V_SREF] * kappa
    fb = vector3(-ca * qs, cnt * cy_dir * qs, cnt * cz_dir * qs)
    f = tmatvec3(C_bM, fb)
    # parachute drag along -V_rel, inflating over tau_chute, released at backshell separation
    chute = smoothstep((t - vp[V_T_CHUTE]) / vp[V_TAU_CHUTE]) * (1.0 - smoothstep((t - vp[V_T_BS]) / vp[V_TAU_SEP]))
    if chute > 0.0 and V > 0.0:
        d = qbar * vp[V_CDA_CHUTE] * chute / V
        for i in range(3):
            f[i] = f[i] - d * vrel[i]
    for i in range(3):
        f[i] = f[i] / m
    out[D_SF:D_SF + 3] = f
    out[D_ACC] = f[0] + gx
    out[D_ACC + 1] = f[1] + gy
    out[D_ACC + 2] = f[2] + gz
    out[D_RHO] = rho
    out[D_P] = P
    out[D_T] = T
    out[D_MACH] = mach
    out[D_QBAR] = qbar
    out[D_CA] = ca * kappa
    out[D_MASS] = m
    out[D_ALPHA] = alpha
    out[D_BETA] = beta
    out[D_ALPHAT] = alpha_t
    return out


@njit
def _deriv(t, y, vp, gp, atab, mtab, aparams, atable):
    d = evaluate(t, y[0:3], y[3:6], vp, gp, atab, mtab, aparams, atable)
    dy = np.empty(6)
    dy[0:3] = y[3:6]
    dy[3:6] = d[D_ACC:D_ACC + 3]
    return dy, d


@njit
def integrate(y0, t0, h, n_steps, vp, gp, atab, mtab, aparams, atable, record):
    """Classical RK4 with fixed step h from t0; returns states (n+1, 6) and specific force (n+1, 3).

    With ``record`` false only the final state is kept (shooting); arrays then have one row.
    """
    n_rec = n_steps + 1 if record else 1
    Y = np.empty((n_rec, 6))
    F = np.empty((n_rec, 3))
    y = y0.copy()
    ys = np.empty(6)  # the stage states y + c h k
    t = t0
    for k in range(n_steps):
        k1, d = _deriv(t, y, vp, gp, atab, mtab, aparams, atable)
        if record:
            Y[k] = y
            F[k] = d[D_SF:D_SF + 3]
        for i in range(6):
            ys[i] = y[i] + 0.5 * h * k1[i]
        k2, _ = _deriv(t + 0.5 * h, ys, vp, gp, atab, mtab, aparams, atable)
        for i in range(6):
            ys[i] = y[i] + 0.5 * h * k2[i]
        k3, _ = _deriv(t + 0.5 * h, ys, vp, gp, atab, mtab, aparams, atable)
        for i in range(6):
            ys[i] = y[i] + h * k3[i]
        k4, _ = _deriv(t + h, ys, vp, gp, atab, mtab, aparams, atable)
        for i in range(6):
            y[i] = y[i] + (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        t = t0 + (k + 1) * h
    _, d = _deriv(t, y, vp, gp, atab, mtab, aparams, atable)
    Y[n_rec - 1] = y
    F[n_rec - 1] = d[D_SF:D_SF + 3]
    return Y, F


@njit
def evaluate_many(ts, Y, vp, gp, atab, mtab, aparams, atable):
    """:func:`evaluate` at many (t, state) rows -> (n, D_SIZE)."""
    out = np.empty((ts.shape[0], D_SIZE))
    for i in range(ts.shape[0]):
        out[i] = evaluate(ts[i], Y[i, 0:3], Y[i, 3:6], vp, gp, atab, mtab, aparams, atable)
    return out


# --- powered descent (kinematic) -------------------------------------------------------------

def _quintic(p0, v0, a0, p1, v1, a1, T):
    """Coefficients c (6, 3) of p(s) = sum c_k s^k matching position/velocity/acceleration."""
    c0, c1, c2 = p0, v0, a0 / 2.0
    M = np.array([[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]])
    rhs = np.stack([p1 - (c0 + c1 * T + c2 * T**2), v1 - (c1 + 2 * c2 * T), a1 - 2 * c2])
    c345 = np.linalg.solve(M, rhs)
    return np.vstack([c0, c1, c2, c345])


def mcmf_dcm(t):
    """R3(Omega t) (n, 3, 3) for an array of times."""
    th = OMEGA * np.asarray(t)
    c, s = np.cos(th), np.sin(th)
    z, o = np.zeros_like(th), np.ones_like(th)
    return np.stack([np.stack([c, s, z], -1), np.stack([-s, c, z], -1), np.stack([z, z, o], -1)], -2)


def _eval_quintic(c, s):
    pos = sum(c[k] * s**k for k in range(6))
    vel = sum(k * c[k] * s ** (k - 1) for k in range(1, 6))
    acc = sum(k * (k - 1) * c[k] * s ** (k - 2) for k in range(2, 6))
    return pos, vel, acc


def powered_descent(t, t_pd, r_pd, v_pd, a_pd, t_cr, t_td, r_site, v_descent, *,
                    brake_height_m=60.0, brake_speed_m_s=2.0):
    """Inertial (r, v, a) in M (n, 3 each) of the kinematic powered descent.

    In MCMF: a braking quintic from the dynamic state at t_pd (position, planet-relative
    velocity and acceleration matched, so the sensed acceleration is continuous) to rest over
    the site but ``brake_height_m`` above it, sinking at ``brake_speed_m_s``; its duration is
    the constant-deceleration estimate 2 dz / (v0 + v1). A second quintic then descends to
    ``v_descent (t_td - t_cr)`` above the site at t_cr moving down at ``v_descent``; then
    constant-rate descent to r_site at t_td (touchdown).
    """
    t = np.asarray(t, dtype=float)
    om = np.array([0.0, 0.0, OMEGA])
    R0 = mcmf_dcm(t_pd)
    pF = R0 @ r_pd
    vF = R0 @ (v_pd - np.cross(om, r_pd))
    aF = R0 @ a_pd - 2 * np.cross(om, vF) - np.cross(om, np.cross(om, pF))
    up = r_site / np.linalg.norm(r_site)
    z0 = float((pF - r_site) @ up)
    sink0 = max(float(-(vF @ up)), 1.0)
    t_b = t_pd + float(np.clip(2.0 * (z0 - brake_height_m) / (sink0 + brake_speed_m_s), 5.0, 0.8 * (t_cr - t_pd)))
    p_b, v_b = r_site + brake_height_m * up, -brake_speed_m_s * up
    p_c = r_site + v_descent * (t_td - t_cr) * up
    c1 = _quintic(pF, vF, aF, p_b, v_b, np.zeros(3), t_b - t_pd)
    c2 = _quintic(p_b, v_b, np.zeros(3), p_c, -v_descent * up, np.zeros(3), t_cr - t_b)
    s1 = np.clip(t - t_pd, 0.0, t_b - t_pd)[:, None]
    s2 = np.clip(t - t_b, 0.0, t_cr - t_b)[:, None]
    pos1, vel1, acc1 = _eval_quintic(c1, s1)
    pos2, vel2, acc2 = _eval_quintic(c2, s2)
    seg2 = (t > t_b)[:, None]
    pos, vel, acc = np.where(seg2, pos2, pos1), np.where(seg2, vel2, vel1), np.where(seg2, acc2, acc1)
    late = (t > t_cr)[:, None]
    pos = np.where(late, r_site + v_descent * (t_td - t)[:, None] * up, pos)
    vel = np.where(late, -v_descent * up, vel)
    acc = np.where(late, 0.0, acc)
    # rotating -> inertial
    Rt = np.transpose(mcmf_dcm(t), (0, 2, 1))
    r_M = np.einsum("nij,nj->ni", Rt, pos)
    v_M = np.einsum("nij,nj->ni", Rt, vel + np.cross(om, pos))
    a_M = np.einsum("nij,nj->ni", Rt, acc + 2 * np.cross(om, vel) + np.cross(om, np.cross(om, pos)))
    return r_M, v_M, a_M
