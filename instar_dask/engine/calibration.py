"""A calibration study: does a reconstruction's 1σ mean 68 %? (``[calibration] flights > 0``).

For each of N synthetic flights (seed ``first_seed + i``) the truth is drawn from the
reconstruction's own a-priori (initial state from Table 4.2, IMU errors from Table 2.3); the
flight is flown without shooting (it lands where it lands) and its measured site is the true
touchdown point plus an error drawn from the constraint's own law (uniform in the sphere of
radius R, or Gaussian with 3σ = R). Each flight is made under each condition (``noise_free``:
no IMU readout noise, random walk or quantisation — what the reconstruction models;
``noisy``: the synthetic IMU's, which it does not) and reconstructed by each policy with this
config's settings. Per unit (flight, condition) the study records where each truth falls in
each policy's final sample (:mod:`instar_dask.stats.calibration`), for:

* the dispersed parameters;
* the landing-sensitive directions ``lsd_1..3``: with θ = m0 + L u (L the prior's Cholesky
  factor), the right singular vectors v_k of the whitened sensitivity J_w = ∂y/∂u of the
  landing point, by central differences of ±1σ at the prior mean: lsd_k = v_kᵀ L⁻¹ (θ − m0);
* the inertial position and velocity at parachute deployment (``r_*_pd``, ``v_*_pd``); with
  ``noise_state = "conditioned"`` (and the landing noise term), each case's carries its own
  noise draw's effect (problems.imu_noise.condition_on_noise).

Units run one after the other on the client's cluster; the next flights are built on it in
the meantime. The study resumes where it stopped (:mod:`instar_dask.store.study`).
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import time
from pathlib import Path

import numpy as np

from instar_dask.stats.calibration import LEVELS, flight_statistics
from instar_dask.store.study import STATUS_OK, STATUS_STOPPED, Study

log = logging.getLogger("instar_dask")

DIRECTIONS = ("lsd_1", "lsd_2", "lsd_3")
DERIVED = ("r_x", "r_y", "r_z", "v_x", "v_y", "v_z")
DERIVED_UNITS = ("m",) * 3 + ("m s-1",) * 3
PD_EVENT = "parachute_deployment"
PREFETCH = 2  # flights built ahead of the one being reconstructed


def quantities(layout) -> tuple[list[str], list[str]]:
    """The study's quantity names and units: the constrained parameters, lsd_1..3, the state at
    parachute deployment."""
    nc = layout.n_constrained
    names = list(layout.names[:nc]) + list(DIRECTIONS) + [f"{q}_pd" for q in DERIVED]
    units = list(layout.units[:nc]) + ["1"] * len(DIRECTIONS) + list(DERIVED_UNITS)
    return names, units


def synth_settings(cfg, seed: int, condition: str, radius_m: float):
    """The SynthSettings of one calibration flight."""
    from instar_dask.synth.generator import SynthSettings

    uniform = cfg.downselect.mode == "uniform"
    s = SynthSettings(seed=seed, shoot=False, truth_step_s=cfg.calibration.truth_step_s,
                      landing_error_radius_m=radius_m if uniform else 0.0,
                      landing_error_sigma_m=20.0 if uniform else radius_m / 3.0)
    if condition == "noise_free":
        s = dataclasses.replace(s, imu_readout_noise=False, imu_random_walk=False, quantisation=False)
    return s


def build_flights(settings: list, paths: list[str]) -> list[str]:
    """Task: fly the truth once and write each condition's flight (atomically)."""
    from instar_dask.inputs.flight import write_flight
    from instar_dask.synth.generator import generate_family

    for tree, path in zip(generate_family(settings, progress=False), paths, strict=True):
        if not Path(path).exists():
            write_flight(tree, path)
    return paths


def _landing(spec, rows: np.ndarray) -> np.ndarray:
    """Task: the landing points (n, 3) of parameter rows, in the site frame."""
    from instar_dask.problems.problem import context

    return context(spec.recipe).simulate(rows, profiles=False, full=False, kernel="reference").landing


