"""Typed access to the MSL tables shipped in ``data/msl`` (spec/msl_parameters.md).

``load_msl()`` reads every table once and returns an :class:`MslData` of frozen
dataclasses in SI units (angles in radians). The data directory is ``<repo>/data`` or
``$INSTAR_DASK_DATA``.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from instar_dask.errors import CovarianceError, DataFileError
from instar_dask.inputs.schema import IMU_PARAM_NAMES, IMU_PARAM_UNITS, STATE_UNITS

G0_M_S2 = 9.80665  # standard gravity, for mg / micro-g conversions [m s-2]
DEG = math.pi / 180.0



def data_dir() -> Path:
    """The package data: ``instar_dask/data`` in an installed wheel, the checkout's top-level
    ``data`` otherwise (``$INSTAR_DASK_DATA`` overrides both)."""
    env = os.environ.get("INSTAR_DASK_DATA")
    if env:
        return Path(env)
    package = Path(__file__).resolve().parents[1]
    inside = package / "data"
    return inside if inside.is_dir() else package.parent / "data"


@dataclass(frozen=True)
class InitialState:
    """A-priori initial state (Table 4.1) and covariance (Table 4.2), SI, angles in rad."""

    epoch_s: float  # seconds after t0
    names: tuple[str, ...]
    units: tuple[str, ...]
    value: np.ndarray  # (9,)
    sigma: np.ndarray  # (9,) as printed in Table 4.1
    covariance: np.ndarray  # (9, 9) symmetrised
    printed_asymmetry: float  # max |G - G^T| of the printed table

    @property
    def position_M(self) -> np.ndarray:
        return self.value[0:3]

    @property
    def velocity_M(self) -> np.ndarray:
        return self.value[3:6]

    @property
    def euler_321(self) -> np.ndarray:
        """(theta_X, theta_Y, theta_Z) [rad]: C_DS/M = R1(theta_X) R2(theta_Y) R3(theta_Z)."""
        return self.value[6:9]


@dataclass(frozen=True)
class ImuErrorModel:
    """IMU a-priori errors (Table 2.3), 1-sigma in SI, in the order of IMU_PARAM_NAMES."""

    sigma: np.ndarray  # (15,) 1-sigma of [b_a, s_a, b_w, s_w, phi]
    accel_noise_sigma_m_s2: float  # 1-sigma readout noise per sample
    gyro_noise_sigma_rad_s: float
    accel_quantum_m_s: float  # velocity increment quantum per sample [m/s]
    gyro_quantum_rad: float  # angle increment quantum per sample [rad]
    names: tuple[str, ...] = IMU_PARAM_NAMES
    units: tuple[str, ...] = IMU_PARAM_UNITS


#: The synthetic flight's genuine random walks [choice] (synthetic_flight.md, IMU noise model).
VELOCITY_RANDOM_WALK_M_S_SQRT_H = 0.02
ANGLE_RANDOM_WALK_DEG_SQRT_H = 0.005


@dataclass(frozen=True)
class ImuNoiseLaw:
    """Additive noise of an integrating IMU on its accumulated increments, per axis: readout
    N(0, σ_r) per sample, a random walk of σ_w √Δt per step and a quantisation carry-over
    U(−q/2, q/2); each sample is the difference of two accumulated values over Δt. The
    synthetic flight's model (synthetic_flight.md, IMU noise [choice]) of Table 2.3's noise and
    quantisation. Velocities in m/s, angles in rad."""

    accel_readout_m_s: float
    gyro_readout_rad: float
    accel_random_walk_m_s_sqrt_s: float
    gyro_random_walk_rad_sqrt_s: float
    accel_quantum_m_s: float
    gyro_quantum_rad: float

    @classmethod
    def msl(cls, dt: float, *, velocity_random_walk_m_s_sqrt_h: float = VELOCITY_RANDOM_WALK_M_S_SQRT_H,
            angle_random_walk_deg_sqrt_h: float = ANGLE_RANDOM_WALK_DEG_SQRT_H) -> ImuNoiseLaw:
        """MSL's IMU at step ``dt`` [s] (Table 2.3: noise read as the per-sample spread of a
        readout noise on the accumulated increments; quantum per sample) with these random walks."""
        ie = load_msl().imu_errors
        return cls(ie.accel_noise_sigma_m_s2 * dt / math.sqrt(2), ie.gyro_noise_sigma_rad_s * dt / math.sqrt(2),
                   velocity_random_walk_m_s_sqrt_h / 60.0, angle_random_walk_deg_sqrt_h * DEG / 60.0,
                   ie.accel_quantum_m_s, ie.gyro_quantum_rad)

    def sample(self, rng: np.random.Generator, n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One realisation: the noise (n, 3) of the specific force [m/s²] and of the body rate
        [rad/s] samples (the accelerometer's draws first, then the gyroscope's)."""
        out = []
        for readout, walk, quantum in ((self.accel_readout_m_s, self.accel_random_walk_m_s_sqrt_s,
                                        self.accel_quantum_m_s),
                                       (self.gyro_readout_rad, self.gyro_random_walk_rad_sqrt_s, self.gyro_quantum_rad)):
            cum = rng.normal(0.0, readout, (n, 3)) + np.cumsum(rng.normal(0.0, walk * math.sqrt(dt), (n, 3)), axis=0)
            cum += rng.uniform(-0.5 * quantum, 0.5 * quantum, (n, 3))
            out.append(np.diff(cum, axis=0, prepend=np.zeros((1, 3))) / dt)
        return out[0], out[1]


