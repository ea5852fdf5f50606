"""The synthetic MSL-like flight (spec/synthetic_flight.md): truth trajectory, sensors, file.

``generate(settings)`` returns the flight DataTree (schema of :mod:`instar_dask.inputs.schema`, truth
in its own group); ``instar-dask synth`` writes it. Deterministic for a given seed: every
random draw comes from its own ``SeedSequence(seed, spawn_key=(stream,))``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares, root

from instar_dask import __version__
from instar_dask.aero import newtonian as aero_model
from instar_dask.constants import MARS_GAMMA, MARS_GM_M3_S2, MARS_R_EQ_M
from instar_dask.core.frames import areocentric_to_cartesian, cartesian_to_areocentric, m_to_mcmf
from instar_dask.core.gravity import gravity_j2
from instar_dask.core.lowlevel import njit
from instar_dask.core.rotations import euler321_to_quat, quat_to_dcm
from instar_dask.inputs.msl import (
    ANGLE_RANDOM_WALK_DEG_SQRT_H,
    VELOCITY_RANDOM_WALK_M_S_SQRT_H,
    ImuNoiseLaw,
    MslData,
    load_msl,
)
from instar_dask.progress import Progress
from instar_dask.synth import attitude as att
from instar_dask.synth import dynamics as dyn
from instar_dask.synth.atmosphere import build_truth_atmosphere
from instar_dask.synth.attitude import smoothstep
from instar_dask.synth.sensors import corrupt, integrating_sensor, transducer

DEG = math.pi / 180.0
IMU_DT = 0.005
STREAMS = ("initial_state", "imu_errors", "accel_noise", "gyro_noise", "meads_tags",
           "meads_errors", "meads_noise", "landing_site", "p0")


@dataclass(frozen=True)
class SynthSettings:
    """Every knob of the synthetic flight (defaults: the spec's MSL-like flight)."""

    seed: int = 1
    disperse_initial_state: bool = True  # truth = published + one Table 4.2 draw
    imu_errors: bool = True  # 15 parameters drawn from Table 2.3
    imu_readout_noise: bool = True
    imu_random_walk: bool = True
    quantisation: bool = True
    meads_errors: bool = True  # transducer bias / scale / nonlinearity
    meads_noise: bool = True
    meads_time_jitter: bool = True
    landing_site_error: bool = True
    p0_error: bool = True
    truth_step_s: float = 0.005 / 6  # fixed RK4 step of the truth: IMU step / 6 (even, for Simpson)
    angle_random_walk_deg_sqrt_h: float = ANGLE_RANDOM_WALK_DEG_SQRT_H
    velocity_random_walk_m_s_sqrt_h: float = VELOCITY_RANDOM_WALK_M_S_SQRT_H
    meads_noise_pa: float = 3.0
    transducer_sigma: tuple[float, float, float] = (5.0, 0.002, 1e-8)  # a [Pa], b [-], c [1/Pa]
    landing_error_sigma_m: float = 20.0  # per axis, MCMF
    landing_error_radius_m: float = 0.0  # > 0: the site error is uniform in a sphere of this radius instead
    ca_deviation_hypersonic: float = 0.02
    ca_deviation_supersonic: float = -0.04
    cp_deviation_hypersonic: float = 0.005
    cp_deviation_supersonic: float = -0.005
    trim_alpha_deg: float = -16.0
    pre_guidance_bank_deg: float = 45.0
    chute_diameter_m: float = 21.5
    chute_cd: float = 0.65
    descent_rate_m_s: float = 0.75
    meads_start_s: float = 540.0
    p0_time_s: float = 540.0
    shoot: bool = True  # solve bank profile + trim so touchdown lands on the measured site
    backshell_height_m: float = 600.0  # height above the site at backshell separation (shooting target)

    def __post_init__(self):
        from instar_dask.errors import ConfigError

        per = IMU_DT / self.truth_step_s
        if abs(per - round(per)) > 1e-9 or round(per) % 2 or round(per) < 2:
            raise ConfigError(f"truth_step_s = {self.truth_step_s!r}: the IMU step {IMU_DT} s must be an even "
                              "multiple of the truth step (interval averages use Simpson's rule); e.g. 0.005/6")

    def with_no_noise(self):
        return dataclasses.replace(self, imu_readout_noise=False, imu_random_walk=False,
                                   meads_noise=False, meads_time_jitter=False)

    def perfect(self):
        """Error-free, noise-free sensors (the truth initial state is still dispersed)."""
        return dataclasses.replace(self.with_no_noise(), imu_errors=False, quantisation=False,
                                   meads_errors=False, landing_site_error=False, p0_error=False)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    def trajectory_settings(self) -> SynthSettings:
        """These settings with every sensor-only field at its default: two settings with equal
        trajectory settings fly the same truth trajectory (only their sensors differ)."""
        defaults = {f.name: f.default for f in dataclasses.fields(SynthSettings) if f.name in SENSOR_FIELDS}
        return dataclasses.replace(self, **defaults)


# fields that only act on the sensors, not on the truth trajectory
SENSOR_FIELDS = ("imu_errors", "imu_readout_noise", "imu_random_walk", "quantisation", "meads_errors",
                 "meads_noise", "meads_time_jitter", "landing_site_error", "p0_error",
                 "angle_random_walk_deg_sqrt_h", "velocity_random_walk_m_s_sqrt_h", "meads_noise_pa",
                 "transducer_sigma", "landing_error_sigma_m", "landing_error_radius_m", "cp_deviation_hypersonic",
                 "cp_deviation_supersonic", "meads_start_s", "p0_time_s")


def _rng(seed: int, stream: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(STREAMS.index(stream),)))


