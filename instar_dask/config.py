"""Pipeline configuration: frozen dataclasses parsed from TOML, validated with field paths.

Every section is a dataclass; unknown keys, wrong types and out-of-range values raise
:class:`~instar_dask.errors.ConfigError` naming the field path (``iterations.first_cases``),
the offending value and what is allowed. Every number has a physical range (``RANGES``); NaN
and infinities are refused everywhere.

A run's identity is :attr:`RunConfig.config_hash`: the SHA-256 of the config *as the user wrote
it, defaults omitted* (:meth:`RunConfig.identity`), without the fields that cannot change a
number (name, description, output path, the ``[flight]`` section: the inputs are identified by
their digests instead). So a new version that adds a key with a default keeps every existing
store's identity.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from instar_dask.errors import ConfigError


@dataclass(frozen=True)
class SyntheticFlight:
    """A synthetic flight built by ``instar-dask synth`` when the flight file is absent."""

    seed: int = 1
    perfect: bool = False  # all sensor errors and noise off


@dataclass(frozen=True)
class FlightConfig:
    path: str = "flights/msl_synthetic_seed1.zarr"  # relative to the config file's directory
    synthetic: SyntheticFlight | None = None  # build `path` if absent
    aerodb: str = ""  # "" = the shipped data/aero/msl_synthetic_aerodb.nc


@dataclass(frozen=True)
class IntegratorConfig:
    """Hamming predictor-corrector coefficients (method.md §4.1); MSL values by default."""

    A1: float = -0.5
    A2: float = 0.5
    a1: float = -0.5
    a2: float = 0.5


@dataclass(frozen=True)
class NavigationConfig:
    output_cadence_s: float = 1.0
    coast_step_s: float = 0.0  # 0: the IMU step throughout (the dissertation's choice)
    coast_end_s: float = 530.0  # end of the exo-atmospheric coast window (s after t0)
    integrator: IntegratorConfig = field(default_factory=IntegratorConfig)


@dataclass(frozen=True)
class AtmosphereConfig:
    enabled: bool = True
    start: str = "p0_time"  # "p0_time" (when the flight's P0 applies), an event name, or seconds
    end: str = "parachute_deployment"
    mach_tolerance: float = 1e-6
    max_iterations: int = 25
    # outside the C_A table: "clamp" (use the edge value, count the steps in the case's status)
    # or "fail" (the case's atmosphere is left out: its atmosphere profiles are NaN)
    out_of_table: str = "clamp"
    # the usable window, where the sensed deceleration exceeds this multiple of the IMU's
    # per-sample readout noise: the atmosphere status counts only there [choice]
    usable_noise_multiple: float = 30.0


@dataclass(frozen=True)
class DispersionConfig:
    """Which inputs are dispersed. The trajectory part (initial state, IMU errors) is updated by
    the downselection; the atmosphere-only inputs keep their a-priori law in every iteration."""

    initial_state: bool = True  # normal, the flight's a-priori covariance
    imu_errors: bool = True  # normal, Table 2.3
    imu_sigma_scale: float = 1.0  # multiplies every IMU 1-sigma
    p0: bool = False  # initial pressure, normal with the flight's p0_sigma_rel (10 % 1-sigma)
    mass: bool = False  # mass offset, normal with the flight's mass_sigma (16 kg 3-sigma)
    ca: bool = False  # Pinier C_A dispersion (method.md §7): eps, A, period, phase
    ca_L: float = 1.0  # Pinier L
    cp: bool = False  # Cp-table grid perturbation for FADS (per-case seed stored, tables built in the task)
    cp_rel_3sigma: float = 0.02  # 3-sigma relative perturbation of every Cp grid value (method.md §7)
    cp_common_rel_3sigma: float = 0.0  # 3-sigma of one factor on all of a case's Cp tables [choice]
    cp_correlation_points: float = 0.0  # correlation length of the per-point draws, grid points [choice]


@dataclass(frozen=True)
class DownselectConfig:
    constraint: str = "landing_site"
    mode: str = "uniform"  # "uniform" sphere of radius R, or "gaussian" with 3 sigma = R
    radius_m: float = 0.0  # 0: the flight's landing_uncertainty
    policy: str = "instar"  # "instar": the dissertation's update (eq. 4.24-4.25); "smc": the weighted posterior
    # the landing point's noise term (problems.imu_noise): "none", or "imu": Sigma from a noise-only Monte
    # Carlo of the nominal over landing_noise_samples realisations of the IMU's noise law
    landing_noise: str = "none"
    landing_noise_samples: int = 64


@dataclass(frozen=True)
class SmcSettings:
    """The ``smc`` policy ([downselect] policy = "smc"; instar_dask.engine.smc): generations
    drawn from proposals fitted to the previous one and weighed by prior x likelihood /
    proposal, until the tolerance (uniform sphere) or the tempering exponent (Gaussian
    constraint) reaches the constraint and the pooled effective sample size the target."""

    target_ess: float = 1000.0  # Kish ESS of the final weighted sample
    quantile: float = 0.5  # tolerance schedule: each epsilon the alpha-quantile of the last distances
    ess_fraction: float = 0.5  # tempering: each generation keeps this fraction of its ESS
    proposal: str = "subspace"  # "subspace", "gaussian", "student_t", "beaumont" (comparison only)
    defensive: float = 0.1  # weight of the prior in every proposal (defensive mixture)
    nu: float = 5.0  # degrees of freedom of the Student-t proposal
    inflation: float = 0.0  # noise inflation of the subspace proposal (0: the mode's default)
    first_cases: int = 1000  # generation 0, from the prior
    cases: int = 250  # each later generation before the final level
    max_cases: int = 5000  # the most cases in one generation
    max_generations: int = 40
    max_total_cases: int = 40_000  # the budget: a clear error when it would be exceeded


@dataclass(frozen=True)
class IterationsConfig:
    first_cases: int = 50_000
    cases: int = 1_000
    max_iterations: int = 10
    stop_valid_fraction: float = 0.985
    block_size: int = 256  # cases per task and per Zarr chunk (a multiple of 16)


@dataclass(frozen=True)
class StorageConfig:
    keep_profiles: str = "valid"  # "valid", "all" or "none"


@dataclass(frozen=True)
class AttributionConfig:
    """Variance shares of the reconstructed atmosphere by dispersed source (attribution.py):
    the final iteration's valid cases again, once per source with only that source dispersed."""

    enabled: bool = False
    altitudes_km: tuple[float, ...] = (20.0, 40.0, 60.0)  # where the printed table reports


