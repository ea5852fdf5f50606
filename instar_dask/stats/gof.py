"""Histograms and goodness of fit (method.md §9; dissertation §5.2): Scott's bins (5.2-5.3)
and Pearson's chi-squared test (5.4) against a normal or uniform model."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from instar_dask.stats.moments import StatisticsError


def scott_bins(x, *, constant: float = 3.5, ddof: int = 1) -> tuple[np.ndarray, float, int]:
    """Scott's histogram bins (5.2–5.3) of the finite values of ``x``.

    h = c σ n^(−1/3) with c = 3.5 and σ the sample standard deviation (``ddof=1``)
    (5.2); k = ⌈(max − min)/h⌉ bins (5.3), equal width (max − min)/k, edges from
    ``np.histogram_bin_edges(x, bins=k)``.

    numpy's ``bins="scott"`` is the same construction with c = (24√π)^(1/3) = 3.4908…
    (:data:`NUMPY_SCOTT_CONSTANT`) and the population σ (ddof = 0): its h is smaller by the
    factor 3.4908/3.5 · √((n − 1)/n), so its k is equal to ours or one more.
    ``scott_bins(x, constant=NUMPY_SCOTT_CONSTANT, ddof=0)`` reproduces numpy's edges.

    Returns
    -------
    edges : ndarray, shape (k + 1,)
    h : float
        The Scott width (5.2) before rounding k up (NaN when σ = 0 or n < 2).
    k : int
        Number of bins; 1 when σ = 0 or n < 2 (numpy's one bin of ±0.5 around a constant).
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    n = x.size
    if n == 0:
        raise StatisticsError("scott_bins: no finite samples")
    sigma = float(np.std(x, ddof=ddof)) if n > ddof else 0.0
    h = constant * sigma * n ** (-1.0 / 3.0)
    if not h > 0:
        return np.histogram_bin_edges(x, bins=1), math.nan, 1
    k = max(1, math.ceil(float(x.max() - x.min()) / h))
    return np.histogram_bin_edges(x, bins=k), h, k


@dataclass(frozen=True, eq=False)
class GofResult:
    """Outcome of a Pearson chi-squared goodness-of-fit test (5.4).

    ``edges`` are the bins used after merging (outer edges ±inf: the model's tails belong to
    the outer bins); ``observed`` and ``expected`` are their counts; ``scott_k`` is the number
    of Scott bins before merging.
    """

    model: str
    params: tuple[float, ...]
    statistic: float
    dof: int
    critical_value: float
    p_value: float
    alpha: float
    verdict: str
    n: int
    n_fitted: int
    edges: np.ndarray
    observed: np.ndarray
    expected: np.ndarray
    scott_k: int

    @property
    def accepted(self) -> bool:
        """True when the model is not rejected at significance ``alpha``."""
        return self.verdict == "accept"


def _merge_sparse(obs, exp, edges, min_expected):
    """Merge bins until every expected count ≥ min_expected (see :func:`chi2_gof`)."""
    obs, exp, edges = list(obs), list(exp), list(edges)
    while len(exp) > 1:
        i = int(np.argmin(exp))
        if exp[i] >= min_expected:
            break
        if i == 0:
            j = 1
        elif i == len(exp) - 1:
            j = i - 1
        else:
            j = i - 1 if exp[i - 1] <= exp[i + 1] else i + 1
        a = min(i, j)
        obs[a:a + 2] = [obs[a] + obs[a + 1]]
        exp[a:a + 2] = [exp[a] + exp[a + 1]]
        del edges[a + 1]
    return np.array(obs, dtype=np.float64), np.array(exp), np.array(edges)


def _model(x: np.ndarray, model, bounds):
    """(name, params, frozen distribution, fitted parameter count) of a chi2_gof model."""
    from scipy import stats as sps  # imported when used: unpickling a result stays light
    bad = StatisticsError(f"chi2_gof: model must be 'normal', 'uniform' or a frozen scipy.stats distribution, "
                          f"got {model!r}")
    if hasattr(model, "cdf"):
        params = tuple(float(p) for p in getattr(model, "args", ()))
        return getattr(getattr(model, "dist", None), "name", "custom"), params, model, 0
    if model == "normal":
        if bounds is not None:
            raise StatisticsError("chi2_gof: bounds apply to the uniform model only")
        params = tuple(float(p) for p in sps.norm.fit(x))
        return "normal", params, sps.norm(*params), 2
    if model != "uniform":
        raise bad
    if bounds is None:
        params, fitted = tuple(float(p) for p in sps.uniform.fit(x)), 2
    else:
        a, b = (float(v) for v in bounds)
        if not b > a:
            raise StatisticsError(f"chi2_gof: uniform bounds must satisfy a < b, got {bounds}")
        params, fitted = (a, b - a), 0
    return "uniform", params, sps.uniform(*params), fitted


def chi2_gof(x, model="normal", *, bounds=None, alpha: float = 0.05, min_expected: float = 5.0,
             n_fitted: int | None = None) -> GofResult:
    """Pearson chi-squared goodness of fit (5.4) of the finite samples ``x`` to a model.

    Bins: Scott's (5.2–5.3, :func:`scott_bins`), with the outer edges opened to ±inf so that
    the expected counts Eᵢ = n [F(eᵢ₊₁) − F(eᵢ)] from the model CDF F sum to n. Sparse bins are
    then merged so every Eᵢ ≥ ``min_expected`` (the usual rule of thumb for the χ²
    approximation): repeatedly, the bin of smallest E (the first one on ties) is merged with
    its neighbour of smaller E (the left one on ties), so the tails are pooled symmetrically.
    Statistic χ² = Σ (Oᵢ − Eᵢ)²/Eᵢ over the k merged bins, dof = k − 1 − n_fitted, rejected
    when χ² exceeds ``scipy.stats.chi2.ppf(1 − alpha, dof)``.

    Parameters
    ----------
    x : array_like
        Samples (non-finite values are left out).
    model : {"normal", "uniform"} or frozen scipy.stats distribution
        "normal": mean and σ fitted by maximum likelihood (``scipy.stats.norm.fit``),
        n_fitted = 2. "uniform": bounds given by ``bounds=(a, b)`` (n_fitted = 0) or fitted
        as the sample min and max (``scipy.stats.uniform.fit``, n_fitted = 2). A frozen
        distribution is used as given (n_fitted = 0 unless stated).
    bounds : (float, float), optional
        Known support of the uniform model.
    alpha : float
        Significance level (5 % by default, as in the dissertation).
    min_expected : float
        Smallest expected count a bin may have after merging.
    n_fitted : int, optional
        Override the number of fitted parameters subtracted from the degrees of freedom.

    Notes
    -----
    With parameters estimated from the raw (ungrouped) samples the statistic is not exactly
    χ²(k − 1 − n_fitted) (Chernoff & Lehmann 1954): it lies between χ²(k − 1 − n_fitted) and
    χ²(k − 1). For the normal model the excess is not measurable here (acceptance of normal
    samples, n = 1000: 0.952 over 10,000 draws). For the uniform model with min/max fitted it
    is large, because the sample extremes estimate the bounds at rate 1/n and cost (nearly) no
    degree of freedom: the statistic is close to χ²(k − 1), and with the default n_fitted = 2
    the test accepts true uniform samples only ≈ 88 % of the time at ``alpha`` = 5 %.
    ``n_fitted=0`` gives a test of size ≈ ``alpha`` (0.947). tests/test_stats.py measures these.
    """
    from scipy import stats as sps  # imported when used: unpickling a result stays light
    x = np.asarray(x, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    n = x.size
    if n < 2:
        raise StatisticsError(f"chi2_gof needs at least 2 finite samples, got {n}")
    if not 0 < alpha < 1:
        raise StatisticsError(f"chi2_gof: alpha must be in (0, 1), got {alpha}")
    name, params, dist, fitted = _model(x, model, bounds)
    if n_fitted is not None:
        fitted = int(n_fitted)

    edges, _, scott_k = scott_bins(x)
    observed, _ = np.histogram(x, bins=edges)
    open_edges = edges.copy()
    open_edges[0], open_edges[-1] = -np.inf, np.inf
    expected = n * np.diff(dist.cdf(open_edges))
    observed, expected, open_edges = _merge_sparse(observed, expected, open_edges, min_expected)
    k = expected.size
    dof = k - 1 - fitted
    if dof < 1:
        raise StatisticsError(f"chi2_gof: only {k} bin(s) with expected count ≥ {min_expected} "
                              f"for {fitted} fitted parameter(s), so dof = {dof} < 1; use more "
                              f"samples (n = {n})")
    res = sps.chisquare(observed, expected, ddof=fitted)
    statistic, p_value = float(res.statistic), float(res.pvalue)
    critical = float(sps.chi2.ppf(1.0 - alpha, dof))
    return GofResult(model=name, params=params, statistic=statistic, dof=dof,
                     critical_value=critical, p_value=p_value, alpha=float(alpha),
                     verdict="reject" if statistic > critical else "accept", n=n,
                     n_fitted=fitted, edges=open_edges, observed=observed, expected=expected,
                     scott_k=scott_k)
