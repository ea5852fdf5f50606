"""The landing constraint's noise term: how far the IMU's own noise moves the reconstructed
landing point, from a noise-only Monte Carlo ([downselect] landing_noise = "imu").

The reconstruction corrects the IMU for its 15 errors (method.md §3) but integrates the
readout noise, random walk and quantisation of the record as if they were signal. They move the
landing point of every case by the same unknown draw ε (~50 m for MSL's IMU: of the order of
the 150 m sphere), which a likelihood that ignores it reads as information: the posterior comes
out too narrow in the directions the landing point sees (the calibration study measures it).
The noise term puts ε into the measurement model, y_site = y(θ) + ε + u (u the constraint's own
error) with ε ~ N(0, Σ_ε): each case's landing point is scored after adding its own draw
L z (L Lᵀ = Σ_ε, z from the case's stream; problems.sampling.landing_noise_normals), which
makes the weighted sample target the posterior of that model exactly (one-draw pseudo-marginal
ABC; Wilkinson 2013). Σ_ε is the covariance of the nominal's landing point over
``samples`` realisations of :class:`ImuNoiseLaw` added to the flight's record.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

#: SeedSequence spawn key of the noise-only Monte Carlo (apart from every case stream).
NOISE_MC_KEY = 0x4E01
DEG = math.pi / 180.0


@dataclass(frozen=True)
class ImuNoiseLaw:
    """Additive noise of an integrating IMU on its accumulated increments, per axis: readout
    N(0, σ_r) per sample, a random walk of σ_w √Δt per step and a quantisation carry-over
    U(−q/2, q/2); each sample is the difference of two accumulated values over Δt. The
    synthetic flight's model (synthetic_flight.md, IMU noise [choice]) of Table 2.3's noise and
    quantisation. Velocities in m/s, angles in rad."""

    accel_readout_m_s: float
    gyro_readout_rad: float
    accel_random_walk_m_s_sqrt_s: float
    gyro_random_walk_rad_sqrt_s: float
    accel_quantum_m_s: float
    gyro_quantum_rad: float

    @classmethod
    def msl(cls, dt: float, *, velocity_random_walk_m_s_sqrt_h: float = 0.02,
            angle_random_walk_deg_sqrt_h: float = 0.005) -> ImuNoiseLaw:
        """MSL's IMU (Table 2.3: noise read as the per-sample spread of a readout noise on the
        accumulated increments; quantum per sample) with the synthetic flight's random walks."""
        from instar_dask.inputs.msl import load_msl

        ie = load_msl().imu_errors
        return cls(ie.accel_noise_sigma_m_s2 * dt / math.sqrt(2.0), ie.gyro_noise_sigma_rad_s * dt / math.sqrt(2.0),
                   velocity_random_walk_m_s_sqrt_h / 60.0, angle_random_walk_deg_sqrt_h * DEG / 60.0,
                   ie.accel_quantum_m_s, ie.gyro_quantum_rad)

    def sample(self, rng: np.random.Generator, n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One realisation: the noise (n, 3) of the specific force [m/s²] and of the body rate
        [rad/s] samples (the accelerometer's draws first, then the gyroscope's)."""
        out = []
        for readout, walk, quantum in ((self.accel_readout_m_s, self.accel_random_walk_m_s_sqrt_s,
                                        self.accel_quantum_m_s),
                                       (self.gyro_readout_rad, self.gyro_random_walk_rad_sqrt_s, self.gyro_quantum_rad)):
            cum = rng.normal(0.0, readout, (n, 3)) + np.cumsum(rng.normal(0.0, walk * math.sqrt(dt), (n, 3)), axis=0)
            cum += rng.uniform(-0.5 * quantum, 0.5 * quantum, (n, 3))
            out.append(np.diff(cum, axis=0, prepend=np.zeros((1, 3))) / dt)
        return out[0], out[1]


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
