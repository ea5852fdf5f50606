"""Compose an INSTAR run from a config: flight, dispersions, iterations, store (method.md §6).

``run(loaded_config, client, ...)`` takes an injected Dask client (the CLI makes one: an
in-process LocalCluster by default, or an existing scheduler). The engine per iteration:
disperse about (mu_k, Gamma_k) -> integrate -> atmosphere -> score -> write (one graph of block
tasks) -> gather scores -> ``instar`` update -> next graph, until the valid fraction reaches the
threshold. Everything is resumable: completed iterations and blocks are skipped on rerun.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from instar_dask import __version__, bands
from instar_dask.config import LoadedConfig
from instar_dask.downselect import LandingSite, TooFewValidCases, instar_update, should_stop
from instar_dask.rounds import BlockSpec, Inputs, run_iteration
from instar_dask.sampling import (
    N_TRAJECTORY,
    TRAJECTORY_NAMES,
    TRAJECTORY_UNITS,
    ExtraParameter,
    Gaussian,
    apriori_gaussian,
)
from instar_dask.store import RunStore, StoreMismatch, iteration_group

# one pass with outputs and atmosphere for every case beats scoring first and re-running the
# kept ones once more than about a third of the cases are kept (atmosphere ~2x navigation)
SINGLE_PASS_ABOVE = 0.3


@dataclass
class RunOutcome:
    status: str  # "complete", "already complete"
    path: Path
    summary: dict


def digest_path(path: Path) -> str:
    """SHA-256 over a file, or over the sorted relative paths and bytes of a directory."""
    h = hashlib.sha256()
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        h.update(str(f.relative_to(path) if path.is_dir() else f.name).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def ensure_flight(lc: LoadedConfig, *, progress=None) -> Path:
    """The config's flight file; a synthetic flight named by the config is built when absent."""
    cfg = lc.config.flight
    path = lc.resolve(cfg.path)
    if path.exists():
        return path
    if cfg.synthetic is None:
        raise FileNotFoundError(f"flight.path = {cfg.path!r}: {path} does not exist; build one with "
                                f"`instar-dask synth --out {path}` or add a [flight.synthetic] recipe")
    from instar_dask.flight import write_flight
    from instar_dask.synth.generator import SynthSettings, generate

    s = SynthSettings(seed=cfg.synthetic.seed)
    if cfg.synthetic.perfect:
        s = s.perfect()
    print(f"building synthetic flight {path} (seed {s.seed}) ...", file=sys.stderr)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_flight(generate(s, progress=progress), path)
    return path