def _hermite_table(x, f):
    """(n, 2) [f, df/dx] on a uniform grid (derivative by 4th-order differences)."""
    return np.stack([f, np.gradient(f, x, edge_order=2)], axis=1)


def aero_tables(gamma=MARS_GAMMA):
    """Uniform-grid Hermite tables of the Newtonian integrals and Cp_max / base for the truth."""
    alpha_t = np.linspace(0.0, 90.0 * DEG, 1801)
    m_ref = 20.0
    cpm_ref = float(aero_model.cp_max(m_ref, gamma))
    ca, cn, _ = aero_model.forebody_coefficients(np.full_like(alpha_t, m_ref), -alpha_t, np.zeros_like(alpha_t), gamma)
    atab = np.hstack([_hermite_table(alpha_t, ca / cpm_ref), _hermite_table(alpha_t, cn / cpm_ref)])
    mach = np.linspace(0.0, 60.0, 12001)
    mach_eval = np.maximum(mach, 1e-3)
    mtab = np.hstack([_hermite_table(mach, aero_model.cp_max(mach_eval, gamma)),
                      _hermite_table(mach, aero_model.base_ca_smooth(mach_eval))])
    grid = (alpha_t[0], alpha_t[1] - alpha_t[0], mach[0], mach[1] - mach[0])
    return np.ascontiguousarray(atab), np.ascontiguousarray(mtab), grid


@dataclass
class TruthModel:
    """Packed parameters of the truth dynamics (numba-ready arrays)."""

    vp: np.ndarray
    gp: np.ndarray
    atab: np.ndarray
    mtab: np.ndarray
    aparams: np.ndarray
    atable: np.ndarray
    atmosphere: object

    def args(self):
        return self.vp, self.gp, self.atab, self.mtab, self.aparams, self.atable


