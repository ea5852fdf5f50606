"""Redundant-data constraints (method.md §6 step 3); small arrays, no Dask.

A constraint scores the landing points of a block of cases — already in the site's frame —
and returns, per case, a valid flag, a likelihood (for weighted policies), the distance and the
residual (computed − reference). :class:`LandingSite` is the redundant measurement of the
dissertation; :class:`NoConstraint` is a plain Monte Carlo of the a-priori dispersions (no
redundant data: every case is valid, one iteration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Score:
    valid: np.ndarray  # (n,) bool
    likelihood: np.ndarray  # (n,) in [0, 1]
    distance_m: np.ndarray  # (n,) the scored distance (of the point plus its noise draw, if any) [m]
    residual: np.ndarray  # (n, 3) computed - reference, in the site frame [m] (no noise draw)


@dataclass(frozen=True)
class LandingSite:
    """A measured point (a landing site) with its uncertainty (method.md §6 step 3).

    ``mode="uniform"``: valid inside the sphere of radius R; ``mode="gaussian"``: accepted
    with probability exp(-d^2 / (2 sigma^2)), sigma = R / 3, using the case's own uniform.
    ``frame`` says how residuals read in the measurement space: "areocentric" (MCMF points:
    East-longitude, latitude and radius differences) or "cartesian" (the axes as they are).
    ``noise_cov_m2`` (3, 3), in the site frame: the noise term (problems.imu_noise) — a case is
    scored at its landing point plus L z, L Lᵀ = the covariance, z (n, 3) its own normals.
    """

    site_mcmf_m: np.ndarray  # (3,) the measured point in its frame [m]
    time_s: float  # when the point is measured [s after t0] (MCMF rotates: the simulator uses it)
    radius_m: float
    mode: str = "uniform"
    name: str = "landing_site"
    frame: str = "areocentric"
    noise_cov_m2: np.ndarray | None = None

    @property
    def has_noise(self) -> bool:
        return self.noise_cov_m2 is not None

    @property
    def noise_chol(self) -> np.ndarray:
        """L (3, 3), lower, L Lᵀ = noise_cov_m2 (a zero row/column where a variance is 0)."""
        c = np.asarray(self.noise_cov_m2, dtype=float)
        d = np.sqrt(np.clip(np.diag(c), 0.0, None))
        keep = d > 0
        out = np.zeros((3, 3))
        out[np.ix_(keep, keep)] = np.linalg.cholesky(c[np.ix_(keep, keep)])
        return out

    def noise_offsets(self, noise_z: np.ndarray) -> np.ndarray:
        """The cases' noise draws ε = L z (n, 3) [m, site frame] from their normals z (n, 3)
        (elementwise, no BLAS)."""
        L, z = self.noise_chol, np.asarray(noise_z, dtype=float)
        return np.stack([L[i, 0] * z[:, 0] + L[i, 1] * z[:, 1] + L[i, 2] * z[:, 2] for i in range(3)], axis=1)

    @property
    def axes(self) -> tuple[str, str, str]:
        return ("east_longitude", "latitude", "radius") if self.frame == "areocentric" else ("y_1", "y_2", "y_3")

    @property
    def sigma_m(self) -> float:
        """1-sigma of the Gaussian constraint (3 sigma = R)."""
        return self.radius_m / 3.0

    def residuals(self, points: np.ndarray) -> np.ndarray:
        """Computed - reference (n, 3) [m] of points (n, 3) in the site frame."""
        p = np.asarray(points, dtype=float)
        return np.stack([p[:, 0] - self.site_mcmf_m[0], p[:, 1] - self.site_mcmf_m[1],
                         p[:, 2] - self.site_mcmf_m[2]], axis=1)

    def score(self, points: np.ndarray, accept_u: np.ndarray, noise_z: np.ndarray | None = None) -> Score:
        """Score landing points (n, 3); with a noise term, each at its point plus L z (z: the
        cases' normals (n, 3); None scores the points as they are, e.g. the nominal)."""
        res = self.residuals(points)
        e = res
        if self.has_noise and noise_z is not None:
            L, z = self.noise_chol, np.asarray(noise_z, dtype=float)
            # elementwise, no BLAS: a case's number must not depend on its block
            e = np.stack([res[:, i] + L[i, 0] * z[:, 0] + L[i, 1] * z[:, 1] + L[i, 2] * z[:, 2]
                          for i in range(3)], axis=1)
        d = np.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2])
        finite = np.isfinite(d)
        if self.mode == "uniform":
            lik = (d <= self.radius_m).astype(float)
            valid = finite & (d <= self.radius_m)
        else:
            lik = np.exp(-0.5 * (d / self.sigma_m) ** 2)
            valid = finite & (accept_u < lik)
        return Score(valid, np.where(finite, lik, 0.0), d, res)

    def measurement_space(self, residual: np.ndarray) -> np.ndarray:
        """The residuals (n, 3) [m] on the measurement axes (:attr:`axes`)."""
        if self.frame != "areocentric":
            return np.asarray(residual, dtype=float).copy()
        site = self.site_mcmf_m
        p = site + residual
        r0 = np.linalg.norm(site)
        lat0, lon0 = math.asin(site[2] / r0), math.atan2(site[1], site[0])
        r = np.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2 + p[:, 2] ** 2)
        lat, lon = np.arcsin(p[:, 2] / r), np.arctan2(p[:, 1], p[:, 0])
        dlon = (lon - lon0 + np.pi) % (2 * np.pi) - np.pi
        return np.stack([dlon * r0 * math.cos(lat0), (lat - lat0) * r0, r - r0], axis=1)

    def to_dict(self) -> dict:
        out = {"name": self.name, "mode": self.mode, "radius_m": self.radius_m, "time_s": self.time_s,
               "site": [float(x) for x in self.site_mcmf_m], "frame": self.frame, "axes": list(self.axes)}
        if self.has_noise:
            out["noise_cov_m2"] = np.asarray(self.noise_cov_m2, dtype=float).tolist()
        return out

    @classmethod
    def from_dict(cls, d: dict) -> LandingSite:
        noise = d.get("noise_cov_m2")
        return cls(np.asarray(d["site"], dtype=float), float(d["time_s"]), float(d["radius_m"]), d["mode"],
                   d.get("name", "landing_site"), d.get("frame", "areocentric"),
                   None if noise is None else np.asarray(noise, dtype=float))


