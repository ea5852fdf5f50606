"""Dispersions of the Monte Carlo cases (method.md §6, eq. 4.22-4.23) and per-case streams.

A case's parameter vector (its layout is the problem's, instar_dask.problems.problem) has a
Gaussian part and extra dispersed inputs. The Gaussian part is drawn by
eigendecomposition of its covariance, x = mu + V (sqrt(d) * z), which honours correlations and
accepts singular (PSD) covariances; other parts come from any ``scipy.stats`` distribution by
inverse CDF of a uniform draw. Every case draws from its own stream,
``SeedSequence(seed, spawn_key=(iteration, case))``, so a case's numbers depend only on
(seed, iteration, case index): never on workers, blocks or task order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from instar_dask.errors import CovarianceError


def case_rng(seed: int, iteration: int, case: int, stream: int | None = None) -> np.random.Generator:
    """The random stream of one case: depends only on (seed, iteration, case index); ``stream``
    (1, 2, ...) gives one of the case's side streams (spawn key (iteration, case, stream)), so
    switching a stage's draws on changes no other number of the case."""
    key = (iteration, int(case)) if stream is None else (iteration, int(case), stream)
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=key))


@dataclass(frozen=True)
class Gaussian:
    """N(mean, cov) drawn as mean + V (sqrt(d) z) with cov = V diag(d) V^T (eq. 4.22-4.23)."""

    mean: np.ndarray  # (p,)
    cov: np.ndarray  # (p, p)
    names: tuple[str, ...] = ()
    V: np.ndarray = field(init=False, repr=False)
    sqrt_d: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        mean = np.asarray(self.mean, dtype=float)
        cov = np.asarray(self.cov, dtype=float)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)
        p = mean.size
        if cov.shape != (p, p):
            raise CovarianceError(f"dispersion covariance has shape {cov.shape}, expected ({p}, {p})")
        if not np.all(np.isfinite(cov)):
            raise CovarianceError(f"dispersion covariance has {int((~np.isfinite(cov)).sum())} non-finite entries")
        scale = np.sqrt(np.abs(np.outer(np.diag(cov), np.diag(cov))))
        scale[scale == 0] = 1.0
        asym = np.abs(cov - cov.T) / scale
        if asym.max() > 1e-9:
            i, j = np.unravel_index(np.argmax(asym), asym.shape)
            raise CovarianceError(f"dispersion covariance is not symmetric at [{self._name(i)}, {self._name(j)}]: "
                                  f"{cov[i, j]:.6g} vs {cov[j, i]:.6g}")
        d, V = np.linalg.eigh(0.5 * (cov + cov.T))
        tol = 1e-10 * max(d.max(), 0.0)
        if d.min() < -tol:
            k = int(np.argmin(d))
            worst = int(np.argmax(np.abs(V[:, k])))
            raise CovarianceError(
                f"dispersion covariance is not positive semi-definite: smallest eigenvalue {d.min():.6g} "
                f"(largest {d.max():.6g}), mostly along {self._name(worst)}; check correlations and units")
        object.__setattr__(self, "V", V)
        object.__setattr__(self, "sqrt_d", np.sqrt(np.clip(d, 0.0, None)))

    def _name(self, i):
        return self.names[i] if i < len(self.names) else str(i)

    def transform(self, z: np.ndarray) -> np.ndarray:
        """Samples (n, p) from standard normals z (n, p), row by row.

        Each row is computed by the same elementwise operations whatever n is (a BLAS matrix
        product would round differently for different batch sizes, breaking method.md §10).
        """
        z = np.atleast_2d(z)
        out = np.empty_like(z)
        for i in range(z.shape[0]):
            out[i] = self.mean + (self.V * (self.sqrt_d * z[i])).sum(axis=1)
        return out