@dataclass(frozen=True)
class FadsConfig:
    """FADS / MEADS estimator inside INSTAR (method.md §8, Figure 5.3): once per valid case of
    the final iteration, with that case's velocity, hydrostatic pressure and Cp tables.
    Defaults are Table 4.6's (instar_dask.fads.FadsSettings documents every choice)."""

    enabled: bool = False
    mach_mode: str = "pressure"  # "pressure": sqrt(2q/(gamma P)); "velocity": INSTAR V / a(T)
    noise_mode: str = "data"  # "data": running-cubic residual std (§5.4.2); "apriori": sigma_p_pa
    qbar_threshold_pa: float = 850.0  # observations where INSTAR's mean q exceeds this
    sigma_p_pa: float = 3.0
    sigma_p_rel: float = 0.0
    outer_mode: str = "dissertation"  # (4.40) as printed, or "joint"
    anderson_depth: int = 4  # Anderson acceleration of the (4.40) iteration (0: as printed) [choice]
    max_outer: int = 50
    allow_missing_ports: bool = False  # run on the other ports when one is all-NaN
    # per-case redraw of the pressure noise (sigma = the estimator's, through the same running
    # mean), so the Monte Carlo also carries the error the measurement noise makes [choice]
    noise_dispersion: bool = False
    block_size: int = 64  # cases per estimator task


@dataclass(frozen=True)
class LinearConfig:
    """The linear-Gaussian problem (``[problem] kind = "linear"``): theta ~ N(mean, covariance)
    in n dimensions, the landing point y = H theta + b (3-D, in the site's frame) scored
    against ``site`` by the [downselect] constraint (radius_m, mode). Its posterior is known
    exactly: the Kalman update (Gaussian constraint) or the prior truncated to the sphere."""

    mean: tuple[float, ...] = ()
    covariance: tuple[tuple[float, ...], ...] = ()  # n rows of n
    H: tuple[tuple[float, ...], ...] = ()  # 3 rows of n
    b: tuple[float, ...] = (0.0, 0.0, 0.0)
    site: tuple[float, ...] = (0.0, 0.0, 0.0)
    names: tuple[str, ...] = ()  # default theta_1 .. theta_n
    units: str = "1"


