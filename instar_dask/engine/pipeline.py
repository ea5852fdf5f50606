"""An INSTAR run from its plan: the iterations on a Dask client, the stages after them, the
store (method.md §6).

``run(plan, client, store=...)`` takes an injected Dask client (the CLI makes one: an
in-process LocalCluster by default, or an existing scheduler). Per iteration: disperse about
(mu_k, Gamma_k) -> simulate -> score -> write (one graph of block tasks) -> gather scores ->
``instar`` update -> next graph, until the valid fraction reaches the threshold. Everything is
resumable: completed iterations and blocks are skipped on rerun, after every recorded file of
the store has been checked against its digest.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import shutil
import time
from pathlib import Path

import numpy as np

from instar_dask.engine.identity import RunOutcome, compare, provenance
from instar_dask.engine.monitor import PeakMemory
from instar_dask.engine.plan import Plan
from instar_dask.engine.rounds import run_iteration
from instar_dask.store import (
    RunStore,
    StoreDamaged,
    StoreMismatch,
    damage_message,
    iteration_group,
    registry,
)

log = logging.getLogger("instar_dask")


def run(plan: Plan, client, *, store: RunStore | None = None, overwrite: bool = False, repair: bool = False,
        progress: bool | None = None, kernels: dict | None = None) -> RunOutcome:
    """Run (or resume, or repair) the pipeline of ``plan`` on ``client``; return how it ended.
    ``kernels``: the kernel warm-up's report (engine.warmup), for the summary JSON."""
    from instar_dask.engine.repair import repair_store

    cfg = plan.lc.config
    store = store or RunStore(plan.lc.store_path)
    store.check_usable(replacing=overwrite)
    prov = provenance()
    with store.locked():
        store.check_usable(replacing=overwrite)
        replaced = []
        if store.state() == "complete":
            try:
                notes = compare(store, plan.identity, plan.problem.digests, prov, resuming=False)
            except (StoreMismatch, StoreDamaged):
                if not overwrite:
                    raise
            else:
                if repair:
                    return RunOutcome("repaired", store.paths.final, {}, notes + repair_store(store, plan))
                store.check_structure()
                return RunOutcome("already complete", store.paths.final, {}, notes)
        if (store.paths.staging / "manifest.json").exists():
            store.building = True
            try:
                compare(store, plan.identity, plan.problem.digests, prov, resuming=True)
            except (StoreMismatch, StoreDamaged):
                if not overwrite:
                    raise
                replaced.append(store.set_aside(store.paths.staging))
            else:
                damage = store.verify(full=True)
                if damage and not repair:
                    raise StoreDamaged(damage_message(store.paths.staging, damage), damage)
                if damage:
                    repair_store(store, plan)
        attrs = plan.root_attrs()
        store.begin({"identity": plan.identity, "config_hash": cfg.config_hash, "digests": plan.problem.digests,
                     "provenance": prov, "replaces": [str(p) for p in replaced],
                     "root_attrs": json.dumps(attrs)}, attrs)  # a string: keeps the key order
        replaced = [Path(p) for p in store.manifest().get("replaces", [])]
        write_summary_json(store, cfg, list(store.manifest()["iterations"]), status="running")
        with PeakMemory() as mem:
            try:
                rows, rounds = _iterate(store, plan, client, progress, mem)
                _stages(store, plan, client, rounds)
                store.write_dataset(convergence(rows), "convergence")
                store.write_root_attrs({"complete": 1})
                path = store.finalise(replaced)
            except BaseException as exc:
                write_summary_json(store, cfg, list(store.manifest()["iterations"]), status="failed", error=exc,
                                   peak_pss_bytes=mem.peak_bytes, kernels=kernels)
                raise
        summary = write_summary_json(store, cfg, rows, status="complete", peak_pss_bytes=mem.peak_bytes,
                                     kernels=kernels)
    return RunOutcome("complete", path, summary)


def _stages(store: RunStore, plan: Plan, client, rounds) -> None:
    """The stages after the last iteration: the weighted posterior (smc), the MSL problem's FADS
    and attribution."""
    cfg = plan.lc.config
    k = store.manifest()["iterations"][-1]["iteration"]
    if rounds.name == "smc":
        from instar_dask.engine.posterior import write_posterior

        write_posterior(store, plan, rounds)
    if cfg.fads.enabled:
        from instar_dask.engine import fads_stage

        fads_stage.run_stage(store, plan, k, rounds.draw_of(k), client, log.info)
    if cfg.attribution.enabled and getattr(plan.problem.recipe(), "atmosphere_window", True) is not None:
        from instar_dask.engine import attribution

        attribution.run_stage(store, plan, k, rounds.draw_of(k), client, log.info)