@dataclass(frozen=True)
class ExtraParameter:
    """A non-Gaussian dispersed input drawn by inverse CDF of a scipy.stats distribution."""

    name: str
    units: str
    distribution: str = "norm"
    args: tuple[float, ...] = ()
    loc: float = 0.0
    scale: float = 1.0

    def law(self):
        """The frozen scipy.stats distribution."""
        import scipy.stats

        dist = getattr(scipy.stats, self.distribution, None)
        if dist is None or not hasattr(dist, "ppf"):
            from instar_dask.errors import ConfigError

            raise ConfigError(f"{self.name}: {self.distribution!r} is not a scipy.stats distribution")
        return dist(*self.args, loc=self.loc, scale=self.scale)

    def ppf(self, u: np.ndarray) -> np.ndarray:
        return self.law().ppf(u)

    def moments(self) -> tuple[float, float]:
        """(mean, standard deviation) of the law."""
        law = self.law()
        return float(law.mean()), float(law.std())


# Each known extra input has a fixed uniform of its case's stream, so switching one source on
# or off never changes another's draws (uncertainty attribution by one-source runs); inputs
# not listed take the slots after these, in their order.
EXTRA_SLOTS = ("P0", "mass_offset", "ca_eps", "ca_amplitude", "ca_period", "ca_phase")


def extra_slots(extras) -> list[int]:
    """The uniform-draw slot of each extra parameter (see EXTRA_SLOTS)."""
    out, nxt = [], len(EXTRA_SLOTS)
    for e in extras:
        if e.name in EXTRA_SLOTS:
            out.append(EXTRA_SLOTS.index(e.name))
        else:
            out.append(nxt)
            nxt += 1
    return out


@dataclass(frozen=True)
class CaseDraws:
    """Realised parameters of a block of cases."""

    cases: np.ndarray  # (n,) global case indices
    params: np.ndarray  # (n, p) trajectory (Gaussian) parameters then extras
    accept_u: np.ndarray  # (n,) a uniform per case, for stochastic (Gaussian) acceptance


def draw_cases(gauss: Gaussian, extras: tuple[ExtraParameter, ...], seed: int, iteration: int,
               cases: np.ndarray) -> CaseDraws:
    """Draw the given global case indices of an iteration (any subset, any order: same numbers)."""
    cases = np.asarray(cases, dtype=np.int64)
    p = gauss.mean.size
    slots = extra_slots(extras)
    n_u = max(slots, default=-1) + 1
    z = np.empty((cases.size, p))
    u = np.empty((cases.size, n_u))
    acc = np.empty(cases.size)
    for k, c in enumerate(cases):
        rng = case_rng(seed, iteration, int(c))
        z[k] = rng.standard_normal(p)
        acc[k] = rng.random()
        u[k] = rng.random(n_u)  # last: adding extras never changes the draws above
    cols = [gauss.transform(z)] + [e.ppf(u[:, s])[:, None] for s, e in zip(slots, extras, strict=True)]
    return CaseDraws(cases, np.hstack(cols), acc)


def cp_table_seed(seed: int, iteration: int, case: int) -> int:
    """The per-case seed of the Cp-table perturbation (method.md §7): a 64-bit integer derived
    from (seed, iteration, case) only, so a case's dispersed tables can be rebuilt from it."""
    ss = np.random.SeedSequence(seed, spawn_key=(iteration, case, 1))
    return int(ss.generate_state(1, dtype=np.uint64)[0])


def landing_noise_normals(seed: int, iteration: int, cases) -> np.ndarray:
    """The standard normals (n, 3) of the cases' landing-noise draws (the constraint's noise
    term, problems.imu_noise): each case's own stream (spawn key 3), so switching the term on
    changes no other number of the case."""
    cases = np.asarray(cases, dtype=np.int64).ravel()
    out = np.empty((cases.size, 3))
    for k, c in enumerate(cases):
        out[k] = case_rng(seed, iteration, c, 3).standard_normal(3)
    return out


def noise_state_normals(seed: int, iteration: int, cases, m: int) -> np.ndarray:
    """The standard normals (n, m) of the cases' residual draws of quantities conditioned on
    their landing-noise draw (problems.imu_noise.condition_on_noise): each case's own stream
    (spawn key 4)."""
    cases = np.asarray(cases, dtype=np.int64).ravel()
    out = np.empty((cases.size, m))
    for k, c in enumerate(cases):
        out[k] = case_rng(seed, iteration, c, 4).standard_normal(m)
    return out


