"""The MSL strapdown problem: an IMU record integrated by inertial navigation from a dispersed
initial state with dispersed sensor errors, the atmosphere reconstructed along the way, the
landing point scored against the measured site (method.md §4-6; the dissertation's case).

The case vector (:data:`LAYOUT` parts): ``state`` — the 9 initial-state parameters (position,
velocity, 3-2-1 Euler angles of the vehicle frame in M, at the a-priori epoch); ``imu_errors``
— the 15 IMU errors (method.md §3); ``atmosphere`` — the atmosphere-only inputs switched on in
[dispersions] (P0, mass offset, the Pinier C_A draws), drawn from their own laws in every
iteration. Building the problem checks the config against the flight (every inconsistency is
a ConfigError naming the field) before a cluster starts.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from instar_dask.constants import MARS_OMEGA_RAD_S
from instar_dask.core.atmosphere import ATM_QUANTITIES
from instar_dask.errors import ConfigError
from instar_dask.inputs.schema import IMU_PARAM_NAMES, IMU_PARAM_UNITS, STATE_NAMES, STATE_UNITS
from instar_dask.problems.constraints import LandingSite, NoConstraint
from instar_dask.problems.problem import CaseLayout, Part, Prior, Problem, Simulated, Simulator
from instar_dask.problems.sampling import ExtraParameter, Gaussian, cp_table_seed

STATE10 = ("r_x", "r_y", "r_z", "v_x", "v_y", "v_z", "q_1", "q_2", "q_3", "q_4")
# status codes of a case (the cases group's ``status``), from the kernel's counts
STATUS_MEANINGS = ("ok", "non_finite_state", "atmosphere_out_of_table", "atmosphere_not_converged")
# atmosphere-only inputs: the per-case atmosphere parameter column each one fills
# ([P0, mass offset, eps, A, f, phase, L], core.atmosphere.ATM_PARAM_NAMES)
ATM_COLUMN = {"P0": 0, "mass_offset": 1, "ca_eps": 2, "ca_amplitude": 3, "ca_period": 4, "ca_phase": 5}


def _event(tree, name_or_time: str, field_path: str) -> float:
    from instar_dask.inputs.flight import event_times

    if name_or_time == "p0_time":
        return float(tree["p0_time"])
    ev = event_times(tree)
    if name_or_time in ev:
        return ev[name_or_time]
    try:
        return float(name_or_time)
    except ValueError:
        raise ConfigError(f"{field_path}: {name_or_time!r} is neither an event of the flight ({sorted(ev)}), "
                          "'p0_time' nor a time in seconds") from None


def atmosphere_dispersions(d, tree, aero) -> tuple[tuple[ExtraParameter, ...], tuple[float, ...]]:
    """Extra (atmosphere-only) dispersed inputs and the undispersed per-case atmosphere
    parameters [P0, mass offset, eps, A, f, phase, L] (method.md §5, §7)."""
    p0 = float(tree["p0"])
    extras = []
    if d.p0:
        extras.append(ExtraParameter("P0", "Pa", "norm", (), p0, p0 * float(tree["p0_sigma_rel"])))
    if d.mass:
        extras.append(ExtraParameter("mass_offset", "kg", "norm", (), 0.0, float(tree["mass_sigma"])))
    if d.ca:
        (e0, e1), (a0, a1) = aero.pinier_epsilon, aero.pinier_amplitude
        (t0, t1), (f0, f1) = aero.pinier_period_s, aero.pinier_phase_rad
        extras += [ExtraParameter("ca_eps", "1", "uniform", (), e0, e1 - e0),
                   ExtraParameter("ca_amplitude", "1", "uniform", (), a0, a1 - a0),
                   ExtraParameter("ca_period", "s", "uniform", (), t0, t1 - t0),
                   ExtraParameter("ca_phase", "rad", "uniform", (), f0, f1 - f0)]
    return tuple(extras), (p0, 0.0, 0.0, 0.0, 0.0, 0.0, float(d.ca_L))


def atmosphere_params(extra_names, atm_base, extra_values: np.ndarray) -> np.ndarray:
    """Per-case atmosphere parameters (n, 7) from the realised extra parameters (n, n_extra)."""
    out = np.tile(np.asarray(atm_base, float), (extra_values.shape[0], 1))
    for j, name in enumerate(extra_names):
        out[:, ATM_COLUMN[name]] = 1.0 / extra_values[:, j] if name == "ca_period" else extra_values[:, j]
    return out


def apriori_gaussian(apriori_state: np.ndarray, state_cov: np.ndarray, imu_sigma: np.ndarray, *,
                     disperse_state: bool = True, disperse_imu: bool = True) -> Gaussian:
    """Iteration-0 dispersion of the 24 trajectory parameters: block-diag(state cov, IMU sigma^2)."""
    cov = np.zeros((24, 24))
    if disperse_state:
        cov[:9, :9] = state_cov
    if disperse_imu:
        cov[9:, 9:] = np.diag(np.asarray(imu_sigma) ** 2)
    mean = np.concatenate([apriori_state, np.zeros(15)])
    return Gaussian(mean, cov, STATE_NAMES + IMU_PARAM_NAMES)


def usable_start(specific_force: np.ndarray, time: np.ndarray, t_from: float, threshold: float) -> float:
    """First time at or after ``t_from`` where the 1 s running mean of the sensed acceleration's
    magnitude reaches ``threshold`` [m/s^2] (the start of the usable window), or +inf."""
    t = np.asarray(time)
    i0 = int(np.searchsorted(t, t_from))
    a = np.linalg.norm(np.asarray(specific_force)[i0:], axis=1)
    if a.size == 0:
        return math.inf
    n = max(1, int(round(1.0 / float(np.median(np.diff(t[: min(t.size, 1000)]))))))
    mean = np.convolve(a, np.ones(n) / n, mode="valid") if a.size >= n else a
    hit = np.flatnonzero(mean >= threshold)
    return float(t[i0 + hit[0]]) if hit.size else math.inf


@dataclass(frozen=True)
class MslRecipe:
    """What a task carries to rebuild the MSL simulator once per worker (paths, digest,
    settings; never the prepared record)."""

    flight_path: str
    flight_digest: str
    aerodb_path: str
    coarse_factor: int
    coast_window: tuple[float, float] | None
    start_time: float  # the a-priori epoch [s after t0]
    end_time: float  # the landing time [s after t0]
    output_cadence_s: float
    atmosphere_window: tuple[float, float] | None
    mach_tolerance: float
    max_iterations: int
    coefficients: tuple[float, float, float, float]  # Hamming (A1, A2, a1, a2)
    count_from_s: float | None  # start of the usable window (status counts)
    atmosphere_fail: bool  # out of table in the usable window: the case's atmosphere is NaN
    extra_names: tuple[str, ...]  # the atmosphere-only parameters, in case-vector order
    atm_base: tuple[float, ...]  # undispersed [P0, mass offset, eps, A, f, phase, L]
    layout: CaseLayout | None = None  # the case vector's parts (state, imu_errors, atmosphere)
    cp_tables: bool = False  # store each case's Cp-table seed (FADS, method.md §7)

    def build(self) -> MslSimulator:
        return MslSimulator(self)


class MslSimulator(Simulator):
    """The prepared IMU record, output steps and atmosphere tables of one flight."""

    status_meanings = STATUS_MEANINGS

    def __init__(self, recipe: MslRecipe):
        from instar_dask.core.navigation import STATUS_NAMES, output_steps
        from instar_dask.inputs.aerodb import load_aerodb
        from instar_dask.inputs.flight import event_times, imu_record, load_flight
        from instar_dask.problems.strapdown import AtmosphereSetup, StepSchedule, prepare_imu

        self.recipe = r = recipe
        tree = load_flight(r.flight_path)
        self.record = rec = imu_record(tree)
        self.prep = prepare_imu(rec, StepSchedule(r.coarse_factor, r.coast_window), start_time=r.start_time,
                                end_time=r.end_time, coefficients=r.coefficients)
        self.steps = output_steps(rec.time[: self.prep.last_step + 1], r.output_cadence_s,
                                  tuple(event_times(tree).values()))
        self.atm = None
        if r.atmosphere_window is not None:
            aero = load_aerodb(r.aerodb_path)
            self.atm = AtmosphereSetup(
                window_s=r.atmosphere_window, ca_mach=aero.mach, ca_alpha_total=aero.alpha_t, ca_table=aero.ca,
                mass_time_s=np.asarray(tree["mass_time"].values, float), mass_kg=np.asarray(tree["mass"].values, float),
                reference_area_m2=float(tree["reference_area"]), mach_tol=r.mach_tolerance,
                max_iter=r.max_iterations, count_from_s=r.count_from_s)
        self.status_names = STATUS_NAMES
        th = MARS_OMEGA_RAD_S * r.end_time
        self._c, self._s = math.cos(th), math.sin(th)

    # --- the engine's interface -------------------------------------------------------------
    def simulate(self, params, *, profiles=True, full=True, kernel="auto", steps=None, stop=False) -> Simulated:
        from instar_dask.problems.strapdown import LANES, reconstruct_block

        params = np.atleast_2d(np.asarray(params, float))
        lay = self.recipe.layout
        atm = self.atm if full else None
        par = None if atm is None else atmosphere_params(
            self.recipe.extra_names, self.recipe.atm_base,
            lay.of(params, "atmosphere") if lay.has("atmosphere") else params[:, :0])
        out_steps = (self.steps if profiles else self.steps[-1:]) if steps is None else steps
        if kernel == "auto":
            kernel = "reference" if params.shape[0] <= LANES // 2 else "batched"
        res = reconstruct_block(self.prep, lay.of(params, "state"), lay.of(params, "imu_errors"),
                                coefficients=self.recipe.coefficients,
                                output_steps=out_steps, atmosphere=atm, atm_params=par, kernel=kernel,
                                stop_at_last_output=stop)
        prof = res.profiles
        if prof is not None and atm is not None and self.recipe.atmosphere_fail:
            # out_of_table = "fail": a case whose C_A lookup left the table inside the usable
            # window keeps its trajectory but not its atmosphere
            failed = res.status[:, list(self.status_names).index("atm_out_of_table")] > 0
            prof = prof.copy()
            for q in ATM_QUANTITIES:
                prof[failed, :, res.quantities.index(q)] = np.nan
        return Simulated(landing=self.landing_mcmf(res.final_state[:, :3]), outputs={"final_state": res.final_state},
                         status=res.status, profiles=prof if profiles or steps is not None else None,
                         quantities=res.quantities, times=res.time)

    def landing_mcmf(self, r_M: np.ndarray) -> np.ndarray:
        """M-frame positions (n, 3) at the landing time rotated into MCMF, elementwise (no BLAS:
        per-case results must not depend on the batch size)."""
        c, s = self._c, self._s
        r = np.asarray(r_M, dtype=float)
        return np.stack([c * r[:, 0] + s * r[:, 1], -s * r[:, 0] + c * r[:, 1], r[:, 2]], axis=1)

    def status_code(self, status):
        col = {n: i for i, n in enumerate(self.status_names)}
        code = np.zeros(status.shape[0], dtype=np.int8)
        code[status[:, col["atm_not_converged"]] > 0] = 3
        code[status[:, col["atm_out_of_table"]] > 0] = 2
        code[status[:, col["nonfinite_state"]] > 0] = 1
        return code

    def profile_quantities(self, full=True):
        from instar_dask.core.navigation import N_NAV_Q, QUANTITIES, UNITS

        n = len(QUANTITIES) if (self.atm is not None and full) else N_NAV_Q
        return QUANTITIES[:n], UNITS[:n]

    def output_times(self):
        return self.prep.time[self.steps]

    def case_outputs(self):
        out = {"final_state": (("state10",), (10,), "float64",
                               {"long_name": "state at the landing time [r m, v m s-1, q] in M", "frame": "M"})}
        if self.recipe.cp_tables:
            out["cp_seed"] = ((), (), "uint64", {"long_name": "seed of the case's Cp-table perturbation "
                                                               "(instar_dask.problems.sampling.perturb_cp_table)"})
        return out

    def coordinates(self):
        return {"state10": list(STATE10), "status_kind": list(self.status_names)}

    def per_case(self, seed: int, iteration: int, cases: np.ndarray) -> dict:
        if not self.recipe.cp_tables:
            return {}
        return {"cp_seed": np.array([cp_table_seed(seed, iteration, int(c)) for c in cases], dtype=np.uint64)}

    # --- the MSL stages (attribution, FADS) ---------------------------------------------------
    def on_altitude(self, params, grid, quantities=("density", "pressure", "temperature")) -> dict:
        """Integrate parameter rows (n, p) with the atmosphere; ``quantities`` on the altitude
        ``grid`` {q: (n, k)} along each case's descent (uncertainty attribution)."""
        from instar_dask.stats.bands import AltitudeResampler

        sim = self.simulate(params, profiles=True, full=True)
        prof = sim.profiles
        to_alt = AltitudeResampler(prof[:, :, sim.quantities.index("altitude")], grid)
        return {q: to_alt(prof[:, :, sim.quantities.index(q)]) for q in quantities}

    def at_times(self, params, times, quantities) -> dict:
        """``quantities`` at arbitrary ``times`` [s after t0] of parameter rows (n, p), linear
        between the two integration steps around each time: {q: (n, len(times))}. For another
        instrument's time tags (MEADS at 8 Hz): the stored profiles' cadence would alias the
        vehicle's attitude oscillation (1.1 Hz on the synthetic flight) into a slow false wiggle."""
        prep = self.prep
        t = np.asarray(times, float)
        g = prep.time[prep.first_step:prep.last_step + 1]
        i = np.clip(np.searchsorted(g, t, side="right") - 1, 0, g.size - 2)
        steps = np.unique(np.concatenate([i, i + 1])) + prep.first_step
        sim = self.simulate(params, profiles=True, full=True, steps=steps, stop=True)
        return {q: np.stack([np.interp(t, sim.times, row) for row in sim.profiles[:, :, sim.quantities.index(q)]])
                for q in quantities}


