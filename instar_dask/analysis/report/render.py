"""Drawing the report's figures: each figure is a job, a drawing function of this package called
as ``function(run, *args)``, run in a small pool of worker processes when the machine has a core
to spare, else in this process. The results are the same either way (the drawing is
deterministic and every sample is seeded); only the wall time differs.

A worker only pays off on an idle core: on a busy machine (Linux's autogroup scheduling shares
the CPU between sessions, not processes) a second process only adds its start-up to the same
share of the CPU. So the default is one process per core found idle over a short look at the
machine's CPU counters (/proc/stat; elsewhere the 1-minute load average), at most MAX_WORKERS.

The workers come from a fork server (``multiprocessing``'s "forkserver" start method, "spawn"
where it is missing): a clean process that imports matplotlib, scipy and this package once,
while this process reads the run, and then forks each worker. No worker is forked from this
process, whose I/O and BLAS threads would make a fork unsafe. The run is pickled once per worker
(its lazily opened tree pickles as references into the store, not as data).
"""

from __future__ import annotations

import logging
import os
import time

#: At most this many drawing processes (the report has about 16 figures of 0.3–1 s each).
MAX_WORKERS = 2
#: Modules the fork server imports once, so that a forked worker starts drawing at once.
#: (xarray's Zarr backend and zarr: the pickled run is unpickled into its store references,
#: which a worker would otherwise import while the next worker waits to be started.)
PRELOAD = ("matplotlib.figure", "matplotlib.backends.backend_agg", "scipy.stats", "xarray.backends.zarr",
           "zarr", "instar_dask.cli", "instar_dask.analysis.report.page")

_RUN = None  # the run a worker draws from (set by _init)
log = logging.getLogger("instar_dask")


def workers_for(requested: int | None) -> int:
    """Drawing processes to use: ``requested``, or (None) one per idle core up to MAX_WORKERS;
    1 means drawing in this process."""
    if requested is not None:
        return max(1, int(requested))
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    if cores < 2:
        return 1
    return max(1, min(MAX_WORKERS, cores, round(_idle_cores(cores))))


def _idle_cores(cores: int, window: float = 0.1) -> float:
    """Cores idle over ``window`` seconds (/proc/stat), else usable cores less the load average."""
    def idle_total():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return v[3] + v[4], sum(v)  # idle + iowait, all

    try:
        i0, t0 = idle_total()
        time.sleep(window)
        i1, t1 = idle_total()
        return (os.cpu_count() or cores) * (i1 - i0) / max(1, t1 - t0)
    except (OSError, ValueError, IndexError):
        try:
            return cores - os.getloadavg()[0]
        except OSError:
            return cores


def _context():
    import multiprocessing as mp

    method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
    ctx = mp.get_context(method)
    if method == "forkserver":
        ctx.set_forkserver_preload(list(PRELOAD))
    return ctx


def start(workers: int) -> None:
    """Start the fork server now (it imports PRELOAD while the caller reads the run)."""
    if workers > 1 and _context().get_start_method() == "forkserver":
        from multiprocessing import forkserver

        forkserver.ensure_running()


def _init(run) -> None:
    global _RUN
    _RUN = run


def _call(fn, args):
    from instar_dask.analysis.report.draw import style

    with style():
        return fn(_RUN, *args)


def render(run, jobs: dict, workers: int) -> dict:
    """The result of every job (key -> (function, args)), drawn with ``workers`` processes;
    the jobs are submitted in the order given (put the longest first)."""
    if workers <= 1 or len(jobs) <= 1:
        log.info("report: drawing %d figure jobs in this process", len(jobs))
        from instar_dask.analysis.report.draw import style

        with style():
            return {key: fn(run, *args) for key, (fn, args) in jobs.items()}
    log.info("report: drawing %d figure jobs in %d worker processes", len(jobs), min(workers, len(jobs)))
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=_context(), initializer=_init,
                             initargs=(run,)) as pool:
        futures = {key: pool.submit(_call, fn, args) for key, (fn, args) in jobs.items()}
        return {key: f.result() for key, f in futures.items()}
