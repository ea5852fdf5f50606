"""Reading a run for its report: the run's small products (convergence, per-case scalars,
dispersions, summaries), its constraint and events, and the flight's truth; never the profiles."""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from instar_dask.problems.constraints import LandingSite, constraint_from_dict
from instar_dask.store import iteration_group, open_run

# report quantity -> truth-group variable
TRUTH_NAMES = {"altitude": "altitude", "alpha": "alpha", "beta": "beta", "mach": "mach",
               "dynamic_pressure": "qbar", "density": "density", "pressure": "pressure",
               "temperature": "temperature", "axial_force_coefficient": "ca"}


@dataclass
class _Run:
    path: Path
    tree: object
    complete: bool
    rows: list  # convergence rows (dicts)
    manifest_rows: list
    iterations: list
    radius: float | None
    mode: str
    stop_pct: float | None
    site_mcmf: np.ndarray | None
    events: dict
    truth_params: dict
    truth_profiles: dict | None  # name -> callable(time) (interpolated truth), None without truth
    config: object = None
    notes: list = field(default_factory=list)
    constraint: object = None  # the run's LandingSite (problems.constraints)
    layout: object = None  # the run's CaseLayout (problems.problem)


def _open_flight(path: str | None):
    """The flight's DataTree (lazy), or None when it cannot be found or read."""
    from instar_dask.inputs.flight import open_flight

    return open_flight(path) if path and Path(path).exists() else None


def _truth_interpolators(flight) -> dict | None:
    """Truth quantities as functions of time [s after t0] (None when the flight has no truth)."""
    if flight is None or "truth" not in flight.children:
        return None
    tr = flight["truth"]
    t = np.asarray(tr["time"].values, dtype=float)
    out = {}
    for name, tname in TRUTH_NAMES.items():
        if tname in tr.data_vars:
            out[name] = np.asarray(tr[tname].values, dtype=float)
    if "v_rel" in tr.data_vars:
        v = np.asarray(tr["v_rel"].values, dtype=float)
        out["speed"] = np.sqrt(np.sum(v * v, axis=1))
    if "alpha" in out and "beta" in out:
        a, b = out["alpha"], out["beta"]
        out["alpha_total"] = np.arctan2(np.sqrt(np.sin(b) ** 2 + (np.sin(a) * np.cos(b)) ** 2),
                                        np.cos(a) * np.cos(b))

    return {k: _Interpolated(t, v) for k, v in out.items()}


class _Interpolated:
    """A truth quantity as a function of time, linear between its finite samples, NaN outside
    them (a class, not a closure, so a run pickles into the drawing processes)."""

    def __init__(self, t: np.ndarray, y: np.ndarray):
        ok = np.isfinite(y)
        self.t, self.y = t[ok], y[ok]

    def __call__(self, x):
        x = np.asarray(x, dtype=float)
        if not self.t.size:
            return np.full(x.shape, np.nan)
        return np.where((x >= self.t[0]) & (x <= self.t[-1]), np.interp(x, self.t, self.y), np.nan)

    def sampled(self, x) -> _Interpolated:
        """The same function known only at the times ``x``: equal to this one there (linear
        interpolation returns a sample's own value at its time), and a few kB to pickle where
        the truth at its own rate is megabytes."""
        x = np.asarray(x, dtype=float)
        return _Interpolated(x, self(x))


def truth_at(run: _Run, t) -> _Run:
    """The run with its truth profiles kept at the times ``t`` [s] only (the drawing processes
    evaluate them at the reported times, nowhere else)."""
    if not run.truth_profiles:
        return run
    return replace(run, truth_profiles={k: f.sampled(t) for k, f in run.truth_profiles.items()})


READ_GROUPS = ("cases", "dispersion")
#: An iteration's statistics along the trajectory: read for the iteration the report shows only.
BAND_GROUPS = ("summary", "summary_altitude", "truth_comparison")
#: Groups the report never reads, left out of the tree it opens (opening them costs seconds).
UNREAD_GROUPS = ("iteration_*/profiles", "fads/cases")