def truth_model(msl: MslData, s: SynthSettings, q_init: np.ndarray) -> TruthModel:
    ev = msl.timeline
    atab, mtab, (a0, da, m0, dm) = aero_tables()
    atm = build_truth_atmosphere()
    aparams, atable = atm.arrays()
    vp = np.zeros(dyn.V_SIZE)
    vp[dyn.V_SREF] = msl.vehicle.reference_area_m2
    vp[dyn.V_GAMMA] = MARS_GAMMA
    vp[dyn.V_M0], vp[dyn.V_M1] = msl.vehicle.mass_kg[0], msl.vehicle.mass_kg[1]
    vp[dyn.V_T_EI], vp[dyn.V_T_SUFR] = msl.vehicle.mass_time_s[0], msl.vehicle.mass_time_s[1]
    vp[dyn.V_DM_SUFR] = msl.vehicle.mass_kg[1] - msl.vehicle.mass_kg[2]
    vp[dyn.V_T_HS], vp[dyn.V_DM_HS] = ev["heat_shield_separation"], 385.0
    vp[dyn.V_T_BS], vp[dyn.V_M_DS] = ev["backshell_separation"], 2270.0
    vp[dyn.V_T_CHUTE] = ev["parachute_deployment"]
    vp[dyn.V_CDA_CHUTE] = s.chute_cd * math.pi * s.chute_diameter_m**2 / 4.0
    vp[dyn.V_TAU_CHUTE] = 1.0
    vp[dyn.V_TAU_SEP] = 1.0
    vp[dyn.V_KAPPA_DS] = 0.4
    vp[dyn.V_DCA_HYP], vp[dyn.V_DCA_SUP] = s.ca_deviation_hypersonic, s.ca_deviation_supersonic
    vp[dyn.V_ALPHA0], vp[dyn.V_DALPHA], vp[dyn.V_MACH0], vp[dyn.V_DMACH] = a0, da, m0, dm
    gp = np.zeros(att.G_SIZE)
    gp[att.G_QINIT:att.G_QINIT + 4] = q_init
    gp[att.G_SLEW0], gp[att.G_SLEW1] = 100.0, 400.0
    gp[att.G_ALPHA] = s.trim_alpha_deg * DEG
    gp[att.G_SIG_PRE] = s.pre_guidance_bank_deg * DEG
    gp[att.G_SIG_RC], gp[att.G_SIG_HA] = 60.0 * DEG, 20.0 * DEG
    gp[att.G_T_GUID] = ev["guidance_start"]
    gp[att.G_T_REV:att.G_T_REV + 3] = [ev["bank_reversal_1"], ev["bank_reversal_2"], ev["bank_reversal_3"]]
    gp[att.G_T_HA], gp[att.G_T_SUFR] = ev["heading_alignment"], ev["entry_ballast_jettison"]
    gp[att.G_T_CHUTE], gp[att.G_T_BS] = ev["parachute_deployment"], ev["backshell_separation"]
    gp[att.G_TAU_REV], gp[att.G_TAU_SUFR] = 10.0, 5.0
    # slew to nadir finished before powered descent: the wind frame degenerates when V_rel turns vertical
    gp[att.G_TAU_NADIR] = 0.98 * (ev["powered_descent"] - ev["backshell_separation"])
    gp[att.G_OSC_AMP:att.G_OSC_AMP + 3] = np.array([0.3, 0.6, 0.4]) * DEG
    gp[att.G_OSC_FREQ:att.G_OSC_FREQ + 3] = [0.6, 1.1, 1.7]
    gp[att.G_PEND_AMP:att.G_PEND_AMP + 2] = np.array([3.0, 2.0]) * DEG
    gp[att.G_PEND_FREQ:att.G_PEND_FREQ + 2] = [0.25, 0.21]
    gp[att.G_T_OSC] = ev["entry_interface"]  # oscillations only in the atmosphere: the coast sees slow slews only
    gp[att.G_LIFT_SIGN] = _lift_sign(vp, gp, atab, mtab, aparams, atable)
    return TruthModel(vp, gp, atab, mtab, aparams, atable, atm)


def _lift_sign(vp, gp, atab, mtab, aparams, atable):
    """+1 if, at zero bank, the trim lift points away from the planet with lift_sign = +1."""
    g = gp.copy()
    g[att.G_LIFT_SIGN] = 1.0
    g[att.G_OSC_AMP:att.G_OSC_AMP + 3] = 0.0
    r = np.array([0.0, 0.0, MARS_R_EQ_M + 50e3])
    v = np.array([5000.0, 0.0, -1000.0])
    t = 0.5 * (g[att.G_SLEW1] + g[att.G_T_GUID])
    g[att.G_SIG_PRE] = 0.0
    d = dyn.evaluate(t, r, v, vp, g, atab, mtab, aparams, atable)
    f = d[dyn.D_SF:dyn.D_SF + 3]
    vr = d[dyn.D_VREL:dyn.D_VREL + 3]
    lift = f - np.dot(f, vr) / np.dot(vr, vr) * vr
    return 1.0 if np.dot(lift, r) > 0 else -1.0