@dataclass(frozen=True)
class BallisticConfig:
    """The single-axis ballistic problem (``[problem] kind = "ballistic_axial"``;
    instar_dask.problems.ballistic): a 3-DoF integration of an axial accelerometer record (Mars
    Pathfinder) from a dispersed entry state, with the sensor errors, C_A, the mass and the
    upper boundary of the hydrostatic integration dispersed. Every 1-sigma is a [choice]
    argued in pipelines/pathfinder.toml."""

    record: str = ""  # the text record (relative to the config); "" = the shipped data/pathfinder record
    facts: str = ""  # the mission facts TOML; "" = the shipped data/pathfinder/entry.toml
    reference_radius_m: float = 3_396_000.0  # altitudes are above this sphere (everywhere)
    gamma: float = 1.33  # ratio of specific heats of the CO2 atmosphere [choice]
    molar_mass_kg_mol: float = 0.04349  # mean molecular weight (Viking composition)
    top_temperature_k: float = 150.0  # upper boundary: T at the top of the usable window, mean
    top_temperature_sigma_k: float = 30.0  # and 1-sigma (normal)
    bias_sigma_m_s2: float = 2.0e-5  # 1-sigma of the range-0 bias about its pre-entry estimate
    range_offset_sigma_quanta: float = 1.0  # 1-sigma offset of each higher range, in its quanta
    scale_sigma: float = 0.003  # 1-sigma scale-factor error (relative)
    flagged_sigma_rel: float = 0.02  # 1-sigma relative error of each interpolated (flagged) group
    bias_window_s: tuple[float, ...] = (9.4, 20.0)  # the quiet stretch that estimates bias and noise
    atmosphere_stride: int = 4  # samples between atmosphere points (4: 8 Hz)
    output_stride: int = 16  # samples between stored profile points (16: 0.5 s)
    mortar_drop: float = 0.2  # the mortar transient: a relative drop of the deceleration in one sample
    disperse_entry_state: bool = True
    disperse_sensor: bool = True
    disperse_mass: bool = True
    disperse_top: bool = True
    disperse_ca: bool = True


@dataclass(frozen=True)
class ProblemConfig:
    """Which reconstruction problem the run solves (instar_dask.problems)."""

    kind: str = "msl_strapdown"  # an IMU record integrated by strapdown navigation (the MSL case)
    linear: LinearConfig = field(default_factory=LinearConfig)
    ballistic: BallisticConfig = field(default_factory=BallisticConfig)


@dataclass(frozen=True)
class CalibrationConfig:
    """A calibration study (``[calibration] flights > 0``; instar_dask.engine.calibration): this
    config's reconstruction run on ``flights`` synthetic flights whose truth is drawn from the
    reconstruction's own a-priori, each with a measured site drawn from the constraint's own
    law, under each condition and policy; the study records where each truth falls."""

    flights: int = 0  # 0: not a study
    first_seed: int = 1000  # flight i is synthetic seed first_seed + i
    conditions: tuple[str, ...] = ("noise_free", "noisy")  # IMU readout noise, random walk, quantisation off / on
    policies: tuple[str, ...] = ("instar", "smc")
    truth_step_s: float = 0.0025  # the flights' truth integration step (the IMU step / 2)
    keep_runs: bool = False  # keep each flight's run stores and flight files (else deleted once recorded)
    # "conditioned": with the landing noise term, the derived quantities (state at parachute
    # deployment) of each case carry its noise draw's own effect (problems.imu_noise) [choice]
    noise_state: str = "none"


