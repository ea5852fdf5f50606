"""The engine's tasks: one Dask graph of block tasks per iteration; only small scores come back.

Worker side, :func:`run_block` draws a block's cases from their own streams, simulates them
with the problem's simulator (built once per worker from the recipe the task carries), scores
them against the constraint and writes the block into the run store. Client side,
:func:`run_iteration` submits the missing blocks (resume skips flagged ones), waits with a
progress bar, and returns when every block of the iteration is stored.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from instar_dask.problems.constraints import LandingSite
from instar_dask.problems.problem import context
from instar_dask.problems.sampling import landing_noise_normals

# fault injection for the reliability tests: "<iteration>:<block>:<marker file>[:<phase>]" makes
# the worker running that block die (os._exit) once, at <phase>: "start" (default), "computed"
# (after the compute, before any write), "writing" (half of the block's arrays written) or
# "written" (every array written, the flag not yet); phase "raise" fails the task every time.
# Several injections: comma-separated.
CRASH_ENV = "INSTAR_DASK_FAULT_INJECT"


@dataclass(frozen=True)
class BlockSpec:
    """One block task: the problem's recipe, where to write, which cases, how to draw them."""

    recipe: object  # the problem's recipe (hashable; the worker builds its simulator once)
    cube: str
    flag_dir: str
    iteration: int
    block: int
    start: int
    stop: int
    seed: int
    draw: object  # engine.policies.InstarDraw | SmcDraw: how the block's cases are drawn
    constraint: LandingSite
    keep_profiles: str  # "valid", "all", "none"
    single_pass: bool = False  # integrate every case with profiles at once (most will be kept)


def _maybe_crash(spec: BlockSpec, phase: str) -> None:
    inject = os.environ.get(CRASH_ENV)
    if not inject:
        return
    for one in inject.split(","):  # several injections, comma-separated
        k, b, marker, *rest = one.split(":")
        if int(k) != spec.iteration or int(b) != spec.block:
            continue
        want = rest[0] if rest else "start"
        if want == "raise" and phase == "start":
            raise RuntimeError(f"injected failure in block {spec.block} of iteration {spec.iteration}")
        if want == phase and not Path(marker).exists():
            Path(marker).touch()
            os._exit(1)  # a worker dying mid-task, once


def compute_block(spec: BlockSpec, cases: np.ndarray, *, full: bool = True, profiles: bool = True,
                  kernel: str = "auto"):
    """Draw and simulate the given cases: (draws, Simulated, Score) — no I/O.

    ``profiles=False`` gives the final state only (the trajectory itself is the same);
    ``full=False`` skips the reconstruction stages that never feed back into the trajectory
    (the atmosphere)."""
    sim = context(spec.recipe)
    d = spec.draw.draw(spec.seed, spec.iteration, cases)
    out = sim.simulate(d.params, profiles=profiles, full=full, kernel=kernel)
    noise_z = None
    if spec.constraint.has_noise:
        noise_z = landing_noise_normals(spec.seed, spec.iteration, cases)
    score = spec.constraint.score(out.landing, d.accept_u, noise_z)
    return d, out, score