def directions(client, plan, spec) -> tuple[np.ndarray, np.ndarray]:
    """(V (3, p), singular values (3,)): the landing-sensitive directions in whitened space."""
    g = plan.problem.prior.gaussian
    L = np.linalg.cholesky(g.cov)
    p = g.mean.size
    rows = np.concatenate([g.mean[None, :] + L.T, g.mean[None, :] - L.T])  # row j: m0 ± L e_j
    y = client.submit(_landing, spec, rows, pure=False).result()
    J = (y[:p] - y[p:]).T / 2.0  # (3, p): metres per whitened unit
    _, S, Vt = np.linalg.svd(J, full_matrices=False)
    return Vt[:3], S[:3]


def _project(theta: np.ndarray, plan, V: np.ndarray) -> np.ndarray:
    g = plan.problem.prior.gaussian
    L = np.linalg.cholesky(g.cov)
    u = np.linalg.solve(L, (np.atleast_2d(theta) - g.mean).T).T
    return u @ V.T


def _at_pd(client, spec, params: np.ndarray, t_pd: float, block: int) -> np.ndarray:
    from instar_dask.engine.rounds import at_times

    futs = [client.submit(at_times, spec, params[i:i + block], np.array([t_pd]), DERIVED, pure=False)
            for i in range(0, params.shape[0], block)]
    parts = client.gather(futs)
    return np.concatenate([np.stack([d[q][:, 0] for q in DERIVED], axis=1) for d in parts])


def _truth(plan, V: np.ndarray, t_pd: float) -> np.ndarray:
    tp = plan.problem.truth_parameters()
    nc = plan.layout.n_constrained
    theta = np.array([tp[n] for n in plan.layout.names[:nc]])
    tr = plan.problem.tree["truth"]
    t = tr["time"].values
    pos = [np.interp(t_pd, t, tr["position"].values[:, j]) for j in range(3)]
    vel = [np.interp(t_pd, t, tr["velocity"].values[:, j]) for j in range(3)]
    return np.concatenate([theta, _project(theta, plan, V)[0], pos, vel])


def final_sample(run_path: Path, policy: str, nc: int):
    """(params (n, nc), weights or None, ESS, cases simulated, (iteration (n,), case (n,))) of a
    finished run."""
    from instar_dask.store import RunStore

    store = RunStore(run_path)
    rows = store.manifest()["iterations"]
    cases = int(sum(r["cases"] for r in rows))
    if policy == "smc":
        post = store.read_dataset("posterior")
        w = post["weight"].values
        keep = w > 0
        ids = (post["iteration"].values[keep], post["case"].values[keep])
        return post["params"].values[keep, :nc], w[keep], float(post.attrs["ess"]), cases, ids
    last = rows[-1]["iteration"]
    c = store.read_cases(last, ["params", "valid"])
    idx = np.flatnonzero(c["valid"] == 1)
    x = c["params"][idx][:, :nc]
    return x, None, float(x.shape[0]), cases, (np.full(idx.size, last), idx)


def noise_conditioned(plan, spec, derived: np.ndarray, ids, t_pd: float) -> np.ndarray:
    """The derived quantities (n, 6) of the final sample's cases ``ids`` (iteration, case) given
    each case's landing-noise draw ε = L z as it was scored (problems.imu_noise)."""
    from instar_dask.problems.imu_noise import condition_on_noise
    from instar_dask.problems.sampling import landing_noise_normals, noise_state_normals

    B, R = plan.problem.landing_noise_scatter().conditional(t_pd, DERIVED)
    site = plan.problem.constraint
    its, cases = ids
    eps, w = np.empty((cases.size, 3)), np.empty((cases.size, len(DERIVED)))
    for k in np.unique(its):
        sel = its == k
        eps[sel] = site.noise_offsets(landing_noise_normals(spec.seed, int(k), cases[sel]))
        w[sel] = noise_state_normals(spec.seed, int(k), cases[sel], len(DERIVED))
    return condition_on_noise(derived, eps, B, R, w)


