import dataclasses
import math

import pytest

from instar_dask.inputs.msl import load_msl


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session):
    """With pytest-xdist, compile the MSL kernels once (the product's warm-up process) before
    the workers start: two processes saving different signatures of one numba function at once
    can corrupt its cache index (numba has no lock on it; numba issue #10128)."""
    if hasattr(session.config, "workerinput") or not session.config.getoption("numprocesses", None):
        return
    from pathlib import Path

    from instar_dask.engine import warmup

    warmup.start(Path(__file__).resolve().parent.parent / "pipelines" / "smoke.toml").finish()


@pytest.fixture(scope="session")
def msl():
    return load_msl()


def minimal_flight_vars(msl, n_imu=2000, n_meads=40, dt=0.005):
    """A small, schema-valid flight (not physical: for validator tests)."""
    from instar_dask.inputs.standin import standin_flight_vars

    return standin_flight_vars(msl, n_imu=n_imu, n_meads=n_meads, dt=dt)


@pytest.fixture
def minimal_flight(msl):
    from instar_dask.inputs.flight import new_flight

    return new_flight(**minimal_flight_vars(msl))


DEG = math.pi / 180


def _family():
    """The session's synthetic flights: seed 1 with every error source, with perfect sensors,
    and with sensor noise only. One truth trajectory: they differ only in their sensors. Its
    truth step is half the IMU step (the product's flights use a sixth): 3x faster to build
    (~100 s for the three on two cores), and every tolerance of the suite holds on it."""
    from instar_dask.synth.generator import SynthSettings

    s = SynthSettings(seed=1, truth_step_s=0.0025)
    return {"seed1": s, "seed1_perfect": s.perfect(),
            "seed1_noise_only": dataclasses.replace(s, imu_errors=False, meads_errors=False,
                                                    landing_site_error=False, p0_error=False)}


@pytest.fixture(scope="session")
def flight_paths(tmp_path_factory):
    """name -> path of the :func:`_family` flights, generated together once per session (or
    reused from $INSTAR_TEST_FLIGHTS/<name>.zarr)."""
    import os
    from pathlib import Path

    from instar_dask.inputs.flight import write_flight
    from instar_dask.synth.generator import generate_family

    cache = os.environ.get("INSTAR_TEST_FLIGHTS")
    root = Path(cache) if cache else tmp_path_factory.getbasetemp() / "flights"
    root.mkdir(parents=True, exist_ok=True)
    paths = {name: root / f"{name}.zarr" for name in _family()}
    missing = [name for name, p in paths.items() if not p.exists()]
    if missing:
        for name, tree in zip(missing, generate_family([_family()[n] for n in missing], progress=False), strict=True):
            write_flight(tree, paths[name])
    return paths


@pytest.fixture(scope="session")
def synth_flight_path(flight_paths):
    """The default synthetic flight (seed 1, every error source on)."""
    return flight_paths["seed1"]


@pytest.fixture(scope="session")
def perfect_flight_path(flight_paths):
    """Seed 1 with perfect sensors (no IMU errors, noise or quantisation)."""
    return flight_paths["seed1_perfect"]


@pytest.fixture(scope="session")
def synth_flight(synth_flight_path):
    from instar_dask.inputs.flight import load_flight

    return load_flight(synth_flight_path)


@pytest.fixture(scope="session")
def perfect_flight(perfect_flight_path):
    from instar_dask.inputs.flight import load_flight

    return load_flight(perfect_flight_path)


SMOKE_TEST_CONFIG = """
name = "{name}"
seed = 7
out = "{out}"
[flight]
path = "{flight}"
[navigation]
coast_step_s = 0.1
[downselect]
radius_m = {radius}
policy = "{policy}"
[iterations]
first_cases = {first}
cases = 48
max_iterations = 2
block_size = {block}
"""


def write_smoke_config(tmp_path, flight, *, name="smoke", block=32, radius=2500.0, first=96, extra="",
                       policy="instar"):
    """A tiny pipeline config (96 + 48 cases, 2.5 km sphere) and its run directory."""
    out = tmp_path / f"run_{name}"
    p = tmp_path / f"{name}.toml"
    p.write_text(SMOKE_TEST_CONFIG.format(name=name, out=out, flight=flight, block=block, radius=radius,
                                          first=first, policy=policy) + extra)
    return p, out


def run_cli(cfg, *args, env=None, timeout=600):
    import os
    import subprocess
    import sys

    e = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "instar_dask", "run", str(cfg), "--no-report", "--no-progress",
                           *args], capture_output=True, text=True, timeout=timeout, env=e)


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory, synth_flight_path):
    """A finished smoke run on 2 local workers: (config path, run directory, CompletedProcess)."""
    tmp = tmp_path_factory.mktemp("smoke")
    cfg, out = write_smoke_config(tmp, synth_flight_path)
    res = run_cli(cfg, "--workers", "2")
    assert res.returncode == 0, res.stderr
    return cfg, out, res


@pytest.fixture(scope="session")
def smoke_run_path(smoke_run):
    return smoke_run[1]


@pytest.fixture(scope="session")
def noise_only_flight(flight_paths):
    """Seed 1 with IMU noise, random walk and quantisation but no bias/scale/misalignment."""
    from instar_dask.inputs.flight import load_flight

    return load_flight(flight_paths["seed1_noise_only"])
