"""Interfaces of the planning plugins and the loop state they receive.

Data flows one way: the controller builds a :class:`LoopContext`, policies and sequencers *propose*
(they never talk to the instrument), auditors *decide* from an :class:`tasai.messages.AuditRequest`, the
controller turns proposals into :class:`tasai.messages.MeasurementRequest` s, the instrument measures,
and the run log records.  Every random choice uses ``ctx.rng`` (one ``numpy.random.Generator`` per run).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from tasai.instrument import InstrumentModel, Position
from tasai.messages import AuditDecision, AuditRequest
from tasai.physics.window import Candidates, Cut


@dataclass
class Dataset:
    """All measurements so far, as arrays (read-only for policies)."""
    H: np.ndarray
    hkl: np.ndarray
    E: np.ndarray
    I: np.ndarray
    sigma: np.ndarray
    count_time: np.ndarray
    phase: list[str]
    falsification: np.ndarray  # bool: flagged falsification probes
    #: raw detector counts and exposure (counts per unit of intensity: I = counts / exposure) per point; NaN
    #: where the data carry no counts (the likelihood is then Gaussian there, see tasai.inference.likelihood)
    counts: np.ndarray | None = None
    exposure: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.E)
        if self.counts is None:
            self.counts = np.full(n, np.nan)
        if self.exposure is None:
            self.exposure = np.full(n, np.nan)

    @classmethod
    def empty(cls) -> "Dataset":
        z = np.zeros(0)
        return cls(z, np.zeros((0, 3)), z, z, z, z, [], np.zeros(0, bool))

    def __len__(self) -> int:
        return len(self.E)

    def append(self, H, hkl, E, I, sigma, count_time, phase, falsification=False, counts=None,
               exposure=None) -> None:
        self.H = np.append(self.H, H)
        self.hkl = np.vstack([self.hkl, np.asarray(hkl, float).reshape(1, 3)])
        self.E = np.append(self.E, E)
        self.I = np.append(self.I, I)
        self.sigma = np.append(self.sigma, sigma)
        self.count_time = np.append(self.count_time, count_time)
        self.phase.append(phase)
        self.falsification = np.append(self.falsification, bool(falsification))
        self.counts = np.append(self.counts, np.nan if counts is None else float(counts))
        self.exposure = np.append(self.exposure, np.nan if exposure is None else float(exposure))


@dataclass
class Proposal:
    """A point a policy proposes.  ``score`` is policy-specific (higher is better)."""
    H: float
    E: float
    hkl: tuple[float, float, float]
    score: float = 0.0
    phase: str = "discovery"
    policy: str = ""
    count_time: float | None = None
    is_falsification_probe: bool = False
    menu_id: str | None = None
    auditor: str | None = None


@dataclass
class LoopContext:
    """What a policy or sequencer sees of the loop.  ``instrument`` is the planner's instrument model
    (kinematics, resolution, motors; a :class:`tasai.physics.tas.TASModel` holds no hidden truth); ``rng`` is the
    run's ``planner`` stream (:mod:`tasai.run.streams`), independent of the instrument's noise."""
    cut: Cut
    data: Dataset
    instrument: InstrumentModel    # never holds the simulated instrument's truth
    position: Position
    rng: np.random.Generator       # the planner stream, never a noise or inference stream
    candidates: Candidates
    count_time: float
    batch: int = 0
    budget_left: int = 0
    inference: Any = None          # tasai.inference.InferenceState during the physics phase
    planned: list[Proposal] = field(default_factory=list)  # already chosen for this batch (avoid repeats)
    options: dict[str, Any] = field(default_factory=dict)


class DiscoveryPolicy(ABC):
    """Model-agnostic: proposes from the data alone."""
    name: str = "discovery"

    @abstractmethod
    def suggest(self, ctx: LoopContext, n: int) -> list[Proposal]:
        """Up to ``n`` proposals (reachable candidates), best first."""

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


class RefinementPolicy(ABC):
    """Physics-informed: scores candidates with the live models (``ctx.inference``)."""
    name: str = "refinement"

    @abstractmethod
    def score(self, ctx: LoopContext, candidates: Candidates) -> "ScoredPool":
        """Score every candidate; the sequencer chooses and orders the batch from the pool."""


@dataclass
class ScoredPool:
    """Candidates with what a sequencer needs to value sets of them.

    ``info`` is the one-step expected information gain per candidate (nats); ``gain_fn(indices)``, when
    given, is the joint information of a *set* (diminishing returns), used by set-aware sequencers."""
    candidates: Candidates
    info: np.ndarray
    count_time: np.ndarray
    gamma: float = 0.7
    bonus: np.ndarray | None = None
    gain_fn: Callable[[Sequence[int]], float] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


class Sequencer(ABC):
    name: str = "sequencer"

    @abstractmethod
    def plan(self, ctx: LoopContext, pool: ScoredPool, n: int) -> list[int]:
        """Choose up to ``n`` indices into ``pool.candidates``, in execution order."""


class Auditor(ABC):
    name: str = "auditor"

    @abstractmethod
    def decide(self, request: AuditRequest) -> AuditDecision:
        """Choose the next mode and up to ``request.max_inject`` menu ids.  Never invent a point."""

    def check(self) -> list[str]:
        """Problems known before the run that will make decisions fall back (e.g. an LLM member without
        its key); the controller reports each as a ``warning`` event when the run starts.  Never blocks."""
        return []

    def close(self) -> None:
        pass


def auditor_problems(auditor: Any) -> list[str]:
    """``auditor.check()`` for any auditor object (a plugin's auditor need not subclass :class:`Auditor`)."""
    check = getattr(auditor, "check", None)
    return list(check()) if callable(check) else []

