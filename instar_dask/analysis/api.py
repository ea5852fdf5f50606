"""Questions a user asks of a finished run, answered from the store (no internals needed).

>>> from instar_dask import open_run, analysis
>>> run = open_run("runs/msl_landing_site")            # an xarray.DataTree
>>> analysis.final_estimate(run)                        # parameter -> mean, sigma, units
>>> analysis.valid_cases(run, iteration=6)              # the valid cases' parameters (xarray)
>>> analysis.bands(run, "density", iteration=6)         # mean/std/percentiles vs time
>>> analysis.cases(run, ["distance"], valid_only=True)  # valid cases of every iteration, one Dataset
>>> analysis.summaries(run, "density")                  # (iteration, stat, time)
>>> analysis.problem(run)["constraint"]                 # what the run was scored against
>>> analysis.posterior(run)                             # smc: the weighted posterior sample
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from instar_dask.store import iteration_group, open_run, resolve_run


def iterations(run, *, complete: bool = True) -> list[int]:
    """Indices of the iterations stored in the run (``complete``: only those whose every case
    is stored; an iteration in progress has unwritten cases)."""
    out = []
    for k in sorted(int(k.split("_")[1]) for k in run.children if k.startswith("iteration_")):
        g = run[iteration_group(k)]
        if "cases" in g.children and (not complete or not np.any(g["cases"]["valid"].values < 0)):
            out.append(k)
    return out


def _last(run, iteration):
    its = iterations(run)
    if iteration is None:
        if not its:
            raise ValueError("the run has no completed iteration yet")
        return its[-1]
    return iteration


def problem(run) -> dict:
    """The run's resolved problem as recorded in its store: kind, case layout (parts with names
    and units), constraint (site, radius, mode, axes), inputs, and the problem's settings."""
    return json.loads(run.attrs["problem"]) if "problem" in run.attrs else {}


def valid_cases(run, iteration: int | None = None):
    """The cases group (xarray.Dataset) of an iteration (default: the last completed), valid
    cases only."""
    cases = run[f"{iteration_group(_last(run, iteration))}/cases"].to_dataset()
    return cases.isel(case=np.nonzero(cases["valid"].values == 1)[0])


def cases(run, variables=None, *, select=None, valid_only: bool = False):
    """The cases of several iterations (default: every completed one; ``select``: a list of them) as one Dataset along
    ``case``, with coordinates ``iteration`` and ``index`` (the case's index in its iteration):
    ``cases(run, ["params", "distance"]).groupby("iteration").count()``."""
    import xarray as xr

    parts = []
    for k in iterations(run) if select is None else select:
        ds = run[f"{iteration_group(k)}/cases"].to_dataset()
        ds = ds[list(variables)] if variables is not None else ds
        if valid_only:
            ds = ds.isel(case=np.flatnonzero(run[f"{iteration_group(k)}/cases"]["valid"].values == 1))
        idx = ds["case"].values
        parts.append(ds.drop_vars("case").assign_coords(iteration=("case", np.full(idx.size, k)), index=("case", idx)))
    return xr.concat(parts, dim="case", data_vars="minimal", coords="minimal", compat="override", join="exact")


def summaries(run, variable: str, group: str = "summary"):
    """One band quantity of every completed iteration stacked: DataArray (iteration, stat, time)
    (``group="summary_altitude"``: against altitude)."""
    import xarray as xr

    its = [k for k in iterations(run) if group in run[iteration_group(k)].children]
    return xr.concat([run[f"{iteration_group(k)}/{group}"][variable] for k in its], dim="iteration") \
        .assign_coords(iteration=its)


def final_estimate(run, iteration: int | None = None) -> dict:
    """Parameter name -> {mean, sigma, units}: the weighted posterior of an smc run (its
    ``posterior`` group), or the valid cases of an iteration (default: the last completed)."""
    if iteration is None and "posterior" in run.children:
        p = run["posterior"]
        names = [str(x) for x in p["param"].values]
        units = [str(x) for x in p["param_units"].values]
        return {n: {"mean": float(m), "sigma": float(s), "units": u}
                for n, m, s, u in zip(names, p["mean"].values, p["std"].values, units, strict=True)}
    c = valid_cases(run, iteration)
    p = c["params"].values
    names = [str(x) for x in c["param"].values]
    units = [str(x) for x in c["param_units"].values]
    if p.shape[0] == 0:
        return {}
    mean, sig = p.mean(axis=0), p.std(axis=0)
    return {n: {"mean": float(m), "sigma": float(s), "units": u} for n, m, s, u in zip(names, mean, sig, units, strict=True)}


def posterior(run):
    """The weighted posterior of an smc run (xarray.Dataset: pooled cases with ``weight``,
    the weighted ``mean``, ``std``, ``covariance``, ``percentiles``), or None."""
    return run["posterior"].to_dataset() if "posterior" in run.children else None


def bands(run, variable: str, iteration: int | None = None):
    """Along-trajectory statistics (stat, time) of a reconstructed quantity over valid cases."""
    return run[f"{iteration_group(_last(run, iteration))}/summary"][variable]


