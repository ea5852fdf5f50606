"""The ``instar-dask`` command line.

Exit codes: 0 success (or nothing to do), 1 internal failure, 2 bad input or usage,
75 a run store is locked by another run.
"""

from __future__ import annotations

import json
import sys

import click

from instar_dask import __version__

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT, EXIT_LOCKED = 0, 1, 2, 75


class _Group(click.Group):
    def invoke(self, ctx):
        from instar_dask.errors import InstarError

        try:
            return super().invoke(ctx)
        except (InstarError, FileNotFoundError, FileExistsError) as exc:
            if ctx.params.get("debug"):
                raise
            click.echo(f"error: {exc}", err=True)
            sys.exit(EXIT_BAD_INPUT)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="instar-dask")
@click.option("--debug", is_flag=True, help="Show full tracebacks instead of one-line errors.")
def main(debug: bool) -> None:
    """Statistical EDL reconstruction (INSTAR) by Monte Carlo on Dask.

    \b
    From a vehicle's IMU record, its a-priori initial state and covariance, and redundant
    observations (landing site, flush air-data pressures), instar-dask reconstructs the
    trajectory, atmosphere and aerodynamics with uncertainties.

    \b
    Typical session:
      instar-dask synth --out flights/msl_seed1.zarr --seed 1   build a synthetic MSL flight
      instar-dask validate flights/msl_seed1.zarr              check a flight before a long run

    Every command has its own --help. Exit codes: 0 ok, 1 failure, 2 bad input, 75 locked.
    """


@main.command()
@click.argument("flight", type=click.Path())
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
def validate(flight: str, as_json: bool) -> None:
    """Validate a FLIGHT file (Zarr or NetCDF) against the flight-data schema.

    Prints what to check before a long run: time span and rates, IMU frame, ports,
    a-priori epoch and landing site. Exit code 2 if the file is invalid.
    """
    from instar_dask.errors import InstarError
    from instar_dask.summary import flight_summary

    try:
        summary = flight_summary(flight)
    except (InstarError, FileNotFoundError) as exc:
        if as_json:
            click.echo(json.dumps({"valid": False, "errors": [f"{type(exc).__name__}: {exc}"]}))
            sys.exit(EXIT_BAD_INPUT)
        raise
    if as_json:
        click.echo(json.dumps(summary, indent=None))
    else:
        from instar_dask.summary import format_summary

        click.echo(format_summary(summary))


@main.command()
@click.option("--out", "out", required=True, type=click.Path(), help="Flight file to write (.zarr or .nc).")
@click.option("--seed", default=1, show_default=True, type=int, help="Seed of every random draw (truth and sensors).")
@click.option("--no-imu-errors", is_flag=True, help="No bias / scale-factor / misalignment errors.")
@click.option("--no-noise", is_flag=True, help="No IMU readout noise or random walk, no MEADS noise or time jitter.")
@click.option("--no-quantisation", is_flag=True, help="No IMU quantisation.")
@click.option("--no-meads-errors", is_flag=True, help="No MEADS transducer bias / scale / nonlinearity.")
@click.option("--no-site-error", is_flag=True, help="Measured landing site = truth touchdown (no measurement error).")
@click.option("--no-p0-error", is_flag=True, help="A-priori P0 = truth pressure (no mesoscale-model error).")
@click.option("--exact-initial-state", is_flag=True, help="Truth initial state = the published Table 4.1 state.")
@click.option("--perfect", is_flag=True, help="All sensor errors, noise and measurement errors off.")
@click.option("--overwrite", is_flag=True, help="Replace FLIGHT if it exists.")
@click.option("--progress/--no-progress", default=None, help="Progress bar (default: only on a terminal).")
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

    from instar_dask.flight import write_flight
    from instar_dask.synth.generator import SynthSettings, generate

    path = Path(out)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass --overwrite to replace it")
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