def noise_residual_picks(seed: int, iteration: int, cases, realisations: int) -> np.ndarray:
    """Each case's residual realisation (n,) in [0, realisations) for its profiles conditioned on
    its landing-noise draw (problems.imu_noise.ProfileConditioning): its own stream (spawn key 5)."""
    cases = np.asarray(cases, dtype=np.int64).ravel()
    return np.array([case_rng(seed, iteration, c, 5).integers(realisations) for c in cases], dtype=np.int64)


def fads_noise_rng(seed: int, iteration: int, case: int) -> np.random.Generator:
    """The stream of one case's MEADS pressure-noise draw in the FADS Monte Carlo (its own
    spawn key, so switching the draw on changes no other number of the case)."""
    return case_rng(seed, iteration, case, 2)


def perturb_cp_table(cp: np.ndarray, table_seed: int, rel_3sigma: float = 0.02,
                     common_rel_3sigma: float = 0.0, correlation_points: float = 0.0) -> np.ndarray:
    """One case's dispersed Cp tables: every grid value times (1 + N(0, (rel_3sigma/3)^2)),
    independently (method.md §7); built inside the task from the case's seed, never stored.

    ``cp``: (port, Mach, alpha, beta). ``correlation_points`` > 0 correlates the draws of
    neighbouring grid values of each port's table: the same white-noise draws are smoothed
    along the Mach, alpha and beta axes by a Gaussian of that standard deviation in grid points
    (correlation ~ exp(-k^2 / (4 L^2)) at a lag of k points), then rescaled so each value's
    relative 3-sigma is still ``rel_3sigma`` [choice, 0 = independent, as the spec says]. At
    the aerodatabase's 1-degree alpha grid the independent draws make the table's slopes
    mostly noise; 2-3 points make the dispersed tables smooth, which moves the FADS angles far
    more (pipelines/README.md has both Monte Carlos).

    ``common_rel_3sigma`` > 0 also multiplies the whole table set (every port, every grid
    point) by one factor (1 + N(0, (common_rel_3sigma/3)^2)) drawn after the grid values from
    the same seed: a systematic error of the database, which the independent draws cannot
    represent (they average out over the ports and the grid, and a common Cp scale maps one to
    one onto q) [choice, off by default].
    """
    rng = np.random.default_rng(np.random.SeedSequence(table_seed))
    z = rng.standard_normal(cp.shape)
    if correlation_points > 0.0:
        z = correlated_unit_normal(z, correlation_points, axes=tuple(range(1, cp.ndim)))
    out = cp * (1.0 + (rel_3sigma / 3.0) * z)
    if common_rel_3sigma > 0.0:
        out *= 1.0 + (common_rel_3sigma / 3.0) * rng.standard_normal()
    return out


def correlated_unit_normal(z: np.ndarray, length: float, axes: tuple[int, ...]) -> np.ndarray:
    """White unit-normal draws ``z`` smoothed along ``axes`` by a Gaussian of standard
    deviation ``length`` (in samples; mirror-reflected at the edges), each value rescaled to
    unit variance again: a stationary field with correlation exp(-k^2 / (4 length^2)) at lag k
    away from the edges."""
    from scipy.ndimage import gaussian_filter1d

    out = z
    for ax in axes:
        n = z.shape[ax]
        # the filter as a matrix (row i: the weights of output i); its row norms are the
        # standard deviations of the smoothed unit draws, which vary near the edges
        K = gaussian_filter1d(np.eye(n), length, axis=0, mode="reflect")
        out = gaussian_filter1d(out, length, axis=ax, mode="reflect")
        shape = [1] * z.ndim
        shape[ax] = n
        out = out / np.sqrt(np.sum(K * K, axis=1)).reshape(shape)
    return out