def _iterate(store: RunStore, plan: Plan, client, progress, mem=None):
    """Run iterations until the policy stops; return (rows, the policy)."""
    from instar_dask.engine.policies import make_rounds

    rows = list(store.manifest()["iterations"])
    rounds = make_rounds(plan, store, rows)  # completes rows whose policy record a crash cut off
    if rows:
        store.update_manifest(iterations=rows)
    while (it := rounds.next()) is not None:
        rows.append(_run_one_iteration(store, plan, it, client, progress, rounds))
        write_summary_json(store, plan.lc.config, rows, status="running", peak_pss_bytes=getattr(mem, "peak_bytes", None))
    return rows, rounds


def convergence(rows):
    """The convergence table (the dissertation's Table 4.5) as a Dataset (iteration)."""
    import xarray as xr

    keys = ("cases", "valid", "valid_pct", "mean_distance_m", "valid_mean_distance_m", "wall_s")
    return xr.Dataset({k: ("iteration", np.array([r[k] for r in rows]), registry.attrs("convergence", k)) for k in keys},
                      coords={"iteration": np.arange(len(rows))})


def template_iteration(store: RunStore, plan: Plan, it, *, pending=None) -> None:
    """The metadata, coordinates and dispersion of iteration ``it``'s groups (deterministic)."""
    import dask.array as da
    import xarray as xr

    cfg = plan.lc.config
    k, B, n = it.index, cfg.iterations.block_size, it.n_cases
    g = iteration_group(k)
    sim = plan.problem.simulator()
    layout = plan.layout
    con = plan.problem.constraint
    coords = {"case": np.arange(n), "param": list(layout.names), "param_units": ("param", list(layout.units)),
              "status_kind": list(sim.status_names), "axis": ["x", "y", "z"], "site_axis": list(con.axes)}
    coords |= sim.coordinates()
    groups = {"cases": _case_vars(n, layout, sim, it.draw)}
    names, units = sim.profile_quantities(True)
    if cfg.storage.keep_profiles != "none" and names:
        times = sim.output_times()
        coords["time"] = ("time", times, {"units": "s", "long_name": plan.problem.time_doc()})
        alt_doc = getattr(plan.problem, "altitude_doc", "") or "altitude"
        groups["profiles"] = {q: (("case", "time"), (n, times.size), "float64",
                                  {"units": u, "long_name": alt_doc if q == "altitude" else q})
                              for q, u in zip(names, units, strict=True)}
    attrs = {"iteration": k, "n_cases": n, "block_size": B, "keep_profiles": cfg.storage.keep_profiles}
    for name, spec in groups.items():
        data, enc = {}, {}
        for var, (dims, shape, dtype, vattrs) in spec.items():
            chunks = tuple(B if d == "case" else s for d, s in zip(dims, shape, strict=True))
            fill = np.nan if np.dtype(dtype).kind == "f" else 0 if np.dtype(dtype).kind == "u" else -1
            data[var] = xr.DataArray(da.full(shape, fill, dtype=dtype, chunks=chunks), dims=dims, attrs=vattrs)
            enc[var] = {"chunks": chunks, "fill_value": fill}
        used = {d for v in data.values() for d in v.dims}
        ds = xr.Dataset(data, coords={c: v for c, v in coords.items() if _coord_dims(c, v) <= used}, attrs=attrs)
        store.template(f"{g}/{name}", ds, enc, pending=pending)
    mean, cov, how = _dispersion_of(it.draw)
    disp = xr.Dataset({"nominal": ("param", mean, registry.attrs("dispersion", "nominal")),
                       "covariance": (("param", "param_"), cov, registry.attrs("dispersion", "covariance"))},
                      coords={"param": list(layout.names[: layout.n_constrained])}, attrs={"drawn_from": how})
    store.write_dataset(disp, f"{g}/dispersion", pending=pending)


def _dispersion_of(draw) -> tuple[np.ndarray, np.ndarray, str]:
    """(mean, covariance, description) of what an iteration draws its constrained part from."""
    from instar_dask.engine.policies import InstarDraw

    if isinstance(draw, InstarDraw):
        return draw.gauss.mean, draw.gauss.cov, "instar: N(nominal, covariance)"
    fitted = getattr(draw.proposal, "fitted", draw.proposal)
    mean = getattr(fitted, "mean", draw.prior.mean)
    cov = getattr(fitted, "cov", getattr(getattr(fitted, "gauss", None), "cov", draw.prior.cov))
    return np.asarray(mean), np.asarray(cov), f"smc proposal: {getattr(draw.proposal, 'name', 'prior')}"


