"""The ``instar-dask`` command line.

Exit codes (``instar_dask.errors``; documented in pipelines/README.md): 0 success (or nothing to
do), 1 unexpected failure, 2 bad input or usage, 3 too few valid cases to continue, 4 the run's
inputs or code changed since it was made, 5 the run store is damaged, 75 the store is locked by
another run. Without ``--debug`` no traceback reaches the user; with ``--json`` a failure is a
JSON object on stdout too.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys

import click

from instar_dask import __version__
from instar_dask.errors import EXIT_BAD_INPUT, EXIT_FAILURE, exit_code

log = logging.getLogger("instar_dask")


def _error_json(ctx, exc, code) -> str:
    if ctx.command.name == "validate" if ctx.command else False:
        return json.dumps({"valid": False, "errors": [f"{type(exc).__name__}: {exc}"]})
    return json.dumps({"error": {"type": type(exc).__name__, "message": str(exc), "exit_code": code}})


class _Group(click.Group):
    """Runs a sub-command; turns every failure into one line (or JSON) and its exit code."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException, SystemExit):
            raise
        except Exception as exc:  # noqa: BLE001 - the one place that reports every failure
            if ctx.meta.get("debug") or ctx.params.get("debug"):
                raise
            code = exit_code(exc)
            sub = ctx.meta.get("command")
            if ctx.meta.get("json"):  # machine readers get JSON only
                click.echo(_error_json(sub or ctx, exc, code))
            elif code == EXIT_FAILURE:
                click.echo(f"internal error: {type(exc).__name__}: {exc}\n(rerun with --debug for the traceback; "
                           "please report it with the command line)", err=True)
            elif code == 75:
                click.echo(f"locked: {exc}", err=True)
            else:
                click.echo(f"error: {exc}", err=True)
            sys.exit(code)


def _set_meta(key):
    def cb(ctx, _param, value):
        if value:
            ctx.meta[key] = value
            ctx.meta["command"] = ctx
        return value
    return cb


def common(f):
    """--debug, -v and -q on every sub-command (also accepted before the sub-command)."""
    f = click.option("--debug", is_flag=True, expose_value=False, callback=_set_meta("debug"),
                     help="Show full tracebacks instead of one-line errors.")(f)
    f = click.option("-v", "--verbose", count=True, expose_value=False, callback=_set_meta("verbose"),
                     help="More log output (-vv: debug).")(f)
    f = click.option("-q", "--quiet", is_flag=True, expose_value=False, callback=_set_meta("quiet"),
                     help="Only warnings and errors on stderr.")(f)
    return f


def json_option(f):
    return click.option("--json", "as_json", is_flag=True, callback=_set_meta("json"),
                        help="Print one JSON object (also on failure) instead of text.")(f)


def _kernels() -> None:
    """Before this process compiles a kernel: the vector width for this CPU (core.lowlevel)."""
    from instar_dask.core import lowlevel

    lowlevel.apply_cpu_features()


def _kernel_plugin():
    """A Dask worker plugin: the same vector width in every worker, before its first task."""
    from distributed import WorkerPlugin

    class KernelSetup(WorkerPlugin):
        name = "instar_dask-kernels"

        def setup(self, worker):
            _kernels()

    return KernelSetup()