@dataclass
class MslStrapdown(Problem):
    """The MSL strapdown problem (see the module docstring); build with :meth:`from_config`."""

    kind = "msl_strapdown"
    settings: MslRecipe | None = None
    tree: object = None  # the flight (xarray.DataTree), truth group included
    readout_noise: float = math.nan  # IMU per-sample readout noise [m/s^2]
    events: dict = field(default_factory=dict)
    landing_noise_mc: tuple = ()  # (nominal, samples, seed) of the landing noise term's Monte Carlo, if any

    @classmethod
    def from_config(cls, lc, *, flight_path: Path | None = None, aerodb_path: Path | None = None,
                    landing_noise: bool = True) -> MslStrapdown:
        """Load the flight and the aerodatabase and check the config against them
        (``landing_noise=False``: without the landing noise term's Monte Carlo)."""
        from instar_dask.core.frames import areocentric_to_cartesian
        from instar_dask.inputs.flight import event_times
        from instar_dask.inputs.msl import load_msl
        from instar_dask.stats.bands import readout_noise
        from instar_dask.store import digest_path

        cfg = lc.config
        flight_path, aerodb_path, tree = _inputs(lc, flight_path, aerodb_path)
        events = event_times(tree)
        t = np.asarray(tree["imu_time"].values, float)
        epoch, t_land = _epoch_and_landing(cfg, tree, events, t, flight_path)
        nav, atm = cfg.navigation, cfg.atmosphere
        factor = _coast_factor(nav, float(np.median(np.diff(t[:1000]))), epoch, float(t[-1]))
        window = _atmosphere_window(atm, tree, epoch, float(t[-1]))
        _check_fads(cfg, tree, flight_path, window, float(t[0]), float(t[-1]))
        noise = readout_noise(tree["specific_force"].values, t, before_s=window[0] if window else t[0] + 500.0)
        count_from = None
        if window is not None and np.isfinite(noise):
            count_from = usable_start(tree["specific_force"].values, t, window[0], atm.usable_noise_multiple * noise)
        site = areocentric_to_cartesian(float(tree["landing_latitude"]), float(tree["landing_longitude"]),
                                        float(tree["landing_radius"]))
        radius = cfg.downselect.radius_m or float(tree["landing_uncertainty"])
        if not radius > 0:
            raise ConfigError(f"downselect.radius_m is 0 and the flight's landing_uncertainty is {radius} m; give "
                              "a positive radius")
        state = np.concatenate([tree["apriori_position"].values, tree["apriori_velocity"].values,
                                tree["apriori_euler321"].values])
        msl, d = load_msl(), cfg.dispersions
        gauss = apriori_gaussian(state, tree["apriori_covariance"].values, msl.imu_errors.sigma * d.imu_sigma_scale,
                                 disperse_state=d.initial_state, disperse_imu=d.imu_errors)
        extras, atm_base = atmosphere_dispersions(d, tree, msl.aero)
        layout = CaseLayout((Part("state", STATE_NAMES, STATE_UNITS), Part("imu_errors", IMU_PARAM_NAMES, IMU_PARAM_UNITS))
                            + ((Part("atmosphere", tuple(e.name for e in extras), tuple(e.units for e in extras),
                                     constrained=False),) if extras else ()))
        digests = {"flight": digest_path(flight_path), "aerodb": digest_path(aerodb_path)}
        recipe = MslRecipe(
            flight_path=str(flight_path), flight_digest=digests["flight"], aerodb_path=str(aerodb_path),
            coarse_factor=factor, coast_window=(float(t[0]), nav.coast_end_s) if factor > 1 else None,
            start_time=epoch, end_time=t_land, output_cadence_s=nav.output_cadence_s, atmosphere_window=window,
            mach_tolerance=atm.mach_tolerance, max_iterations=atm.max_iterations, coefficients=_coefficients(nav),
            count_from_s=count_from, atmosphere_fail=atm.out_of_table == "fail",
            extra_names=tuple(e.name for e in extras), atm_base=atm_base, layout=layout, cp_tables=d.cp)
        constraint = NoConstraint() if cfg.downselect.constraint == "none" else \
            LandingSite(site, t_land, radius, cfg.downselect.mode)
        noise_mc = ()
        if cfg.downselect.landing_noise == "imu" and landing_noise and constraint.name == "landing_site":
            noise_mc = (np.asarray(gauss.mean, float), cfg.downselect.landing_noise_samples, cfg.seed)
            constraint = dataclasses.replace(constraint, noise_cov_m2=_imu_noise_cov(recipe, *noise_mc))
        return cls(layout=layout, prior=Prior(gauss, extras), constraint=constraint,
                   inputs={"flight": flight_path, "aerodb": aerodb_path}, digests=digests, settings=recipe,
                   tree=tree, readout_noise=noise, events=events, landing_noise_mc=noise_mc)

    def landing_noise_scatter(self):
        """The landing noise term's noise-only Monte Carlo (problems.imu_noise.NoiseScatter)."""
        if not self.landing_noise_mc:
            raise ValueError('this problem has no landing noise term ([downselect] landing_noise = "none")')
        return imu_noise_scatter(self.settings, *self.landing_noise_mc)

    def profile_conditioning(self, seed, iterations, cases, times):
        """With the landing noise term: the cases' navigation profiles conditioned on their own
        noise draws (problems.imu_noise.ProfileConditioning); the atmosphere's pass unchanged."""
        if not self.landing_noise_mc:
            return None
        from instar_dask.problems.imu_noise import ProfileConditioning
        from instar_dask.problems.sampling import landing_noise_normals, noise_residual_picks

        scatter = self.landing_noise_scatter()
        gain, resid = scatter.profile_law()
        times = np.asarray(times, float)
        if not np.array_equal(times, scatter.times):
            gain, resid = _on_times(gain, scatter.times, times, 0), _on_times(resid, scatter.times, times, 1)
        its, cases = np.asarray(iterations, np.int64), np.asarray(cases, np.int64)
        eps, pick = np.empty((cases.size, 3)), np.empty(cases.size, dtype=np.int64)
        for k in np.unique(its):
            sel = its == k
            eps[sel] = self.constraint.noise_offsets(landing_noise_normals(seed, int(k), cases[sel]))
            pick[sel] = noise_residual_picks(seed, int(k), cases[sel], resid.shape[0])
        return ProfileConditioning(scatter.quantities, gain, resid, eps, pick)

    @classmethod
    def warm_up(cls, lc, flight_path: Path | None = None) -> None:
        """The kernels of a run of ``lc`` on a stand-in flight (inputs.standin; or on
        ``flight_path``): the scoring pass (batched, final state only), the nominal (one-case,
        final state only) and the profile passes of both kernels with every stage (which of
        the two a block calls depends on its valid count)."""
        import tempfile

        from instar_dask.inputs.standin import write_standin_flight

        with tempfile.TemporaryDirectory(prefix="instar-standin-") as tmp:
            problem = cls.from_config(lc, flight_path=flight_path or write_standin_flight(Path(tmp) / "standin.zarr"),
                                      landing_noise=False)
            sim = problem.recipe().build()
            g = problem.prior.gaussian
            x = np.concatenate([np.asarray(g.mean, float), [e.law().median() for e in problem.prior.extras]])[None, :]
            for kernel in ("batched", "reference"):
                sim.simulate(x, profiles=False, full=False, kernel=kernel)
                sim.simulate(x, profiles=True, full=True, kernel=kernel)

    def recipe(self) -> MslRecipe:
        return self.settings

    def describe(self) -> dict:
        r = self.settings
        return super().describe() | {
            "events": self.events, "apriori_epoch_s": r.start_time, "landing_time_s": r.end_time,
            "atmosphere_window_s": list(r.atmosphere_window) if r.atmosphere_window else None,
            "usable_window_start_s": r.count_from_s, "readout_noise_mps2": self.readout_noise,
            "integrator": list(r.coefficients), "coarse_factor": r.coarse_factor,
            "coast_window_s": list(r.coast_window) if r.coast_window else None,
            "output_cadence_s": r.output_cadence_s, "mach_tolerance": r.mach_tolerance,
            "max_iterations": r.max_iterations, "atmosphere_out_of_table": "fail" if r.atmosphere_fail else "clamp",
            "has_truth": "truth" in self.tree.children}

    def truth_parameters(self) -> dict:
        if "truth" not in self.tree.children:
            return {}
        tr = self.tree["truth"]
        vals = np.concatenate([tr["initial_state"].values, tr["imu_errors"].values])
        return {n: float(v) for n, v in zip(self.layout.names, vals, strict=False)}

    def truth_comparison(self, summary_time, summary_altitude):
        from instar_dask.stats.bands import truth_comparison

        if "truth" not in self.tree.children or self.settings.atmosphere_window is None:
            return None
        return truth_comparison(self.tree["truth"], summary_time, summary_altitude, noise_mps2=self.readout_noise,
                                window=self.settings.atmosphere_window)


