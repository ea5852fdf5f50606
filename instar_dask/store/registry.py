"""The run store's variables: group, dims, dtype, units and doc of each (the flight's are in
:mod:`instar_dask.inputs.schema`; both use its :class:`VarSpec`, and :func:`variables` lists
them together).

The engine templates the groups from these entries (units and long names come from here, not
from the code that writes them), and the README's run-store table is generated from them
(``python -m instar_dask.store.registry``; a test keeps it current). ``problem`` marks the
variables only one problem kind writes, ``policy`` those only one round policy writes. ``{q}`` in a name stands for every profile quantity.
"""

from __future__ import annotations

from instar_dask.inputs.schema import FLIGHT_VARS, VarSpec

ITER = "iteration_NNN"  # the group of one iteration: iteration_000, iteration_001, ...


def _v(group, name, dims, units, doc, dtype="float64", problem="", **kw) -> VarSpec:
    return VarSpec(name, dims, units, doc, kind={"f": "f", "i": "i", "u": "i"}[dtype[0]], group=group,
                   dtype=dtype, problem=problem, **kw)


RUN_VARS: tuple[VarSpec, ...] = (
    # --- per case ------------------------------------------------------------------------------
    _v(f"{ITER}/cases", "params", ("case", "param"), "see param_units", "realised dispersed parameters, one column "
       "per name of the case layout (coordinate param, its units in param_units)"),
    _v(f"{ITER}/cases", "valid", ("case",), "1", "case satisfies the redundant data (1) or not (0)", "int8"),
    _v(f"{ITER}/cases", "status", ("case",), "1", "reconstruction status code (flag_meanings: the problem's)", "int8"),
    _v(f"{ITER}/cases", "status_counts", ("case", "status_kind"), "1", "per-case kernel status counts", "int64"),
    _v(f"{ITER}/cases", "landing_residual", ("case", "axis"), "m",
       "landing point computed - reference, in the site's frame (MCMF for MSL)"),
    _v(f"{ITER}/cases", "landing_residual_site", ("case", "site_axis"), "m",
       "landing residual on the measurement axes (East-longitude, latitude, radius differences for MSL)"),
    _v(f"{ITER}/cases", "distance", ("case",), "m", "distance of the landing point from the reference site "
       "(with [downselect] landing_noise: of the point plus the case's noise draw, as it was scored)"),
    _v(f"{ITER}/cases", "likelihood", ("case",), "1", "constraint likelihood (uniform sphere: 0/1)"),
    _v(f"{ITER}/cases", "final_state", ("case", "state10"), "mixed",
       "state at the landing time [r m, v m s-1, q] in M", problem="msl_strapdown", frame="M"),
    _v(f"{ITER}/cases", "cp_seed", ("case",), "1", "seed of the case's Cp-table perturbation "
       "(instar_dask.problems.sampling.perturb_cp_table; with the Cp dispersion)", "uint64", problem="msl_strapdown"),
    _v(f"{ITER}/cases", "mortar_state", ("case", "state6"), "mixed",
       "state at the parachute mortar fire [r m, v m s-1] in M", problem="ballistic_axial", frame="M"),
    _v(f"{ITER}/cases", "peak_deceleration", ("case",), "m s-2", "peak of the case's corrected axial deceleration",
       problem="ballistic_axial"),
    _v(f"{ITER}/cases", "log_prior", ("case",), "1", "smc: log prior density of the case's constrained part "
       "(the Gaussian a priori)", policy="smc"),
    _v(f"{ITER}/cases", "log_proposal", ("case",), "1", "smc: log density of the generation's whole proposal "
       "(defensive mixture included) at the case", policy="smc"),
    _v(f"{ITER}/cases", "log_likelihood", ("case",), "1", "smc: log likelihood term of the generation (uniform: "
       "0 within its tolerance, -inf outside; gaussian: -d^2 / (2 sigma^2), untempered)", policy="smc"),
    # --- profiles, bands -------------------------------------------------------------------------
    _v(f"{ITER}/profiles", "{q}", ("case", "time"), "per quantity", "reconstructed trajectory and atmosphere at "
       "the output cadence for the kept cases (NaN for the others): r_x..z, v_x..z, q_1..4, altitude, latitude, "
       "longitude, v_rel_x..z, alpha, beta, alpha_total, density, pressure, temperature, mach, dynamic_pressure, "
       "axial_force_coefficient (ballistic_axial: altitude above the 3396.0 km sphere, speed, flight_path_angle, "
       "latitude, longitude, deceleration, density, pressure, temperature, mach, knudsen, axial_force_coefficient, "
       "dynamic_pressure)", problem="msl_strapdown ballistic_axial"),
    _v(f"{ITER}/summary", "{q}", ("stat", "time"), "per quantity", "mean, std, the 0.135/16/50/84/99.865 "
       "percentiles and the count over the valid cases, per time (speed derived from v_rel)",
       problem="msl_strapdown ballistic_axial"),
    _v(f"{ITER}/summary_altitude", "{q}", ("stat", "altitude"), "per quantity", "the same on a 500 m altitude "
       "grid, each case resampled along its descent", problem="msl_strapdown ballistic_axial"),
    _v(f"{ITER}/truth_comparison", "{truth,mean,std,lo3,hi3,z,inside3}_{q}[_h]", ("time",), "per quantity",
       "synthetic flights: the truth density, pressure, temperature against the reconstructed bands, z-scores "
       "(_h: against altitude) and the usable window", problem="msl_strapdown"),
    _v(f"{ITER}/dispersion", "nominal", ("param",), "see param", "the iteration's nominal (the Gaussian part)"),
    _v(f"{ITER}/dispersion", "covariance", ("param", "param_"), "see param", "the iteration's covariance"),
    # --- the smc posterior ----------------------------------------------------------------------
    _v("posterior", "iteration", ("sample",), "1", "generation of each pooled case", "int64", policy="smc"),
    _v("posterior", "case", ("sample",), "1", "the case's index in its generation", "int64", policy="smc"),
    _v("posterior", "weight", ("sample",), "1", "normalised posterior weight (sum 1): pi L / q within the "
       "generation times the generation's share ESS_k / sum ESS", policy="smc"),
    _v("posterior", "params", ("sample", "param"), "see param_units", "the pooled cases' parameters", policy="smc"),
    _v("posterior", "distance", ("sample",), "m", "landing distance of each pooled case", policy="smc"),
    _v("posterior", "landing_residual_site", ("sample", "site_axis"), "m", "the pooled cases' landing residuals "
       "on the measurement axes", policy="smc"),
    _v("posterior", "has_profiles", ("sample",), "1", "1 where the case's profiles are stored (the weighted "
       "bands are over these)", "int8", policy="smc"),
    _v("posterior", "mean", ("param",), "see param_units", "weighted posterior mean", policy="smc"),
    _v("posterior", "std", ("param",), "see param_units", "weighted posterior standard deviation", policy="smc"),
    _v("posterior", "covariance", ("param", "param_"), "see param_units", "weighted posterior covariance",
       policy="smc"),
    _v("posterior", "percentiles", ("percentile", "param"), "see param_units", "weighted posterior percentiles",
       policy="smc"),
    _v("posterior", "prior_mean", ("param",), "see param_units", "a-priori mean", policy="smc"),
    _v("posterior", "prior_std", ("param",), "see param_units", "a-priori standard deviation", policy="smc"),
    _v("posterior/summary", "{q}", ("stat", "time"), "per quantity", "weighted bands over the pooled cases with "
       "profiles (mean, std, weighted percentiles, count)", policy="smc"),
    _v("posterior/summary_altitude", "{q}", ("stat", "altitude"), "per quantity", "the same against altitude",
       policy="smc"),
    _v("posterior/truth_comparison", "{truth,mean,std,lo3,hi3,z,inside3}_{q}[_h]", ("time",), "per quantity",
       "synthetic flights: the truth against the weighted bands", policy="smc"),
    # --- the run ---------------------------------------------------------------------------------
    _v("convergence", "cases", ("iteration",), "1", "cases integrated", "int64"),
    _v("convergence", "valid", ("iteration",), "1", "valid cases", "int64"),
    _v("convergence", "valid_pct", ("iteration",), "%", "valid cases, percent"),
    _v("convergence", "mean_distance_m", ("iteration",), "m", "landing distance of the iteration's nominal"),
    _v("convergence", "valid_mean_distance_m", ("iteration",), "m", "mean landing distance of the valid cases"),
    _v("convergence", "wall_s", ("iteration",), "s", "wall time of the iteration"),
    _v("attribution", "{var,share}_{q}", ("source", "altitude"), "per quantity",
       "variance of density, pressure, temperature with one source dispersed, and its share",
       problem="msl_strapdown ballistic_axial"),
    _v("fads/cases", "{output}", ("fcase", "obs_time"), "per output", "per-case MEADS estimates and derived "
       "parameters (instar_dask.engine.fads_stage.OUTPUTS), case: the iteration's case index of each row",
       problem="msl_strapdown"),
    _v("fads", "{output}", ("stat", "time"), "per output", "the statistics over the cases of every FADS output, "
       "and the estimator's mean 1-sigma", problem="msl_strapdown"),
)

