"""The smc policy's weighted posterior, written as the run's ``posterior`` group (method.md §6).

The final-level generations are pooled (engine.smc.SmcPolicy.posterior: each generation's
importance weights pi L / q_k normalised within it and scaled by its share ESS_k / sum ESS):

* ``posterior``: the pooled cases (``iteration``, ``case``, ``weight``, ``params``,
  ``distance``) and the weighted estimate of every parameter (mean, standard deviation,
  covariance, percentiles), beside the prior's mean and standard deviation;
* ``posterior/summary`` and ``posterior/summary_altitude``: weighted bands of every stored
  profile quantity against time and altitude, over the pooled cases whose profiles are stored
  (every case with a positive weight in uniform mode; in gaussian mode the cases within
  4.5 sigma, the weight beyond is recorded as ``truncated_weight``); with the landing noise
  term the navigation profiles are first conditioned on each case's own noise draw
  (Problem.profile_conditioning; problems.imu_noise.ProfileConditioning);
* ``posterior/truth_comparison`` when the problem knows its truth.
"""

from __future__ import annotations

import json

import numpy as np

from instar_dask.stats import DEFAULT_PERCENTILES, kish_ess, mean_cov, percentile_bands
from instar_dask.store import iteration_group, registry


def pooled(store, rounds) -> dict:
    """The pooled final-level cases in generation/case order: iteration, case, weight (sum 1),
    params (n, size), distance, has_profiles (within the kept radius)."""
    post = rounds.posterior()
    its = sorted(set(post.generation.tolist()))
    parts = {"params": [], "distance": [], "valid": [], "landing_residual_site": []}
    for k in its:
        c = store.read_cases(k, list(parts))
        idx = post.case[post.generation == k]
        for name in parts:
            parts[name].append(c[name][idx])
    out = {name: np.concatenate(v) for name, v in parts.items()}
    return {"iteration": post.generation.astype(np.int64), "case": post.case.astype(np.int64),
            "weight": post.weights, "params": out["params"], "distance": out["distance"],
            "landing_residual_site": out["landing_residual_site"],
            "has_profiles": (out["valid"] == 1) & (post.weights > 0), "posterior": post}


def estimate(params: np.ndarray, weights: np.ndarray) -> dict:
    """Weighted mean (p,), standard deviation (p,), covariance (p, p) and percentiles
    (len(DEFAULT_PERCENTILES), p) of the parameter rows with a positive weight."""
    keep = weights > 0
    mean, cov = mean_cov(params[keep], weights[keep])
    return {"mean": mean, "std": np.sqrt(np.diag(cov)), "covariance": cov,
            "percentiles": percentile_bands(params[keep], percentiles=DEFAULT_PERCENTILES, weights=weights[keep])}


def write_posterior(store, plan, rounds, *, read_store=None) -> None:
    """The ``posterior`` group of an smc run (read from ``read_store``, default ``store``)."""
    import xarray as xr

    from instar_dask.stats import bands

    src = read_store or store
    pool = pooled(src, rounds)
    post, w = pool["posterior"], pool["weight"]
    layout = plan.layout
    est = estimate(pool["params"], w)
    prior = plan.problem.prior
    prior_mean, prior_std = prior_moments(prior, layout)
    n = w.size
    has = pool["has_profiles"]
    cfg = rounds.policy.config
    attrs = {"policy": "smc", "mode": cfg.mode, "radius_m": cfg.radius_m, "ess": float(post.ess),
             "ess_of_weights": kish_ess(w), "converged": int(post.converged),
             "total_cases": int(post.total_cases), "generations": json.dumps(sorted(post.shares)),
             "shares": json.dumps({str(k): v for k, v in post.shares.items()}),
             "truncated_weight": float(w[(w > 0) & ~has].sum()), "proposal": cfg.proposal}
    pct = np.asarray(DEFAULT_PERCENTILES, dtype=float)
    var = {"iteration": ("sample", pool["iteration"]), "case": ("sample", pool["case"]),
           "weight": ("sample", w), "params": (("sample", "param"), pool["params"]),
           "distance": ("sample", pool["distance"]), "has_profiles": ("sample", has.astype(np.int8)),
           "landing_residual_site": (("sample", "site_axis"), pool["landing_residual_site"]),
           "mean": ("param", est["mean"]), "std": ("param", est["std"]),
           "covariance": (("param", "param_"), est["covariance"]),
           "percentiles": (("percentile", "param"), est["percentiles"]),
           "prior_mean": ("param", prior_mean), "prior_std": ("param", prior_std)}
    ds = xr.Dataset({k: (v[0], v[1], registry.attrs("posterior", k)) for k, v in var.items()},
                    coords={"sample": np.arange(n), "param": list(layout.names),
                            "param_units": ("param", list(layout.units)), "percentile": pct,
                            "site_axis": list(plan.problem.constraint.axes)},
                    attrs=attrs)
    store.write_dataset(ds, "posterior")
    idx = np.flatnonzero(has)
    if not idx.size or not src.has_group(f"{iteration_group(int(pool['iteration'][0]))}/profiles"):
        return
    prof = src.read_dataset(f"{iteration_group(int(pool['iteration'][0]))}/profiles", isel={"case": slice(0, 0)})
    names = list(prof.data_vars)
    units = {q: prof[q].attrs.get("units", "") for q in names}
    its, cases = pool["iteration"][idx], pool["case"][idx]
    order = np.concatenate([np.flatnonzero(its == k) for k in np.unique(its)])  # the order read() returns
    condition = plan.problem.profile_conditioning(plan.lc.config.seed, its[order], cases[order], prof["time"].values)

    def read(qs):
        parts = [src.read_profiles(int(k), cases[its == k], qs) for k in np.unique(its)]
        out = {q: np.concatenate([p[q] for p in parts]) for q in qs}
        return out if condition is None else condition(out)

    summ, summ_h = bands.summarise(read, names, prof["time"].values, units, weights=w[idx])
    store.write_dataset(summ, "posterior/summary")
    store.write_dataset(summ_h, "posterior/summary_altitude")
    truth = plan.problem.truth_comparison(summ, summ_h)
    if truth is not None:
        store.write_dataset(truth, "posterior/truth_comparison")


def prior_moments(prior, layout) -> tuple[np.ndarray, np.ndarray]:
    """Prior mean and standard deviation (size,) of every parameter (the extras from their laws)."""
    g = prior.gaussian
    mean = np.full(layout.size, np.nan)
    std = np.full(layout.size, np.nan)
    nc = layout.n_constrained
    mean[:nc], std[:nc] = g.mean, np.sqrt(np.diag(g.cov))
    for j, e in enumerate(prior.extras):
        mean[nc + j], std[nc + j] = e.moments()
    return mean, std