_NOISE_MC: dict = {}  # (flight digest, arc, integrator, nominal, samples, seed) -> NoiseScatter (a process's memo)
_NOISE_MC_KEEP = 2  # the memo keeps the latest few (a study's flights each have their own)


def imu_noise_scatter(recipe: MslRecipe, mean: np.ndarray, samples: int, seed: int):
    """The noise-only Monte Carlo of the landing noise term (problems.imu_noise.NoiseScatter):
    the nominal ``mean`` reconstructed from the flight plus ``samples`` realisations of MSL's IMU
    noise law, memoised per process."""
    import logging
    import time

    from instar_dask.inputs.msl import ImuNoiseLaw
    from instar_dask.problems.imu_noise import noise_scatter

    mean = np.asarray(mean, float)
    key = (recipe.flight_digest, recipe.start_time, recipe.end_time, recipe.coarse_factor, recipe.coast_window,
           recipe.coefficients, recipe.output_cadence_s, mean.tobytes(), samples, seed)
    if key not in _NOISE_MC:
        t0 = time.perf_counter()
        sim = recipe.build()
        scatter = noise_scatter(sim, mean, ImuNoiseLaw.msl(float(sim.record.dt)), samples, seed)
        while len(_NOISE_MC) >= _NOISE_MC_KEEP:
            _NOISE_MC.pop(next(iter(_NOISE_MC)))
        _NOISE_MC[key] = scatter
        logging.getLogger("instar_dask").info(
            "landing noise term: %d IMU-noise realisations of the nominal land with an rms scatter of %.1f m "
            "(%.1f s)", samples, math.sqrt(np.trace(scatter.covariance)), time.perf_counter() - t0)
    return _NOISE_MC[key]