def _unread(cube: Path, manifest_rows: list) -> tuple[str, ...]:
    """UNREAD_GROUPS, and the band groups of every iteration but the last stored and the last
    completed one (the one the report can show)."""
    its = sorted(p.name for p in cube.iterdir() if p.name.startswith("iteration_"))
    keep = set(its[-1:]) | {iteration_group(max(r["iteration"] for r in manifest_rows))} if manifest_rows else set()
    return UNREAD_GROUPS + tuple(f"{g}/{b}" for g in its if g not in keep for b in BAND_GROUPS)


def _load(run_path) -> _Run:
    from instar_dask.store import StoreDamaged, damage_message, resolve_run

    store, _ = resolve_run(run_path)
    path = store.paths.final
    state = store.state()
    manifest_rows = list(store.manifest().get("iterations", []))
    tree = open_run(path, skip=_unread(store.cube, manifest_rows))  # every recorded file present with its size
    notes = []
    from instar_dask.analysis import iterations as _iterations
    from instar_dask.analysis import truth_of

    done = [r["iteration"] for r in manifest_rows]
    started = [k for k in _iterations(tree) if "cases" in tree[iteration_group(k)].children]
    iters = [k for k in started if k in done] if state != "complete" else started
    # the digests of everything the report reads (never the profile cubes)
    groups = tuple(f"{iteration_group(k)}/{g}" for k in iters for g in READ_GROUPS + BAND_GROUPS
                   if g in tree[iteration_group(k)].children) + (
        "zarr.json", "convergence", "attribution", "fads/zarr.json", "posterior") + tuple(
        f"fads/{v}" for v in (tree["fads"].data_vars if "fads" in tree.children else ()))
    damage = store.verify(full=True, only=groups)
    if damage:
        raise StoreDamaged(damage_message(store.where, damage), damage)
    for k in sorted(set(started) - set(iters)):
        notes.append(f"Iteration {k} is in progress ({len(store.done_blocks(k))} blocks stored); it is not shown, "
                     "and the estimate is that of the last completed iteration.")
    if "convergence" in tree.children:
        conv = tree["convergence"].to_dataset().load()
        rows = []
        for i, k in enumerate(conv["iteration"].values):
            r = {"iteration": int(k)}
            for v in conv.data_vars:
                r[v] = conv[v].values[i].item()
            rows.append(r)
    else:
        rows = [dict(r) for r in manifest_rows]
        if rows:
            notes.append("This run has no convergence group yet (it is not complete); the table "
                         "comes from the run's manifest.")
    cfg = None
    try:
        from instar_dask.config import parse_config

        cfg = parse_config(tomllib.loads(tree.attrs["config_toml"]))
    except Exception as exc:  # an older or foreign config: report without it
        notes.append(f"The run's config could not be parsed ({type(exc).__name__}: {exc}); "
                     "the stop threshold and the stage settings are omitted.")
    problem = json.loads(tree.attrs["problem"]) if "problem" in tree.attrs else None
    flight_path = (problem or {}).get("inputs", {}).get("flight") or tree.attrs.get("flight_path")
    flight = _open_flight(flight_path)
    constraint, events = _legacy_constraint(flight, cfg) if problem is None else (
        constraint_from_dict(problem["constraint"]), problem.get("events", {}))
    if flight is None and problem is not None and problem["kind"] == "msl_strapdown":
        notes.append(f"The run's flight ({flight_path}) is not readable: no truth overlays.")
    return _Run(path=path, tree=tree, complete=state == "complete", rows=rows, manifest_rows=manifest_rows,
                iterations=iters, radius=constraint.radius_m if constraint else None,
                mode=constraint.mode if constraint else "uniform",
                stop_pct=100.0 * cfg.iterations.stop_valid_fraction if cfg and cfg.downselect.policy == "instar"
                else None,
                site_mcmf=constraint.site_mcmf_m if constraint else None, events=events,
                truth_params=truth_of(tree), truth_profiles=_truth_interpolators(flight), config=cfg, notes=notes,
                constraint=constraint, layout=_layout(problem, tree))