@dataclass(frozen=True)
class Site:
    """A point in areocentric MCMF coordinates."""

    latitude_rad: float
    east_longitude_rad: float
    radius_m: float


@dataclass(frozen=True)
class LandingSite:
    """Landing site (Table 2.4) and its uncertainty."""

    targeted: Site
    measured: Site  # rover radius
    measured_imu: Site  # radius + tether & rover: the IMU height at touchdown
    uncertainty_m: float
    imu_height_above_rover_m: float


@dataclass(frozen=True)
class Vehicle:
    """Reference area and mass schedule (Table 2.1, §4.1.4)."""

    reference_diameter_m: float
    reference_area_m2: float
    heatshield_diameter_m: float
    mass_time_s: np.ndarray  # nodes, non-decreasing; a repeated time carries a step
    mass_kg: np.ndarray
    mass_sigma_kg: float  # 1-sigma

    def mass_at(self, t_s):
        """Mass [kg] at t [s]: linear between nodes, right-continuous at steps, held outside."""
        return schedule_at(t_s, self.mass_time_s, self.mass_kg)


def schedule_at(t_s, node_t, node_y):
    """Piecewise-linear schedule with steps (repeated node times), right-continuous."""
    t = np.asarray(t_s, dtype=float)
    k = np.searchsorted(node_t, t, side="right") - 1  # last node <= t (after any step)
    k = np.clip(k, 0, len(node_t) - 1)
    k1 = np.minimum(k + 1, len(node_t) - 1)
    dt = node_t[k1] - node_t[k]
    w = np.where(dt > 0, (t - node_t[k]) / np.where(dt > 0, dt, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)
    return node_y[k] + w * (node_y[k1] - node_y[k])


@dataclass(frozen=True)
class MeadsApriori:
    """MEADS estimator a-priori values, 1-sigma and tolerances (Table 4.6), SI, rad."""

    qbar_threshold_pa: float
    initial_time_s: float
    local_initial: np.ndarray  # (4,) alpha [rad], beta [rad], qbar [Pa], P_inf [Pa]
    local_sigma: np.ndarray  # (4,)
    local_tolerance: np.ndarray  # (4,)
    global_initial: np.ndarray  # (3,) bias [Pa], scale factor [-], nonlinearity [1/Pa]
    global_sigma: np.ndarray  # (3,)
    global_tolerance: np.ndarray  # (3,)


@dataclass(frozen=True)
class AeroUncertainty:
    """CFD uncertainties (Table 5.1), dispersion settings and base-pressure constants."""

    ca_rel_3sigma_hypersonic: float  # Mach > mach_hi
    ca_rel_3sigma_supersonic: float  # Mach < mach_lo
    ca_rel_3sigma_rarefied: float  # Knudsen > 0.1
    mach_hi: float
    mach_lo: float
    knudsen_min: float
    pinier_L: float
    pinier_epsilon: tuple[float, float]
    pinier_amplitude: tuple[float, float]
    pinier_period_s: tuple[float, float]
    pinier_phase_rad: tuple[float, float]
    cp_rel_3sigma: float
    p0_rel_1sigma: float
    base_mach_max: float
    base_cp_coeffs: tuple[float, float, float, float]
    table: dict  # the whole Table 5.1 as read


@dataclass(frozen=True)
class MslData:
    """Every MSL table, typed."""

    initial_state: InitialState
    imu_errors: ImuErrorModel
    landing_site: LandingSite
    timeline: dict[str, float]
    vehicle: Vehicle
    meads: MeadsApriori
    aero: AeroUncertainty


def _read(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise DataFileError(
            f"MSL data file {path} is missing; expected it in {path.parent} "
            "(set INSTAR_DASK_DATA to the project's data directory)"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise DataFileError(f"MSL data file {path} is not valid TOML: {exc}") from None


def check_covariance(cov: np.ndarray, name: str, *, sym_rtol: float = 1e-9, psd_rtol: float = 1e-12):
    """Raise :class:`CovarianceError` unless ``cov`` is square, symmetric and PSD.

    Symmetric within ``sym_rtol`` of its largest |entry|; PSD when the smallest eigenvalue is
    >= -psd_rtol * largest eigenvalue.
    """
    cov = np.asarray(cov, dtype=float)
    if cov.ndim != 2 or cov.shape[0] != cov.shape[1]:
        raise CovarianceError(f"{name}: covariance must be square, got shape {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise CovarianceError(f"{name}: covariance has {int(np.sum(~np.isfinite(cov)))} non-finite entries")
    asym = np.abs(cov - cov.T)
    scale = max(np.max(np.abs(cov)), np.finfo(float).tiny)
    if asym.max() > sym_rtol * scale:
        i, j = np.unravel_index(np.argmax(asym), asym.shape)
        raise CovarianceError(
            f"{name}: covariance is not symmetric: entry ({i},{j}) = {cov[i, j]:.6g} but "
            f"({j},{i}) = {cov[j, i]:.6g} (|difference| {asym[i, j]:.3g} > {sym_rtol:g} x "
            f"{scale:.3g}); symmetrise it with (G + G.T)/2 if the asymmetry is a transcription slip"
        )
    w = np.linalg.eigvalsh(cov)
    if w[0] < -psd_rtol * max(w[-1], 0.0) or w[-1] <= 0.0 and w[0] < 0.0:
        raise CovarianceError(
            f"{name}: covariance is not positive semi-definite: smallest eigenvalue {w[0]:.6g} "
            f"(largest {w[-1]:.6g}); check the block's correlations (|rho| <= 1) and units"
        )
    return w


def _initial_state(d: dict) -> InitialState:
    units = tuple(d["units"])
    value = np.array(d["value"], dtype=float)
    sigma = np.array(d["sigma"], dtype=float)
    deg = np.array([u == "deg" for u in units])
    value[deg] *= DEG
    sigma[deg] *= DEG
    rows = np.array(d["covariance"]["rows"], dtype=float)
    if rows.shape != (9, 9):
        raise DataFileError(f"initial_state.toml: covariance.rows must be 9x9, got {rows.shape}")
    asym = float(np.max(np.abs(rows - rows.T)))
    cov = 0.5 * (rows + rows.T) if d["covariance"].get("symmetrise", False) else rows
    check_covariance(cov, "initial_state.toml covariance (Table 4.2)")
    return InitialState(
        epoch_s=float(d["epoch_s"]),
        names=tuple(d["order"]),
        units=STATE_UNITS,
        value=value,
        sigma=sigma,
        covariance=cov,
        printed_asymmetry=asym,
    )


def _imu_errors(d: dict) -> ImuErrorModel:
    a, g = d["accelerometer"], d["gyroscope"]
    ba = a["bias_3sigma_ug"] * 1e-6 * G0_M_S2 / 3.0
    sa = a["scale_factor_3sigma_ppm"] * 1e-6 / 3.0
    bw = g["bias_3sigma_deg_hr"] * DEG / 3600.0 / 3.0
    sw = g["scale_factor_3sigma_ppm"] * 1e-6 / 3.0
    phi = a["misalignment_3sigma_deg"] * DEG / 3.0
    if g["misalignment_3sigma_deg"] != a["misalignment_3sigma_deg"]:
        raise DataFileError("imu_errors.toml: the misalignments are shared by both triads; "
                            "accelerometer and gyroscope misalignment must be equal")
    sigma = np.repeat([ba, sa, bw, sw, phi], 3).astype(float)
    return ImuErrorModel(
        sigma=sigma,
        accel_noise_sigma_m_s2=a["noise_3sigma_mg"] * 1e-3 * G0_M_S2 / 3.0,
        gyro_noise_sigma_rad_s=g["noise_3sigma_deg_s"] * DEG / 3.0,
        accel_quantum_m_s=a["quantum_mm_s"] * 1e-3,
        gyro_quantum_rad=g["quantum_deg_s"] * DEG * 0.005,
    )


def _site(d: dict, radius_key: str = "radius_m") -> Site:
    return Site(d["latitude_deg"] * DEG, d["east_longitude_deg"] * DEG, float(d[radius_key]))


def _landing_site(d: dict) -> LandingSite:
    return LandingSite(
        targeted=_site(d["targeted"]),
        measured=_site(d["measured"]),
        measured_imu=_site(d["measured"], "imu_radius_m"),
        uncertainty_m=float(d["uncertainty_m"]),
        imu_height_above_rover_m=float(d["imu_height_above_rover_m"]),
    )


def _vehicle(d: dict) -> Vehicle:
    t = np.array(d["mass_schedule"]["time_s"], dtype=float)
    m = np.array(d["mass_schedule"]["mass_kg"], dtype=float)
    if t.shape != m.shape or np.any(np.diff(t) < 0):
        raise DataFileError("vehicle.toml: mass_schedule.time_s must be non-decreasing and as long as mass_kg")
    dia = float(d["reference_diameter_m"])
    return Vehicle(
        reference_diameter_m=dia,
        reference_area_m2=math.pi * dia * dia / 4.0,
        heatshield_diameter_m=float(d["heatshield_diameter_m"]),
        mass_time_s=t,
        mass_kg=m,
        mass_sigma_kg=float(d["mass_3sigma_kg"]) / 3.0,
    )


def _meads(d: dict) -> MeadsApriori:
    lo, gl = d["local"], d["global"]
    aoa, ss, qb, ps = lo["angle_of_attack"], lo["sideslip"], lo["dynamic_pressure"], lo["static_pressure"]
    b, sf, nl = gl["bias"], gl["scale_factor"], gl["nonlinearity"]
    return MeadsApriori(
        qbar_threshold_pa=float(d["qbar_threshold_pa"]),
        initial_time_s=float(d["initial_time_s"]),
        local_initial=np.array([aoa["initial_deg"] * DEG, ss["initial_deg"] * DEG, qb["initial_pa"], ps["initial_pa"]]),
        local_sigma=np.array([aoa["sigma_deg"] * DEG, ss["sigma_deg"] * DEG, qb["sigma_pa"], ps["sigma_pa"]]),
        local_tolerance=np.array([aoa["tolerance_deg"] * DEG, ss["tolerance_deg"] * DEG, qb["tolerance_pa"], ps["tolerance_pa"]]),
        global_initial=np.array([b["initial_pa"], sf["initial"], nl["initial_per_pa"]]),
        global_sigma=np.array([b["sigma_pa"], sf["sigma"], nl["sigma_per_pa"]]),
        global_tolerance=np.array([b["tolerance_pa"], sf["tolerance"], nl["tolerance_per_pa"]]),
    )


def _aero(d: dict) -> AeroUncertainty:
    c = d["cfd"]
    p = d["pinier"]
    return AeroUncertainty(
        ca_rel_3sigma_hypersonic=c["mach_gt_10"]["ca_rel"],
        ca_rel_3sigma_supersonic=c["mach_lt_5"]["ca_rel"],
        ca_rel_3sigma_rarefied=c["knudsen_gt_0p1"]["ca_rel"],
        mach_hi=c["mach_gt_10"]["mach_min"],
        mach_lo=c["mach_lt_5"]["mach_max"],
        knudsen_min=c["knudsen_gt_0p1"]["knudsen_min"],
        pinier_L=float(p["L"]),
        pinier_epsilon=tuple(p["epsilon_uniform"]),
        pinier_amplitude=tuple(p["amplitude_uniform"]),
        pinier_period_s=tuple(p["period_uniform_s"]),
        pinier_phase_rad=tuple(p["phase_uniform_rad"]),
        cp_rel_3sigma=d["cp_table"]["relative_3sigma"],
        p0_rel_1sigma=d["initial_pressure"]["relative_1sigma"],
        base_mach_max=d["base_pressure"]["mach_max"],
        base_cp_coeffs=tuple(d["base_pressure"]["a"]),
        table=c,
    )


@cache
def _load(root: str) -> MslData:
    r = Path(root) / "msl"
    try:
        return MslData(
            initial_state=_initial_state(_read(r / "initial_state.toml")),
            imu_errors=_imu_errors(_read(r / "imu_errors.toml")),
            landing_site=_landing_site(_read(r / "landing_site.toml")),
            timeline={k: float(v) for k, v in _read(r / "timeline.toml")["events"].items()},
            vehicle=_vehicle(_read(r / "vehicle.toml")),
            meads=_meads(_read(r / "meads_apriori.toml")),
            aero=_aero(_read(r / "aero_uncertainty.toml")),
        )
    except KeyError as exc:
        raise DataFileError(f"MSL data files in {r}: missing key {exc}") from None


def load_msl(root: str | os.PathLike | None = None) -> MslData:
    """Every MSL table of ``data/msl`` as typed objects (SI, radians); read once, cached."""
    return _load(str(root if root is not None else data_dir()))