def _site_frame(site_F):
    """(up, east, north) unit vectors (3,) at an MCMF point."""
    up = site_F / np.linalg.norm(site_F)
    east = np.cross([0.0, 0.0, 1.0], up)
    east /= np.linalg.norm(east)
    return up, east, np.cross(up, east)


SHOOT_TOLERANCE_KM = 1e-4  # 0.1 m at backshell separation: the powered descent then flies to the site


def _shoot(model: TruthModel, y_start, t_from, t_bs, site_F, h, backshell_height_m, progress):
    """Range-control bank, heading-alignment bank and pre-guidance bank that bring the
    vehicle over the site, ``backshell_height_m`` above it, at backshell separation."""
    up, east, north = _site_frame(site_F)
    n = int(round((t_bs - t_from) / h))

    def residual(x):
        gp = model.gp.copy()
        gp[att.G_SIG_RC], gp[att.G_SIG_HA], gp[att.G_SIG_PRE] = x
        Y, _ = dyn.integrate(y_start, t_from, h, n, model.vp, gp, model.atab, model.mtab,
                             model.aparams, model.atable, False)
        d = m_to_mcmf(Y[-1, :3], t_bs) - site_F
        progress.advance(1.0)
        return np.array([d @ east, d @ north, d @ up - backshell_height_m]) / 1000.0

    x0 = np.array([model.gp[att.G_SIG_RC], model.gp[att.G_SIG_HA], model.gp[att.G_SIG_PRE]])
    lo, hi = np.array([10 * DEG, -100 * DEG, -90 * DEG]), np.array([130 * DEG, 100 * DEG, 90 * DEG])
    # Powell's hybrid method (MINPACK hybrd): one finite-difference Jacobian, then rank-one
    # (Broyden) updates: ~10 trajectories where the trust-region least squares flew ~40
    sol = root(residual, x0, method="hybr", options={"xtol": 1e-9, "maxfev": 40})
    x, f = sol.x, sol.fun
    if not (np.linalg.norm(f) < SHOOT_TOLERANCE_KM and np.all(x >= lo) and np.all(x <= hi)):
        sol = least_squares(residual, x0, bounds=(lo, hi), diff_step=1e-4, xtol=1e-10, ftol=1e-10, max_nfev=60)
        x, f = sol.x, sol.fun
    return x, float(np.linalg.norm(f) * 1000.0)


def _simpson_average(x, idx0, per):
    """Interval averages of node values x (n, k) centred on nodes idx0 + per*j, over +-per/2."""
    half = per // 2
    w = np.ones(per + 1)
    w[1:-1:2], w[2:-1:2] = 4.0, 2.0
    w /= w.sum()
    pad = np.concatenate([np.repeat(x[:1], half, 0), x, np.repeat(x[-1:], half, 0)])
    out = np.zeros((idx0.size, x.shape[1]))
    for j, wj in enumerate(w):
        out += wj * pad[idx0 + j]
    return out


def body_rates(q, h):
    """Body rates (n, 3) [rad/s] from a quaternion history at step h: w = 2 Xi(q)^T dq/dt."""
    q = q.copy()
    flip = np.cumsum(np.r_[0, (np.einsum("ij,ij->i", q[1:], q[:-1]) < 0)]) % 2 == 1
    q[flip] *= -1.0
    dq = np.empty_like(q)
    dq[2:-2] = (-q[4:] + 8 * q[3:-1] - 8 * q[1:-3] + q[:-4]) / (12 * h)
    dq[:2] = (q[1:3] - q[0:2]) / h
    dq[-2:] = (q[-2:] - q[-3:-1]) / h
    q1, q2, q3, q4 = q.T
    xi = np.stack([np.stack([q4, -q3, q2], -1), np.stack([q3, q4, -q1], -1),
                   np.stack([-q2, q1, q4], -1), np.stack([-q1, -q2, -q3], -1)], -2)  # (n, 4, 3)
    return 2.0 * np.einsum("nij,ni->nj", xi, dq)


@dataclass
class _Trajectory:
    """The truth trajectory of a flight, before any sensor (shared by settings whose
    ``trajectory_settings()`` are equal)."""

    imu_t: np.ndarray
    truth: dict
    f_avg: np.ndarray
    w_avg: np.ndarray
    gp: np.ndarray
    miss_bs: float