def _imu_noise_cov(recipe: MslRecipe, mean: np.ndarray, samples: int, seed: int) -> np.ndarray:
    """Σ_ε (3, 3) [m²] of the landing noise term (:func:`imu_noise_scatter`)."""
    return imu_noise_scatter(recipe, mean, samples, seed).covariance


def _on_times(a: np.ndarray, src: np.ndarray, dst: np.ndarray, axis: int) -> np.ndarray:
    """``a`` sampled at times ``src`` along ``axis``, linearly interpolated to times ``dst``."""
    i = np.clip(np.searchsorted(src, dst, side="right") - 1, 0, src.size - 2)
    w = np.clip((dst - src[i]) / (src[i + 1] - src[i]), 0.0, 1.0)
    shape = [1] * a.ndim
    shape[axis] = dst.size
    w = w.reshape(shape)
    return np.take(a, i, axis=axis) * (1.0 - w) + np.take(a, i + 1, axis=axis) * w


def _inputs(lc, flight_path, aerodb_path):
    """(flight path, aerodatabase path, the flight loaded and validated); both files checked."""
    from instar_dask.inputs.aerodb import default_aerodb_path, load_aerodb
    from instar_dask.inputs.flight import load_flight

    cfg = lc.config
    flight_path = Path(flight_path) if flight_path is not None else lc.resolve(cfg.flight.path)
    aerodb_path = Path(aerodb_path) if aerodb_path is not None else (
        lc.resolve(cfg.flight.aerodb) if cfg.flight.aerodb else default_aerodb_path())
    if not flight_path.exists():
        raise FileNotFoundError(f"flight.path = {cfg.flight.path!r}: {flight_path} does not exist; build one with "
                                f"`instar-dask synth --out {flight_path}` or add a [flight.synthetic] recipe")
    if not aerodb_path.exists():
        raise FileNotFoundError(f"flight.aerodb: {aerodb_path} does not exist")
    tree = load_flight(flight_path)
    load_aerodb(aerodb_path)  # a bad table set fails here, not in a worker
    return flight_path, aerodb_path, tree


