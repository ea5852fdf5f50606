"""What a reconstruction problem is, for the engine: a case layout, a prior, a constraint, and
a recipe from which each worker builds the simulator once.

A *case* is one parameter vector θ laid out by a :class:`CaseLayout` (named parts with names
and units: the initial state, the sensor errors, the atmosphere-only inputs, ...). The engine
knows a problem only through :class:`Problem`:

* ``layout`` and ``prior``: the Gaussian part of θ (the parts the redundant data can see, which
  the round policies update) and the extras (the other parts, drawn from their own laws in
  every iteration);
* ``constraint``: the redundant datum a case is scored against (a landing site, ...);
* ``recipe()``: a small picklable object a task carries (paths, digests, settings); on the
  worker, :func:`context` turns it into a :class:`Simulator` (the prepared sensor record and
  tables), built once per process and cached;
* ``describe()``: the resolved problem as JSON, stored in the run store so that the report and
  the analysis never re-derive it from the config.

Two implementations: :mod:`instar_dask.problems.msl` (strapdown navigation of an IMU record
with the atmosphere, the dissertation's MSL case) and :mod:`instar_dask.problems.linear` (an
exact linear-Gaussian problem whose posterior is known in closed form). A new vehicle is a new
module here with a ``Problem`` subclass, registered in :data:`KINDS`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from instar_dask.problems.constraints import LandingSite
from instar_dask.problems.sampling import ExtraParameter, Gaussian


@dataclass(frozen=True)
class Part:
    """A named slice of the case vector."""

    name: str  # e.g. "state", "imu_errors", "atmosphere"
    names: tuple[str, ...]  # one per parameter
    units: tuple[str, ...]
    constrained: bool = True  # the redundant data can see it: the round policies update it


@dataclass(frozen=True)
class CaseLayout:
    """The case vector's parts, in order: the constrained parts first (the Gaussian part the
    policies update), then the others."""

    parts: tuple[Part, ...]

    def __post_init__(self):
        flags = [p.constrained for p in self.parts]
        if flags != sorted(flags, reverse=True):
            raise ValueError("CaseLayout: the constrained parts must come first")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for p in self.parts for n in p.names)

    @property
    def units(self) -> tuple[str, ...]:
        return tuple(u for p in self.parts for u in p.units)

    @property
    def size(self) -> int:
        return len(self.names)

    @property
    def n_constrained(self) -> int:
        """Length of the leading Gaussian part (the parts the constraint can see)."""
        return sum(len(p.names) for p in self.parts if p.constrained)

    def slice(self, part: str) -> slice:
        """Columns of ``part`` in a case vector."""
        i = 0
        for p in self.parts:
            if p.name == part:
                return slice(i, i + len(p.names))
            i += len(p.names)
        raise KeyError(f"no part {part!r} in the case layout; parts: {[p.name for p in self.parts]}")

    def of(self, params: np.ndarray, part: str) -> np.ndarray:
        """The columns of ``part`` of case vectors (..., size)."""
        return np.asarray(params)[..., self.slice(part)]

    def has(self, part: str) -> bool:
        return any(p.name == part for p in self.parts)

    def to_dict(self) -> list[dict]:
        return [{"name": p.name, "names": list(p.names), "units": list(p.units), "constrained": p.constrained}
                for p in self.parts]

    @classmethod
    def from_dict(cls, parts: list[dict]) -> CaseLayout:
        return cls(tuple(Part(d["name"], tuple(d["names"]), tuple(d["units"]), d["constrained"]) for d in parts))


@dataclass(frozen=True)
class Prior:
    """The a-priori law of a case: Gaussian over the constrained parts, each extra from its own
    scipy.stats law (method.md §6)."""

    gaussian: Gaussian
    extras: tuple[ExtraParameter, ...] = ()


@dataclass(frozen=True)
class Simulated:
    """What a simulator returns for K cases (arrays indexed by case first)."""

    landing: np.ndarray  # (K, 3) the point the constraint scores, in the site's frame [m]
    outputs: dict  # name -> (K, ...) per-case results stored in the cases group (e.g. final_state)
    status: np.ndarray  # (K, n_status) int64 counts named by the simulator's status_names
    profiles: np.ndarray | None = None  # (K, n_time, n_quantity) at the output times, or None
    quantities: tuple[str, ...] = ()
    times: np.ndarray | None = None  # (n_time,) [s]


class Simulator(ABC):
    """The worker side of a problem: built once per process from its recipe."""

    #: per-case status counts; the engine maps them to one status code per case
    status_names: tuple[str, ...] = ()
    #: status code of each case: 0 ok, 1 non-finite (never valid), 2.. problem-specific
    status_meanings: tuple[str, ...] = ("ok", "non_finite")

    @abstractmethod
    def simulate(self, params: np.ndarray, *, profiles: bool, full: bool, kernel: str = "auto") -> Simulated:
        """Integrate cases (K, p): ``profiles`` at the output times (else the final state
        only), ``full`` with every reconstruction stage (e.g. the atmosphere); ``kernel``
        "reference" forces the one-case path (bit-identical)."""

    def status_code(self, status: np.ndarray) -> np.ndarray:
        """One code per case (``status_meanings``) from the status counts (K, n_status)."""
        return np.zeros(status.shape[0], dtype=np.int8)

    def profile_quantities(self, full: bool) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(names, units) of the stored profile quantities (empty: no profiles)."""
        return (), ()

    def output_times(self) -> np.ndarray:
        """(n_time,) times [s] of the stored profiles."""
        return np.zeros(0)

    def case_outputs(self) -> dict:
        """Per-case outputs the cases group stores: name -> (dims after ``case``, shape, dtype,
        attrs)."""
        return {}

    def coordinates(self) -> dict:
        """Coordinates the case outputs and profiles use (name -> values or (dim, values, attrs))."""
        return {}

    def per_case(self, seed: int, iteration: int, cases: np.ndarray) -> dict:
        """Per-case outputs that depend on the case's index, not on its simulation."""
        return {}