def _layout(problem: dict | None, tree):
    """The run's case layout as recorded; for an older store, the MSL layout by names."""
    from instar_dask.inputs.schema import IMU_PARAM_NAMES, IMU_PARAM_UNITS, STATE_NAMES, STATE_UNITS
    from instar_dask.problems.problem import CaseLayout, Part

    if problem is not None:
        return CaseLayout.from_dict(problem["layout"])
    names = json.loads(tree.attrs.get("param_names", "[]"))
    rest = [n for n in names if n not in STATE_NAMES + IMU_PARAM_NAMES]
    return CaseLayout((Part("state", STATE_NAMES, STATE_UNITS), Part("imu_errors", IMU_PARAM_NAMES, IMU_PARAM_UNITS))
                      + ((Part("atmosphere", tuple(rest), ("",) * len(rest), constrained=False),) if rest else ()))


def _legacy_constraint(flight, cfg):
    """A store written before runs recorded their problem: the constraint and the events from
    its flight (None, {} when the flight cannot be read)."""
    if flight is None:
        return None, {}
    root = flight.to_dataset()
    radius = float(cfg.downselect.radius_m) if cfg is not None and cfg.downselect.radius_m else \
        float(root["landing_uncertainty"].values)
    lat, lon = float(root["landing_latitude"].values), float(root["landing_longitude"].values)
    rad = float(root["landing_radius"].values)
    site = np.array([rad * math.cos(lat) * math.cos(lon), rad * math.cos(lat) * math.sin(lon), rad * math.sin(lat)])
    et = root["event_time"]
    events = {str(k): float(v) for k, v in zip(et["event"].values, et.values, strict=True)}
    return LandingSite(site, events.get("touchdown", 0.0), radius, cfg.downselect.mode if cfg else "uniform"), events


#: The report's name for the smc run's weighted posterior where an iteration index would go.
POSTERIOR = "posterior"


def _group(run: _Run, k):
    """The tree node holding iteration k's (or the posterior's) summaries."""
    return run.tree[POSTERIOR] if k == POSTERIOR else run.tree[iteration_group(k)]


def _shown(run: _Run, k) -> int | str:
    """What the report's estimate, bands and histograms show: the weighted posterior of an smc
    run, else the last completed iteration."""
    return POSTERIOR if POSTERIOR in run.tree.children else run.iterations[-1]


def _label(run: _Run, k, n: int | None = None) -> str:
    """'iteration 6 (1,234 valid cases)' or 'the weighted posterior (ESS 1,062 of 2,055 cases)'."""
    if k == POSTERIOR:
        a = run.tree[POSTERIOR].attrs
        m = int(run.tree[POSTERIOR].sizes["sample"])
        return f"the weighted posterior (ESS {float(a['ess']):,.0f} of {m:,} cases)"
    return f"iteration {k}" + (f" ({n:,} valid cases)" if n is not None else "")


def _of(run: _Run, k) -> str:
    """'the valid cases of iteration 6' or 'the weighted posterior (importance weights)'."""
    return ("the pooled cases of the weighted posterior (each with its importance weight)" if k == POSTERIOR
            else f"the valid cases of iteration {k}")


def _cases(run: _Run, k, names) -> dict:
    """Per-case arrays of iteration k (only these variables are read); for the posterior, its
    pooled cases with ``valid`` = 1 and their ``weight``."""
    if k == POSTERIOR:
        g = run.tree[POSTERIOR]
        out = {n: np.asarray(g[n].values) for n in names if n not in ("valid",)}
        out["valid"] = np.ones(g.sizes["sample"], dtype=np.int8)
        out["weight"] = np.asarray(g["weight"].values)
        return out
    g = run.tree[f"{iteration_group(k)}/cases"]
    return {n: np.asarray(g[n].values) for n in names}


def _summary(run: _Run, k):
    g = _group(run, k)
    return g["summary"].to_dataset() if "summary" in g.children else None
