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

The same draw moves the rest of the reconstructed trajectory too: the state at parachute
deployment of a case reconstructed from the record is off by δ(t), correlated with ε. Under
the model the truth of such a quantity x is x(θ) + δ, and the Monte Carlo gives (ε, δ(t))
jointly: with δ | ε ~ N(B ε, R) (the linear-Gaussian regression of the realisations,
:meth:`NoiseScatter.conditional`), a case's x(θ) + B ε_case + R^½ w (w its own normals,
:func:`condition_on_noise`) is a draw of x from that posterior. Without it the weighted sample's
derived quantities carry the spread of θ that only ε explains (too wide). A run's bands do the
same at every output time (:class:`ProfileConditioning`, with the residual of one realisation
instead of a Gaussian draw, so that a profile stays smooth in time).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from instar_dask.inputs.msl import ImuNoiseLaw

#: SeedSequence spawn key of the noise-only Monte Carlo (apart from every case stream).
NOISE_MC_KEY = 0x4E01


@dataclasses.dataclass(frozen=True)
class NoiseScatter:
    """The noise-only Monte Carlo: one case reconstructed from the record plus each of S
    realisations of the IMU noise law."""

    points: np.ndarray  # (S, 3) landing points [m, the constraint's frame]
    times: np.ndarray  # (T,) output times [s after t0]
    quantities: tuple[str, ...]  # the profiles' quantity names
    profiles: np.ndarray  # (S, T, Q) the case's profiles of each realisation

    @property
    def covariance(self) -> np.ndarray:
        """Σ_ε (3, 3) [m²] of the landing points (:func:`noise_covariance`)."""
        return noise_covariance(self.points)

    def at(self, t: float, quantities) -> np.ndarray:
        """The realisations' ``quantities`` at time ``t`` [s after t0], linear between outputs: (S, m)."""
        cols = [self.quantities.index(q) for q in quantities]
        return np.stack([[np.interp(t, self.times, row[:, c]) for c in cols] for row in self.profiles])

    def conditional(self, t: float, quantities) -> tuple[np.ndarray, np.ndarray]:
        """(B (m, 3), R (m, m)): the linear-Gaussian law δ | ε ~ N(B ε, R) of the noise's effect δ
        on ``quantities`` at time ``t`` given its effect ε on the landing point (module docstring)."""
        return regression(self.at(t, quantities), self.points)

    def profile_law(self) -> tuple[np.ndarray, np.ndarray]:
        """(gain (T, Q, 3), residuals (S, T, Q)): the regression of every profile value on the
        landing points, and each realisation's residual about it (a time-correlated draw of
        the part of δ(t) that ε does not explain)."""
        y = self.points - self.points.mean(axis=0)
        S, T, Q = self.profiles.shape
        x = (self.profiles - self.profiles.mean(axis=0)).reshape(S, T * Q)
        gain = (x.T @ y) @ np.linalg.pinv(y.T @ y, hermitian=True)  # (T Q, 3)
        return gain.reshape(T, Q, 3), (x - y @ gain.T).reshape(S, T, Q)


@dataclasses.dataclass(frozen=True)
class ProfileConditioning:
    """Profiles of given cases conditioned on their own landing-noise draws: each quantity's
    value at each time + gain ε_case + the residual of the case's own realisation (a residual
    bootstrap: the profiles stay smooth in time). Call it on {q: (n, T)}; quantities the
    Monte Carlo does not have pass unchanged."""

    quantities: tuple[str, ...]
    gain: np.ndarray  # (T, Q, 3)
    residuals: np.ndarray  # (S, T, Q)
    eps: np.ndarray  # (n, 3) the cases' draws as scored [m]
    pick: np.ndarray  # (n,) each case's residual realisation

    def __call__(self, profiles: dict) -> dict:
        out = dict(profiles)
        for q, x in profiles.items():
            if q not in self.quantities:
                continue
            j = self.quantities.index(q)
            y = np.array(x, dtype=float, copy=True)
            for k in range(3):  # elementwise: a case's values do not depend on the others
                y += self.eps[:, k:k + 1] * self.gain[None, :, j, k]
            y += self.residuals[self.pick, :, j]
            out[q] = y
        return out