@dataclass(frozen=True)
class RunConfig:
    name: str = "run"
    seed: int = 0
    out: str = ""  # default store path (relative to the config file); "" = runs/<name>.zarr
    description: str = ""
    problem: ProblemConfig = field(default_factory=ProblemConfig)
    flight: FlightConfig = field(default_factory=FlightConfig)
    navigation: NavigationConfig = field(default_factory=NavigationConfig)
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    dispersions: DispersionConfig = field(default_factory=DispersionConfig)
    downselect: DownselectConfig = field(default_factory=DownselectConfig)
    iterations: IterationsConfig = field(default_factory=IterationsConfig)
    smc: SmcSettings = field(default_factory=SmcSettings)
    storage: StorageConfig = field(default_factory=StorageConfig)
    attribution: AttributionConfig = field(default_factory=AttributionConfig)
    fads: FadsConfig = field(default_factory=FadsConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)

    def to_dict(self) -> dict:
        """Every field, defaults resolved."""
        return _plain(dataclasses.asdict(self))

    def canonical_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def identity(self) -> dict:
        """The fields that determine the numbers, where they differ from their defaults."""
        out = _non_default(self)
        for key in NOT_IN_IDENTITY:
            out.pop(key, None)
        return out

    @property
    def config_hash(self) -> str:
        """SHA-256 of :meth:`identity` (stable when a new version adds a key with a default)."""
        return hashlib.sha256(json.dumps(self.identity(), sort_keys=True, separators=(",", ":")).encode()).hexdigest()


# fields that cannot change a number: labels, where the output goes, and where the inputs are
# (the inputs themselves are identified by their digests)
NOT_IN_IDENTITY = ("name", "description", "out", "flight")

CHOICES = {
    "problem.kind": ("msl_strapdown", "linear", "ballistic_axial"),
    "downselect.mode": ("uniform", "gaussian"),
    "downselect.policy": ("instar", "smc"),
    "smc.proposal": ("subspace", "gaussian", "student_t", "beaumont"),
    "downselect.constraint": ("landing_site", "none"),
    "downselect.landing_noise": ("none", "imu"),
    "calibration.noise_state": ("none", "conditioned"),
    "storage.keep_profiles": ("valid", "all", "none"),
    "atmosphere.out_of_table": ("clamp", "fail"),
    "fads.mach_mode": ("pressure", "velocity"),
    "fads.noise_mode": ("data", "apriori"),
    "fads.outer_mode": ("dissertation", "joint"),
}

