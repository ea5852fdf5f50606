"""Round policies: what each iteration draws, and when the rounds stop (method.md §6 step 4-5);
small arrays on the client, no Dask.

* ``instar`` (:class:`InstarRounds`), the dissertation's scheme: the next nominal and
  covariance are the mean and the (1/N) covariance of the valid cases (eq. 4.24-4.25), until
  the valid fraction reaches a threshold or the iteration budget is spent.
* ``smc`` (:class:`SmcRounds`): the weighted posterior p(θ | site) by ABC-SMC / adaptive
  importance sampling (:mod:`instar_dask.engine.smc`): each generation is drawn from a
  proposal fitted to the previous one and weighed by π L / q; the final weighted sample is
  the posterior.

A policy is rebuilt on every (re)start from the stored iterations (:meth:`replay`): its state
is a deterministic function of the stored cases, so a resumed run continues exactly where the
interrupted one was, and any iteration's draw can be reproduced (``rerun-case``, repair).
What a task needs to draw its cases is a small picklable *draw* (:class:`InstarDraw`,
:class:`SmcDraw`), carried by the block specs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from instar_dask.errors import EXIT_TOO_FEW_VALID, InstarError
from instar_dask.problems.sampling import (
    CaseDraws,
    ExtraParameter,
    Gaussian,
    case_rng,
    draw_cases,
    extra_slots,
)


class TooFewValidCases(InstarError):
    """Too few valid cases to update the dispersion (the covariance would be singular)."""

    exit_code = EXIT_TOO_FEW_VALID


@dataclass(frozen=True)
class Update:
    mean: np.ndarray  # (p,)
    cov: np.ndarray  # (p, p)
    n_valid: int


def instar_update(valid_params: np.ndarray) -> Update:
    """mu = mean of the valid cases; Gamma = (1/N) D D^T, D = valid - mu (eq. 4.24-4.25)."""
    x = np.asarray(valid_params, dtype=float)
    n, p = x.shape
    if n < p + 1:
        raise TooFewValidCases(
            f"only {n} valid case(s) for {p} dispersed parameters: the updated covariance would be "
            f"singular (need at least {p + 1}). Run more cases in this iteration (iterations.first_cases / "
            "iterations.cases) or loosen the constraint (downselect.radius_m, or mode = \"gaussian\")"
        )
    mean = x.mean(axis=0)
    D = x - mean
    return Update(mean, (D.T @ D) / n, n)


def should_stop(valid_fraction: float, iteration: int, *, threshold: float, max_iterations: int) -> bool:
    """Stop rule: valid fraction >= threshold, or the iteration budget is spent."""
    return valid_fraction >= threshold or iteration + 1 >= max_iterations


# --- draws (carried by the tasks) ----------------------------------------------------------------


@dataclass(frozen=True)
class InstarDraw:
    """Cases from N(mean, cov) over the constrained part, the extras from their own laws."""

    gauss: Gaussian
    extras: tuple[ExtraParameter, ...]

    @property
    def nominal(self) -> np.ndarray:
        return self.gauss.mean

    def draw(self, seed: int, iteration: int, cases) -> CaseDraws:
        return draw_cases(self.gauss, self.extras, seed, iteration, cases)

    def case_terms(self, draws: CaseDraws, distance: np.ndarray) -> dict:
        return {}

    def valid(self, score) -> np.ndarray:
        return score.valid


@dataclass(frozen=True, eq=False)
class SmcDraw:
    """Cases from an smc generation's proposal (its variates first in each case's stream, the
    extras' uniforms after them), with each case's weight terms: log pi, log q and, once
    scored, log L (uniform: 0 inside the generation's tolerance, -inf outside; gaussian:
    -d^2 / (2 sigma^2), untempered)."""

    proposal: object  # engine.smc.proposals.Proposal
    prior: object  # engine.smc.proposals.MvNormal
    extras: tuple[ExtraParameter, ...]
    mode: str
    epsilon: float  # the generation's tolerance [m] (uniform), NaN (gaussian)
    sigma_m: float
    valid_within_m: float  # R (uniform); 4.5 sigma = 1.5 R (gaussian: weights below 4e-5 of the peak beyond)

    @property
    def nominal(self) -> np.ndarray:
        fitted = getattr(self.proposal, "fitted", self.proposal)
        return np.asarray(getattr(fitted, "mean", self.prior.mean), dtype=float)

    def draw(self, seed: int, iteration: int, cases) -> CaseDraws:
        from instar_dask.engine.smc.proposals import draw_variates

        cases = np.asarray(cases, dtype=np.int64)
        p = self.prior.dim
        slots = extra_slots(self.extras)
        n_u = max(slots, default=-1) + 1
        v = np.empty((cases.size, p + 2))
        u = np.empty((cases.size, n_u))
        for i, c in enumerate(cases):
            rng = case_rng(seed, iteration, int(c))
            v[i] = draw_variates(rng, p)
            u[i] = rng.random(n_u)  # after the proposal's variates: adding extras changes nothing above
        theta = self.proposal.sample(v)
        cols = [theta] + [e.ppf(u[:, s])[:, None] for s, e in zip(slots, self.extras, strict=True)]
        return CaseDraws(cases, np.hstack(cols), np.zeros(cases.size))

    def case_terms(self, draws: CaseDraws, distance: np.ndarray) -> dict:
        theta = draws.params[:, : self.prior.dim]
        d = np.asarray(distance, dtype=float)
        if self.mode == "uniform":
            alive = np.isfinite(d) & (d <= self.epsilon)
            log_lik = np.where(alive, 0.0, -np.inf)
        else:
            alive = np.isfinite(d)
            log_lik = np.where(alive, -0.5 * np.square(np.where(alive, d, 0.0) / self.sigma_m), -np.inf)
        return {"log_prior": self.prior.logpdf(theta), "log_proposal": self.proposal.logpdf(theta),
                "log_likelihood": log_lik}

    def valid(self, score) -> np.ndarray:
        """Kept (profiles stored): within ``valid_within_m`` of the site; the weights carry the rest."""
        return np.isfinite(score.distance_m) & (score.distance_m <= self.valid_within_m)


@dataclass
class Iteration:
    """One iteration to run: its index, case count and draw."""

    index: int
    n_cases: int
    draw: InstarDraw | SmcDraw


# --- the policies ---------------------------------------------------------------------------------


class InstarRounds:
    """The dissertation's update (eq. 4.24-4.25) and stop rule."""

    name = "instar"

    def __init__(self, plan):
        self.plan = plan
        it = plan.lc.config.iterations
        self.threshold, self.max_iterations = it.stop_valid_fraction, it.max_iterations
        self.first_cases, self.cases = it.first_cases, it.cases
        self.extras = plan.problem.prior.extras
        self.draws = [InstarDraw(plan.problem.prior.gaussian, self.extras)]
        self.stopped = False

    def replay(self, store, rows) -> None:
        for row in rows:
            row |= self.record(store, row)

    def next(self) -> Iteration | None:
        if self.stopped:
            return None
        k = len(self.draws) - 1
        return Iteration(k, self.first_cases if k == 0 else self.cases, self.draws[k])

    def record(self, store, row) -> dict:
        """Iteration ``row['iteration']`` is stored: the stop rule, or the next dispersion."""
        k = row["iteration"]
        if should_stop(row["valid_fraction"], k, threshold=self.threshold, max_iterations=self.max_iterations):
            self.stopped = True
            return {}
        c = store.read_cases(k, ["params", "valid"])
        upd = instar_update(c["params"][c["valid"] == 1][:, : self.plan.layout.n_constrained])
        self.draws.append(InstarDraw(Gaussian(upd.mean, upd.cov, self.draws[0].gauss.names), self.extras))
        return {}

    def draw_of(self, k: int) -> InstarDraw:
        return self.draws[k]

    def weights_of(self, store, k: int):
        """Iteration k's statistics are unweighted over its valid cases."""
        return None