def _event(tree, name_or_time: str) -> float:
    from instar_dask.flight import event_times

    if name_or_time == "p0_time":
        return float(tree["p0_time"])
    ev = event_times(tree)
    if name_or_time in ev:
        return ev[name_or_time]
    try:
        return float(name_or_time)
    except ValueError:
        from instar_dask.errors import ConfigError

        raise ConfigError(f"atmosphere window: {name_or_time!r} is neither an event ({sorted(ev)}), "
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


def _versions() -> dict:
    from importlib.metadata import version

    return {"instar_dask": __version__} | {p: version(p) for p in ("numpy", "numba", "dask", "distributed",
                                                                     "xarray", "zarr", "scipy")}


class Plan:
    """Everything fixed before the first task: inputs, a-priori dispersion, constraint, specs."""

    def __init__(self, lc: LoadedConfig, flight_path: Path, aerodb_path: Path | None = None):
        from instar_dask.aerodb import default_aerodb_path
        from instar_dask.flight import event_times, load_flight
        from instar_dask.msl import load_msl

        self.lc, cfg = lc, lc.config
        self.flight_path = flight_path
        tree = load_flight(flight_path)
        self.tree = tree
        events = event_times(tree)
        self.t_land = events.get("touchdown", float(tree["imu_time"].values[-1]))
        aerodb = aerodb_path or (lc.resolve(cfg.flight.aerodb) if cfg.flight.aerodb else default_aerodb_path())
        self.aerodb_path = Path(aerodb)
        if not self.aerodb_path.exists():
            raise FileNotFoundError(f"flight.aerodb: {self.aerodb_path} does not exist")
        self.digests = {"flight": digest_path(flight_path), "aerodb": digest_path(self.aerodb_path)}
        nav = cfg.navigation
        dt = float(np.median(np.diff(tree["imu_time"].values[:1000])))
        factor = max(1, int(round(nav.coast_step_s / dt))) if nav.coast_step_s else 1
        t0 = float(tree["imu_time"].values[0])
        atm = cfg.atmosphere
        window = (_event(tree, atm.start), _event(tree, atm.end)) if atm.enabled else None
        self.inputs = Inputs(
            flight_path=str(flight_path), flight_digest=self.digests["flight"], aerodb_path=str(self.aerodb_path),
            coarse_factor=factor, coast_window=(t0, nav.coast_end_s) if factor > 1 else None,
            end_time=self.t_land, output_cadence_s=nav.output_cadence_s, output_extra_times=(),
            atmosphere_window=window, mach_tolerance=atm.mach_tolerance, max_iterations=atm.max_iterations)
        from instar_dask.core.frames import areocentric_to_cartesian

        site = areocentric_to_cartesian(float(tree["landing_latitude"]), float(tree["landing_longitude"]),
                                        float(tree["landing_radius"]))
        radius = cfg.downselect.radius_m or float(tree["landing_uncertainty"])
        self.constraint = LandingSite(site, self.t_land, radius, cfg.downselect.mode)
        state = np.concatenate([tree["apriori_position"].values, tree["apriori_velocity"].values,
                                tree["apriori_euler321"].values])
        imu_sigma = load_msl().imu_errors.sigma * cfg.dispersions.imu_sigma_scale
        self.apriori = apriori_gaussian(state, tree["apriori_covariance"].values, imu_sigma,
                                        disperse_state=cfg.dispersions.initial_state,
                                        disperse_imu=cfg.dispersions.imu_errors)
        self.extras, self.atm_base = atmosphere_dispersions(cfg.dispersions, tree, load_msl().aero)
        self.param_names = TRAJECTORY_NAMES + tuple(e.name for e in self.extras)
        self.param_units = TRAJECTORY_UNITS + tuple(e.units for e in self.extras)
        from instar_dask.bands import readout_noise

        self.readout_noise = readout_noise(tree["specific_force"].values, tree["imu_time"].values,
                                           before_s=window[0] if window else t0 + 500.0)
        ig = cfg.navigation.integrator
        self.coefficients = (ig.A1, ig.A2, ig.a1, ig.a2)

    def n_cases(self, k: int) -> int:
        it = self.lc.config.iterations
        return it.first_cases if k == 0 else it.cases

    def specs(self, store: RunStore, k: int, gauss: Gaussian, blocks=None, *,
              expected_valid: float = 0.0) -> list[BlockSpec]:
        """Block tasks of iteration k. ``expected_valid`` (the last iteration's valid
        fraction) picks the cheaper of the two equivalent task plans (rounds.run_block)."""
        cfg = self.lc.config
        B, n = cfg.iterations.block_size, self.n_cases(k)
        nb = math.ceil(n / B)
        flag_dir = store.paths.staging / "blocks" / iteration_group(k)
        return [BlockSpec(self.inputs, str(store.cube), str(flag_dir), k, b, b * B, min(n, (b + 1) * B),
                          cfg.seed, gauss, self.extras, self.coefficients, self.constraint,
                          cfg.storage.keep_profiles, self.atm_base, expected_valid >= SINGLE_PASS_ABOVE,
                          cfg.dispersions.cp)
                for b in range(nb) if blocks is None or b in blocks]


def _case_vars(n, p, n_status, status_names, plan: Plan):
    f8, i1 = "float64", "int8"
    return {
        "params": (("case", "param"), (n, p), f8, {"long_name": "realised dispersed parameters", "units": "see param_units"}),
        "valid": (("case",), (n,), i1, {"long_name": "case satisfies the redundant data (1) or not (0)",
                                       "flag_values": [0, 1], "flag_meanings": "invalid valid"}),
        "status": (("case",), (n,), i1, {"long_name": "reconstruction status", "flag_values": [0, 1, 2, 3],
                                        "flag_meanings": "ok non_finite_state atmosphere_out_of_table atmosphere_not_converged"}),
        "status_counts": (("case", "status_kind"), (n, n_status), "int64", {"long_name": "per-case kernel status counts"}),
        "final_state": (("case", "state10"), (n, 10), f8, {"long_name": "state at the landing time [r m, v m s-1, q] in M", "frame": "M"}),
        "landing_residual": (("case", "axis"), (n, 3), f8, {"long_name": "landing position computed - reference, MCMF", "units": "m", "frame": "MCMF"}),
        "landing_residual_site": (("case", "site_axis"), (n, 3), f8, {"long_name": "landing residual as East-longitude, latitude, radius differences", "units": "m"}),
        "distance": (("case",), (n,), f8, {"long_name": "distance of the landing position from the reference site", "units": "m"}),
        "likelihood": (("case",), (n,), f8, {"long_name": "constraint likelihood (uniform: 0/1)", "units": "1"}),
    } | ({"cp_seed": (("case",), (n,), "uint64", {
        "long_name": "seed of the case's Cp-table perturbation (instar_dask.sampling.perturb_cp_table)"})}
        if plan.lc.config.dispersions.cp else {})


def run(lc: LoadedConfig, client, *, out: Path | None = None, overwrite: bool = False,
        progress: bool | None = None, log=print) -> RunOutcome:
    """Run (or resume) the pipeline of ``lc`` on ``client``; return how it ended."""
    import xarray as xr

    cfg = lc.config
    final = Path(out) if out is not None else lc.store_path
    store = RunStore(final)
    flight_path = ensure_flight(lc, progress=progress)
    plan = Plan(lc, flight_path)
    with store.locked():
        state = store.state()
        if state != "absent" and overwrite:
            store.remove()
            state = "absent"
        if state != "absent":
            store.check_identity(cfg.config_hash, plan.digests)
        if state == "complete":
            summary = json.loads(store.paths.summary_json.read_text()) if store.paths.summary_json.exists() else {}
            return RunOutcome("already complete", final, summary)
        attrs = {
            "title": f"instar_dask run {cfg.name}", "Conventions": "CF-1.11", "featureType": "trajectory",
            "source": f"instar_dask {__version__}", "config_toml": lc.text, "config_hash": cfg.config_hash,
            "config_json": cfg.canonical_json(), "seed": str(cfg.seed), "input_digests": json.dumps(plan.digests),
            "flight_path": str(flight_path), "aerodb_path": str(plan.aerodb_path), "versions": json.dumps(_versions()),
            "date_created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "history": " ".join(sys.argv), "param_names": json.dumps(plan.param_names),
        }
        store.begin(cfg.config_hash, plan.digests, attrs)
        gauss = plan.apriori
        rows = list(store.manifest()["iterations"])
        for row in rows:  # completed iterations: rebuild the dispersion chain deterministically
            gauss = _next_dispersion(store, row["iteration"], plan, gauss)
        k = len(rows)
        stopped = bool(rows) and should_stop(rows[-1]["valid_fraction"], rows[-1]["iteration"],
                                             threshold=cfg.iterations.stop_valid_fraction,
                                             max_iterations=cfg.iterations.max_iterations)
        while not stopped:
            row = _run_one_iteration(store, plan, k, gauss, client, progress, log)
            rows.append(row)
            store.update_manifest(iterations=rows)
            _write_summary_json(store, cfg, rows, complete=False)
            stopped = should_stop(row["valid_fraction"], k, threshold=cfg.iterations.stop_valid_fraction,
                                  max_iterations=cfg.iterations.max_iterations)
            if not stopped:
                gauss = _next_dispersion(store, k, plan, gauss)
            k += 1
        if cfg.fads.enabled:
            from instar_dask import fads_mc

            fads_mc.run_stage(store, plan, rows[-1]["iteration"], gauss, client, log)
        if cfg.attribution.enabled and plan.inputs.atmosphere_window is not None:
            _attribution(store, plan, rows[-1]["iteration"], gauss, client, log)
        conv = xr.Dataset(
            {name: ("iteration", np.array([r[key] for r in rows]), {"units": u, "long_name": ln})
             for name, key, u, ln in (
                 ("cases", "cases", "1", "cases integrated"), ("valid", "valid", "1", "valid cases"),
                 ("valid_pct", "valid_pct", "%", "valid cases, percent"),
                 ("mean_distance_m", "mean_distance_m", "m", "landing distance of the iteration's nominal trajectory"),
                 ("valid_mean_distance_m", "valid_mean_distance_m", "m", "mean landing distance of the valid cases"),
                 ("wall_s", "wall_s", "s", "wall time of the iteration"))},
            coords={"iteration": np.arange(len(rows))})
        store.write_dataset(conv, "convergence")
        store.write_root_attrs({"complete": 1})
        path = store.finalise()
        summary = _write_summary_json(store, cfg, rows, complete=True)
    return RunOutcome("complete", path, summary)


def _attribution(store: RunStore, plan: Plan, k: int, gauss: Gaussian, client, log) -> None:
    """Variance shares by source for the valid cases of iteration k (attribution.py)."""
    import xarray as xr

    from instar_dask import attribution

    c = store.read_cases(k, ["params", "valid"])
    params = c["params"][c["valid"] == 1]
    if params.shape[0] < 2:
        return
    summ = xr.open_zarr(store.cube, group=f"{iteration_group(k)}/summary_altitude", consolidated=False, chunks=None)
    total = {q: summ[q].sel(stat="std").values ** 2 for q in attribution.QUANTITIES}
    sources = attribution.active_sources(plan.lc.config.dispersions, plan.param_names)
    spec = plan.specs(store, k, gauss)[0]
    t0 = time.perf_counter()
    ds = attribution.attribute(client, spec, params, plan.param_names, sources, params[:, :N_TRAJECTORY].mean(axis=0),
                               float(plan.atm_base[0]), summ["altitude"].values, total,
                               block=plan.lc.config.iterations.block_size)
    ds.attrs["iteration"] = k
    store.write_dataset(ds, "attribution")
    alts = tuple(1e3 * a for a in plan.lc.config.attribution.altitudes_km)
    log(attribution.share_table(ds, alts) + f"\n({len(sources)} one-source runs, {time.perf_counter() - t0:.1f} s)")


def _next_dispersion(store: RunStore, k: int, plan: Plan, prev: Gaussian) -> Gaussian:
    c = store.read_cases(k, ["params", "valid"])
    valid = c["valid"] == 1
    upd = instar_update(c["params"][valid][:, :N_TRAJECTORY])
    return Gaussian(upd.mean, upd.cov, prev.names)


def _run_one_iteration(store: RunStore, plan: Plan, k: int, gauss: Gaussian, client, progress, log) -> dict:
    import xarray as xr

    cfg = plan.lc.config
    t0 = time.perf_counter()
    n = plan.n_cases(k)
    p = len(plan.param_names)
    from instar_dask.core.navigation import N_NAV_Q
    from instar_dask.reconstruct import QUANTITIES, STATUS_NAMES, UNITS
    from instar_dask.rounds import worker_context

    prep, steps, atm = worker_context(plan.inputs)
    n_q = len(QUANTITIES) if atm is not None else N_NAV_Q
    times = prep.time[steps]
    coords = {"case": np.arange(n), "param": list(plan.param_names), "param_units": ("param", list(plan.param_units)),
              "status_kind": list(STATUS_NAMES), "axis": ["x", "y", "z"],
              "site_axis": ["east_longitude", "latitude", "radius"],
              "state10": ["r_x", "r_y", "r_z", "v_x", "v_y", "v_z", "q_1", "q_2", "q_3", "q_4"],
              "time": ("time", times, {"units": "s", "long_name": "seconds after t0"})}
    profiles = None
    if cfg.storage.keep_profiles != "none":
        profiles = {q: (("case", "time"), (n, times.size), "float64", {"units": u, "long_name": q})
                    for q, u in zip(QUANTITIES[:n_q], UNITS[:n_q], strict=True)}
    attrs = {"iteration": k, "n_cases": n, "block_size": cfg.iterations.block_size,
             "keep_profiles": cfg.storage.keep_profiles}
    store.create_iteration(k, _case_vars(n, p, len(STATUS_NAMES), STATUS_NAMES, plan), profiles, attrs, coords,
                           cfg.iterations.block_size)
    g = iteration_group(k)
    store.write_dataset(xr.Dataset({"nominal": ("param", gauss.mean), "covariance": (("param", "param_"), gauss.cov)},
                                   coords={"param": list(gauss.names)}), f"{g}/dispersion")
    done = store.done_blocks(k)
    prev = store.manifest()["iterations"]
    expected = prev[-1]["valid_fraction"] if prev and k > 0 else 0.0
    specs = [s for s in plan.specs(store, k, gauss, expected_valid=expected) if s.block not in done]
    results, nominal = run_iteration(client, specs, nominal_mean=gauss.mean, progress=progress,
                                     label=f"iteration {k}: {n} cases")
    c = store.read_cases(k, ["valid", "distance", "status"])
    valid = c["valid"] == 1
    nv = int(valid.sum())
    # summary bands over the valid cases (profiles of valid cases only are kept by default),
    # against time and altitude, one quantity at a time; the truth comparison when there is one
    if profiles is not None and nv:
        idx = np.nonzero(valid)[0]
        units = {q: profiles[q][3]["units"] for q in profiles}
        summ, summ_h = bands.summarise(lambda names: store.read_profiles(k, idx, names), list(profiles),
                                       times, units)
        store.write_dataset(summ, f"{g}/summary")
        store.write_dataset(summ_h, f"{g}/summary_altitude")
        if "truth" in plan.tree.children and plan.inputs.atmosphere_window is not None:
            store.write_dataset(bands.truth_comparison(plan.tree["truth"], summ, summ_h, noise_mps2=plan.readout_noise,
                                                       window=plan.inputs.atmosphere_window),
                                f"{g}/truth_comparison")
    wall = time.perf_counter() - t0
    compute = sum(r["compute_s"] for r in results)
    row = {"iteration": k, "cases": n, "valid": nv, "valid_fraction": nv / n, "valid_pct": 100.0 * nv / n,
           "mean_distance_m": nominal["distance_m"], "nominal_residual_m": nominal["residual_m"],
           "valid_mean_distance_m": float(c["distance"][valid].mean()) if nv else float("nan"),
           "wall_s": wall, "task_compute_s": compute, "blocks_run": len(results),
           "task_s": sum(r["task_s"] for r in results), "task_cpu_s": sum(r["task_cpu_s"] for r in results),
           "task_compute_cpu_s": sum(r["compute_cpu_s"] for r in results),
           "status_counts": {str(s): int((c["status"] == s).sum()) for s in range(4)}}
    log(f"iteration {k}: {nv}/{n} valid ({row['valid_pct']:.2f} %), nominal lands {row['mean_distance_m']:.1f} m "
        f"from the site, {wall:.1f} s")
    if nv < N_TRAJECTORY + 1 and not should_stop(row["valid_fraction"], k, threshold=cfg.iterations.stop_valid_fraction,
                                                   max_iterations=cfg.iterations.max_iterations):
        store.update_manifest(iterations=store.manifest()["iterations"] + [row])
        instar_update(np.zeros((nv, N_TRAJECTORY)))  # raises TooFewValidCases with the advice
    return row


def _write_summary_json(store: RunStore, cfg, rows, *, complete: bool) -> dict:
    s = {"name": cfg.name, "config_hash": cfg.config_hash, "complete": complete, "store": str(store.paths.final),
         "iterations": [{k: r[k] for k in ("iteration", "cases", "valid", "valid_pct", "mean_distance_m", "wall_s")}
                        for r in rows],
         "updated": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}
    store.write_summary_json(s)
    return s


__all__ = ["run", "RunOutcome", "Plan", "ensure_flight", "StoreMismatch", "TooFewValidCases"]