def _trajectory(s: SynthSettings, msl: MslData, bar) -> _Trajectory:
    st, ev = msl.initial_state, msl.timeline
    # --- truth initial state ----------------------------------------------------------
    x0 = st.value.copy()
    if s.disperse_initial_state:
        w, V = np.linalg.eigh(st.covariance)
        x0 = x0 + V @ (np.sqrt(np.clip(w, 0, None)) * _rng(s.seed, "initial_state").standard_normal(9))
    q_init = euler321_to_quat(*x0[6:9])
    model = truth_model(msl, s, q_init)
    h = s.truth_step_s
    t_start, t_bs = st.epoch_s, ev["backshell_separation"]
    t_pd, t_cr, t_td = ev["powered_descent"], ev["skycrane_start"], ev["touchdown"]
    site = msl.landing_site.measured_imu
    site_F = areocentric_to_cartesian(site.latitude_rad, site.east_longitude_rad, site.radius_m)
    y0 = np.concatenate([x0[:3], x0[3:6]])
    # --- shooting on the bank profile (coarse step) -----------------------------------
    bar.advance(2, "synth: shooting bank profile")
    h_s = 10 * h
    t_cache = 400.0  # far above the atmosphere: the shooting parameters act later
    Yg, _ = dyn.integrate(y0, t_start, h_s, int(round((t_cache - t_start) / h_s)), *model.args(), False)
    miss_bs = float("nan")
    if s.shoot:
        x, miss_bs = _shoot(model, Yg[-1], t_cache, t_bs, site_F, h_s, s.backshell_height_m, bar)
        model.gp[att.G_SIG_RC], model.gp[att.G_SIG_HA], model.gp[att.G_SIG_PRE] = x
    # powered-descent heading: keep the azimuth of +x_DS at backshell separation (small slew)
    Yb, _ = dyn.integrate(Yg[-1], t_cache, h_s, int(round((t_bs - t_cache) / h_s)), *model.args(), False)
    model.gp[att.G_NADIR_AZ] = att.azimuth_of(att.guidance_dcm(t_bs, Yb[-1, :3], Yb[-1, 3:], model.gp), Yb[-1, :3])
    bar.done = 60.0
    # --- truth: fine RK4 to powered descent, then the kinematic descent ---------------
    bar.advance(0, "synth: truth trajectory")
    n_dyn = int(round((t_pd - t_start) / h))
    Y, F = dyn.integrate(y0, t_start, h, n_dyn, *model.args(), True)
    t_nodes_dyn = t_start + h * np.arange(n_dyn + 1)
    d_pd = dyn.evaluate(t_pd, Y[-1, :3], Y[-1, 3:], *model.args())
    if not s.shoot:  # lands where it is (a calibration flight), not at the measured site
        site_F = _free_touchdown(t_pd, Y[-1, :3], Y[-1, 3:], t_cr, site_F)
    per = int(round(IMU_DT / h))
    n_imu = int(round((t_td - t_start) / IMU_DT)) + 1
    n_nodes = (n_imu - 1) * per + per // 2 + 1
    t_nodes = t_start + h * np.arange(n_nodes)
    t_late = t_nodes[n_dyn + 1:]
    r_l, v_l, a_l = dyn.powered_descent(t_late, t_pd, Y[-1, :3], Y[-1, 3:], d_pd[dyn.D_ACC:dyn.D_ACC + 3],
                                        t_cr, t_td, site_F, s.descent_rate_m_s)
    g_l = np.array([gravity_j2(r) for r in r_l])
    R = np.vstack([Y[:, :3], r_l])
    Vv = np.vstack([Y[:, 3:], v_l])
    Fm = np.vstack([F, a_l - g_l])
    del Y, F
    bar.advance(15, "synth: attitude and rates")
    Q = att_many(t_nodes, R, Vv, model.gp)
    A = quat_dcms(Q)
    f_v = np.einsum("nij,nj->ni", A, Fm)
    w_v = body_rates(Q, h)
    idx = per * np.arange(n_imu)
    imu_t = t_start + IMU_DT * np.arange(n_imu)
    f_avg = _simpson_average(f_v, idx, per)
    w_avg = _simpson_average(w_v, idx, per)
    # --- truth at the IMU times -------------------------------------------------------
    r_t, v_t, q_t = R[idx], Vv[idx], Q[idx]
    diag = dyn.evaluate_many(imu_t, np.hstack([r_t, v_t]), *model.args())
    truth = _truth_group(imu_t, r_t, v_t, q_t, diag, f_v[idx], x0, t_nodes_dyn[-1])
    return _Trajectory(imu_t=imu_t, truth=truth, f_avg=f_avg, w_avg=w_avg, gp=model.gp.copy(), miss_bs=miss_bs)