# Physical range of every number: path -> (low, high, what it means). Bounds are inclusive;
# a "> 0" lower bound is written as the smallest value that makes sense. A test checks that
# every numeric field of every section is listed here.
RANGES = {
    "seed": (0, 2**63 - 1, "a non-negative integer"),
    "flight.synthetic.seed": (0, 2**63 - 1, "a non-negative integer"),
    "navigation.output_cadence_s": (1e-3, 3600.0, "seconds between stored profile samples"),
    "navigation.coast_step_s": (0.0, 10.0, "seconds (0: the IMU step throughout)"),
    "navigation.coast_end_s": (-1e6, 1e6, "seconds after t0, inside the IMU record"),
    "navigation.integrator.A1": (-10.0, 10.0, "a Hamming predictor coefficient"),
    "navigation.integrator.A2": (-10.0, 10.0, "a Hamming predictor coefficient"),
    "navigation.integrator.a1": (-10.0, 10.0, "a Hamming corrector coefficient"),
    "navigation.integrator.a2": (-10.0, 10.0, "a Hamming corrector coefficient"),
    "atmosphere.mach_tolerance": (1e-15, 1e-2, "a relative Mach change (1e-6 is the default)"),
    "atmosphere.max_iterations": (1, 1000, "Mach iterations per step"),
    "atmosphere.usable_noise_multiple": (1.0, 1e6, "a multiple of the IMU readout noise"),
    "dispersions.imu_sigma_scale": (0.0, 100.0, "a factor on every IMU 1-sigma"),
    "dispersions.ca_L": (0.0, 1.0, "Pinier's L (|dC_A| <= U needs 1 - |eps| L >= 0; the dissertation uses 1)"),
    "dispersions.cp_rel_3sigma": (0.0, 0.5, "a relative 3-sigma (0.02 = 2 %)"),
    "dispersions.cp_common_rel_3sigma": (0.0, 0.5, "a relative 3-sigma (0.02 = 2 %)"),
    "dispersions.cp_correlation_points": (0.0, 100.0, "a correlation length in grid points"),
    "downselect.radius_m": (0.0, 1e6, "metres (0: the flight's landing_uncertainty)"),
    "downselect.landing_noise_samples": (8, 100_000, "IMU-noise realisations"),
    "iterations.first_cases": (1, 10**9, "cases"),
    "iterations.cases": (1, 10**9, "cases"),
    "iterations.max_iterations": (1, 1000, "iterations"),
    "iterations.stop_valid_fraction": (1e-6, 1.0, "a fraction (0.985 means 98.5 %)"),
    "iterations.block_size": (16, 65536, "cases per task, a multiple of 16"),
    "attribution.altitudes_km": (0.0, 1000.0, "altitudes in km"),
    "smc.target_ess": (1.0, 1e8, "an effective sample size"),
    "smc.quantile": (0.01, 0.99, "a quantile of the distances (0.5: the median)"),
    "smc.ess_fraction": (0.01, 0.99, "a fraction of the ESS"),
    "smc.defensive": (0.0, 0.9, "the prior's weight in each proposal"),
    "smc.nu": (1.0, 1000.0, "degrees of freedom"),
    "smc.inflation": (0.0, 100.0, "a factor (0: the mode's default)"),
    "smc.first_cases": (16, 10**8, "cases"),
    "smc.cases": (16, 10**8, "cases"),
    "smc.max_cases": (16, 10**8, "cases"),
    "smc.max_generations": (2, 1000, "generations"),
    "smc.max_total_cases": (16, 10**9, "cases"),
    "problem.linear.mean": (-1e12, 1e12, "finite numbers"),
    "problem.linear.covariance": (-1e24, 1e24, "finite numbers"),
    "problem.linear.H": (-1e12, 1e12, "finite numbers"),
    "problem.linear.b": (-1e12, 1e12, "finite numbers [m]"),
    "problem.linear.site": (-1e12, 1e12, "finite numbers [m]"),
    "problem.ballistic.reference_radius_m": (1e5, 1e8, "metres"),
    "problem.ballistic.gamma": (1.0001, 1.7, "a ratio of specific heats"),
    "problem.ballistic.molar_mass_kg_mol": (1e-3, 1.0, "kg per mol"),
    "problem.ballistic.top_temperature_k": (10.0, 1000.0, "kelvin"),
    "problem.ballistic.top_temperature_sigma_k": (0.0, 300.0, "kelvin"),
    "problem.ballistic.bias_sigma_m_s2": (0.0, 10.0, "m s-2"),
    "problem.ballistic.range_offset_sigma_quanta": (0.0, 100.0, "quanta of each range"),
    "problem.ballistic.scale_sigma": (0.0, 0.5, "a relative 1-sigma (0.003 = 0.3 %)"),
    "problem.ballistic.flagged_sigma_rel": (0.0, 1.0, "a relative 1-sigma"),
    "problem.ballistic.bias_window_s": (-1e6, 1e6, "two times [s] in the data's time base"),
    "problem.ballistic.atmosphere_stride": (1, 1000, "samples"),
    "problem.ballistic.output_stride": (1, 10000, "samples"),
    "problem.ballistic.mortar_drop": (0.01, 0.99, "a relative drop in one sample"),
    "fads.qbar_threshold_pa": (0.0, 1e7, "pascals"),
    "fads.sigma_p_pa": (1e-9, 1e6, "pascals"),
    "fads.sigma_p_rel": (0.0, 1.0, "a relative 1-sigma"),
    "fads.anderson_depth": (0, 50, "past iterates"),
    "fads.max_outer": (0, 10000, "outer iterations"),
    "fads.block_size": (1, 100000, "cases per task"),
    "calibration.flights": (0, 100000, "flights"),
    "calibration.first_seed": (0, 2**31 - 1, "a seed"),
    "calibration.truth_step_s": (1e-5, 0.005, "s"),
}