@dataclass(frozen=True)
class NoConstraint:
    """No redundant data (``[downselect] constraint = "none"``): every case is valid, with
    likelihood 1; distances and residuals are NaN. The instar policy then stops after its
    first iteration (its valid fraction is 1): the result is the a-priori Monte Carlo."""

    name: str = "none"
    mode: str = "none"
    radius_m: float = math.nan
    time_s: float = math.nan
    frame: str = "cartesian"
    has_noise = False

    @property
    def axes(self) -> tuple[str, str, str]:
        return ("y_1", "y_2", "y_3")

    @property
    def site_mcmf_m(self) -> np.ndarray:
        return np.full(3, np.nan)

    def score(self, points: np.ndarray, accept_u: np.ndarray, noise_z=None) -> Score:
        n = np.asarray(points).shape[0]
        nan = np.full(n, np.nan)
        return Score(np.ones(n, dtype=bool), np.ones(n), nan, np.full((n, 3), np.nan))

    def measurement_space(self, residual: np.ndarray) -> np.ndarray:
        return np.asarray(residual, dtype=float).copy()

    def to_dict(self) -> dict:
        return {"name": self.name, "mode": self.mode}


def constraint_from_dict(d: dict):
    """The constraint a run store describes (its ``problem`` attribute's ``constraint``)."""
    return NoConstraint() if d.get("name") == "none" else LandingSite.from_dict(d)
