"""Calibration statistics against exact oracles, and a miniature study for the plumbing."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from instar_dask.stats.calibration import (
    LEVELS,
    coverage_band,
    flight_statistics,
    holm,
    over_flights,
    rank_test,
    z2_band,
)

ROOT = Path(__file__).resolve().parent.parent


def test_rank_is_the_weighted_cdf_at_the_truth():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((200_000, 1))
    st = flight_statistics(x, None, np.array([1.0]))
    assert st["rank"][0] == pytest.approx(stats.norm.cdf(1.0), abs=3e-3)
    assert st["z"][0] == pytest.approx(1.0, abs=1e-2) and st["inside"][:, 0].tolist() == [0, 0, 1]  # 1 sigma: just outside 68.27 %
    # importance weights N(1, 1) / N(0, 1) move the sample to N(1, 1): the truth 1 is its median
    w = stats.norm.pdf(x[:, 0], 1.0) / stats.norm.pdf(x[:, 0])
    st = flight_statistics(x, w, np.array([1.0]))
    assert st["rank"][0] == pytest.approx(0.5, abs=1e-2) and st["mean"][0] == pytest.approx(1.0, abs=2e-2)


def _sbc(scale: float, flights=400, draws=400, seed=2):
    """Simulation-based calibration of a conjugate normal model: theta ~ N(0, 1), y = theta +
    N(0, 0.5^2); the exact posterior is N(0.8 y, 0.2). ``scale`` multiplies the posterior sigma."""
    rng = np.random.default_rng(seed)
    theta = rng.standard_normal(flights)
    y = theta + 0.5 * rng.standard_normal(flights)
    rank, z, inside = [], [], []
    for t, yy in zip(theta, y, strict=True):
        s = 0.8 * yy + scale * np.sqrt(0.2) * rng.standard_normal((draws, 1))
        st = flight_statistics(s, None, np.array([t]))
        rank.append(st["rank"]), z.append(st["z"]), inside.append(st["inside"])
    return over_flights(np.array(rank), np.array(z), np.array(inside))


def test_an_exact_posterior_is_calibrated_and_a_narrow_one_is_not():
    good = _sbc(1.0)
    for i, level in enumerate(LEVELS):
        assert good["coverage_lo"][i, 0] <= good["coverage"][i, 0] <= good["coverage_hi"][i, 0], level
    assert good["z2_lo"][0] <= good["mean_z2"][0] <= good["z2_hi"][0] and good["rank_p"][0] > 0.01
    bad = _sbc(0.6)  # instar-like: sigma at 0.6 of the posterior's
    assert bad["coverage"][1, 0] < bad["coverage_lo"][1, 0] and bad["mean_z2"][0] > bad["z2_hi"][0]
    assert bad["rank_p"][0] < 1e-6 and bad["rank_counts"][0, 0] > 2 * bad["rank_counts"][4, 0]


def test_bands_and_holm():
    lo, hi = coverage_band(100, 0.68)
    assert (lo, hi) == (stats.binom.ppf(0.025, 100, 0.68) / 100, stats.binom.ppf(0.975, 100, 0.68) / 100)
    assert z2_band(100) == pytest.approx((stats.chi2.ppf(0.025, 100) / 100, stats.chi2.ppf(0.975, 100) / 100))
    np.testing.assert_allclose(holm(np.array([0.01, 0.04, 0.03, np.nan])), [0.03, 0.06, 0.06, np.nan])
    counts, p = rank_test(np.linspace(0.0, 1.0, 1000, endpoint=False) + 0.0005)
    assert counts.tolist() == [100] * 10 and p == pytest.approx(1.0)


MINI = {
    'out = "../runs/msl_calibration"': None,
    "flights = 100": "flights = 1",
    "first_cases = 50000         # instar at the main job's sizes": "first_cases = 2000",
    "cases = 1000": "cases = 400",
    "max_iterations = 10": "max_iterations = 3",
    "block_size = 512": "block_size = 256",
    "target_ess = 1000           # smc at its defaults": "target_ess = 150\nfirst_cases = 400\ncases = 150",
    'mode = "uniform"            # 150 m sphere (the flights\' landing_uncertainty)': 'mode = "uniform"\nradius_m = 2500.0',
}


def test_a_miniature_study_runs_resumes_and_reports(tmp_path):
    """Plumbing only (1 flight, tiny sizes, a 2.5 km sphere): the study records every unit,
    a rerun does nothing, inspect and the report read it."""
    text = (ROOT / "pipelines" / "msl_calibration.toml").read_text()
    for old, new in MINI.items():
        assert old in text, old
        text = text.replace(old, new if new is not None else f'out = "{tmp_path / "study"}"')
    cfg = tmp_path / "mini.toml"
    cfg.write_text(text)
    cli = [sys.executable, "-m", "instar_dask"]
    r = subprocess.run(cli + ["run", str(cfg), "--no-progress", "--workers", "2"], capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stderr
    assert "smc, noisy: 1 flight (" in r.stdout and "report:" in r.stdout
    from instar_dask.store.study import open_study

    ds = open_study(tmp_path / "study").load()
    assert dict(ds.sizes) == {"flight": 1, "condition": 2, "policy": 2, "quantity": 33, "level": 3, "direction": 3}
    assert np.all(ds["status"].values == 0)
    r_ = ds["rank"].values
    assert np.all((r_ >= 0) & (r_ <= 1))
    # the site error follows the constraint's law (inside the 2.5 km sphere) and the truth is shared by the policies
    assert np.all(ds["site_error_m"].values <= 2500.0)
    assert not list((tmp_path / "study" / "flights").iterdir()) and not list((tmp_path / "study" / "runs").iterdir())
    again = subprocess.run(cli + ["run", str(cfg), "--no-progress", "--workers", "1", "--no-report"],
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "calibration: flight" not in again.stderr, again.stderr
    s = json.loads(subprocess.run(cli + ["inspect", str(tmp_path / "study"), "--json"], capture_output=True,
                                  text=True, check=True).stdout)
    assert s["units_done"] == 1 and set(s["policies"]) == {"instar", "smc"}
    assert (tmp_path / "study" / "report" / "index.html").exists()


def test_every_pipeline_loads_and_the_noise_study_reuses_the_noisy_flights(tmp_path):
    """Every shipped config parses; msl_calibration_noise.toml flies exactly the noisy flights of
    msl_calibration.toml (same seeds and settings) and its reconstructions carry the noise term."""
    from instar_dask.config import load_config
    from instar_dask.engine.calibration import sub_config, synth_settings

    configs = {p.stem: load_config(p) for p in sorted((ROOT / "pipelines").glob("*.toml"))}
    main, fix = configs["msl_calibration"].config, configs["msl_calibration_noise"]
    assert fix.config.calibration.first_seed == main.calibration.first_seed and fix.config.seed == main.seed
    for i in (0, 57):
        seed = main.calibration.first_seed + i
        assert synth_settings(fix.config, seed, "noisy", 150.0) == synth_settings(main, seed, "noisy", 150.0)
    sub = sub_config(fix, 3, "noisy", "smc", tmp_path / "f.zarr", tmp_path / "run").config
    assert sub.downselect.landing_noise == "imu" and sub.downselect.policy == "smc" and sub.seed == main.seed + 3
    assert main.downselect.landing_noise == "none"
    # the full fix: the same reconstructions, the derived states conditioned on each case's draw
    state = configs["msl_calibration_noise_state"].config
    assert state.calibration.noise_state == "conditioned" and fix.config.calibration.noise_state == "none"
    same = dataclasses.replace(state, name=fix.config.name, description=fix.config.description, out=fix.config.out,
                               calibration=dataclasses.replace(state.calibration, noise_state="none"))
    assert same.config_hash == fix.config.config_hash


def test_the_summary_names_the_noise_term():
    from instar_dask.analysis.calibration import _landing_noise, summary_text

    assert _landing_noise('[downselect]\nlanding_noise = "imu"\n') == "imu"
    assert _landing_noise("[downselect]\nmode = 'uniform'\n") == "none"
    s = {"units_done": 0, "flights": 3, "policies": {}, "landing_noise": "imu"}
    assert 'IMU-noise term ([downselect] landing_noise = "imu")' in summary_text(s)
    assert "IMU-noise" not in summary_text(s | {"landing_noise": "none"})
    assert 'noise_state = "conditioned"' in summary_text(s | {"noise_state": "conditioned"})
    assert "noise_state" not in summary_text(s)