def generate(settings: SynthSettings = SynthSettings(), *, progress: bool | None = None, msl: MslData | None = None):
    """The synthetic flight as a schema DataTree (truth in the ``truth`` group)."""
    return generate_family([settings], progress=progress, msl=msl)[0]


def generate_family(settings_list, *, progress: bool | None = None, msl: MslData | None = None) -> list:
    """:func:`generate` for several settings, flying each distinct truth trajectory once
    (settings that differ only in sensor fields, ``SENSOR_FIELDS``, share it). Each flight is
    bit for bit the one ``generate`` returns for its settings alone."""
    msl = msl or load_msl()
    flown: dict = {}
    out = []
    for s in settings_list:
        key = s.trajectory_settings()
        if key not in flown:
            bar = Progress(100.0, "synth: truth initial state", enabled=progress)
            with bar:
                flown[key] = _trajectory(s, msl, bar)
                bar.advance(10, "synth: sensors")
                tree = _with_sensors(s, msl, flown[key])
                bar.done = 100.0
        else:
            tree = _with_sensors(s, msl, flown[key])
        out.append(tree)
    return out


def site_error(s: SynthSettings, rng: np.random.Generator) -> np.ndarray:
    """The measured site's error (3,) [m, MCMF]: N(0, sigma^2 I), or uniform in the sphere of
    ``landing_error_radius_m`` (a direction, then the radius by inverse CDF r = R u^(1/3))."""
    if s.landing_error_radius_m > 0:
        d = rng.standard_normal(3)
        return s.landing_error_radius_m * rng.random() ** (1.0 / 3.0) * d / np.linalg.norm(d)
    return s.landing_error_sigma_m * rng.standard_normal(3)


def _free_touchdown(t_pd, r_pd, v_pd, t_cr, site_F) -> np.ndarray:
    """Without shooting the vehicle lands where it is: the ground point (the site's radius)
    below its position at powered descent, moved along its horizontal planet-relative velocity
    by the braking distance (uniform deceleration over the braking time of powered_descent)."""
    om = np.array([0.0, 0.0, dyn.OMEGA])
    R0 = dyn.mcmf_dcm(t_pd)
    pF = R0 @ r_pd
    vF = R0 @ (v_pd - np.cross(om, r_pd))
    up = pF / np.linalg.norm(pF)
    z0 = float(np.linalg.norm(pF) - np.linalg.norm(site_F))
    sink0 = max(float(-(vF @ up)), 1.0)
    t_b = float(np.clip(2.0 * (z0 - 60.0) / (sink0 + 2.0), 5.0, 0.8 * (t_cr - t_pd)))
    vh = vF - (vF @ up) * up
    ground = pF + 0.5 * t_b * vh
    return ground / np.linalg.norm(ground) * np.linalg.norm(site_F)


