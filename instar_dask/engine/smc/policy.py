"""The smc policy: a state machine whose final weighted sample targets p(θ | site).

An engine drives it without Dask::

    policy = SmcPolicy(prior_mean, prior_cov, SmcConfig(mode="uniform", radius_m=150.0))
    gen = policy.first_generation()
    while isinstance(gen, Generation):
        theta = gen.sample(seed, cases)                 # row-wise, per-case streams
        distance, residual = simulate(theta)            # landing distance (n,), y − s (n, 3)
        gen = policy.update(theta, distance, residual)  # next Generation, or Stop
    post = policy.posterior()                           # particles, weights, ESS, diagnostics

Generation k draws θ ~ q_k and weighs it by w ∝ π(θ) L_k(θ) / q_k(θ) (log space; q_k the
whole density of what was sampled, defensive mixture included).

* ``mode="uniform"``: L_k = 1{d ≤ ε_k}; ε₀ = ∞ (generation 0 is the prior), then
  ε_k = max(R, α-quantile of generation k−1's weighted alive distances) (Drovandi & Pettitt
  2011; pyABC's quantile epsilon).
* ``mode="gaussian"``: L = exp(−d²/(2σ²)), σ = R/3, tempered: generation k is weighed by L^β_k,
  β_k ≥ β_{k−1} the largest value whose weights keep ESS ≥ ``ess_fraction`` times their ESS
  at β_{k−1} (and ≥ p + 1), by bisection (:func:`choose_beta`; Jasra, Stephens, Doucet &
  Tsagaris 2011; Del Moral, Doucet & Jasra 2012). There is no stochastic accept: the final
  weights use the likelihood itself.

The final level is ε = R (uniform) or β = 1 (gaussian). Generations at the final level are
pooled, each with its own importance weights π L / q_j, normalised within the generation and
scaled by the generation's share ESS_j / Σ ESS_i (:meth:`SmcPolicy.posterior`); the policy stops
when Σ ESS_j ≥ ``target_ess``. Why per-generation weights rather than the deterministic-mixture
(balance heuristic) weights π L / Σ_j (n_j/N) q_j:

* q_j was fixed before generation j's cases were drawn, so each generation's weights are an
  ordinary importance sample given the past and the pooled estimate is consistent by a plain
  martingale argument. The balance heuristic evaluates each case under proposals fitted *after*
  it and from it (AMIS recycling, Cornuet, Marin, Mira & Robert 2012), whose consistency needs
  extra conditions (Marin, Pudlo & Sedki 2019).
* A case's weight needs only its own stored terms (log π, log q_k, log L, generation) and its
  generation's normaliser and share (:func:`case_weight`), so one case can be replayed.
* Of all per-generation scalings c_j of the normalised weights, c_j ∝ ESS_j maximises the Kish
  ESS of the pool, (Σ c_j)² / Σ (c_j² / ESS_j) = Σ ESS_j (Cauchy–Schwarz): no generation at the
  final level is wasted, and a poor one is down-weighted rather than allowed to dominate.
  The share is a function of the generation's own weights, a bias of order 1/n_j.

The default proposal is ``"subspace"`` (:func:`~instar_dask.smc.proposals.fit_subspace`): the
prior updated by a linear pseudo-measurement of the site, with the local sensitivity regressed
from the weighted particles. The landing point sees ~3 of the 24 directions; this proposal keeps
the other ~21 *exactly* at the prior, where the target is, so they cost no ESS, and it fits
only k × (p + 1) regression coefficients rather than a p × p covariance, so a few hundred cases
per generation suffice. A fitted Gaussian or t (``"gaussian"``, ``"student_t"``) must estimate
the prior-like directions from the particles, and every sampling error in those 21 variances
costs ESS, which makes the next fit worse; Beaumont's kernel N(θⱼ, 2Σ_w) (``"beaumont"``, for
comparison) inflates them to three times the prior variance. Measured on the 24-parameter toy
of tests/test_smc.py (sphere mode, λ = 0.1): one generation at ε = R from the same weighted
particles (ESS ≈ 1000) has an ESS per case of 0.51 (subspace), 0.36 (Gaussian), 0.16 (t, ν = 5)
and 0.002 (Beaumont). Whole runs to ESS 1000 at R: the subspace proposal with 250 cases per
generation needs 6,615 cases; with 250 the Gaussian, t and Beaumont proposals collapse to a
generation with no case alive; with 2,000 the Gaussian needs 38,156 cases and the t still
collapses.

The subspace proposal is one Gaussian: if the landing point curves over the prior's spread of
the directions it hardly sees, so that their 1σ moves it by more than about R/2, a Gaussian
cannot follow the curved posterior ridge and the ESS per case falls (the weights stay exact;
tests/test_smc.py runs a curved 6-D toy with a 60 m shift; a 24-D toy with 300 m collapses).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import logsumexp

from instar_dask.engine.smc.proposals import (
    MvNormal,
    Proposal,
    SmcBudgetError,
    SmcError,
    draw_variates,
    fit_beaumont,
    fit_gaussian,
    fit_student_t,
    fit_subspace,
)
from instar_dask.problems.sampling import case_rng
from instar_dask.stats import DEFAULT_PERCENTILES, kish_ess, mean_cov, percentile_bands

__all__ = [
    "MODES",
    "PROPOSALS",
    "CaseTerms",
    "Generation",
    "GenerationDiagnostics",
    "Posterior",
    "SmcConfig",
    "SmcPolicy",
    "Stop",
    "case_weight",
    "choose_beta",
    "log_weight",
    "next_tolerance",
]

MODES = ("uniform", "gaussian")
PROPOSALS = ("subspace", "gaussian", "student_t", "beaumont")

#: Default inflation f of the subspace proposal's pseudo-measurement noise, per mode. Sphere:
#: the proposal targets the generation's own ε_k; on the 24-parameter toy the ESS per case at
#: R is 0.50 for f = 1 and 1.2, 0.39 for 1.5, 0.23 for 2 (acceptance rises, weights spread),
#: so 1.2 buys a margin for nonlinearity at no cost. Tempering: the proposal is built at
#: β_{k−1} and generation k is weighed at β_k > β_{k−1}, so it is already wider than its
#: target; f > 1 slows the β growth per generation by about 1/f² (toy: 11 generations for
#: f = 1, 13 for f = 1.2).
DEFAULT_INFLATION = {"uniform": 1.2, "gaussian": 1.0}

#: Bisection steps for β (resolution 2⁻⁵⁰ of the bracket).
_BISECTION_STEPS = 50
#: Safety factor on the cases planned to close the ESS gap at the final level.
_PLAN_MARGIN = 1.1


@dataclass(frozen=True)
class SmcConfig:
    """Settings of the smc policy (distances in metres).

    Parameters
    ----------
    mode : {"uniform", "gaussian"}
        L = 1{d ≤ R} with a tolerance schedule, or L = exp(−d²/(2σ²)), σ = R/3, tempered.
    radius_m : float
        R.
    target_ess : float
        Stop when the pooled Kish ESS at the final level reaches this.
    quantile : float
        α of the tolerance schedule (uniform mode).
    ess_fraction : float
        Tempering keeps each generation's ESS at β_k ≥ this fraction of its ESS at β_{k−1}
        (gaussian mode).
    proposal : {"subspace", "gaussian", "student_t", "beaumont"}
        See the module docstring.
    defensive : float
        λ of the defensive prior component, q = (1 − λ) q_fit + λ π.
    nu : float
        Degrees of freedom of the Student-t proposal.
    inflation : float, optional
        f of the subspace proposal's noise; None takes :data:`DEFAULT_INFLATION` [mode].
    first_cases, cases : int
        Cases of generation 0 (the prior) and of every later generation before the final
        level; at the final level a generation has enough cases to close the ESS gap at the
        last generation's ``proposal_ess`` per case (+10 %), between ``cases`` and
        ``max_cases``.
    max_cases : int
        Most cases in one generation.
    model_noise_var_m2 : float
        Per-axis variance [m²] of a noise term in the measurement model (the landing point's
        IMU-noise term: tr Σ_ε / 3); the subspace proposal adds it to its pseudo-measurement
        noise, so that it is as wide as the posterior of that model (0: none).
    max_generations, max_total_cases : int
        Budget; :class:`SmcBudgetError` when the next generation would exceed it.
    """

    mode: str = "uniform"
    radius_m: float = 150.0
    target_ess: float = 1000.0
    quantile: float = 0.5
    ess_fraction: float = 0.5
    proposal: str = "subspace"
    defensive: float = 0.1
    nu: float = 5.0
    inflation: float | None = None
    first_cases: int = 1000
    cases: int = 250
    max_cases: int = 5000
    max_generations: int = 40
    max_total_cases: int = 40_000
    model_noise_var_m2: float = 0.0

    def __post_init__(self):
        def bad(name, why):
            raise SmcError(f"SmcConfig.{name} = {getattr(self, name)!r}: {why}")

        if self.mode not in MODES:
            bad("mode", f"must be one of {MODES}")
        if self.proposal not in PROPOSALS:
            bad("proposal", f"must be one of {PROPOSALS}")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            bad("radius_m", "must be a positive finite distance in metres")
        if not 0 < self.quantile < 1:
            bad("quantile", "must be in (0, 1) (0.5: halve the alive mass per generation)")
        if not 0 < self.ess_fraction < 1:
            bad("ess_fraction", "must be in (0, 1)")
        if not 0 <= self.defensive < 1:
            bad("defensive", "must be in [0, 1)")
        if not (math.isfinite(self.nu) and self.nu > 0):
            bad("nu", "must be positive")
        if not (math.isfinite(self.model_noise_var_m2) and self.model_noise_var_m2 >= 0):
            bad("model_noise_var_m2", "must be a non-negative finite variance in m²")
        if self.inflation is not None and not (math.isfinite(self.inflation) and self.inflation > 0):
            bad("inflation", "must be positive (or None for the mode's default)")
        for name in ("first_cases", "cases", "max_cases", "max_generations", "max_total_cases"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or v < 1:
                bad(name, "must be a positive integer")
        if self.max_cases < self.cases:
            bad("max_cases", f"must be ≥ cases = {self.cases}")
        if not (math.isfinite(self.target_ess) and 0 < self.target_ess <= self.max_total_cases):
            bad("target_ess", f"must be in (0, max_total_cases = {self.max_total_cases}]: an ESS "
                              "never exceeds the number of cases")

    @property
    def sigma_m(self) -> float:
        """σ = R/3 of the gaussian likelihood [m]."""
        return self.radius_m / 3.0

    @property
    def noise_inflation(self) -> float:
        """f of the subspace proposal (the configured one or the mode's default)."""
        return DEFAULT_INFLATION[self.mode] if self.inflation is None else float(self.inflation)


@dataclass(frozen=True, eq=False)
class Generation:
    """One generation to simulate: n_cases cases θ ~ ``proposal``.

    ``epsilon`` is its tolerance [m] in uniform mode (∞ for generation 0, the prior), NaN in
    gaussian mode; ``beta_min`` is β_{k−1} in gaussian mode (its own β is chosen ≥ it once its
    cases are simulated, 0 for generation 0), 1 in uniform mode. Case c of generation k draws
    its variates from ``case_rng(seed, k, c)``.
    """

    index: int
    proposal: Proposal
    n_cases: int
    epsilon: float
    beta_min: float

    def variates(self, seed: int, cases) -> np.ndarray:
        """Variates (n, p + 2) of the given case indices, each from its own stream."""
        cases = np.asarray(cases, dtype=np.int64).ravel()
        p = self.proposal.dim
        out = np.empty((cases.size, p + 2))
        for i, c in enumerate(cases):
            out[i] = draw_variates(case_rng(seed, self.index, int(c)), p)
        return out

    def sample(self, seed: int, cases) -> np.ndarray:
        """θ (n, p) of the given case indices (any subset, any order: the same rows)."""
        return self.proposal.sample(self.variates(seed, cases))


@dataclass(frozen=True)
class Stop:
    """The policy has finished: ``reason``, the pooled ESS and the cases simulated."""

    reason: str
    ess: float
    total_cases: int


@dataclass(frozen=True, eq=False)
class CaseTerms:
    """What each case of a generation needs to recompute its weight (arrays (n,)).

    ``log_likelihood`` is the generation's: uniform, 0 if d ≤ ε_k else −∞; gaussian,
    −d²/(2σ²) (untempered; the weight uses β_k times it), −∞ for a failed case (NaN d).
    """

    generation: int
    log_prior: np.ndarray
    log_proposal: np.ndarray
    log_likelihood: np.ndarray


@dataclass(frozen=True)
class GenerationDiagnostics:
    """Per generation: tolerance ε [m] (NaN in gaussian mode), β, alive cases (d ≤ ε, or a
    finite d), Kish ESS of its weights, log Σ w (its normaliser), whether it is at the final
    level, the proposal, notes (regularisations, stalls), and ``proposal_ess``: the ESS of its
    weights at the level its proposal was built for (= ess in uniform mode, the ESS at β_{k−1}
    in gaussian mode), which plans the case counts at the final level."""

    index: int
    n_cases: int
    epsilon: float
    beta: float
    alive: int
    ess: float
    log_sum_weights: float
    proposal_ess: float
    final: bool
    proposal: str
    notes: tuple[str, ...] = ()

    @property
    def ess_per_case(self) -> float:
        return self.ess / self.n_cases

    @property
    def acceptance(self) -> float:
        return self.alive / self.n_cases


@dataclass(frozen=True, eq=False)
class Posterior:
    """Pooled final-level particles with normalised weights (Σ = 1), in generation/case order.

    ``theta`` (n, p), ``weights``, ``generation`` and ``case`` (n,), ``residual`` (n, k) when
    the engine passed it. ``shares`` maps each pooled generation to ESS_j / Σ ESS_i;
    ``converged`` says whether the target ESS was reached.
    """

    theta: np.ndarray
    weights: np.ndarray
    generation: np.ndarray
    case: np.ndarray
    ess: float
    converged: bool
    shares: dict[int, float]
    diagnostics: tuple[GenerationDiagnostics, ...]
    total_cases: int
    residual: np.ndarray | None = None

    def mean_cov(self, unbiased: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Weighted mean (p,) and covariance (p, p) (:func:`instar_dask.stats.mean_cov`)."""
        keep = self.weights > 0
        return mean_cov(self.theta[keep], self.weights[keep], unbiased=unbiased)

    def percentiles(self, percentiles=DEFAULT_PERCENTILES) -> np.ndarray:
        """Weighted percentiles (len(percentiles), p) (:func:`instar_dask.stats.percentile_bands`)."""
        return percentile_bands(self.theta, percentiles=percentiles, weights=self.weights)


def log_weight(log_prior, log_proposal, log_likelihood, beta: float = 1.0) -> np.ndarray:
    """Unnormalised log w = log π + β log L − log q; −∞ where log L = −∞ (a dead case)."""
    lp = np.asarray(log_prior, dtype=np.float64)
    lq = np.asarray(log_proposal, dtype=np.float64)
    ll = np.asarray(log_likelihood, dtype=np.float64)
    alive = ll > -np.inf
    return np.where(alive, lp + beta * np.where(alive, ll, 0.0) - lq, -np.inf)


def case_weight(log_prior, log_proposal, log_likelihood, beta: float, log_sum_weights: float,
                share: float) -> np.ndarray:
    """A case's posterior weight from its stored terms: exp(log w − log Σ_gen w) · share.

    ``beta`` and ``log_sum_weights`` are its generation's (:class:`GenerationDiagnostics`),
    ``share`` the generation's share of the pool (:attr:`Posterior.shares`, 0 if not pooled).
    """
    lw = log_weight(log_prior, log_proposal, log_likelihood, beta)
    return np.exp(lw - log_sum_weights) * share


def _normalised(lw: np.ndarray) -> tuple[np.ndarray, float]:
    total = float(logsumexp(lw))
    return np.exp(lw - total), total


def choose_beta(log_prior, log_proposal, log_likelihood, beta_min: float,
                ess_fraction: float, min_ess: float = 0.0) -> float:
    """Largest β in [β_min, 1] whose weights π L^β / q keep ESS(β) ≥ bar, by bisection.

    bar = max(ess_fraction · ESS(β_min), min_ess). Returns 1 if β = 1 qualifies, β_min if not
    even β_min does (ESS(β_min) < min_ess: no tempering progress this generation). The bar is
    relative to the ESS the generation has at the previous level, as in Del Moral, Doucet &
    Jasra (2012): a bar of ess_fraction · n would stall for ever whenever the proposal's own
    ESS at β_min is below it. ``min_ess`` (the policy passes p + 1, enough for a non-singular
    fit) stops a degenerate generation from jumping to β = 1 on a handful of particles.
    """

    def ess(beta):
        w, _ = _normalised(log_weight(log_prior, log_proposal, log_likelihood, beta))
        return kish_ess(w)

    bar = max(ess_fraction * ess(beta_min), min_ess)
    if ess(1.0) >= bar:
        return 1.0
    lo, hi = float(beta_min), 1.0
    if ess(lo) < bar:
        return lo
    for _ in range(_BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        if ess(mid) >= bar:
            lo = mid
        else:
            hi = mid
    return lo


def next_tolerance(distance, weights, quantile: float, radius: float) -> float:
    """ε = max(R, α-quantile of the distances of the particles with positive weight).

    Weighted quantile of :func:`instar_dask.stats.percentile_bands` (Akinshin 2023).
    """
    w = np.asarray(weights, dtype=np.float64)
    keep = w > 0
    q = percentile_bands(np.asarray(distance, dtype=np.float64)[keep], percentiles=[100.0 * quantile],
                         weights=w[keep])[0]
    return max(float(radius), float(q))


@dataclass(frozen=True, eq=False)
class _Record:
    generation: Generation
    theta: np.ndarray
    residual: np.ndarray | None
    terms: CaseTerms
    log_w: np.ndarray
    diag: GenerationDiagnostics


class SmcPolicy:
    """ABC-SMC / adaptive importance sampling of p(θ | site) ∝ π(θ) L(y(θ)); see the module.

    Parameters
    ----------
    prior_mean : (p,)
    prior_cov : (p, p), positive definite
        The Gaussian prior π of the dispersed parameters.
    config : SmcConfig
    """

    def __init__(self, prior_mean, prior_cov, config: SmcConfig | None = None):
        self.config = SmcConfig() if config is None else config
        self.prior = MvNormal(prior_mean, prior_cov, "prior")
        self._records: list[_Record] = []
        self._pending: Generation | None = None
        self._pending_notes: tuple[str, ...] = ()
        self._stop: Stop | None = None

    @property
    def dim(self) -> int:
        return self.prior.dim

    @property
    def total_cases(self) -> int:
        return sum(r.generation.n_cases for r in self._records)

    @property
    def diagnostics(self) -> tuple[GenerationDiagnostics, ...]:
        return tuple(r.diag for r in self._records)

    @property
    def pending(self) -> Generation | None:
        """The generation waiting for :meth:`update` (None before the start and after a stop)."""
        return self._pending

    def case_terms(self, generation: int) -> CaseTerms:
        """The stored weight terms of every case of a simulated generation."""
        return self._records[generation].terms

    def generation(self, index: int) -> Generation:
        """A simulated generation (its proposal, case count, ε or β_min)."""
        return self._records[index].generation

    def first_generation(self) -> Generation:
        """Generation 0: ``first_cases`` cases from the prior (ε₀ = ∞, or β chosen ≥ 0)."""
        if self._records or self._stop is not None:
            raise SmcError("first_generation: the policy has already started; build a new "
                           "SmcPolicy to start again")
        uniform = self.config.mode == "uniform"
        self._pending = Generation(0, self.prior, self.config.first_cases,
                                   math.inf if uniform else math.nan, 1.0 if uniform else 0.0)
        return self._pending

    def update(self, theta, distance, residual=None) -> Generation | Stop:
        """Weigh the simulated pending generation; return the next one or :class:`Stop`.

        Parameters
        ----------
        theta : (n, p)
            The realised parameters of the n = ``pending.n_cases`` cases, in case order.
        distance : (n,)
            Landing distance |y − s| [m]; NaN for a failed case (never alive).
        residual : (n, k), optional
            Landing residual y − s [m] (the coordinates of ``distance``); required by the
            ``"subspace"`` proposal.
        """
        gen = self._pending
        if gen is None:
            raise SmcError("update: no pending generation (call first_generation() first; "
                           "after a Stop the policy is finished)")
        theta, d, res = self._check_inputs(gen, theta, distance, residual)
        cfg = self.config
        uniform = cfg.mode == "uniform"
        alive = np.isfinite(d) & (d <= gen.epsilon) if uniform else np.isfinite(d)
        if not alive.any():
            level = f"d ≤ ε = {gen.epsilon:.6g} m" if uniform else "a finite distance"
            before = (f"; the previous generation's ESS was {self._records[-1].diag.ess:.1f}"
                      if self._records else "")
            raise SmcError(f"generation {gen.index}: none of its {gen.n_cases} cases is alive "
                           f"({level}; {int(np.isnan(d).sum())} NaN distances{before}). Check "
                           "the simulation and the site/residual units, run more cases "
                           "(SmcConfig.cases / first_cases) or use a better proposal "
                           "(SmcConfig.proposal)")
        log_prior = self.prior.logpdf(theta)
        log_q = gen.proposal.logpdf(theta)
        notes = list(self._pending_notes)
        if uniform:
            log_lik = np.where(alive, 0.0, -np.inf)
            beta = 1.0
        else:
            log_lik = np.where(alive, -0.5 * np.square(np.where(alive, d, 0.0) / cfg.sigma_m),
                               -np.inf)
            beta = choose_beta(log_prior, log_q, log_lik, gen.beta_min, cfg.ess_fraction,
                               self.dim + 1)
            if beta == gen.beta_min < 1.0:
                notes.append(f"tempering made no progress (β = {beta:.6g}): the ESS at β_min is "
                             f"below p + 1 = {self.dim + 1}")
        log_w = log_weight(log_prior, log_q, log_lik, beta)
        w, log_sum = _normalised(log_w)
        ess = kish_ess(w)
        proposal_ess = ess if uniform else kish_ess(
            _normalised(log_weight(log_prior, log_q, log_lik, gen.beta_min))[0])
        final = gen.epsilon == cfg.radius_m if uniform else beta == 1.0
        diag = GenerationDiagnostics(gen.index, gen.n_cases, gen.epsilon, beta, int(alive.sum()),
                                     ess, log_sum, proposal_ess, bool(final),
                                     _describe(gen.proposal), tuple(notes))
        terms = CaseTerms(gen.index, log_prior, log_q, log_lik)
        self._records.append(_Record(gen, theta, res, terms, log_w, diag))
        self._pending = None
        pooled = self._pooled_ess()
        if final and pooled >= cfg.target_ess:
            self._stop = Stop("converged", pooled, self.total_cases)
            return self._stop
        return self._next_generation(gen, d, w, beta, final, pooled)

    def posterior(self) -> Posterior:
        """The pooled final-level sample (see the module docstring for the pooling)."""
        pool = [r for r in self._records if r.diag.final]
        if not pool:
            level = (f"ε = R = {self.config.radius_m:g} m" if self.config.mode == "uniform"
                     else "β = 1")
            raise SmcError(f"posterior: no generation has reached the final level ({level}) "
                           f"after {len(self._records)} generation(s); keep updating")
        total = sum(r.diag.ess for r in pool)
        shares = {r.diag.index: r.diag.ess / total for r in pool}
        weights = np.concatenate([np.exp(r.log_w - r.diag.log_sum_weights) * shares[r.diag.index]
                                  for r in pool])
        has_res = all(r.residual is not None for r in pool)
        return Posterior(
            theta=np.concatenate([r.theta for r in pool]),
            weights=weights,
            generation=np.concatenate([np.full(r.generation.n_cases, r.diag.index) for r in pool]),
            case=np.concatenate([np.arange(r.generation.n_cases) for r in pool]),
            ess=float(total), converged=self._stop is not None, shares=shares,
            diagnostics=self.diagnostics, total_cases=self.total_cases,
            residual=np.concatenate([r.residual for r in pool]) if has_res else None)

    # ----------------------------------------------------------------------------------------

    def _check_inputs(self, gen, theta, distance, residual):
        n, p = gen.n_cases, self.dim
        theta = np.asarray(theta, dtype=np.float64)
        if theta.shape != (n, p):
            raise SmcError(f"update: theta has shape {theta.shape}, expected ({n}, {p}) for "
                           f"generation {gen.index}")
        if not np.all(np.isfinite(theta)):
            row = int(np.flatnonzero(~np.all(np.isfinite(theta), axis=1))[0])
            raise SmcError(f"update: theta[{row}] is not finite; the realised parameters of every "
                           "case must be finite (a failed simulation is a NaN distance)")
        d = np.asarray(distance, dtype=np.float64)
        if d.shape != (n,):
            raise SmcError(f"update: distance has shape {d.shape}, expected ({n},)")
        if np.any(d < 0):
            i = int(np.flatnonzero(d < 0)[0])
            raise SmcError(f"update: distance[{i}] = {float(d[i])!r} is negative; pass |y − s| in metres")
        res = None
        if residual is not None:
            res = np.asarray(residual, dtype=np.float64)
            if res.ndim != 2 or res.shape[0] != n:
                raise SmcError(f"update: residual has shape {res.shape}, expected ({n}, k)")
        elif self.config.proposal == "subspace":
            raise SmcError("update: the 'subspace' proposal regresses the landing residual on θ: "
                           "pass residual (n, 3) = y − s [m], or choose another "
                           "SmcConfig.proposal")
        return theta, d, res

    def _pooled_ess(self) -> float:
        return sum(r.diag.ess for r in self._records if r.diag.final)

    def _fit_particles(self, final: bool, w_last: np.ndarray):
        """θ, weights and residuals the next proposal is fitted to: the pool, or the last gen."""
        if final:
            post = self.posterior()
            return post.theta, post.weights, post.residual
        last = self._records[-1]
        return last.theta, w_last, last.residual

    def _next_generation(self, gen, d, w, beta, final, pooled) -> Generation:
        cfg = self.config
        uniform = cfg.mode == "uniform"
        if uniform:
            epsilon = next_tolerance(d, w, cfg.quantile, cfg.radius_m)
            next_final = epsilon == cfg.radius_m
        else:
            epsilon, next_final = math.nan, beta == 1.0
        n = self._plan_cases(next_final, final, pooled)
        theta, weights, res = self._fit_particles(final, w)
        if cfg.proposal == "subspace" and not uniform and beta == 0.0:
            proposal, notes = self.prior, ["β = 0 (no tempering progress from the prior): the "
                                           "next generation draws from the prior again"]
        elif cfg.proposal == "subspace":
            k = res.shape[1]
            noise_var = (epsilon ** 2 / (k + 2) if uniform else cfg.sigma_m ** 2 / beta) + cfg.model_noise_var_m2
            proposal, notes = fit_subspace(theta, res, weights, self.prior, cfg.defensive,
                                           noise_var, cfg.noise_inflation)
        elif cfg.proposal == "gaussian":
            proposal, notes = fit_gaussian(theta, weights, self.prior, cfg.defensive)
        elif cfg.proposal == "student_t":
            proposal, notes = fit_student_t(theta, weights, self.prior, cfg.defensive, cfg.nu)
        else:
            proposal, notes = fit_beaumont(theta, weights, self.prior, cfg.defensive)
        self._pending_notes = tuple(notes)
        self._pending = Generation(gen.index + 1, proposal, n, epsilon,
                                   1.0 if uniform else beta)
        return self._pending

    def _plan_cases(self, next_final: bool, final: bool, pooled: float) -> int:
        cfg = self.config
        last = self._records[-1].diag
        if next_final:
            gap = cfg.target_ess - (pooled if final else 0.0)
            n = math.ceil(_PLAN_MARGIN * gap * last.n_cases / max(last.proposal_ess, 1e-12))
            n = min(max(n, cfg.cases), cfg.max_cases)
        else:
            n = cfg.cases
        used = self.total_cases
        n = min(n, cfg.max_total_cases - used)
        if last.index + 1 >= cfg.max_generations or n < cfg.cases:
            level = (f"ε = {last.epsilon:.6g} m (R = {cfg.radius_m:g} m)" if cfg.mode == "uniform"
                     else f"β = {last.beta:.6g}")
            limit = (f"max_generations = {cfg.max_generations}"
                     if last.index + 1 >= cfg.max_generations
                     else f"max_total_cases = {cfg.max_total_cases} (next generation needs ≥ "
                          f"{cfg.cases} cases, {cfg.max_total_cases - used} left)")
            raise SmcBudgetError(
                f"smc: target_ess = {cfg.target_ess:g} not reached within {limit}: after "
                f"{last.index + 1} generations and {used} cases the level is {level}, the pooled "
                f"ESS {pooled:.1f}, the last ESS per case {last.ess_per_case:.3g}. Raise the "
                "budget, lower target_ess, or use a better proposal (SmcConfig.proposal)")
        return n


def _describe(proposal: Proposal) -> str:
    return getattr(proposal, "name", type(proposal).__name__)