VAR_BY_KEY = {(s.group.split("/")[-1] if s.group.startswith(ITER) else s.group, s.name): s for s in RUN_VARS}


def spec(group: str, name: str) -> VarSpec:
    """The registry entry of ``name`` in ``group`` (an iteration's groups by their last part)."""
    key = (group.split("/")[-1] if group.startswith("iteration_") else group, name)
    try:
        return VAR_BY_KEY[key]
    except KeyError:
        raise KeyError(f"{group}/{name} is not in the run-store registry (instar_dask.store.registry)") from None


def attrs(group: str, name: str, **extra) -> dict:
    """CF attributes of a registered variable: units and long_name (and frame)."""
    s = spec(group, name)
    a = {"units": s.units, "long_name": s.doc} | ({"frame": s.frame} if s.frame else {})
    return a | extra


def variables() -> tuple[VarSpec, ...]:
    """Every variable of the one registry: the flight's, then the run store's."""
    return FLIGHT_VARS + RUN_VARS


def markdown_table() -> str:
    """The run-store variables as a Markdown table (for the README)."""
    lines = ["| group | variable | dims | units | description |", "|---|---|---|---|---|"]
    for s in RUN_VARS:
        dims = ", ".join(s.dims)
        only = [x for x in (s.problem, s.policy and f"policy {s.policy}") if x]
        doc = s.doc + (f" ({', '.join(only)} only)" if only else "")
        lines.append(f"| {s.group} | `{s.name}` | ({dims}) | {s.units} | {doc} |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(markdown_table())