def _setup_logging(ctx) -> None:
    """Timestamped log lines on stderr: INFO by default, DEBUG with -vv, WARNING with -q."""
    verbose, quiet = ctx.meta.get("verbose", 0), ctx.meta.get("quiet", False)
    level = logging.WARNING if quiet else logging.DEBUG if verbose >= 2 else logging.INFO
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s", "%H:%M:%S"))
    log.handlers[:] = [handler]
    log.setLevel(level)
    log.propagate = False


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="instar-dask")
@click.option("--debug", is_flag=True, callback=_set_meta("debug"), help="Show full tracebacks instead of one-line errors.")
def main(debug: bool) -> None:
    """Statistical EDL reconstruction (INSTAR) by Monte Carlo on Dask.

    \b
    From a vehicle's IMU record, its a-priori initial state and covariance, and redundant
    observations (landing site, flush air-data pressures), instar-dask reconstructs the
    trajectory, atmosphere and aerodynamics with uncertainties.

    \b
    Typical session:
      instar-dask run pipelines/msl_landing_site.toml   the dissertation's experiment, with report
      instar-dask inspect runs/msl_landing_site          convergence table and final estimate
      instar-dask report runs/msl_landing_site           figures + index.html
      instar-dask verify runs/msl_landing_site           check every file of a run against its digest
      instar-dask export runs/msl_landing_site           the case table as CSV, the bands as NetCDF
      instar-dask synth --out flights/f.zarr --seed 1    build a synthetic MSL flight (truth inside)
      instar-dask validate flights/f.zarr                check a flight before a long run
      instar-dask reconstruct flights/f.zarr             nominal reconstruction, landing miss
      instar-dask bench                                  kernel speed on this machine
      instar-dask bench --pipeline pipelines/smoke.toml  ... and a block of that pipeline, stage by stage

    \b
    Every command has its own --help. Exit codes: 0 ok (or already complete), 1 unexpected
    failure, 2 bad config or input, 3 too few valid cases to continue, 4 inputs or code changed
    since the run was made, 5 run store damaged, 75 run store locked by another run.
    """


@main.command()
@click.argument("flight", type=click.Path())
@json_option
@common
def validate(flight: str, as_json: bool) -> None:
    """Validate a FLIGHT file (Zarr or NetCDF) against the flight-data schema.

    Prints what to check before a long run: time span and rates, IMU frame, ports,
    a-priori epoch and landing site. Exit code 2 if the file is invalid.
    """
    from instar_dask.inputs.summary import flight_summary

    summary = flight_summary(flight)
    if as_json:
        click.echo(json.dumps(summary, indent=None))
    else:
        from instar_dask.inputs.summary import format_summary

        click.echo(format_summary(summary))


def _is_flight(path) -> bool:
    from instar_dask.store import zarr_attrs

    attrs = zarr_attrs(path)
    return attrs is not None and "imu_frame" in attrs and "format_version" in attrs


