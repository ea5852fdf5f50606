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
      instar-dask validate FLIGHT.zarr        check a flight file before a long run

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
