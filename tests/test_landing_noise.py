"""The landing constraint's IMU-noise term ([downselect] landing_noise = "imu"; problems.imu_noise):
the noise law against the synthetic IMU's own sensor model, the scoring against the
non-central χ² law of a noisy point in a sphere, the Monte Carlo's covariance against the
synthetic flight's actual noise draw, and a run with the term (per-case draws, replay)."""

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats

from instar_dask.inputs.msl import ImuNoiseLaw
from instar_dask.problems.constraints import LandingSite
from instar_dask.problems.imu_noise import (
    condition_on_noise,
    landing_scatter,
    noise_covariance,
    regression,
)
from instar_dask.problems.sampling import landing_noise_normals, noise_state_normals
from tests.conftest import run_cli, write_smoke_config

DT = 0.005


def test_the_noise_law_reproduces_the_synthetic_sensor():
    """Noise of synth.sensors.integrating_sensor (its own code: readout, random walk and
    carry-over quantisation of a moving signal) against ImuNoiseLaw.sample: the per-sample
    spread and the spread of the accumulated error after 60 s, over 400 realisations of each,
    agree within their sampling error (F test at 0.1 %)."""
    from instar_dask.synth.sensors import integrating_sensor

    law = ImuNoiseLaw.msl(DT)
    n, reps = 12_000, 400
    t = np.arange(n) * DT
    rate = np.stack([9.0 + 3.0 * np.sin(0.7 * t), -2.0 + 0.5 * t / 60.0, 1.0 + np.cos(0.3 * t)], axis=1)
    rng = np.random.default_rng(3)
    ours = np.random.default_rng(4)
    sensor_end, law_end, sensor_step, law_step = [], [], [], []
    for _ in range(reps):
        e = integrating_sensor(rate, DT, rng, readout_sigma=law.accel_readout_m_s,
                               random_walk_sigma=law.accel_random_walk_m_s_sqrt_s,
                               quantum=law.accel_quantum_m_s) - rate
        a, _ = law.sample(ours, n, DT)
        sensor_end.append(e.sum(axis=0) * DT)
        law_end.append(a.sum(axis=0) * DT)
        sensor_step.append(e[n // 2])
        law_step.append(a[n // 2])
    for x, y in ((sensor_end, law_end), (sensor_step, law_step)):
        vx, vy = np.var(np.ravel(x), ddof=1), np.var(np.ravel(y), ddof=1)
        dof = 3 * reps - 1
        p = 2 * min(stats.f.cdf(vx / vy, dof, dof), stats.f.sf(vx / vy, dof, dof))
        assert p > 1e-3, (vx, vy, p)
    # the velocity random walk dominates the accumulated error after 60 s: sigma_w sqrt(T)
    assert math.sqrt(np.var(np.ravel(law_end))) == pytest.approx(law.accel_random_walk_m_s_sqrt_s * math.sqrt(60.0),
                                                                 rel=0.1)


def test_a_noisy_point_is_scored_by_the_noncentral_chi2_law():
    """Isotropic Σ = σ² I: P(|x + σ z| ≤ R) for a point at distance d is the non-central χ²
    CDF at R²/σ² (3 degrees of freedom, non-centrality d²/σ²); 200,000 draws within 4σ."""
    R, sigma, n = 150.0, 60.0, 200_000
    site = LandingSite(np.zeros(3), 0.0, R, noise_cov_m2=sigma ** 2 * np.eye(3), frame="cartesian")
    z = np.random.default_rng(11).standard_normal((n, 3))
    for d in (0.0, 120.0, 180.0, 300.0):
        points = np.tile([d / math.sqrt(3.0)] * 3, (n, 1))
        got = site.score(points, np.zeros(n), z).valid.mean()
        want = stats.ncx2.cdf(R ** 2 / sigma ** 2, 3, d ** 2 / sigma ** 2)
        assert abs(got - want) < 4 * math.sqrt(want * (1 - want) / n) + 1e-12, (d, got, want)
    plain = site.score(np.tile([170.0, 0, 0], (4, 1)), np.zeros(4))  # no draws: scored as it is
    assert not plain.valid.any() and np.allclose(plain.distance_m, 170.0)


def test_noise_draws_belong_to_their_case():
    """A case's draw depends on (seed, iteration, case) only: any subset, any order."""
    a = landing_noise_normals(7, 2, np.arange(10))
    b = landing_noise_normals(7, 2, np.array([9, 3, 4]))
    assert np.array_equal(b, a[[9, 3, 4]])
    assert not np.array_equal(landing_noise_normals(7, 3, [3]), a[[3]])


def test_the_regression_is_the_conditional_law_of_a_joint_gaussian():
    """(x, y) jointly Gaussian (m = 4, 3; a random covariance): the sample regression of 40,000
    draws gives the analytic B = Σ_xy Σ_yy⁻¹ and R = Σ_xx − B Σ_yx (within 5 %), and the
    conditioned draws at a fixed ε have mean value + B ε and covariance R (scipy's law of the
    conditional: the same formula, so the check is the sampling, not the algebra)."""
    rng = np.random.default_rng(5)
    A = rng.standard_normal((7, 7))
    cov = A @ A.T + 0.5 * np.eye(7)
    s = stats.multivariate_normal(np.zeros(7), cov).rvs(40_000, random_state=rng)
    B, R = regression(s[:, :4], s[:, 4:])
    b_ex = cov[:4, 4:] @ np.linalg.inv(cov[4:, 4:])
    r_ex = cov[:4, :4] - b_ex @ cov[4:, :4]
    assert np.abs(B - b_ex).max() < 0.05 * np.abs(b_ex).max()
    assert np.abs(R - r_ex).max() < 0.05 * np.abs(r_ex).max()
    n, eps = 40_000, np.array([1.0, -2.0, 0.5])
    vals = np.tile([10.0, 20.0, 30.0, 40.0], (n, 1))
    got = condition_on_noise(vals, np.tile(eps, (n, 1)), b_ex, r_ex, rng.standard_normal((n, 4)))
    se = np.sqrt(np.diag(r_ex) / n)
    assert np.all(np.abs(got.mean(axis=0) - (vals[0] + b_ex @ eps)) < 5 * se)
    assert np.abs(np.cov(got, rowvar=False) - r_ex).max() < 0.05 * np.abs(r_ex).max()
    # a case's draw is its own: the same rows from any subset
    w = noise_state_normals(3, 1, np.arange(6), 4)
    assert np.array_equal(noise_state_normals(3, 1, [4, 1], 4), w[[4, 1]])
    sub = condition_on_noise(vals[:6], np.tile(eps, (6, 1)), b_ex, r_ex, w)
    assert np.array_equal(condition_on_noise(vals[[4, 1]], np.tile(eps, (2, 1)), b_ex, r_ex, w[[4, 1]]), sub[[4, 1]])


@pytest.fixture(scope="module")
def noise_problem(flight_paths, tmp_path_factory):
    """The smoke pipeline on seed 1 flown with IMU noise only, with the term (32 realisations)."""
    from instar_dask.config import load_config
    from instar_dask.engine.plan import Plan

    cfg, _ = write_smoke_config(tmp_path_factory.mktemp("noise"), flight_paths["seed1_noise_only"])
    cfg.write_text(cfg.read_text().replace("[downselect]\n", '[downselect]\nlanding_noise = "imu"\n'
                                                             "landing_noise_samples = 32\n"))
    return Plan.from_config(load_config(cfg)).problem


def test_the_monte_carlo_sizes_the_flights_own_noise_draw(noise_problem, flight_paths):
    """Seed 1 flown with IMU noise only and with perfect sensors (one truth): the truth's
    initial state reconstructed from each lands apart by the flight's own noise draw (58 m).
    Under the Monte Carlo's Σ (32 realisations; rms 116 m) that draw is a plausible one: its
    squared Mahalanobis distance is below the χ²₃ 99.9 % point (measured: 0.79)."""
    from instar_dask.inputs.flight import imu_record, load_flight
    from instar_dask.problems.strapdown import reconstruct_block

    cov = noise_problem.constraint.noise_cov_m2
    assert cov.shape == (3, 3) and np.allclose(cov, cov.T)
    rms = math.sqrt(np.trace(cov))
    assert 10.0 < rms < 300.0, rms
    sim = noise_problem.recipe().build()
    ends = []
    for name in ("seed1_noise_only", "seed1_perfect"):
        tree = load_flight(flight_paths[name])
        x0 = tree["truth"]["initial_state"].values[None, :]
        ends.append(reconstruct_block(imu_record(tree), x0, np.zeros((1, 15))).final_state[:, :3])
    draw = (sim.landing_mcmf(ends[0]) - sim.landing_mcmf(ends[1]))[0]
    m2 = float(draw @ np.linalg.solve(cov, draw))
    assert m2 < stats.chi2.ppf(0.999, 3), (np.linalg.norm(draw), rms, m2)
    # the same realisations give the same points; the covariance is their sample covariance
    law = ImuNoiseLaw.msl(DT)
    x = noise_problem.prior.gaussian.mean
    a = landing_scatter(sim, x, law, 2, 5)
    assert np.array_equal(a, landing_scatter(sim, x, law, 2, 5))
    assert np.array_equal(noise_covariance(a), np.cov(a.T))


def test_the_noise_effect_at_parachute_deployment_follows_from_its_landing_effect(noise_problem, flight_paths):
    """The same two flights: the noise draw's effect on the state at parachute deployment
    (δ: noise-only minus perfect, the truth's initial state) is predicted by its landing
    effect ε through the Monte Carlo's regression δ | ε ~ N(B ε, R): δ − B ε is plausible under
    the regression's predictive law (Hotelling's T² below its 99.9 % point; measured: δ's
    position (-13.9, 4.0, -24.0) m against B ε (-11.0, 4.1, -23.7) m, T² 24 of 41), and
    conditioning removes most of the spread (R's position σ under a fifth of δ's; measured on
    a calibration flight: 1-2.5 m of 17-33 m)."""
    from instar_dask.engine.calibration import DERIVED
    from instar_dask.inputs.flight import imu_record, load_flight
    from instar_dask.problems.strapdown import reconstruct_block

    t_pd = float(noise_problem.events["parachute_deployment"])
    scatter = noise_problem.landing_noise_scatter()
    B, R = scatter.conditional(t_pd, DERIVED)
    sim = noise_problem.recipe().build()
    land, at_pd = [], []
    for name in ("seed1_noise_only", "seed1_perfect"):
        tree = load_flight(flight_paths[name])
        rec = imu_record(tree)
        i = int(np.searchsorted(rec.time, t_pd))
        res = reconstruct_block(rec, tree["truth"]["initial_state"].values[None, :], np.zeros((1, 15)),
                                output_steps=np.array([i - 1, i, i + 1]))
        land.append(sim.landing_mcmf(res.final_state[:, :3])[0])
        at_pd.append([np.interp(t_pd, res.time, res.quantity(q)[0]) for q in DERIVED])
    eps, delta = land[0] - land[1], np.subtract(*at_pd)
    r = delta - B @ eps
    # a new draw against a regression fitted to S realisations: Hotelling's T² (R is their
    # sample covariance about the fit, divisor S - 1; ν = S - 4 degrees of freedom)
    S, m = scatter.points.shape[0], len(DERIVED)
    nu = S - 4
    y = scatter.points - scatter.points.mean(axis=0)
    h = 1.0 / S + float(eps @ np.linalg.solve(y.T @ y, eps))
    t2 = float(r @ np.linalg.solve(R * (S - 1) / nu, r)) / (1.0 + h)
    assert t2 < nu * m / (nu - m + 1) * stats.f.ppf(0.999, m, nu - m + 1), (delta, B @ eps, t2)
    spread = np.cov(scatter.at(t_pd, DERIVED), rowvar=False)
    assert np.all(np.sqrt(np.diag(R)[:3]) < 0.2 * np.sqrt(np.diag(spread)[:3]))


def test_the_study_conditions_each_cases_state_on_its_scored_draw(noise_problem):
    """engine.calibration.noise_conditioned on 20,000 cases of the seed-1 problem: what it adds
    to a case's state at parachute deployment is B ε (ε = L z from the case's own stream, the
    draw its landing point was scored with) plus a residual with covariance R, uncorrelated
    with ε (within 5 % / 0.05)."""
    from types import SimpleNamespace

    from instar_dask.engine.calibration import DERIVED, noise_conditioned

    t_pd = float(noise_problem.events["parachute_deployment"])
    n = 20_000
    cases = np.arange(n)
    ids = (np.full(n, 2), cases)
    base = np.tile(np.arange(6.0), (n, 1))
    got = noise_conditioned(SimpleNamespace(problem=noise_problem), SimpleNamespace(seed=11), base, ids, t_pd)
    B, R = noise_problem.landing_noise_scatter().conditional(t_pd, DERIVED)
    eps = landing_noise_normals(11, 2, cases) @ noise_problem.constraint.noise_chol.T
    resid = got - base - eps @ B.T
    np.testing.assert_allclose(np.cov(resid, rowvar=False), R, atol=0.05 * np.abs(R).max())
    corr = np.corrcoef(np.hstack([resid, eps]), rowvar=False)[:6, 6:]
    assert np.abs(corr).max() < 0.05
    assert np.abs(resid.mean(axis=0)).max() < 5 * np.sqrt(np.diag(R).max() / n)


def test_a_run_with_the_noise_term_records_it_and_replays_a_case(synth_flight_path, tmp_path):
    """The smoke pipeline with the term: its Σ is in the store's problem description, every
    case is scored at its own draw (the stored distance differs from the plain residual's
    norm) and a case replays alone bit for bit."""
    import json

    from instar_dask.engine.replay import rerun_case
    from instar_dask.store import open_run

    cfg, out = write_smoke_config(tmp_path, synth_flight_path)
    cfg.write_text(cfg.read_text().replace("[downselect]\n", '[downselect]\nlanding_noise = "imu"\n'
                                                             "landing_noise_samples = 8\n"))
    res = run_cli(cfg, "--workers", "1")
    assert res.returncode == 0, res.stderr
    assert "landing noise term: 8 IMU-noise realisations" in res.stderr
    run = open_run(out)
    problem = json.loads(run.attrs["problem"]) if isinstance(run.attrs["problem"], str) else run.attrs["problem"]
    cov = np.asarray(problem["constraint"]["noise_cov_m2"])
    assert cov.shape == (3, 3) and np.all(np.diag(cov) > 0)
    c = run["iteration_000/cases"]
    plain = np.linalg.norm(c["landing_residual"].values, axis=1)
    assert not np.allclose(c["distance"].values, plain)
    assert np.isfinite(c["distance"].values).all()
    assert rerun_case(out, 0, 5)["identical"]
    from click.testing import CliRunner

    from instar_dask.cli import main

    shown = CliRunner().invoke(main, ["inspect", str(out)]).output
    rms = math.sqrt(np.trace(cov))
    assert f"constraint: landing site, uniform in the sphere R = 2500 m; IMU-noise term: rms {rms:.1f} m" in shown
    # the iteration's bands are those of its valid cases conditioned on their own draws
    from instar_dask.config import load_config
    from instar_dask.engine.plan import Plan
    from instar_dask.stats.bands import bands
    from instar_dask.store import RunStore

    idx = np.flatnonzero(c["valid"].values == 1)
    raw = RunStore(out).read_profiles(0, idx, ["altitude"])
    problem = Plan.from_config(load_config(cfg)).problem
    times = run["iteration_000/profiles"]["time"].values
    got = problem.profile_conditioning(7, np.zeros(idx.size, int), idx, times)(raw)["altitude"]
    summary = run["iteration_000/summary"]["altitude"].values
    np.testing.assert_allclose(summary, bands(got), rtol=1e-12, atol=1e-9)
    assert not np.allclose(summary, bands(raw["altitude"]), rtol=1e-6)


def test_the_term_needs_a_landing_site(tmp_path, synth_flight_path):
    from instar_dask.config import load_config
    from instar_dask.errors import ConfigError

    cfg, _ = write_smoke_config(tmp_path, synth_flight_path)
    cfg.write_text(cfg.read_text().replace("[downselect]\n", '[downselect]\nlanding_noise = "imu"\n'
                                                             'constraint = "none"\n'))
    with pytest.raises(ConfigError, match="landing_noise"):
        load_config(cfg)
    cfg.write_text(cfg.read_text().replace('landing_noise = "imu"', 'landing_noise = "gps"')
                   .replace('constraint = "none"\n', ""))
    with pytest.raises(ConfigError, match="landing_noise"):
        load_config(cfg)
    cfg.write_text(cfg.read_text().replace('landing_noise = "gps"', 'landing_noise = "none"')
                   + '\n[calibration]\nnoise_state = "conditioned"\n')
    with pytest.raises(ConfigError, match='noise_state = "conditioned".*landing_noise = "none"'):
        load_config(cfg)


def test_dataclass_round_trip():
    site = LandingSite(np.ones(3), 1.0, 150.0, noise_cov_m2=np.diag([4.0, 9.0, 0.0]))
    back = LandingSite.from_dict(site.to_dict())
    assert np.array_equal(back.noise_cov_m2, site.noise_cov_m2)
    assert np.allclose(back.noise_chol @ back.noise_chol.T, site.noise_cov_m2)
    plain = dataclasses.replace(site, noise_cov_m2=None)
    assert "noise_cov_m2" not in plain.to_dict() and not plain.has_noise


def test_smc_with_the_noise_term_recovers_the_exact_posterior_of_the_noisy_model():
    """A 24-parameter linear toy, its landing point scored with a 100 m noise term (each case
    at y + σ z, z from its own stream). Exact oracle: the sphere posterior of the toy augmented
    by the noise (θ' = (θ, ε), H' = [H I]), marginalised to θ. smc with the proposal's noise
    variance (model_noise_var_m2 = σ²) matches its landing-direction σ within 12 % and its mean
    within 0.25 σ (measured over 6 seeds: σ ratios 0.94-1.03; without the proposal's term
    0.85-0.94 at 3.8 times the cases)."""
    from scipy import linalg

    from instar_dask.engine.smc.policy import Generation, SmcConfig, SmcPolicy
    from instar_dask.engine.smc.toy import LinearToy, landing_sigma_ratios

    R, sig = 150.0, 100.0
    toy = LinearToy.random(24, seed=3, landing_sigma_m=1500.0)
    p = toy.dim
    aug = LinearToy(np.concatenate([toy.mean, np.zeros(3)]), linalg.block_diag(toy.cov, sig ** 2 * np.eye(3)),
                    np.hstack([toy.H, np.eye(3)]), toy.offset, toy.site)
    m_ex, c_ex, _ = aug.sphere_posterior(R)
    m_ex, c_ex = m_ex[:p], c_ex[:p, :p]
    seed = 1
    pol = SmcPolicy(toy.mean, toy.cov, SmcConfig(mode="uniform", radius_m=R, model_noise_var_m2=sig ** 2))
    gen = pol.first_generation()
    while isinstance(gen, Generation):
        cases = np.arange(gen.n_cases)
        theta = gen.sample(seed, cases)
        res = toy.residual(theta)
        gen = pol.update(theta, toy.distance(res + sig * landing_noise_normals(seed, gen.index, cases)), res)
    m, c = pol.posterior().mean_cov()
    ratios = landing_sigma_ratios(c, c_ex, toy.H)
    assert np.all((ratios > 0.88) & (ratios < 1.12)), ratios
    y_err = toy.H @ (m - m_ex)
    y_cov = toy.H @ c_ex @ toy.H.T
    assert float(y_err @ np.linalg.solve(y_cov, y_err)) < 0.25 ** 2 * 3, y_err


def test_the_weighted_posteriors_profiles_carry_each_cases_noise_draw(synth_flight_path, tmp_path):
    """smc with the term on the smoke problem: the posterior's profiles are conditioned on each
    case's own draw. Exact at the landing time, where δ = ε: a case's conditioned position
    lands on the very point it was scored at (its landing point plus its draw, to 1e-4 m),
    and the stored bands are those of the conditioned profiles."""
    from instar_dask.config import load_config
    from instar_dask.engine.plan import Plan
    from instar_dask.stats.bands import bands
    from instar_dask.store import RunStore, open_run

    smc = "[smc]\nfirst_cases = 128\ncases = 64\ntarget_ess = 100\nmax_total_cases = 3000\n"
    cfg, out = write_smoke_config(tmp_path, synth_flight_path, policy="smc", extra=smc)
    cfg.write_text(cfg.read_text().replace("[downselect]\n", '[downselect]\nlanding_noise = "imu"\n'
                                                             "landing_noise_samples = 8\n"))
    res = run_cli(cfg, "--workers", "2")
    assert res.returncode == 0, res.stderr
    problem = Plan.from_config(load_config(cfg)).problem
    run, store = open_run(out), RunStore(out)
    post = run["posterior"]
    keep = post["has_profiles"].values == 1
    its, cases, w = post["iteration"].values[keep], post["case"].values[keep], post["weight"].values[keep]
    times = run[f"iteration_{int(its[0]):03d}/profiles"]["time"].values
    qs = ["r_x", "r_y", "r_z", "altitude"]
    raw = [store.read_profiles(int(k), cases[its == k], qs) for k in np.unique(its)]
    raw = {q: np.concatenate([p[q] for p in raw]) for q in qs}
    got = problem.profile_conditioning(7, its, cases, times)(raw)
    sim = problem.recipe().build()
    end = np.stack([got[q][:, -1] for q in ("r_x", "r_y", "r_z")], axis=1)
    assert times[-1] == pytest.approx(problem.constraint.time_s)
    scored = []
    for k in np.unique(its):
        c = store.read_cases(int(k), ["landing_residual"])
        z = landing_noise_normals(7, int(k), cases[its == k])
        scored.append(c["landing_residual"][cases[its == k]] + z @ problem.constraint.noise_chol.T)
    np.testing.assert_allclose(sim.landing_mcmf(end) - problem.constraint.site_mcmf_m, np.concatenate(scored),
                               atol=1e-4)
    assert not np.allclose(got["r_x"][:, -1], raw["r_x"][:, -1], atol=1.0)
    stored = run["posterior/summary"]
    np.testing.assert_allclose(stored["altitude"].values, bands(got["altitude"], w), rtol=1e-12, atol=1e-9)