def sub_config(lc, i: int, condition: str, policy: str, flight: Path, out: Path):
    """The LoadedConfig of one flight's reconstruction (this config without its study section)."""
    from instar_dask.config import CalibrationConfig, LoadedConfig, to_toml

    cfg = lc.config
    sub = dataclasses.replace(cfg, name=f"{cfg.name}_{i:04d}_{condition}_{policy}", seed=cfg.seed + i, out=str(out),
                              flight=dataclasses.replace(cfg.flight, path=str(flight), synthetic=None),
                              downselect=dataclasses.replace(cfg.downselect, policy=policy),
                              calibration=CalibrationConfig())
    return LoadedConfig(sub, to_toml(sub), out.with_suffix(".toml"))


def run_unit(lc, client, i: int, c: int, flight: Path, runs: Path) -> dict:
    """Reconstruct one flight under one condition with every policy; the unit's arrays."""
    from instar_dask.engine import pipeline
    from instar_dask.engine.plan import Plan
    from instar_dask.engine.policies import TooFewValidCases
    from instar_dask.engine.smc import SmcError
    from instar_dask.store import RunStore

    cfg, cal = lc.config, lc.config.calibration
    cond = cal.conditions[c]
    out = {k: [] for k in ("mean", "std", "rank", "z", "inside", "status", "cases", "ess", "wall_s")}
    truth = V = S = None
    for policy in cal.policies:
        run_path = runs / f"flight_{i:04d}_{cond}_{policy}"
        plan = Plan.from_config(sub_config(lc, i, cond, policy, flight, run_path))
        spec = plan.specs(RunStore(run_path), plan.prior_iteration())[0]
        if truth is None:
            V, S = directions(client, plan, spec)
            t_pd = float(plan.problem.events[PD_EVENT])
            truth = _truth(plan, V, t_pd)
        t0 = time.perf_counter()
        nq = truth.size
        try:
            pipeline.run(plan, client, store=RunStore(run_path), progress=False)
        except (TooFewValidCases, SmcError) as exc:
            log.warning("flight %d (%s), %s: stopped: %s", i, cond, policy, str(exc).splitlines()[0])
            for k, v in (("mean", np.nan), ("std", np.nan), ("rank", np.nan), ("z", np.nan)):
                out[k].append(np.full(nq, v))
            out["inside"].append(np.full((len(LEVELS), nq), -1, dtype=np.int8))
            out["status"].append(STATUS_STOPPED)
            rows = RunStore(run_path).manifest().get("iterations", [])
            out["cases"].append(float(sum(r["cases"] for r in rows)))
            out["ess"].append(np.nan)
            out["wall_s"].append(time.perf_counter() - t0)
            continue
        nc = plan.layout.n_constrained
        theta, w, ess, cases, ids = final_sample(run_path, policy, nc)
        derived = _at_pd(client, spec, theta, t_pd, cfg.iterations.block_size)
        if cal.noise_state == "conditioned":
            derived = noise_conditioned(plan, spec, derived, ids, t_pd)
        samples = np.concatenate([theta, _project(theta, plan, V), derived], axis=1)
        st = flight_statistics(samples, w, truth)
        for k in ("mean", "std", "rank", "z", "inside"):
            out[k].append(st[k])
        out["status"].append(STATUS_OK)
        out["cases"].append(float(cases))
        out["ess"].append(ess)
        out["wall_s"].append(time.perf_counter() - t0)
    site = plan.problem.constraint
    td = plan.problem.tree["truth"]["position"].values[-1]
    from instar_dask.core.frames import m_to_mcmf

    err = float(np.linalg.norm(m_to_mcmf(td, float(plan.problem.tree["truth"]["time"].values[-1])) - site.site_mcmf_m))
    data = {k: np.asarray(v) for k, v in out.items()}
    data["status"] = data["status"].astype(np.int8)
    data["inside"] = data["inside"].astype(np.int8)
    return data | {"truth": truth, "singular_values": S, "site_error_m": err}