def run_block(spec: BlockSpec) -> dict:
    """Task: compute one block, write it into the store, return its small scores.

    Two passes by default: every case is simulated once to score it (final state only) and
    the cases whose profiles are kept (by default the valid ones) again with their outputs
    and every reconstruction stage (which never feed back into the trajectory; the final
    states are checked identical), so a 50,000-case iteration with 0.1 % valid pays the
    profiles for 50. ``spec.single_pass`` simulates every case with outputs at once and drops
    what is not kept — cheaper when most cases will be kept. Both give the same store, bit for
    bit.
    """
    from instar_dask import store

    t0, c0 = time.perf_counter(), time.thread_time()
    _maybe_crash(spec, "start")
    sim = context(spec.recipe)
    cases = np.arange(spec.start, spec.stop)
    single = spec.single_pass and spec.keep_profiles != "none"
    d, res, score = compute_block(spec, cases, full=single, profiles=single)
    status = res.status.astype(np.int64)
    code = sim.status_code(status)
    valid = spec.draw.valid(score) & (code != 1)  # a non-finite trajectory is never valid
    keep = valid if spec.keep_profiles == "valid" else np.ones_like(valid) if spec.keep_profiles == "all" else None
    profiles, quantities = None, ()
    if single:
        status[~keep, 1:] = 0  # what the scoring pass (no atmosphere) reports for dropped cases
        code = sim.status_code(status)
        if keep.any() and res.profiles is not None:
            profiles = res.profiles.transpose(2, 0, 1).copy()  # (quantity, case, time), as below
            profiles[:, ~keep] = np.nan
            quantities = res.quantities
    elif keep is not None and keep.any() and sim.profile_quantities(True)[0]:
        # second pass for the kept cases only: profiles at the output cadence, every stage
        _, ra, _ = compute_block(spec, cases[keep])
        if not (np.array_equal(ra.landing, res.landing[keep]) and all(
                np.array_equal(v, res.outputs[k][keep]) for k, v in ra.outputs.items())):
            raise RuntimeError("trajectory changed between the scoring and the profile pass (kernel bug)")
        # one contiguous (case, time) array per quantity: zarr then encodes without a copy
        profiles = np.full((ra.profiles.shape[2], cases.size, ra.profiles.shape[1]), np.nan)
        profiles[:, keep] = ra.profiles.transpose(2, 0, 1)
        quantities = ra.quantities
        status[keep] = ra.status
        code = sim.status_code(status)
    t1, c1 = time.perf_counter(), time.thread_time()
    _maybe_crash(spec, "computed")
    data = {
        "cases/params": d.params,
        "cases/valid": valid.astype(np.int8),
        "cases/status": code,
        "cases/status_counts": status,
        "cases/landing_residual": score.residual,
        "cases/landing_residual_site": spec.constraint.measurement_space(score.residual),
        "cases/distance": score.distance_m,
        "cases/likelihood": score.likelihood,
    } | {f"cases/{k}": v for k, v in res.outputs.items()} | {
        f"cases/{k}": v for k, v in sim.per_case(spec.seed, spec.iteration, cases).items()} | {
        f"cases/{k}": v for k, v in spec.draw.case_terms(d, score.distance_m).items()}
    if profiles is not None:
        for j, q in enumerate(quantities):
            data[f"profiles/{q}"] = profiles[j]
    if os.environ.get(CRASH_ENV):  # the reliability tests: die with half of the arrays written
        half = dict(list(data.items())[: len(data) // 2])
        store.write_rows(spec.cube, store.iteration_group(spec.iteration), spec.start, half)
        _maybe_crash(spec, "writing")
    files = store.write_rows(spec.cube, store.iteration_group(spec.iteration), spec.start, data)
    _maybe_crash(spec, "written")
    store.write_flag(spec.flag_dir, spec.block, files)
    return {"block": spec.block, "n": int(cases.size), "valid": int(valid.sum()), "files": files,
            "compute_s": t1 - t0, "compute_cpu_s": c1 - c0, "task_s": time.perf_counter() - t0,
            "task_cpu_s": time.thread_time() - c0}


def run_nominal(spec: BlockSpec, mean: np.ndarray) -> dict:
    """Task: simulate the undispersed nominal (the constrained part at ``mean``, the extras at
    their nominal values) and score it."""
    x = np.asarray(mean, float)[None, :]
    out = context(spec.recipe).simulate(x, profiles=False, full=False, kernel="reference")
    score = spec.constraint.score(out.landing, np.zeros(1))
    return {"distance_m": float(score.distance_m[0]), "residual_m": score.residual[0].tolist()}


def run_iteration(client, specs: list[BlockSpec], *, nominal=None, progress=None, label=""):
    """Submit the blocks (and ``nominal`` = (a block spec, the mean) if given), wait for all;
    returns (block results, the nominal's score or None)."""
    from distributed import as_completed

    from instar_dask.progress import Progress

    futures = [client.submit(run_block, s, retries=1, pure=False) for s in specs]
    nominal_f = None
    if nominal is not None:
        nominal_f = client.submit(run_nominal, *nominal, pure=False)
    out = []
    with Progress(max(len(futures), 1), label, enabled=progress) as bar:
        for f in as_completed(futures):
            out.append(f.result())
            bar.advance(1)
    nominal = nominal_f.result() if nominal_f is not None else None
    return out, nominal


def on_altitude(spec: BlockSpec, params: np.ndarray, grid: np.ndarray, quantities) -> dict:
    """Task: the problem simulator's profiles of given parameter rows on an altitude grid."""
    return context(spec.recipe).on_altitude(params, grid, quantities)


def at_times(spec: BlockSpec, params: np.ndarray, times: np.ndarray, quantities) -> dict:
    """The problem simulator's ``quantities`` of given parameter rows at arbitrary times."""
    return context(spec.recipe).at_times(params, times, quantities)
