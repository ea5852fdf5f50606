"""Multivariate normal probability within k sigma (the dissertation's Table 3.2) and covariance
ellipses at a stated probability."""

from __future__ import annotations

import numpy as np

from instar_dask.errors import CovarianceError
from instar_dask.stats.moments import StatisticsError


def probability_within_k_sigma(n, k):
    """P(an n-variate normal lies inside its kσ ellipsoid) = P(χ²ₙ ≤ k²) (Table 3.2).

    For n = 1 this is P(|x − μ| ≤ kσ) (3.70–3.71). Broadcasts over ``n`` and ``k``.
    """
    from scipy import stats as sps  # imported when used: unpickling a result stays light
    return sps.chi2.cdf(np.square(np.asarray(k, dtype=np.float64)), np.asarray(n))


def probability_table(ns=(1, 2, 3, 4), ks=(1, 2, 3)) -> np.ndarray:
    """Table 3.2: ``table[i, j] = probability_within_k_sigma(ns[i], ks[j])``."""
    return probability_within_k_sigma(np.asarray(ns)[:, None], np.asarray(ks)[None, :])


def ellipse_radius_for_probability(p, n: int = 2):
    """Mahalanobis radius r (in σ) whose n-D ellipsoid holds probability p: √(χ²ₙ⁻¹(p)).

    In 2-D, p = 0.989 gives r ≈ 3.00 and p = 0.99 gives r ≈ 3.035.
    """
    from scipy import stats as sps  # imported when used: unpickling a result stays light
    p = np.asarray(p, dtype=np.float64)
    if np.any((p <= 0) | (p >= 1)):
        raise StatisticsError(f"ellipse_radius_for_probability: p must be in (0, 1), got {p}")
    return np.sqrt(sps.chi2.ppf(p, n))


def covariance_ellipse(cov, p: float, n_points: int = 181, center=(0.0, 0.0),
                       atol: float = 1e-12) -> np.ndarray:
    """Outline of the 2-D ellipse {x : (x − c)ᵀ Σ⁻¹ (x − c) = r²} holding probability p.

    r = :func:`ellipse_radius_for_probability` (p, 2); points c + r V √d [cos θ, sin θ] for
    θ from 0 to 2π inclusive (a closed curve), with Σ = V diag(d) Vᵀ. Label plots with p,
    not with "rσ".

    Parameters
    ----------
    cov : array_like, shape (2, 2)
        Symmetric positive semi-definite covariance (eigenvalues ≥ −atol·max|eig| allowed,
        clipped to 0).
    p : float
        Enclosed probability.
    n_points : int
        Number of outline points (first = last).
    center : (float, float)
        Ellipse centre (e.g. the nominal or mean landing point).

    Returns
    -------
    ndarray, shape (n_points, 2)
    """
    cov = np.asarray(cov, dtype=np.float64)
    if cov.shape != (2, 2) or not np.all(np.isfinite(cov)):
        raise CovarianceError(f"covariance_ellipse: cov must be a finite 2×2 matrix, got {cov!r}")
    scale = max(float(np.max(np.abs(cov))), np.finfo(float).tiny)
    if abs(cov[0, 1] - cov[1, 0]) > 1e-10 * scale:
        raise CovarianceError(f"covariance_ellipse: cov is not symmetric: {cov.tolist()}")
    d, v = np.linalg.eigh(0.5 * (cov + cov.T))
    if d[0] < -atol * max(abs(d[1]), np.finfo(float).tiny):
        raise CovarianceError(f"covariance_ellipse: cov has a negative eigenvalue {d[0]:.3e}; "
                              "it must be positive semi-definite")
    if n_points < 3:
        raise StatisticsError(f"covariance_ellipse: n_points must be ≥ 3, got {n_points}")
    r = float(ellipse_radius_for_probability(p, 2))
    theta = np.linspace(0.0, 2.0 * np.pi, n_points)
    unit = np.stack([np.cos(theta), np.sin(theta)])
    pts = r * (v * np.sqrt(np.clip(d, 0.0, None))) @ unit
    return pts.T + np.asarray(center, dtype=np.float64)