def _epoch_and_landing(cfg, tree, events: dict, t: np.ndarray, flight_path) -> tuple[float, float]:
    """The a-priori epoch and the landing time, both checked against the IMU record."""
    t_start, t_end = float(t[0]), float(t[-1])
    dt = float(np.median(np.diff(t[:1000])))
    epoch = float(tree["apriori_epoch"])
    if not t_start - 1e-6 * dt <= epoch < t_end:
        raise ConfigError(f"apriori_epoch = {epoch} s of {flight_path} is outside its IMU record "
                          f"[{t_start}, {t_end}] s; the initial state must lie inside the record")
    t_land = events.get("touchdown", t_end)
    if cfg.downselect.constraint == "landing_site" and not epoch < t_land <= t_end + 1e-6 * dt:
        raise ConfigError(f"downselect.constraint = 'landing_site': the touchdown time {t_land} s must lie "
                          f"after the a-priori epoch {epoch} s and inside the IMU record (ends {t_end} s)")
    return epoch, t_land


def _atmosphere_window(atm, tree, epoch: float, t_end: float) -> tuple[float, float] | None:
    if not atm.enabled:
        return None
    window = (_event(tree, atm.start, "atmosphere.start"), _event(tree, atm.end, "atmosphere.end"))
    if not epoch <= window[0] < window[1] <= t_end:
        raise ConfigError(f"atmosphere.start / atmosphere.end = {atm.start!r} / {atm.end!r} give the window "
                          f"{window[0]} .. {window[1]} s; it must be non-empty and inside the IMU record "
                          f"({epoch} .. {t_end} s)")
    return window