def run_study(lc, client, *, out: Path, progress=None) -> dict:
    """Run (or resume) the study of ``lc`` into ``out``; returns the study summary."""
    from instar_dask.analysis.calibration import study_summary
    from instar_dask.engine.plan import Plan
    from instar_dask.inputs.msl import load_msl
    from instar_dask.progress import Progress

    cfg, cal = lc.config, lc.config.calibration
    study = Study(out)
    study.check_usable()
    radius = cfg.downselect.radius_m or load_msl().landing_site.uncertainty_m
    with study.locked():
        flights_dir, runs = out / "flights", out / "runs"
        flights_dir.mkdir(parents=True, exist_ok=True)
        runs.mkdir(parents=True, exist_ok=True)
        conds = cal.conditions
        paths = {(i, c): flights_dir / f"flight_{i:04d}_{cond}.zarr" for i in range(cal.flights)
                 for c, cond in enumerate(conds)}
        done = study.done(cfg.config_hash)
        todo = [u for u in sorted(paths) if done is None or u not in done]
        flights = sorted({i for i, _ in todo})
        building: dict = {}

        def build(i):
            if i not in building:
                want = [c for c in range(len(conds)) if (i, c) in todo and not paths[(i, c)].exists()]
                sets = [synth_settings(cfg, cal.first_seed + i, conds[c], radius) for c in want]
                building[i] = client.submit(build_flights, sets, [str(paths[(i, c)]) for c in want], pure=False,
                                            priority=-10) if want else None

        with Progress(len(paths), "calibration: flights x conditions", enabled=progress) as bar:
            bar.advance(len(paths) - len(todo))
            for n, i in enumerate(flights):
                for k in flights[n:n + PREFETCH + 1]:
                    build(k)
                if building[i] is not None:
                    building[i].result()
                if done is None:  # a new study: its quantities from the first flight's problem
                    first = [u for u in todo if u[0] == i][0]
                    plan = Plan.from_config(sub_config(lc, i, conds[first[1]], cal.policies[0], paths[first], runs / "x"))
                    names, units = quantities(plan.layout)
                    coords = {"flight": np.arange(cal.flights), "condition": list(conds), "policy": list(cal.policies),
                              "quantity": names, "quantity_units": ("quantity", units), "level": list(LEVELS),
                              "direction": list(DIRECTIONS)}
                    study.begin(cfg.config_hash, coords, {"config_toml": lc.text, "first_seed": cal.first_seed,
                                                          "radius_m": radius, "mode": cfg.downselect.mode})
                    done = set()
                for c in [c for ii, c in todo if ii == i]:
                    t0 = time.perf_counter()
                    study.write_unit(i, c, run_unit(lc, client, i, c, paths[(i, c)], runs))
                    log.info("calibration: flight %d, %s recorded (%.0f s)", i, conds[c], time.perf_counter() - t0)
                    bar.advance(1)
                    if not cal.keep_runs:
                        _clean(runs, i, conds[c], cal.policies, paths[(i, c)])
    return study_summary(out)


def _clean(runs: Path, i: int, condition: str, policies, flight: Path) -> None:
    """Delete a recorded unit's run stores (with their lock and summary files) and its flight."""
    from instar_dask.store import remove_run_dir

    for policy in policies:
        run = runs / f"flight_{i:04d}_{condition}_{policy}"
        remove_run_dir(run)
        for extra in (run.with_name(run.name + ".lock"), run.with_name(run.name + ".summary.json")):
            extra.unlink(missing_ok=True)
    shutil.rmtree(flight, ignore_errors=True)


__all__ = ["run_study", "run_unit", "quantities", "synth_settings", "final_sample", "directions", "noise_conditioned"]