def _with_sensors(s: SynthSettings, msl: MslData, traj: _Trajectory):
    """The flight of settings ``s`` on the truth trajectory ``traj``: IMU, MEADS, site, P0."""
    from instar_dask.inputs.flight import new_flight

    st, ev = msl.initial_state, msl.timeline
    imu_t = traj.imu_t
    truth = dict(traj.truth)
    r_t = truth["position"]
    gp = traj.gp
    # --- IMU sensor -----------------------------------------------------------------------
    imu_err = np.zeros(15)
    if s.imu_errors:
        imu_err = msl.imu_errors.sigma * _rng(s.seed, "imu_errors").standard_normal(15)
    law = ImuNoiseLaw.msl(IMU_DT, velocity_random_walk_m_s_sqrt_h=s.velocity_random_walk_m_s_sqrt_h,
                          angle_random_walk_deg_sqrt_h=s.angle_random_walk_deg_sqrt_h)
    a_meas = corrupt(traj.f_avg, imu_err[0:3], imu_err[3:6], imu_err[12:15])
    w_meas = corrupt(traj.w_avg, imu_err[6:9], imu_err[9:12], imu_err[12:15])
    a_meas = integrating_sensor(
        a_meas, IMU_DT, _rng(s.seed, "accel_noise"),
        readout_sigma=law.accel_readout_m_s if s.imu_readout_noise else 0.0,
        random_walk_sigma=law.accel_random_walk_m_s_sqrt_s if s.imu_random_walk else 0.0,
        quantum=law.accel_quantum_m_s if s.quantisation else 0.0)
    w_meas = integrating_sensor(
        w_meas, IMU_DT, _rng(s.seed, "gyro_noise"),
        readout_sigma=law.gyro_readout_rad if s.imu_readout_noise else 0.0,
        random_walk_sigma=law.gyro_random_walk_rad_sqrt_s if s.imu_random_walk else 0.0,
        quantum=law.gyro_quantum_rad if s.quantisation else 0.0)
    truth["imu_errors"] = imu_err
    # --- MEADS ----------------------------------------------------------------------
    meads = _meads(s, msl, imu_t, truth)
    truth["transducer_errors"] = meads.pop("transducer_errors")
    truth["port_cp"] = meads.pop("port_cp")
    # --- landing site, P0 -----------------------------------------------------------
    r_td_F = m_to_mcmf(r_t[-1], imu_t[-1])
    meas_F = r_td_F + (site_error(s, _rng(s.seed, "landing_site")) if s.landing_site_error else 0.0)
    lat, lon, rad = cartesian_to_areocentric(meas_F)
    p_true0 = float(np.interp(s.p0_time_s, imu_t, truth["pressure"]))
    p0 = p_true0 * (1.0 + msl.aero.p0_rel_1sigma * _rng(s.seed, "p0").standard_normal()) if s.p0_error else p_true0
    tree = new_flight(
        dict(
            imu_time=imu_t, specific_force=a_meas, body_rate=w_meas,
            imu_to_vehicle=np.eye(3), vehicle_to_body=np.array(att.C_B_DS), cm_lever_arm=np.zeros(3),
            **meads,
            apriori_epoch=np.float64(st.epoch_s), apriori_position=st.position_M,
            apriori_velocity=st.velocity_M, apriori_euler321=st.euler_321,
            apriori_covariance=st.covariance,
            mass_time=msl.vehicle.mass_time_s, mass=msl.vehicle.mass_kg,
            mass_sigma=np.float64(msl.vehicle.mass_sigma_kg),
            reference_area=np.float64(msl.vehicle.reference_area_m2),
            landing_latitude=np.float64(lat), landing_longitude=np.float64(lon),
            landing_radius=np.float64(rad), landing_uncertainty=np.float64(msl.landing_site.uncertainty_m),
            event_time=np.array(list(ev.values())),
            p0=np.float64(p0), p0_time=np.float64(s.p0_time_s), p0_sigma_rel=np.float64(msl.aero.p0_rel_1sigma),
        ),
        coords={"event": list(ev.keys())},
        attrs={
            "title": f"instar_dask synthetic MSL-like flight (seed {s.seed})",
            "source": f"instar_dask {__version__} synth generator",
            "imu_frame": "DS", "vehicle_frame": "DS",
            "synthetic": 1,
            "synth_settings": s.to_json(),
            "synth_seed": s.seed,
            "synth_bank_range_control_deg": float(gp[att.G_SIG_RC] / DEG),
            "synth_bank_heading_alignment_deg": float(gp[att.G_SIG_HA] / DEG),
            "synth_bank_pre_guidance_deg": float(gp[att.G_SIG_PRE] / DEG),
            "synth_shooting_miss_at_backshell_sep_m": traj.miss_bs,
            "comment": "Synthetic: MEADS port layout and aerodynamics are not MSL's (spec/synthetic_flight.md).",
        },
        truth=truth,
        truth_attrs={"description": "hidden truth; never read by reconstruction code"},
    )
    return tree


def att_many(t, R, V, gp):
    return _att_many(np.ascontiguousarray(t), np.ascontiguousarray(R), np.ascontiguousarray(V), gp)


@njit
def _att_many(t, R, V, gp):
    out = np.empty((t.shape[0], 4))
    for i in range(t.shape[0]):
        out[i] = att.attitude(t[i], R[i], V[i], gp)
    return out