@lru_cache(maxsize=4)
def context(recipe) -> Simulator:
    """The simulator of a recipe, built once per worker process (recipes are hashable)."""
    return recipe.build()


@dataclass
class Problem(ABC):
    """A reconstruction problem (see the module docstring)."""

    kind = "abstract"
    layout: CaseLayout
    prior: Prior
    constraint: LandingSite
    inputs: dict[str, Path] = field(default_factory=dict)  # name -> file the problem reads
    digests: dict[str, str] = field(default_factory=dict)  # name -> digest of that file

    @abstractmethod
    def recipe(self):
        """The picklable, hashable recipe a task carries; ``recipe.build()`` -> Simulator."""

    def simulator(self) -> Simulator:
        return context(self.recipe())

    def describe(self) -> dict:
        """The resolved problem (JSON), stored in the run store's root attrs ``problem``."""
        return {"kind": self.kind, "layout": self.layout.to_dict(), "constraint": self.constraint.to_dict(),
                "inputs": {k: str(v) for k, v in self.inputs.items()}, "digests": dict(self.digests)}

    @classmethod
    def warm_up(cls, lc) -> None:
        """Call, on stand-in inputs of the real ones' types, every kernel a run of ``lc`` will
        call, so that numba compiles (or loads) them here and its cache serves the workers
        (engine.warmup). Nothing to compile: nothing to do."""
        return None

    def extra_attrs(self) -> dict:
        """Root attributes of the run store this problem adds (e.g. a real flight's UTC time base)."""
        return {}

    def time_doc(self) -> str:
        """The long name of the stored time coordinate."""
        return "seconds after t0"

    def truth_parameters(self) -> dict:
        """Parameter name -> true value, when the inputs know the truth (synthetic data)."""
        return {}

    def truth_comparison(self, summary_time, summary_altitude):
        """A Dataset comparing the summaries with the truth, or None."""
        return None

    def profile_conditioning(self, seed: int, iterations: np.ndarray, cases: np.ndarray, times: np.ndarray):
        """A function {q: (n, T)} -> {q: (n, T)} giving the profiles of the cases (iterations[i],
        cases[i]) at ``times`` as the posterior's (e.g. conditioned on each case's own noise draw),
        or None when the reconstructed profiles are the posterior's."""
        return None


def build_problem(lc, **paths: Path) -> Problem:
    """The problem a loaded config names (``[problem] kind``), with its inputs checked;
    ``paths``: ``<input>_path`` overrides of the inputs the problem reads (as a run store
    records them: MSL ``flight_path``, ``aerodb_path``; ballistic ``record_path``, ``facts_path``)."""
    return problem_class(lc.config.problem.kind).from_config(lc, **paths)


def problem_class(kind: str) -> type[Problem]:
    """The Problem subclass registered for ``kind`` in :data:`KINDS`."""
    import importlib

    from instar_dask.errors import ConfigError

    if kind not in KINDS:
        raise ConfigError(f"problem.kind: {kind!r} is not a known problem; choose one of {sorted(KINDS)}")
    module, cls = KINDS[kind]
    return getattr(importlib.import_module(module), cls)


#: problem kind -> (module, class)
KINDS = {"msl_strapdown": ("instar_dask.problems.msl", "MslStrapdown"),
         "linear": ("instar_dask.problems.linear", "LinearProblem"),
         "ballistic_axial": ("instar_dask.problems.ballistic", "BallisticAxial")}