def truth_of(run) -> dict:
    """Truth values of the dispersed parameters, when the run's input knows them (a synthetic
    flight's truth group)."""
    from instar_dask.inputs.flight import open_flight

    path = run.attrs.get("flight_path")
    if not path or not Path(path).exists() or problem(run).get("kind", "msl_strapdown") != "msl_strapdown":
        return {}
    tree = open_flight(path)
    if tree is None or "truth" not in tree.children:
        return {}
    tr = tree["truth"]
    names = json.loads(run.attrs["param_names"])
    vals = np.concatenate([tr["initial_state"].values, tr["imu_errors"].values])
    return {n: float(v) for n, v in zip(names, vals, strict=False)}


def run_summary(path) -> dict:
    """The ``instar-dask inspect --json`` object: completeness, the completed iterations, the
    iteration in progress (if any), the estimate of the last *completed* iteration, truth."""
    from instar_dask.store import StoreDamaged, damage_message

    store, _ = resolve_run(path)
    run = open_run(path)  # checks the structure first
    m = store.manifest()
    rows = m["iterations"]
    # the digests of what the summary reads: the root, the convergence rows, the estimate's cases
    read = ("zarr.json", "convergence") + ((f"{iteration_group(rows[-1]['iteration'])}/cases",) if rows else ())
    damage = store.verify(full=True, only=read)
    if damage:
        raise StoreDamaged(damage_message(store.where, damage), damage)
    done = {r["iteration"] for r in rows}
    post = run["posterior"].attrs if "posterior" in run.children else None
    out = {
        "complete": store.state() == "complete",
        "policy": policy_of(run),
        "iterations": [iteration_row(r) for r in rows],
        "trajectory_integrations": int(sum(r["cases"] for r in rows)),
        "profile_integrations": int(sum(r.get("profile_integrations", 0) for r in rows)),
        "nominal_integrations": int(sum(r.get("nominal_integrations", 1) for r in rows)),
        "estimate_iteration": rows[-1]["iteration"] if rows else None,
        "estimate_from": ("posterior" if post is not None else "valid cases") if rows else None,
        "estimate": final_estimate(run, None if post is not None else rows[-1]["iteration"]) if rows else {},
        "truth": truth_of(run),
        "constraint": problem(run).get("constraint"),
    }
    if post is not None:
        out["posterior"] = {"ess": float(post["ess"]), "converged": bool(post["converged"]),
                            "generations": json.loads(post["generations"]),
                            "truncated_weight": float(post["truncated_weight"]), "proposal": post["proposal"]}
    started = [k for k in iterations(run, complete=False) if k not in done]
    if started and not out["complete"]:
        k = started[0]
        a = run[f"{iteration_group(k)}/cases"].attrs
        nb = -(-int(a["n_cases"]) // int(a["block_size"]))
        out["in_progress"] = {"iteration": k, "blocks": nb, "blocks_done": len(store.done_blocks(k))}
    return out


def policy_of(run) -> str:
    """The run's round policy ("instar" for stores that predate the choice)."""
    try:
        return json.loads(run.attrs["config_json"]).get("downselect", {}).get("policy", "instar")
    except (KeyError, ValueError):
        return "instar"


ROW_KEYS = ("cases", "valid", "valid_pct", "mean_distance_m", "wall_s")
SMC_KEYS = ("ess", "tolerance_m", "beta", "alive", "final_level", "proposal")


def iteration_row(r: dict) -> dict:
    """One iteration's row of ``inspect --json`` and the summary JSON (smc: with its ESS and
    tolerance or tempering exponent)."""
    out = {k: r[k] for k in ROW_KEYS} | {"iteration": r["iteration"]}
    out["profile_integrations"] = r.get("profile_integrations")
    if r.get("policy") == "smc":
        out |= {k: r.get(k) for k in SMC_KEYS}
        out["tolerance_m"] = None if out["tolerance_m"] is None or not np.isfinite(out["tolerance_m"]) \
            else out["tolerance_m"]
    return out


def share_table(ds, altitudes_m=(20e3, 40e3, 60e3), quantity: str = "density") -> str:
    """Plain-text table of the variance shares of ``quantity`` at a few altitudes (``ds``: a
    run's ``attribution`` group, instar_dask.engine.attribution)."""
    src = list(ds["source"].values)
    lines = [f"Variance share of {quantity} by source (one source dispersed at a time, "
             f"{ds.attrs.get('cases', '?')} cases)",
             f"{'altitude (km)':>14} " + " ".join(f"{s:>11}" for s in src) + f" {'sum/total':>10}"]
    for h in altitudes_m:
        row = ds.sel(altitude=h, method="nearest")
        shares = " ".join(f"{100 * float(row[f'share_{quantity}'].sel(source=s)):>10.1f}%" for s in src)
        lines.append(f"{float(row['altitude']) / 1e3:>14.1f} {shares} {float(row[f'sum_over_total_{quantity}']):>10.3f}")
    return "\n".join(lines)



__all__ = ["iterations", "problem", "valid_cases", "cases", "summaries", "final_estimate", "posterior", "bands",
           "truth_of", "run_summary", "share_table", "policy_of", "iteration_row"]