@dataclass
class SmcRounds:
    """The weighted posterior policy (engine.smc.SmcPolicy) behind the rounds interface."""

    plan: object
    name: str = "smc"
    policy: object = field(init=False)
    draws: list = field(init=False, default_factory=list)
    pending: object = field(init=False, default=None)

    def __post_init__(self):
        from instar_dask.engine.smc import SmcPolicy

        g = self.plan.problem.prior.gaussian
        self.policy = SmcPolicy(g.mean, g.cov, smc_config(self.plan))
        self.pending = self.policy.first_generation()

    def _draw(self, gen) -> SmcDraw:
        c = self.policy.config
        within = c.radius_m if c.mode == "uniform" else 1.5 * c.radius_m
        return SmcDraw(gen.proposal, self.policy.prior, self.plan.problem.prior.extras, c.mode, gen.epsilon,
                       c.sigma_m, within)

    def replay(self, store, rows) -> None:
        for row in rows:
            row |= self.record(store, row)

    def next(self) -> Iteration | None:
        from instar_dask.engine.smc import Generation

        if not isinstance(self.pending, Generation):
            return None
        return Iteration(self.pending.index, self.pending.n_cases, self.draw_of(self.pending.index))

    def record(self, store, row) -> dict:
        """Weigh the stored generation and fit the next proposal (on the client, in case order);
        returns the generation's diagnostics for its manifest row."""
        k = row["iteration"]
        self.draw_of(k)
        c = store.read_cases(k, ["params", "distance", "landing_residual"])
        theta = c["params"][:, : self.plan.layout.n_constrained]
        self.pending = self.policy.update(theta, c["distance"], c["landing_residual"])
        d = self.policy.diagnostics[k]
        uniform = self.policy.config.mode == "uniform"
        return {"policy": "smc", "ess": d.ess, "tolerance_m": d.epsilon if uniform else None,
                "beta": d.beta, "alive": d.alive, "final_level": d.final,
                "log_sum_weights": d.log_sum_weights, "proposal": d.proposal, "notes": list(d.notes)}

    def draw_of(self, k: int) -> SmcDraw:
        """Generation k's draw (the pending one's once the policy has fitted it)."""
        if k == len(self.draws):
            from instar_dask.engine.smc import Generation

            if not (isinstance(self.pending, Generation) and self.pending.index == k):
                raise IndexError(f"smc generation {k} has not been fitted (the policy is at {self.pending})")
            self.draws.append(self._draw(self.pending))
        return self.draws[k]

    def weights_of(self, store, k: int) -> np.ndarray:
        """Importance weights (n_case,) of generation k's cases for the posterior at the final
        level, pi L / q_k with L the constraint's own likelihood (1{d <= R}, or the Gaussian),
        normalised; zero outside the kept cases (whose profiles are not stored)."""
        from instar_dask.engine.smc import log_weight

        c = store.read_cases(k, ["valid", "distance", "log_prior", "log_proposal"])
        cfg = self.policy.config
        d = c["distance"]
        ok = (c["valid"] == 1) & np.isfinite(d)
        if cfg.mode == "uniform":
            ok &= d <= cfg.radius_m
            log_lik = np.where(ok, 0.0, -np.inf)
        else:
            log_lik = np.where(ok, -0.5 * np.square(np.where(ok, d, 0.0) / cfg.sigma_m), -np.inf)
        lw = log_weight(c["log_prior"], c["log_proposal"], log_lik)
        if not np.isfinite(lw).any():
            return np.zeros(d.size)
        w = np.exp(lw - lw[np.isfinite(lw)].max())
        return w / w.sum()

    def posterior(self):
        """The pooled final-level weighted sample (engine.smc.Posterior)."""
        return self.policy.posterior()


def smc_config(plan):
    """The engine.smc.SmcConfig of a plan: the constraint's mode and radius (and its noise
    term's per-axis variance), the [smc] settings."""
    from instar_dask.engine.smc import SmcConfig

    s, con = plan.lc.config.smc, plan.problem.constraint
    return SmcConfig(mode=con.mode, radius_m=con.radius_m, target_ess=s.target_ess, quantile=s.quantile,
                     ess_fraction=s.ess_fraction, proposal=s.proposal, defensive=s.defensive, nu=s.nu,
                     inflation=s.inflation or None, first_cases=s.first_cases, cases=s.cases, max_cases=s.max_cases,
                     max_generations=s.max_generations, max_total_cases=s.max_total_cases,
                     model_noise_var_m2=float(np.trace(con.noise_cov_m2)) / 3.0 if con.has_noise else 0.0)


def make_rounds(plan, store, rows):
    """The config's policy, replayed over the stored iterations ``rows``."""
    cfg = plan.lc.config
    if cfg.downselect.policy == "smc":
        rounds = SmcRounds(plan)
    else:
        rounds = InstarRounds(plan)
    rounds.replay(store, rows)
    return rounds