def regression(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B (m, 3), R (m, m)) of the sample regression of x (S, m) on y (S, 3) about their means:
    B = C_xy C_yy⁺ and R = C_xx − B C_yx (C the sample covariances; ⁺ the pseudo-inverse, so a
    landing axis the noise does not move contributes nothing)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    c = np.cov(np.hstack([x, y]), rowvar=False)
    m = x.shape[1]
    cxx, cxy, cyy = c[:m, :m], c[:m, m:], c[m:, m:]
    B = cxy @ np.linalg.pinv(cyy, hermitian=True)
    R = cxx - B @ cxy.T
    return B, (R + R.T) / 2.0


def condition_on_noise(values: np.ndarray, eps: np.ndarray, B: np.ndarray, R: np.ndarray,
                       normals: np.ndarray) -> np.ndarray:
    """Draws (n, m) of quantities given each case's landing-noise draw: values (n, m) reconstructed
    from the record, + B ε (eps (n, 3) [m], as scored: problems.constraints.LandingSite.score)
    + R^½ w (normals (n, m): each case's own, problems.sampling.noise_state_normals). Elementwise
    sums in a fixed order (no BLAS): a case's result does not depend on the others."""
    w, V = np.linalg.eigh(np.asarray(R, float))
    S = V * np.sqrt(np.clip(w, 0.0, None))  # S Sᵀ = R (R may be singular)
    out = np.array(values, dtype=float, copy=True)
    for i in range(out.shape[1]):
        for k in range(3):
            out[:, i] += B[i, k] * eps[:, k]
        for k in range(S.shape[1]):
            out[:, i] += S[i, k] * normals[:, k]
    return out


def noise_scatter(sim, params: np.ndarray, law: ImuNoiseLaw, samples: int, seed: int) -> NoiseScatter:
    """The case ``params`` (p,) reconstructed from the record of ``sim`` (an MslSimulator) plus
    ``samples`` realisations of ``law``, with its profiles at the simulator's output times
    (one-case reference kernel: the same numbers wherever it runs)."""
    from instar_dask.problems.strapdown import StepSchedule, prepare_imu, reconstruct_block

    r, rec = sim.recipe, sim.record
    lay = r.layout
    x = np.atleast_2d(np.asarray(params, dtype=float))
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(NOISE_MC_KEY,)))
    points, profiles = np.empty((samples, 3)), []
    for j in range(samples):
        dsf, dw = law.sample(rng, rec.time.size, rec.dt)
        noisy = dataclasses.replace(rec, specific_force=rec.specific_force + dsf, body_rate=rec.body_rate + dw)
        prep = prepare_imu(noisy, StepSchedule(r.coarse_factor, r.coast_window), start_time=r.start_time,
                           end_time=r.end_time, coefficients=r.coefficients)
        res = reconstruct_block(prep, lay.of(x, "state"), lay.of(x, "imu_errors"), coefficients=r.coefficients,
                                output_steps=sim.steps, kernel="reference")
        points[j] = sim.landing_mcmf(res.final_state[:, :3])[0]
        profiles.append(res.profiles[0])
    return NoiseScatter(points, np.asarray(res.time, float), tuple(res.quantities), np.stack(profiles))


def landing_scatter(sim, params: np.ndarray, law: ImuNoiseLaw, samples: int, seed: int) -> np.ndarray:
    """Landing points (samples, 3) [m, the constraint's frame] of :func:`noise_scatter`."""
    return noise_scatter(sim, params, law, samples, seed).points


def noise_covariance(points: np.ndarray) -> np.ndarray:
    """Σ_ε (3, 3) [m²]: the sample covariance of the landing points about their mean."""
    return np.cov(np.asarray(points, dtype=float), rowvar=False)


__all__ = ["ImuNoiseLaw", "NoiseScatter", "ProfileConditioning", "noise_scatter", "landing_scatter", "noise_covariance", "regression",
           "condition_on_noise", "NOISE_MC_KEY"]