def _plain(x):
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _non_default(obj) -> dict:
    """The fields of a config dataclass that differ from their defaults (nested, plain types)."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(v):
            sub = _non_default(v) if dataclasses.is_dataclass(default) else _plain(dataclasses.asdict(v))
            if sub:
                out[f.name] = sub
        elif v != default:
            out[f.name] = _plain(v)
    return out


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _build(cls, data, path: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{path or 'config'}: expected a table (section), got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"{path + '.' if path else ''}{unknown[0]}: unknown key; allowed keys in "
                          f"[{path or 'top level'}] are {names}")
    kwargs = {}
    for name in names:
        if name not in data:
            continue
        fpath = f"{path}.{name}" if path else name
        kwargs[name] = _value(hints[name], data[name], fpath)
    return cls(**kwargs)


def _value(tp, v, path):
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return None if v is None else _value(args[0], v, path)
    if dataclasses.is_dataclass(tp):
        return _build(tp, v, path)
    if origin is tuple:
        inner = typing.get_args(tp)[0]
        if not isinstance(v, list):
            raise ConfigError(f"{path}: expected a list, got {v!r}")
        if inner is str:
            if not all(isinstance(x, str) for x in v):
                raise ConfigError(f"{path}: expected a list of strings, got {v!r}")
            return tuple(v)
        if typing.get_origin(inner) is tuple:  # a matrix: a list of rows of numbers
            if not all(isinstance(r, list) for r in v):
                raise ConfigError(f"{path}: expected a list of rows (lists of numbers), got {v!r}")
            return tuple(tuple(_number(float, x, path, f"{path}[{i}][{j}]") for j, x in enumerate(r))
                         for i, r in enumerate(v))
        return tuple(_number(float, x, path, f"{path}[{i}]") for i, x in enumerate(v))
    if tp is bool:
        if not isinstance(v, bool):
            raise ConfigError(f"{path}: expected true or false, got {v!r}")
        return v
    if tp in (int, float):
        return _number(tp, v, path, path)
    if tp is str:
        if isinstance(v, (int, float)) and not isinstance(v, bool) and path in ("atmosphere.start", "atmosphere.end"):
            if not math.isfinite(v):
                raise ConfigError(f"{path}: {v!r} is not a time; give seconds after t0, an event name or 'p0_time'")
            return repr(float(v))
        if not isinstance(v, str):
            raise ConfigError(f"{path}: expected a string, got {v!r}")
        if path in CHOICES and v not in CHOICES[path]:
            raise ConfigError(f"{path}: {v!r} is not allowed; choose one of {list(CHOICES[path])}")
        return v
    raise ConfigError(f"{path}: unsupported type {_type_name(tp)}")


def _number(tp, v, key, where):
    """An int or float field: type, finiteness and its physical range (RANGES[key])."""
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ConfigError(f"{where}: expected an integer, got {v!r} ({type(v).__name__})")
    elif isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {v!r} ({type(v).__name__})")
    else:
        v = float(v)
        if not math.isfinite(v):
            raise ConfigError(f"{where}: {v!r} is not a finite number; give a value in "
                              f"{_range_text(key)}")
    lo, hi, what = RANGES[key]
    if not lo <= v <= hi:
        raise ConfigError(f"{where}: {v!r} is out of range; expected {what} in {_range_text(key)}")
    if key == "iterations.block_size" and v % 16:
        raise ConfigError(f"{where}: must be a multiple of 16 (the kernel's lane block), got {v!r}; "
                          f"try {max(16, v // 16 * 16)}")
    return v


def _range_text(key) -> str:
    lo, hi, _ = RANGES[key]
    return f"[{lo:g}, {hi:g}]"


def parse_config(data: dict) -> RunConfig:
    """A validated :class:`RunConfig` from a TOML-like dict."""
    cfg = _build(RunConfig, data, "")
    _check_combinations(cfg)
    return cfg


def _check_combinations(cfg: RunConfig) -> None:
    """Settings that are each valid but not together."""
    cal = cfg.calibration
    for key, allowed in (("conditions", ("noise_free", "noisy")), ("policies", ("instar", "smc"))):
        bad = [v for v in getattr(cal, key) if v not in allowed]
        if bad or not getattr(cal, key) or len(set(getattr(cal, key))) != len(getattr(cal, key)):
            raise ConfigError(f"calibration.{key} = {list(getattr(cal, key))}: give distinct values from {list(allowed)}")
    per = 0.005 / cal.truth_step_s
    if abs(per - round(per)) > 1e-9 or round(per) % 2:
        raise ConfigError(f"calibration.truth_step_s = {cal.truth_step_s!r}: the IMU step 0.005 s must be an even "
                          "multiple of it (the IMU averages use Simpson's rule); e.g. 0.0025 or 0.005/6")
    if cal.flights and cfg.downselect.constraint == "none":
        raise ConfigError('calibration.flights with downselect.constraint = "none": a calibration study scores '
                          "each flight against its measured site; give a constraint")
    if cfg.downselect.landing_noise != "none" and (cfg.downselect.constraint != "landing_site"
                                                   or cfg.problem.kind != "msl_strapdown"):
        raise ConfigError(f'downselect.landing_noise = "{cfg.downselect.landing_noise}": the IMU-noise term of the '
                          'landing point needs constraint = "landing_site" and problem.kind = "msl_strapdown" (got '
                          f'"{cfg.downselect.constraint}", "{cfg.problem.kind}"); set landing_noise = "none"')
    if cal.noise_state != "none" and cfg.downselect.landing_noise == "none":
        raise ConfigError(f'calibration.noise_state = "{cal.noise_state}" conditions the derived quantities on each '
                          'case\'s landing-noise draw, but downselect.landing_noise = "none" (no draw); set '
                          'landing_noise = "imu" or noise_state = "none"')
    if cfg.downselect.policy == "smc" and cfg.downselect.constraint == "none":
        raise ConfigError('downselect.policy = "smc" with constraint = "none": the weighted posterior needs '
                          'redundant data to weigh by; use policy = "instar" (one a-priori Monte Carlo iteration)')
    if cfg.downselect.policy == "smc":
        for section in ("fads", "attribution"):
            if getattr(cfg, section).enabled:
                raise ConfigError(
                    f"{section}.enabled = true with downselect.policy = \"smc\": the {section} stage runs an "
                    "unweighted Monte Carlo over the last iteration's valid cases, which is not the smc "
                    f"posterior (a weighted sample pooled over generations); set {section}.enabled = false, "
                    "or use policy = \"instar\"")
        if cfg.smc.max_cases < cfg.smc.cases:
            raise ConfigError(f"smc.max_cases = {cfg.smc.max_cases}: must be at least smc.cases = {cfg.smc.cases}")
        if cfg.smc.target_ess > cfg.smc.max_total_cases:
            raise ConfigError(f"smc.target_ess = {cfg.smc.target_ess:g}: an effective sample size never exceeds "
                              f"the cases simulated; keep it at most smc.max_total_cases = {cfg.smc.max_total_cases}")


@dataclass(frozen=True)
class LoadedConfig:
    """A config with its source text and the directory relative paths are resolved against."""

    config: RunConfig
    text: str
    path: Path

    @property
    def base(self) -> Path:
        return self.path.parent

    def resolve(self, rel: str) -> Path:
        p = Path(rel).expanduser()
        return p if p.is_absolute() else (self.base / p).resolve()

    @property
    def store_path(self) -> Path:
        return self.resolve(self.config.out or f"runs/{self.config.name}.zarr")


def to_toml(cfg: RunConfig) -> str:
    """A TOML text that parses back to ``cfg``: its non-default fields and its labels."""
    data = cfg.identity()
    for key in ("name", "description", "out"):
        if getattr(cfg, key):
            data[key] = getattr(cfg, key)
    fl = _non_default(cfg.flight)
    if fl:
        data["flight"] = fl
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
    lines = [f"{k} = {_toml_value(v)}" for k, v in sorted(scalars.items())]

    def table(prefix, d):
        flat = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if flat:
            lines.append(f"\n[{prefix}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in sorted(flat.items()))
        for k, v in sorted(d.items()):
            if isinstance(v, dict):
                table(f"{prefix}.{k}", v)

    for k, v in sorted(data.items()):
        if isinstance(v, dict):
            table(k, v)
    return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ConfigError(f"to_toml: cannot write {v!r}")


def read_text(path: Path, what: str) -> str:
    """The UTF-8 text of a file, or a ConfigError that names the file and what is wrong."""
    try:
        return path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"{what} {path} is a directory, not a file") from None
    except PermissionError:
        raise ConfigError(f"{what} {path} is not readable (permission denied)") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{what} {path} is not UTF-8 text (byte {exc.start}: {exc.reason}); "
                          "save it as UTF-8") from None


def load_config(path) -> LoadedConfig:
    """Read and validate a pipeline TOML file."""
    path = Path(path)
    text = read_text(path, "config file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    try:
        cfg = parse_config(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return LoadedConfig(cfg, text, path.resolve())