@njit
def _quat_dcms(Q):
    out = np.empty((Q.shape[0], 3, 3))
    for i in range(Q.shape[0]):
        out[i] = quat_to_dcm(Q[i])
    return out


def quat_dcms(Q):
    return _quat_dcms(np.ascontiguousarray(Q))


def _truth_group(t, r, v, q, diag, f_v, x0, t_dyn_end):
    late = t > t_dyn_end  # powered descent: no aerodynamic model there
    rn = np.linalg.norm(r, axis=1)
    out = dict(
        time=t, position=r, velocity=v, attitude=q, v_rel=diag[:, dyn.D_VREL:dyn.D_VREL + 3],
        altitude=rn - MARS_R_EQ_M, alpha=diag[:, dyn.D_ALPHA], beta=diag[:, dyn.D_BETA],
        mach=diag[:, dyn.D_MACH], qbar=diag[:, dyn.D_QBAR], density=diag[:, dyn.D_RHO],
        pressure=diag[:, dyn.D_P], temperature=diag[:, dyn.D_T], ca=np.where(late, np.nan, diag[:, dyn.D_CA]),
        truth_mass=diag[:, dyn.D_MASS], sensed_acceleration=f_v, initial_state=x0,
    )
    out["gravity"] = MARS_GM_M3_S2 / rn**2
    return out


def _meads(s: SynthSettings, msl: MslData, imu_t, truth) -> dict:
    cone, clock = aero_model.ports_rad()
    n_port = cone.size
    t_end = msl.timeline["final_meads_measurement"]
    n = int(math.floor((t_end - s.meads_start_s) * 8.0)) + 1
    base = s.meads_start_s + np.arange(n) / 8.0
    offsets = 1.5e-3 * np.arange(n_port)[:, None]
    rng_t = _rng(s.seed, "meads_tags")
    jitter = rng_t.uniform(-2e-4, 2e-4, (n_port, n)) if s.meads_time_jitter else 0.0
    tags = np.minimum(base[None, :] + offsets + jitter, t_end)
    tags = np.maximum.accumulate(tags + 1e-9 * np.arange(n)[None, :], axis=1)
    sel = (imu_t >= s.meads_start_s - 1.0) & (imu_t <= t_end + 1.0)
    spl = {k: CubicSpline(imu_t[sel], truth[k][sel]) for k in ("qbar", "mach", "alpha", "beta", "pressure")}
    vals = {k: f(tags) for k, f in spl.items()}
    cp = aero_model.port_cp(vals["mach"], vals["alpha"], vals["beta"], cone[:, None], clock[:, None])
    dev = s.cp_deviation_supersonic + (s.cp_deviation_hypersonic - s.cp_deviation_supersonic) * np.vectorize(smoothstep)((vals["mach"] - 5.0) / 5.0)
    cp = cp * (1.0 + dev)
    p_true = vals["qbar"] * cp + vals["pressure"]
    errs = np.zeros((n_port, 3))
    errs[:, 1] = 1.0
    if s.meads_errors:
        z = _rng(s.seed, "meads_errors").standard_normal((n_port, 3))
        errs += z * np.array(s.transducer_sigma)
    p_meas = transducer(p_true, errs[:, 0:1], errs[:, 1:2], errs[:, 2:3], _rng(s.seed, "meads_noise"),
                        s.meads_noise_pa if s.meads_noise else 0.0)
    return dict(meads_time=tags, meads_pressure=p_meas, port_cone_angle=cone, port_clock_angle=clock,
                transducer_errors=errs, port_cp=cp)


def ensure_flight(path: Path, seed: int, *, perfect: bool = False, progress: bool | None = None) -> Path:
    """The synthetic flight at ``path``, built (seed ``seed``; ``perfect``: no sensor errors)
    when it does not exist yet, and reused afterwards."""
    import logging

    from instar_dask.inputs.flight import write_flight

    path = Path(path)
    if path.exists():
        return path
    s = SynthSettings(seed=seed)
    if perfect:
        s = s.perfect()
    logging.getLogger("instar_dask").info("building synthetic flight %s (seed %d) ...", path, s.seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_flight(generate(s, progress=progress), path)
    return path