def _case_vars(n: int, layout, sim, draw) -> dict:
    """The cases group's variables: name -> (dims, shape, dtype, attrs), from the registry."""
    def var(name, dims=(), shape=(), **extra):
        return (("case", *dims), (n, *shape), registry.spec("cases", name).dtype, registry.attrs("cases", name) | extra)

    out = {"params": var("params", ("param",), (layout.size,)),
           "valid": var("valid", flag_values=[0, 1], flag_meanings="invalid valid"),
           "status": var("status", flag_values=list(range(len(sim.status_meanings))),
                         flag_meanings=" ".join(sim.status_meanings)),
           "status_counts": var("status_counts", ("status_kind",), (len(sim.status_names),)),
           "landing_residual": var("landing_residual", ("axis",), (3,)),
           "landing_residual_site": var("landing_residual_site", ("site_axis",), (3,)),
           "distance": var("distance"), "likelihood": var("likelihood")}
    for name, (dims, shape, dtype, attrs) in sim.case_outputs().items():
        out[name] = (("case", *dims), (n, *shape), dtype, registry.attrs("cases", name) | attrs)
    if getattr(draw, "mode", None) is not None:  # an smc generation: each case's weight terms
        out |= {t: var(t) for t in ("log_prior", "log_proposal", "log_likelihood")}
    return out


def _coord_dims(name, value) -> set:
    if isinstance(value, tuple):
        d = value[0]
        return {d} if isinstance(d, str) else set(d)
    return {name}


def summaries(store: RunStore, plan: Plan, k: int, *, weights=None, read_store: RunStore | None = None,
              pending=None) -> int:
    """Bands over the valid cases against time and altitude (and the truth comparison) of
    iteration k, read from ``read_store`` (default ``store``), weighted by ``weights``
    (n_case,) if given (an smc generation); returns the valid count. With the landing noise
    term the profiles are first conditioned on each case's own draw
    (Problem.profile_conditioning)."""
    from instar_dask.stats import bands

    src = read_store or store
    g = iteration_group(k)
    valid = src.read_cases(k, ["valid"])["valid"] == 1
    if weights is not None:
        valid &= np.asarray(weights) > 0
    idx = np.flatnonzero(valid)
    if not (idx.size and src.has_group(f"{g}/profiles")):
        return int(idx.size)
    prof = src.read_dataset(f"{g}/profiles", isel={"case": slice(0, 0)})
    names = list(prof.data_vars)
    units = {q: prof[q].attrs.get("units", "") for q in names}
    grid = getattr(plan.problem, "altitude_grid_m", None)
    condition = plan.problem.profile_conditioning(plan.lc.config.seed, np.full(idx.size, k), idx, prof["time"].values)

    def read(qs):
        out = src.read_profiles(k, idx, qs)
        return out if condition is None else condition(out)

    summ, summ_h = bands.summarise(read, names, prof["time"].values, units,
                                   bands.ALTITUDE_GRID_M if grid is None else grid,
                                   weights=None if weights is None else np.asarray(weights)[idx])
    summ["time"].attrs.update(prof["time"].attrs)
    if getattr(plan.problem, "altitude_doc", ""):
        summ_h["altitude"].attrs["long_name"] = plan.problem.altitude_doc
        summ["altitude"].attrs["long_name"] = plan.problem.altitude_doc
    store.write_dataset(summ, f"{g}/summary", pending=pending)
    store.write_dataset(summ_h, f"{g}/summary_altitude", pending=pending)
    truth = plan.problem.truth_comparison(summ, summ_h)
    if truth is not None:
        store.write_dataset(truth, f"{g}/truth_comparison", pending=pending)
    return int(valid.sum())


