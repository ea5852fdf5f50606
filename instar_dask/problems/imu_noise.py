"""The landing constraint's noise term: how far the IMU's own noise moves the reconstructed
landing point, from a noise-only Monte Carlo ([downselect] landing_noise = "imu").

The reconstruction corrects the IMU for its 15 errors (method.md §3) but integrates the
readout noise, random walk and quantisation of the record as if they were signal. They move the
landing point of every case by the same unknown draw ε (~100 m rms for MSL's IMU: of the order of
the 150 m sphere), which a likelihood that ignores it reads as information: the posterior comes
out too narrow in the directions the landing point sees (the calibration study measures it).
The noise term puts ε into the measurement model, y_site = y(θ) + ε + u (u the constraint's own
error) with ε ~ N(0, Σ_ε): each case's landing point is scored after adding its own draw
L z (L Lᵀ = Σ_ε, z from the case's stream; problems.sampling.landing_noise_normals), which
makes the weighted sample target the posterior of that model exactly (one-draw pseudo-marginal
ABC; Wilkinson 2013). Σ_ε is the covariance of the nominal's landing point over
``samples`` realisations of :class:`~instar_dask.inputs.msl.ImuNoiseLaw` added to the flight's record.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from instar_dask.inputs.msl import ImuNoiseLaw

#: SeedSequence spawn key of the noise-only Monte Carlo (apart from every case stream).
NOISE_MC_KEY = 0x4E01


def landing_scatter(sim, params: np.ndarray, law: ImuNoiseLaw, samples: int, seed: int) -> np.ndarray:
    """Landing points (samples, 3) [m, the constraint's frame] of the case ``params`` (p,)
    reconstructed from the record of ``sim`` (an MslSimulator) plus ``samples`` realisations of
    ``law`` (one-case reference kernel: the same numbers wherever it runs)."""
    from instar_dask.problems.strapdown import StepSchedule, prepare_imu, reconstruct_block

    r, rec = sim.recipe, sim.record
    lay = r.layout
    x = np.atleast_2d(np.asarray(params, dtype=float))
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(NOISE_MC_KEY,)))
    points = np.empty((samples, 3))
    for j in range(samples):
        dsf, dw = law.sample(rng, rec.time.size, rec.dt)
        noisy = dataclasses.replace(rec, specific_force=rec.specific_force + dsf, body_rate=rec.body_rate + dw)
        prep = prepare_imu(noisy, StepSchedule(r.coarse_factor, r.coast_window), start_time=r.start_time,
                           end_time=r.end_time, coefficients=r.coefficients)
        res = reconstruct_block(prep, lay.of(x, "state"), lay.of(x, "imu_errors"), coefficients=r.coefficients,
                                output_steps=sim.steps[-1:], kernel="reference")
        points[j] = sim.landing_mcmf(res.final_state[:, :3])[0]
    return points


def noise_covariance(points: np.ndarray) -> np.ndarray:
    """Σ_ε (3, 3) [m²]: the sample covariance of the landing points about their mean."""
    return np.cov(np.asarray(points, dtype=float), rowvar=False)


__all__ = ["ImuNoiseLaw", "landing_scatter", "noise_covariance", "NOISE_MC_KEY"]