def _coefficients(nav) -> tuple[float, float, float, float]:
    from instar_dask.core.integrator import check_coefficients, hamming_coefficients

    ig = nav.integrator
    coefficients = (ig.A1, ig.A2, ig.a1, ig.a2)
    try:
        check_coefficients(hamming_coefficients(*coefficients))
    except ValueError as exc:
        raise ConfigError(f"navigation.integrator: {exc}") from None
    return coefficients


def _coast_factor(nav, dt: float, epoch: float, t_end: float) -> int:
    if not nav.coast_step_s:
        if nav.output_cadence_s < dt * (1 - 1e-6):
            raise ConfigError(f"navigation.output_cadence_s = {nav.output_cadence_s} s is shorter than the IMU step "
                              f"{dt:.6g} s; give at least one step")
        return 1
    factor = int(round(nav.coast_step_s / dt))
    if factor < 2 or abs(factor * dt - nav.coast_step_s) > 1e-6 * nav.coast_step_s + 1e-9:
        raise ConfigError(f"navigation.coast_step_s = {nav.coast_step_s} s must be a whole multiple (>= 2) of "
                          f"the IMU step {dt:.6g} s, or 0; e.g. {max(2, factor) * dt:.6g}")
    if not epoch < nav.coast_end_s <= t_end:
        raise ConfigError(f"navigation.coast_end_s = {nav.coast_end_s} s must lie inside the IMU record "
                          f"after the a-priori epoch ({epoch} .. {t_end} s)")
    if nav.output_cadence_s < dt * (1 - 1e-6):
        raise ConfigError(f"navigation.output_cadence_s = {nav.output_cadence_s} s is shorter than the IMU step "
                          f"{dt:.6g} s; give at least one step")
    return factor


def _check_fads(cfg, tree, flight_path, window, t_start: float, t_end: float) -> None:
    if not cfg.fads.enabled:
        return
    if "meads_time" not in tree or "meads_pressure" not in tree:
        raise ConfigError(f"fads.enabled: the flight {flight_path} has no MEADS data (meads_time, meads_pressure); "
                          "switch [fads] off")
    mt = np.asarray(tree["meads_time"].values)
    if mt.size and not (t_start <= np.nanmin(mt) and np.nanmax(mt) <= t_end):
        raise ConfigError(f"fads.enabled: the MEADS record ({np.nanmin(mt)} .. {np.nanmax(mt)} s) of "
                          f"{flight_path} is not inside its IMU record ({t_start} .. {t_end} s)")
    if window is None:
        raise ConfigError("fads.enabled needs the atmosphere ([atmosphere] enabled = true): the estimator "
                          "starts from INSTAR's velocity and hydrostatic pressure")