def _run_one_iteration(store: RunStore, plan: Plan, it, client, progress, rounds) -> dict:
    """Run iteration ``it``'s missing blocks, let the policy weigh it (the stop rule or the next
    draw), write its summaries and commit its manifest row."""
    t0 = time.perf_counter()
    k, n = it.index, it.n_cases
    if not store.has_group(f"{iteration_group(k)}/cases"):
        template_iteration(store, plan, it)  # recorded at once: blocks are written into it
    store.flag_dir(k).mkdir(parents=True, exist_ok=True)
    done = store.done_blocks(k)
    prev = store.manifest()["iterations"]
    expected = prev[-1]["valid_fraction"] if prev and k > 0 else 0.0
    every = plan.specs(store, it, expected_valid=expected)
    results, nominal = run_iteration(client, [s for s in every if s.block not in done], nominal=(every[0], it.draw.nominal),
                                     progress=progress, label=f"iteration {k}: {n} cases")
    pending = {}
    for recs in list(done.values()) + [r["files"] for r in results]:
        pending.update(recs)
    c = store.read_cases(k, ["valid", "distance", "status"])
    valid = c["valid"] == 1
    nv = int(valid.sum())
    row = {"iteration": k, "cases": n, "valid": nv, "valid_fraction": nv / n, "valid_pct": 100.0 * nv / n,
           "mean_distance_m": nominal["distance_m"], "nominal_residual_m": nominal["residual_m"],
           "valid_mean_distance_m": float(c["distance"][valid].mean()) if nv else float("nan"),
           "blocks_run": len(results), "task_compute_s": sum(r["compute_s"] for r in results),
           "task_s": sum(r["task_s"] for r in results), "task_cpu_s": sum(r["task_cpu_s"] for r in results),
           "task_compute_cpu_s": sum(r["compute_cpu_s"] for r in results),
           "profile_integrations": _profile_integrations(plan, n, nv, expected), "nominal_integrations": 1,
           "status_counts": {str(s): int((c["status"] == s).sum())
                             for s in range(len(plan.problem.simulator().status_meanings))}}
    summaries(store, plan, k, weights=rounds.weights_of(store, k), pending=pending)
    row["wall_s"] = time.perf_counter() - t0
    before = store.manifest()["iterations"]
    store.update_manifest(iterations=before + [row], files=pending)
    shutil.rmtree(store.flag_dir(k), ignore_errors=True)  # its records are in the manifest now
    row |= rounds.record(store, row)  # the stop rule or the next draw (a policy error: the iteration stays stored)
    store.update_manifest(iterations=before + [row])
    extra = f", ESS {row['ess']:.0f}" if "ess" in row else ""
    if np.isfinite(row["mean_distance_m"]):
        extra += f", nominal lands {row['mean_distance_m']:.1f} m from the site"
    log.info("iteration %d: %d/%d valid (%.2f %%)%s, %.1f s", k, nv, n, row["valid_pct"], extra, row["wall_s"])
    return row


def _profile_integrations(plan: Plan, n: int, n_valid: int, expected_valid: float) -> int:
    """Cases integrated a second time for their profiles (rounds.run_block's two-pass plan)."""
    from instar_dask.engine.plan import SINGLE_PASS_ABOVE

    keep = plan.lc.config.storage.keep_profiles
    if keep == "none" or expected_valid >= SINGLE_PASS_ABOVE or not plan.problem.simulator().profile_quantities(True)[0]:
        return 0
    return n_valid if keep == "valid" else n


def write_summary_json(store: RunStore, cfg, rows, *, status: str, error: BaseException | None = None,
                       peak_pss_bytes: int | None = None, kernels: dict | None = None) -> dict:
    """``<run>.summary.json``: where a run is, for monitoring (written at every stage, and when
    a run fails: its error, its exit code and when), with the peak summed PSS of this process
    and its workers so far (engine.monitor), the tasks' compute seconds and, apart from them,
    the kernels' compile or cache-load seconds in the warm-up process (engine.warmup)."""
    from instar_dask.analysis.api import iteration_row

    s = {"name": cfg.name, "config_hash": cfg.config_hash, "status": status, "complete": status == "complete",
         "store": str(store.paths.final), "policy": cfg.downselect.policy,
         "iterations": [iteration_row(r) for r in rows],
         "trajectory_integrations": int(sum(r["cases"] for r in rows)),
         "profile_integrations": int(sum(r.get("profile_integrations", 0) for r in rows)),
         "nominal_integrations": int(sum(r.get("nominal_integrations", 1) for r in rows)),
         "peak_pss_bytes": peak_pss_bytes, "compute_s": float(sum(r.get("task_compute_s", 0.0) for r in rows)),
         "kernels": kernels,
         "updated": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}
    if rows and rows[-1].get("policy") == "smc":
        final = [r for r in rows if r.get("final_level")]
        s["ess"] = float(sum(r["ess"] for r in final))
    if error is not None:
        from instar_dask.errors import exit_code

        s["error"] = {"type": type(error).__name__, "message": str(error), "exit_code": exit_code(error)}
    store.write_summary_json(s)
    return s