@main.command()
@click.option("--out", "out", required=True, type=click.Path(), help="Flight file to write (.zarr or .nc).")
@click.option("--seed", default=1, show_default=True, type=click.IntRange(min=0), help="Seed of every random draw (truth and sensors).")
@click.option("--no-imu-errors", is_flag=True, help="No bias / scale-factor / misalignment errors.")
@click.option("--no-noise", is_flag=True, help="No IMU readout noise or random walk, no MEADS noise or time jitter.")
@click.option("--no-quantisation", is_flag=True, help="No IMU quantisation.")
@click.option("--no-meads-errors", is_flag=True, help="No MEADS transducer bias / scale / nonlinearity.")
@click.option("--no-site-error", is_flag=True, help="Measured landing site = truth touchdown (no measurement error).")
@click.option("--no-p0-error", is_flag=True, help="A-priori P0 = truth pressure (no mesoscale-model error).")
@click.option("--exact-initial-state", is_flag=True, help="Truth initial state = the published Table 4.1 state.")
@click.option("--perfect", is_flag=True, help="All sensor errors, noise and measurement errors off.")
@click.option("--overwrite", is_flag=True, help="Replace FLIGHT if it exists (only a flight file is ever replaced).")
@click.option("--progress/--no-progress", default=None, help="Progress bar (default: only on a terminal).")
@common
def synth(out, seed, no_imu_errors, no_noise, no_quantisation, no_meads_errors, no_site_error,
          no_p0_error, exact_initial_state, perfect, overwrite, progress):
    """Build a synthetic MSL-like flight with known truth (spec: synthetic_flight.md).

    \b
    Flies the real MSL initial state (Table 4.1 plus one Table 4.2 draw) through a
    Newtonian 70-deg sphere-cone entry, parachute and powered descent onto the measured MSL
    landing site, and writes the IMU (200 Hz), MEADS (8 Hz, 7 ports), a-priori knowledge and
    the hidden truth (group `truth`). Deterministic for a given seed; about a minute.

    \b
    Example:
      instar-dask synth --out flights/msl_seed1.zarr --seed 1
      instar-dask synth --out flights/perfect.zarr --perfect      sensors without any error
    """
    import dataclasses
    from pathlib import Path

    from instar_dask.inputs.flight import _format, write_flight
    from instar_dask.synth.generator import SynthSettings, generate

    _setup_logging(click.get_current_context())
    _kernels()
    path = Path(out)
    _format(path)  # an unknown suffix fails now, not after a minute of simulation
    if path.exists():
        if not overwrite:
            raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
        if path.is_dir() and not _is_flight(path):
            raise FileExistsError(f"{path} exists and is not a flight store; refusing to replace it: choose "
                                  "another --out")
    s = SynthSettings(seed=seed)
    if perfect:
        s = s.perfect()
    if no_noise:
        s = s.with_no_noise()
    s = dataclasses.replace(
        s,
        imu_errors=s.imu_errors and not no_imu_errors,
        quantisation=s.quantisation and not no_quantisation,
        meads_errors=s.meads_errors and not no_meads_errors,
        landing_site_error=s.landing_site_error and not no_site_error,
        p0_error=s.p0_error and not no_p0_error,
        disperse_initial_state=not exact_initial_state,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tree = generate(s, progress=progress)
    write_flight(tree, path, overwrite=overwrite)
    click.echo(f"wrote {path}")


# Dask settings of the embedded cluster: no statistical profiler sampling the task threads every
# 10 ms, slower system-monitor and event-loop ticks (their CPU competes with the kernels)
QUIET_WORKERS = {"distributed.worker.profile.enabled": False, "distributed.admin.system-monitor.interval": "2s",
                 "distributed.admin.tick.interval": "200ms", "distributed.worker.memory.monitor-interval": "1s"}


@contextlib.contextmanager
def _client(scheduler: str | None, scheduler_file: str | None, workers: int | None):
    """A Dask client: an existing scheduler, or an in-process LocalCluster (processes, 1 thread
    each, one per core the process may use: dask.system.CPU_COUNT honours cgroup and affinity
    limits)."""
    import os

    import dask
    from dask.system import CPU_COUNT
    from distributed import Client, LocalCluster

    os.environ.setdefault("NUMBA_NUM_THREADS", "1")  # spawned workers inherit it: no oversubscription
    if not click.get_current_context().meta.get("debug"):
        # a failed task is reported once, as our one-line error; the workers' own tracebacks
        # and state-machine chatter stay out of the user's terminal (--debug shows them). The
        # spawned workers set up their logging from the environment, before any config reaches them.
        os.environ.setdefault("DASK_LOGGING", repr({"distributed.worker": "critical", "distributed.nanny": "error"}))
    if scheduler or scheduler_file:
        with Client(scheduler, scheduler_file=scheduler_file) as client:
            client.register_plugin(_kernel_plugin())
            _say_dashboard(client)
            yield client
        return
    n = workers or CPU_COUNT or 1
    # the kernels hold a core each for seconds: keep the workers' housekeeping threads quiet
    dask.config.set(QUIET_WORKERS)
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster, \
            Client(cluster) as client:
        client.register_plugin(_kernel_plugin())
        log.info("local cluster: %d worker process(es), 1 thread each", n)
        _say_dashboard(client)
        yield client


def _say_dashboard(client) -> None:
    try:
        import bokeh  # noqa: F401  (distributed serves its dashboard only with bokeh)
    except ImportError:
        return
    log.info("dashboard: %s", client.dashboard_link)


def _check_workers(client, read: list, write_dir) -> None:
    """Before the first task: every worker can read the inputs and write the run directory (a
    multi-node cluster needs them on a shared filesystem)."""
    from instar_dask.errors import ConfigError

    def probe(read, write_dir):
        import os
        import socket
        import uuid

        missing = [str(p) for p in read if not os.access(p, os.R_OK)]
        ok = True
        try:
            p = os.path.join(write_dir, f".probe-{uuid.uuid4().hex[:8]}")
            with open(p, "w"):
                pass
            os.remove(p)
        except OSError:
            ok = False
        return {"host": socket.gethostname(), "missing": missing, "writable": ok}

    res = client.run(probe, [str(p) for p in read], str(write_dir))
    for addr, r in sorted(res.items()):
        if r["missing"] or not r["writable"]:
            what = (f"cannot read {r['missing'][0]}" if r["missing"] else f"cannot write into {write_dir}")
            raise ConfigError(f"Dask worker {addr} on {r['host']} {what}: the workers need the flight, the "
                              "aerodatabase and the run directory on a filesystem they share with this machine "
                              "(a multi-node cluster needs a shared filesystem)")


@main.command()
@click.argument("config", type=click.Path())
@click.option("--out", type=click.Path(), default=None, help="Run directory (default: the config's `out`).")
@click.option("--scheduler", default=None, help="Address of an existing Dask scheduler (tcp://host:8786).")
@click.option("--scheduler-file", default=None, type=click.Path(), help="Scheduler file of an existing cluster.")
@click.option("--workers", default=None, type=click.IntRange(min=1), help="Local workers (default: one per usable core).")
@click.option("--overwrite", is_flag=True,
              help="Replace a run of ours made by a different config or from other inputs (the new run is built "
                   "aside; the old one is deleted only once the new one is published).")
@click.option("--repair", is_flag=True, help="Rebuild damaged files of the run bit for bit (see `instar-dask verify`).")
@click.option("--progress/--no-progress", default=None, help="Progress bars (default: only on a terminal).")
@click.option("--report/--no-report", "make_report", default=True, help="Write the report when the run completes.")
@common
def run(config, out, scheduler, scheduler_file, workers, overwrite, repair, progress, make_report):
    """Run (or resume) the INSTAR pipeline of CONFIG (a pipelines/*.toml file).

    \b
    Each iteration disperses its cases about the current nominal, integrates them on the
    cluster, scores them against the landing site and updates the nominal and covariance
    from the valid cases (method.md §6), until the valid fraction reaches the threshold.
    Results go to a resumable run directory; a second run of the same config is a no-op
    (it starts no cluster and writes nothing).

    \b
    Everything is checked before a cluster starts: the config, the flight, and that --out is
    either new or a run of ours. A run only ever replaces a run of its own.

    \b
    Exit codes (for cron): 0 done or already complete, 1 unexpected failure, 2 bad config or
    input, 3 too few valid cases to continue, 4 the inputs (or the code) changed since the
    run was made, 5 the store is damaged (--repair), 75 locked by another run.
    A machine-readable <run>.summary.json beside the store tells monitoring where it is.
    """
    from pathlib import Path

    from instar_dask.config import load_config
    from instar_dask.engine import identity
    from instar_dask.store import RunStore

    _setup_logging(click.get_current_context())
    lc = load_config(config)
    if lc.config.calibration.flights:
        _run_study(lc, Path(out).resolve() if out else lc.store_path, scheduler, scheduler_file, workers, progress,
                   make_report)
        return
    store = RunStore(Path(out).resolve() if out else lc.store_path)
    store.check_usable()
    inputs = identity.input_paths(lc)
    identity.check_outputs({"--out": store.paths.final}, inputs | {"config file": lc.path})
    if not (overwrite or repair) and store.state() == "complete" and all(p.exists() for p in inputs.values()):
        _finish(identity.already_complete(lc, store, inputs), make_report, lc.config.problem.kind)
        return
    from instar_dask.engine import pipeline, warmup
    from instar_dask.engine.plan import Plan

    synthetic = lc.config.flight.synthetic if "flight" in inputs else None
    # a local cluster compiles the kernels once, in a side process, while the flight is built
    building = synthetic is not None and not inputs["flight"].exists()
    warm = warmup.start(lc.path) if building and not (scheduler or scheduler_file) else None
    try:
        if synthetic is not None:
            from instar_dask.synth.generator import ensure_flight

            ensure_flight(inputs["flight"], synthetic.seed, perfect=synthetic.perfect, progress=progress)
        _kernels()
        plan = Plan.from_config(lc)
        with _client(scheduler, scheduler_file, workers) as client:
            store.paths.final.parent.mkdir(parents=True, exist_ok=True)
            _check_workers(client, list(inputs.values()), store.paths.final.parent)
            kernels = warm.finish() if warm else None
            warm = None
            outcome = pipeline.run(plan, client, store=store, overwrite=overwrite, repair=repair, progress=progress,
                                   kernels=kernels)
    finally:
        if warm is not None:
            warm.cancel()
    _finish(outcome, make_report, lc.config.problem.kind)


def _run_study(lc, out, scheduler, scheduler_file, workers, progress, make_report) -> None:
    """A config with a [calibration] section: the calibration study (engine.calibration)."""
    from instar_dask.analysis.calibration import summary_text
    from instar_dask.engine.calibration import run_study
    from instar_dask.store.study import Study

    Study(out).check_usable()
    _kernels()
    with _client(scheduler, scheduler_file, workers) as client:
        summary = run_study(lc, client, out=out, progress=progress)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    click.echo(summary_text(summary))
    click.echo(f"\nstudy stored in {out}")
    if make_report:
        try:
            from instar_dask.analysis.report.calibration import write_calibration_report
        except ImportError:
            return
        click.echo(f"report: {write_calibration_report(out)}")


def _finish(outcome, make_report: bool, kind: str) -> None:
    for n in outcome.notes:
        log.warning("note: %s", n)
    if outcome.status == "already complete":
        _entry_summary(outcome.path, kind)
        click.echo(f"already complete: {outcome.path}")
        rpt = outcome.path / "report" / "index.html"
        click.echo(f"report: {rpt}" if rpt.exists() else f"(no report yet: instar-dask report {outcome.path})")
        return
    click.echo(_format_inspect(_inspect(outcome.path)))
    _entry_summary(outcome.path, kind)
    click.echo(f"run stored in {outcome.path}" if outcome.status == "complete" else f"{outcome.status}: {outcome.path}")
    if make_report and outcome.status == "complete":
        try:
            from instar_dask.analysis.report import write_report
        except ImportError:
            return
        click.echo(f"report: {write_report(outcome.path, outcome.path / 'report', workers=None)}")


def _entry_summary(path, kind: str) -> None:
    """A ballistic (single-axis) run's closing numbers (analysis/entry.py); the store is
    opened only for such a run (a no-op rerun of any other stays cheap)."""
    if kind != "ballistic_axial":
        return
    from instar_dask.analysis.entry import entry_summary
    from instar_dask.store import open_run

    run = open_run(path)
    cfg = json.loads(run.attrs["config_json"])
    click.echo("\n" + entry_summary(run, tuple(cfg["attribution"]["altitudes_km"])) + "\n")


def _inspect(path) -> dict:
    from instar_dask.analysis import run_summary

    return run_summary(path)


def _constraint_line(c: dict | None) -> list[str]:
    """'constraint: ...' (with the IMU-noise term's rms scatter when the run has one)."""
    if not c or c.get("name") in (None, "none"):
        return []
    law = "uniform in the sphere" if c.get("mode") == "uniform" else "Gaussian, 3 sigma ="
    line = f"constraint: {c['name'].replace('_', ' ')}, {law} R = {c['radius_m']:g} m"
    if c.get("noise_cov_m2") is not None:
        cov = c["noise_cov_m2"]
        line += f"; IMU-noise term: rms {sum(cov[i][i] for i in range(3)) ** 0.5:.1f} m"
    return ["", line]


def _format_inspect(d: dict) -> str:
    smc = d.get("policy") == "smc"
    head = f"{'iteration':>9} {'cases':>8} {'valid':>7} {'valid %':>8} {'mean distance (m)':>18} {'wall (s)':>9}"
    lines = _constraint_line(d.get("constraint")) + ["", "Generations (smc: tolerance or tempering exponent, effective sample size)" if smc
             else "Convergence (Table 4.5 form)", head + (f" {'epsilon (m)':>12} {'beta':>7} {'ESS':>8}" if smc else "")]
    for r in d["iterations"]:
        line = (f"{r['iteration']:>9d} {r['cases']:>8,d} {r['valid']:>7,d} {r['valid_pct']:>8.2f} "
                f"{r['mean_distance_m']:>18.3f} {r['wall_s']:>9.1f}")
        if smc and r.get("ess") is not None:
            eps = r.get("tolerance_m")
            line += f" {'-' if eps is None else f'{eps:.1f}':>12}"  # none: the prior (or tempering)
            line += f" {r['beta']:>7.4f} {r['ess']:>8.1f}"
        lines.append(line)
    if d.get("in_progress"):
        p = d["in_progress"]
        lines.append(f"{p['iteration']:>9d} {'(in progress: ' + str(p['blocks_done']) + ' of ' + str(p['blocks']) + ' blocks)':>50}")
    post = d.get("posterior")
    if post:
        lines += ["", f"{d['trajectory_integrations']:,d} cases simulated in all (+ {d['profile_integrations']:,d} "
                  f"profile re-integrations, {d['nominal_integrations']} nominals); posterior ESS {post['ess']:.0f} "
                  f"from generation(s) {', '.join(map(str, post['generations']))}"
                  + ("" if post["converged"] else " (not converged)")]
    if d.get("estimate"):
        what = ("the weighted posterior (smc)" if d.get("estimate_from") == "posterior"
                else f"the valid cases of iteration {d['estimate_iteration']}")
        lines += ["", f"Final estimate (mean +- 1 sigma of {what})" + (" vs truth" if d.get("truth") else "")]
        for name, e in d["estimate"].items():
            tr = d.get("truth", {}).get(name)
            extra = f"   truth {tr:.9g}  ({(e['mean'] - tr) / e['sigma']:+.2f} sigma)" if tr is not None and e["sigma"] > 0 else ""
            lines.append(f"  {name:>8} {e['mean']:>18.9g} +- {e['sigma']:<12.4g} {e['units']:<8}{extra}")
    if not d["complete"]:
        lines += ["", "(run not complete: the estimate is that of the last completed iteration)" if d.get("estimate")
                  else "(run not complete: no iteration completed yet)"]
    else:
        lines.append("")
    return "\n".join(lines)


@main.command()
@click.argument("run_dir", type=click.Path())
@json_option
@common
def inspect(run_dir, as_json):
    """Print a run's convergence table and final estimate with 1 sigma (vs truth if known).

    For a run still in progress the table holds the completed iterations, the estimate is the
    last completed iteration's, and the iteration in progress is shown with its block count.
    """
    from instar_dask.store.study import is_study

    if is_study(run_dir):
        from instar_dask.analysis.calibration import study_summary, summary_text

        s = study_summary(run_dir)
        click.echo(json.dumps(s) if as_json else summary_text(s))
        return
    d = _inspect(run_dir)
    click.echo(json.dumps(d) if as_json else _format_inspect(d))


@main.command()
@click.argument("run_dir", type=click.Path())
@json_option
@common
def verify(run_dir, as_json):
    """Check every file of a run store against the size and digest recorded when it was written.

    \b
    Exit code 0 when the store is whole, 5 when a file is missing, truncated or altered (each
    named, with the block or group it belongs to and the fix: `instar-dask run CONFIG --repair`
    rebuilds blocks and summaries bit for bit).
    """
    from instar_dask.store import StoreDamaged, damage_message, resolve_run

    store, _ = resolve_run(run_dir)
    recs = store.records()
    damage = store.verify(full=True)
    if as_json:
        click.echo(json.dumps({"store": str(store.where), "files": len(recs), "whole": not damage,
                               "damage": [{"path": d.path, "problem": d.problem, "producer": list(d.producer)}
                                          for d in damage]}))
        if damage:
            sys.exit(5)
        return
    if not recs:
        click.echo(f"{store.where}: no file records (a store written before digests were recorded): nothing to check")
        return
    if damage:
        raise StoreDamaged(damage_message(store.where, damage), damage)
    click.echo(f"{store.where}: whole ({len(recs)} files match their recorded digests)")


@main.command()
@click.argument("run_dir", type=click.Path())
@click.option("--out", type=click.Path(), default=None, help="Directory to write into (default: RUN_DIR/export).")
@click.option("--parquet", is_flag=True, help="The case table as Parquet (needs pyarrow) instead of CSV.")
@common
def export(run_dir, out, parquet):
    """Write a run in formats tools outside the xarray world read.

    \b
    cases.csv (or .parquet): one row per case of every completed iteration, every parameter
    and per-case result, units in the headers ("X [m]"); convergence.csv; and per iteration
    the bands against time and altitude as NetCDF-3 (summary_iteration_NNN.nc, ...) with
    units and long names in their attributes.
    """
    from pathlib import Path

    from instar_dask.engine.identity import check_outputs
    from instar_dask.store import resolve_run
    from instar_dask.store.export import export_run

    store, cube = resolve_run(run_dir)
    target = Path(out) if out else store.where / "export"
    check_outputs({"--out": target}, {"run store": cube, "manifest": store.where / "manifest.json"})
    for p in export_run(run_dir, target, parquet=parquet):
        click.echo(f"wrote {p}")


@main.command()
@click.argument("run_dir", type=click.Path())
@common
def fads(run_dir):
    """Print a run's FADS (MEADS) results: the Table 4.6-style estimate of its first valid case
    and the Monte Carlo spread of alpha, beta, q next to the estimator's 1-sigma.

    \b
    The FADS stage runs inside `instar-dask run` when the config has [fads] enabled = true
    (pipelines/msl_meads.toml): once per valid case of the final iteration, with that case's
    INSTAR velocity, hydrostatic pressure and dispersed Cp tables (method.md §8).
    """
    from instar_dask import open_run
    from instar_dask.errors import ConfigError

    run = open_run(run_dir)
    if "fads" not in run.children:
        raise ConfigError(f"{run_dir}: no fads group (the run's config had no [fads] stage)")
    a = run["fads"].attrs
    click.echo(a.get("table_4_6", ""))
    click.echo("")
    click.echo(a.get("spread_table", ""))
    click.echo(f"\n{a.get('cases', '?')} cases ({a.get('cases_converged', '?')} fully converged) x "
               f"{a.get('observations', '?')} observation times; {a.get('wall_s', float('nan')):.1f} s")


@main.command("rerun-case")
@click.argument("run_dir", type=click.Path())
@click.argument("iteration", type=int)
@click.argument("case", type=int)
@common
def rerun_case(run_dir, iteration, case):
    """Re-run one CASE of ITERATION of a stored run alone and compare it bit for bit."""
    from instar_dask.engine.replay import rerun_case as _rerun

    _kernels()
    r = _rerun(run_dir, iteration, case)
    click.echo(f"iteration {iteration} case {case}: valid {r['valid']}, landing distance {r['distance_m']:.3f} m")
    if "weight" in r:
        w = r["weight"]
        click.echo(f"posterior weight {w['recomputed']:.6g} (stored {w['stored']:.6g}): "
                   + ("identical" if w["identical"] else "DIFFERS"))
    same = r["identical"] and r.get("weight", {}).get("identical", True)
    click.echo("identical to the stored result, bit for bit" if same else
               f"DIFFERS from the stored result: {r['differences']}")
    if not same:
        sys.exit(EXIT_FAILURE)


@main.command()
@click.argument("run_dir", type=click.Path())
@click.option("--out", type=click.Path(), default=None, help="Report directory (default: RUN_DIR/report).")
@click.option("--workers", type=click.IntRange(1, 2), default=None,
              help="Processes drawing the figures (default: one per idle core, at most 2).")
@common
def report(run_dir, out, workers):
    """Write the figures and an HTML/Markdown report of a run (needs matplotlib: the `report` extra).

    \b
    Convergence table and plot, landing-site dispersions per iteration with probability
    ellipses, the estimate vs a-priori (and truth), trajectory and atmosphere bands vs time and
    altitude, histograms with chi-squared verdicts. Opens in any browser: RUN_DIR/report/index.html
    The report is built aside and swapped in whole; a damaged store is refused first.
    """
    from pathlib import Path

    from instar_dask.store.study import is_study

    if is_study(run_dir):
        from instar_dask.analysis.report.calibration import write_calibration_report

        click.echo(f"report: {write_calibration_report(Path(run_dir), Path(out) if out else None)}")
        return
    from instar_dask.analysis.report import write_report

    path = write_report(Path(run_dir), Path(out) if out else None, workers=workers)
    click.echo(f"report: {path}")


@main.command()
@click.argument("flight", type=click.Path())
@click.option("--out", type=click.Path(), default=None, help="Write the reconstruction (Zarr) here.")
@click.option("--coast-step", default=0.0, show_default=True, type=click.FloatRange(0.0, 10.0),
              help="Coarse step [s] in the exo-atmospheric coast (0: the IMU step throughout).")
@click.option("--no-atmosphere", is_flag=True, help="Trajectory only.")
@click.option("--overwrite", is_flag=True, help="Replace OUT if it exists (only a reconstruction of ours is replaced).")
@json_option
@common
def reconstruct(flight, out, coast_step, no_atmosphere, overwrite, as_json):
    """Nominal reconstruction of FLIGHT: the a-priori case, trajectory and atmosphere.

    Prints the landing-site miss (computed - reference, MCMF, and its magnitude), the model
    being the dissertation's Table 4.3 (MSL: 923.974 m).
    """
    from pathlib import Path

    from instar_dask.engine.identity import check_outputs
    from instar_dask.inputs.aerodb import default_aerodb_path
    from instar_dask.problems.nominal import NOMINAL_TITLE, reconstruct_nominal
    from instar_dask.store import write_dataset_atomic, zarr_attrs

    if out:
        check_outputs({"--out": Path(out)}, {"flight": Path(flight), "aerodatabase": default_aerodb_path()})
        if Path(out).exists() and not overwrite:
            raise FileExistsError(f"{out} exists; pass --overwrite to replace it")
    _kernels()
    r = reconstruct_nominal(flight, coast_step_s=coast_step, atmosphere=not no_atmosphere)
    if out:
        write_dataset_atomic(r.dataset, out, overwrite=overwrite,
                             kind_ok=lambda p: (zarr_attrs(p) or {}).get("title") == NOMINAL_TITLE)
    if as_json:
        click.echo(json.dumps({"landing_miss_m": r.landing_miss_m,
                               "landing_miss_xyz_m": [float(v) for v in r.landing_miss_xyz_m],
                               "landing_miss_site_m": [float(v) for v in r.landing_miss_site_m]}))
        return
    dx, dy, dz = r.landing_miss_xyz_m
    e, n, u = r.landing_miss_site_m
    click.echo("Nominal landing-site miss (computed - reference, Table 4.3 form)")
    click.echo(f"  MCMF   dX {dx:10.3f} m   dY {dy:10.3f} m   dZ {dz:10.3f} m")
    click.echo(f"  site   East-longitude {e:10.3f} m   latitude {n:10.3f} m   radius {u:10.3f} m")
    click.echo(f"  distance {r.landing_miss_m:.3f} m   (MSL flight, dissertation: 923.974 m)")
    if out:
        click.echo(f"wrote {out}")


@main.command()
@click.option("--flight", type=click.Path(), default=None,
              help="Time on this flight's IMU record (default: a synthetic MSL-like record).")
@click.option("--cases", default=256, show_default=True, type=click.IntRange(16, 1 << 20), help="Cases per kernel call.")
@json_option
@click.option("--pipeline", "pipeline", type=click.Path(), default=None,
              help="Also time one block of this pipeline's iteration-0 cases stage by stage: scoring, "
                   "+ profiles, + atmosphere (per case and per 1,000 cases on all cores).")
@common
def bench(flight, cases, as_json, pipeline):
    """Time the batched navigation kernel on this machine (under a minute).

    \b
    Reports ns per case-step per core, cases/s, the projected time of a 50,000-case 982 s arc,
    the fraction of the double-precision FMA peak (counted flops per step, measured clock and
    vector width) and the speed-up over a NumPy batch reference run in the same invocation.
    With --pipeline CONFIG it then times a block of that pipeline on its own flight:

    \b
      instar-dask bench --pipeline pipelines/msl_cfd_dispersion.toml
    """
    from instar_dask.bench.kernel import format_bench, run_bench

    _kernels()
    imu = None
    if flight:
        from instar_dask.inputs.flight import imu_record, load_flight

        imu = imu_record(load_flight(flight))
    plan = None
    if pipeline:
        from instar_dask.bench.stage import format_stage_bench, run_stage_bench, stage_bench_plan
        from instar_dask.config import load_config

        plan = stage_bench_plan(load_config(pipeline))  # bad config or input stops here, before any timing
    d = run_bench(imu, cases=cases)
    if plan is not None:
        d["pipeline"] = run_stage_bench(plan, cases=cases)
    if as_json:
        click.echo(json.dumps(d, default=str))
        return
    click.echo(format_bench(d))
    if plan is not None:
        click.echo(format_stage_bench(d["pipeline"]))


__all__ = ["main", "EXIT_BAD_INPUT"]
