"""``tasai bench blind``: blind reconstruction (paper Table 1, Figs 2-4, Table S1; notes sections 3.6 and 4.1).

Each method measures a scenario ``budget`` times (one point per suggestion, the same action space for
every method: the reachable 101 x 101 candidate grid over the scenario window) and the reconstruction
error of :mod:`tasai.planning.scoring` is checked after every ``check_every`` measurements and at the end.

Truth and noise
---------------
* The five analytic scenarios use the ``analytic`` backend models ``blind_*`` through
  :class:`tasai.physics.observation.ObservationModel` (Lorentzian A gamma / pi / (x^2 + gamma^2) + background,
  no resolution broadening, as the paper's analytic columns).  They are fixed-Q toys with no real lattice:
  the cut is Q = (H, 0, 0) and the instrument model is :class:`tasai.physics.tas.TASModel` with
  ``kinematics = "none"`` (every point reachable, sigma_E = 0, simple motor model).
* Counting noise: Poisson with 6000 counts per unit intensity (100 counts/s per unit, 60 s), the
  reference value: counts ~ Poisson(6000 I), I_obs = counts / 6000, sigma = sqrt(max(counts, 1)) / 6000,
  no systematic floor.  Measurements are simulated directly from the observation model (not through the
  ``simulated_tas`` driver: the driver adds nothing for kinematics-free toys but a request round trip).
* The PySpinW rows use the ``pyspinw`` backend presets ``blind_pyspinw_single`` (J1 = 2.5 meV) and
  ``blind_pyspinw_gapped`` (J1 = 3.5, easy-axis D = 0.3; the reference's SpinW anisotropy diag(0, 0, 0.3)
  read as a 0.3 meV easy-axis term in the preset's -D (n.S)^2 convention), S = 1 AFM chain, with Gaussian
  Cooper-Nathans *projected* broadening from :class:`tasai.physics.tas.TASModel` (Ef = 14.7 meV, PG(002), 30'
  mosaics, 40-40-40-40' / 120' collimation) and real fixed-Ef kinematics.  Decisions: the resolution and
  the kinematics use the *same* 3 x 3 x 6 A lattice as the spectrum (the reference evaluated the
  resolution on 4 x 4 x 10 A, a different sample); the cut is Q = (1 + H, 0, 0), H in [0, 0.5], E in
  [1, 20] meV, because on (H, 0, 0) with H <= 0.5 (|Q| <= 1.05 1/A) almost the whole window is
  kinematically inaccessible, and below 1 meV the Goldstone intensity at (1.5, 0, 0) dominates the score.  The reference's PySpinW window and intensity scale are not recorded, so these
  rows are not comparable number-for-number with Table 1.

Methods
-------
``METHODS`` maps a name to ``fn(scenario, seed, rng, budget, *, noise_rng) -> list[(H, E, I, sigma)]`` (a
:class:`Trace`, a list that also carries the per-suggestion planner times).  grid, random and
enhanced Log-GP are the discovery plugins of this package.  Each run derives two independent generators
from the seed's SeedSequence (:class:`tasai.run.streams.RunStreams`): ``rng`` (its ``planner`` child) for the
method, ``noise_rng`` (its ``noise`` child) for the counting noise - a method never shares, sees or can
replay the noise generator.

``physics`` and ``hybrid`` run the real controller (:func:`tasai.run.controller.run_experiment`) with the
benchmark's world behind the instrument interface (:class:`WorldDriver`: the same truth, the same noise
from the same ``noise_rng``; the config holds no truth), in batches of ``controller_batch`` (5) with 60 s counts:

* candidates (``candidates = "family"``, the default since issue 29): every class of :data:`FAMILY` (the
  PySpinW rows: :data:`PYSPINW_FAMILY`) with equal priors, the posterior selects; every parameter (incl.
  amplitude and background) free over the broad bounds of :data:`CANDIDATE_PRIORS`, the same for every
  scenario, fits started from the prior means and random draws - never the truth.  ``"truth_absent"``
  removes the true class and every class that contains it exactly (:data:`CONTAINS`: two_branches with
  A2 = 0 is the single branch), so no candidate can represent the truth (column ``hybrid_truth_absent``).
  ``"own"`` (the default before issue 29, column ``hybrid_own``) gives only the scenario's class: the physics
  columns then know the Hamiltonian class, its evidence ratio is at the cap from the start (the reference's
  TAS-AI column instead fitted one fixed square-lattice FM model, with a different dispersion, to every
  scenario);
* the hand-back (``hybrid_hand_back``, on): when no candidate fits - every model's Poisson deviance per dof
  at least 3 x its expected value under counting noise and above its 2-sd range
  (:func:`tasai.run.controller.no_candidate_fits`) - the run log says so (warning ``no_candidate_fits``) and
  the batches go back to enhanced Log-GP (phase ``discovery``) until a candidate fits again; the rows record
  ``handed_back_at`` (measurement counts) and ``handed_back_at_end``;
* ``physics``: ``physics_seeds`` (8) uninformed space-filling Halton seed points (snapped to the candidate
  grid), discovery off (``grid_points = max_points = 0``), then info_rate + greedy to the budget;
* ``hybrid``: the full loop - enhanced Log-GP coarse grid and active discovery, the automatic handoff
  (background frozen at the discovery estimate), then info_rate + greedy, and - once the fitted model is
  decisive, fits (reduced chi^2 <= 3) and predicts its map to an expected error of 2 % - the ``mapping``
  phase to the budget (:mod:`tasai.planning.mapping`, policy ``map_idw`` with the scorer's interpolation settings:
  the fitted map decides *where* to count, the score is still computed from the raw data; map_idw values a
  point near the worst-mapped nodes also as the first of a pair - one-point map gains are myopic on a sharp
  ridge, and with them the hybrid's map stalled at an error of about 0.22).
  ``hybrid_mapping = false`` keeps info_rate + greedy to the budget (the previous hybrid column).

On the PySpinW rows the candidate is the scenario's PySpinW preset (S = 1 AFM chain) with J1 (and D), the
amplitude and the background free over the same broad bounds, seen through the same Cooper-Nathans
instrument model and kinematics as the truth (``controller_pyspinw = false`` skips these slow rows).

They are scored by the same scorer from their raw measurements (``final_error``).  ``model_error`` is an
extra: the same error formula with the leader's fitted model map in place of the IDW estimate.
"""
from __future__ import annotations

import inspect
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.errors import MissingDependencyError, RequestRefused
from tasai.instrument import Position, StatefulDriver
from tasai.messages import Measurement, MeasurementRequest
from tasai.run.streams import RunStreams
from tasai.planning.scoring import BlindScorer
from tasai.bench import BenchOutput

NAME = "blind"

COUNTS_PER_UNIT = 6000.0


@dataclass(frozen=True)
class Scenario:
    name: str
    model: str                       # analytic backend model
    params: dict
    amplitude: float
    background: float
    h_range: tuple[float, float]
    e_range: tuple[float, float]


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("single_branch", "blind_single_branch", {"J": 5.0, "D": 0.1, "gamma": 0.5}, 1.0, 0.01, (0.0, 0.5), (0.0, 40.0)),
    Scenario("two_branches", "blind_two_branches", {"J1": 5.0, "J2": 3.0, "D": 0.1, "A2": 0.5, "gamma": 0.5}, 1.0, 0.01,
             (0.0, 0.5), (0.0, 40.0)),
    Scenario("weak_signal", "blind_weak_signal", {"J": 5.0, "gamma": 0.5}, 0.1, 0.05, (0.0, 0.5), (0.0, 40.0)),
    Scenario("sharp_feature", "blind_sharp_feature", {"J": 5.0, "gamma": 0.1}, 1.0, 0.01, (0.0, 0.5), (0.0, 40.0)),
    Scenario("gap_mode", "blind_gap_mode", {"J": 5.0, "Delta": 2.0, "gamma": 0.5}, 1.0, 0.01, (0.0, 0.5), (0.0, 30.0)),
)}


@dataclass(frozen=True)
class SpinWScenario:
    """A PySpinW truth on the real Cooper-Nathans instrument (lattice of the spectrum, real kinematics)."""
    name: str
    preset: str
    params: dict
    origin: tuple[float, float, float]
    h_range: tuple[float, float]
    e_range: tuple[float, float]
    amplitude: float = 1.0
    background: float = 0.01


#: Q = (1 + H, 0, 0), H in [0, 0.5] (|Q| = 2.09-3.14 1/A on the 3 A lattice: every point of the window is
#: reachable with Ef = 14.7 meV up to E = 20 meV; on the reference's (H, 0, 0) with H in [0, 0.5] almost the
#: whole window would be kinematically inaccessible).  E starts at 1 meV, a practical thermal-TAS inelastic
#: limit: from E = 0 the resolution-broadened Goldstone intensity at the magnetic zone centre (1.5, 0, 0)
#: would give one reference point 85 % of the truth's sum of squares, and the score would measure little else)
SPINW_SCENARIOS: dict[str, SpinWScenario] = {s.name: s for s in (
    SpinWScenario("pyspinw_single", "blind_pyspinw_single", {"J1": 2.5}, (1.0, 0.0, 0.0), (0.0, 0.5), (1.0, 20.0)),
    SpinWScenario("pyspinw_gapped", "blind_pyspinw_gapped", {"J1": 3.5, "D": 0.3}, (1.0, 0.0, 0.0), (0.0, 0.5),
                  (1.0, 20.0)),
)}
PYSPINW_SCENARIOS = tuple(SPINW_SCENARIOS)


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    budget: int = Field(default=300, ge=5, le=5000, description="measurements per run")
    threshold: float = Field(default=0.20, gt=0, description="success when the error falls below this")
    check_every: int = Field(default=5, ge=1, description="error checked every this many measurements")
    scenarios: list[str] = Field(default_factory=lambda: list(SCENARIOS) + list(PYSPINW_SCENARIOS))
    methods: list[str] = Field(default_factory=lambda: ["grid", "random", "enhanced_loggp", "physics", "hybrid"])
    n_h: int = Field(default=101, ge=2, le=1000, description="candidate grid along H")
    n_e: int = Field(default=101, ge=2, le=1000, description="candidate grid along E")
    batch_size: int = Field(default=1, ge=1, le=50, description="points per suggestion, the same for all methods")
    reference_n: int = Field(default=30, ge=2, le=500, description="reference grid n x n of the scorer")
    loggp_options: dict[str, Any] = Field(default_factory=dict, description="options of enhanced_loggp")
    # physics-only and hybrid (the controller)
    controller_batch: int = Field(default=5, ge=1, le=50, description="controller batch size (physics, hybrid)")
    physics_seeds: int = Field(default=8, ge=0, le=100, description="physics-only: uninformed Halton seed points")
    candidates: Literal["own", "family", "truth_absent"] = Field(
        default="family", description="candidates of the physics / hybrid columns: every class of the family "
        "with equal priors (FAMILY; PYSPINW_FAMILY on the PySpinW rows), the family without the classes that can "
        "represent the truth, or the scenario's own class only (before issue 29 the default; it starts the "
        "hybrid at the evidence cap)")
    hybrid_hand_back: bool = Field(default=True, description="hybrid: discovery.hand_back - when no candidate "
                                   "fits (deviance per dof well above what the counting noise allows), the "
                                   "batches go back to enhanced Log-GP")
    controller_mcmc: bool = Field(default=False, description="inference.mcmc of the controller runs")
    controller_pyspinw: bool = Field(default=True, description="run physics / hybrid on the PySpinW rows too "
                                     "(PySpinW candidates; about 1-2 min per run at N = 300)")
    physics_set: list[str] = Field(default_factory=list, description="dotted overrides of the physics-only config")
    hybrid_set: list[str] = Field(default_factory=list, description="dotted overrides of the hybrid config")
    hybrid_mapping: bool = Field(default=True, description="the hybrid ends with the mapping phase (map_idw with "
                                 "the scorer's interpolation settings) once its model is ready; false = without")
    truth_resolution: Literal["projected", "linearised", "sampled"] = Field(
        default="projected", description="PySpinW rows: how the world's instrument resolves the truth (the planner "
        "keeps the projected width): 'projected' as published, 'sampled' = the full 4-D convolution (the "
        "misspecified row); the analytic rows have no spectrometer (kinematics = 'none'), so no resolution matrix")
    truth_order: tuple[int, int, int] = Field(
        default=(5, 5, 1), description="truth_resolution = 'sampled': Gauss-Hermite nodes along Qx, Qy, Qz (the "
        "PySpinW spectra do not disperse along c, so one node in Qz loses nothing; PySpinW costs ~0.2 ms per Q)")


# paper Table 1 (success, median measurements-to-threshold, *mean* final error) and Table S1 (ms)
_T1 = {
    "single_branch": {"grid": ("5/5", 140, 0.079), "random": ("5/5", 15, 0.122), "enhanced_loggp": ("5/5", 20, 0.433),
                      "physics": ("5/5", 85, 0.160)},
    "two_branches": {"grid": ("5/5", 160, 0.087), "random": ("5/5", 35, 0.122), "enhanced_loggp": ("5/5", 20, 0.343),
                     "physics": ("5/5", 150, 0.137)},
    "weak_signal": {"grid": ("5/5", 5, 0.034), "random": ("5/5", 5, 0.042), "enhanced_loggp": ("5/5", 5, 0.234),
                    "physics": ("5/5", 5, 0.074)},
    "sharp_feature": {"grid": ("5/5", 35, 0.122), "random": ("5/5", 5, 0.152), "enhanced_loggp": ("5/5", 15, 0.271),
                      "physics": ("5/5", 80, 0.173)},
    "gap_mode": {"grid": ("5/5", 105, 0.075), "random": ("5/5", 15, 0.076), "enhanced_loggp": ("4/5", 22, 0.303),
                 "physics": ("1/5", 70, 0.200)},
    "pyspinw_single": {"grid": ("0/5", None, 0.430), "random": ("0/5", None, 0.571), "enhanced_loggp": ("0/5", None, 0.449),
                       "physics": ("0/5", None, 0.885)},
    "pyspinw_gapped": {"grid": ("0/5", None, 0.639), "random": ("0/5", None, 0.562), "enhanced_loggp": ("0/5", None, 0.490),
                       "physics": ("0/5", None, 0.913)},
}
_S1 = {"analytic": {"grid": 0.00028, "random": 0.00959, "enhanced_loggp": 847.8, "physics": 15.98},
       "pyspinw": {"grid": 0.00081, "random": 0.01658, "enhanced_loggp": 965.9, "physics": 16.03}}

PAPER: dict[str, dict[str, Any]] = {}
for _sc, _rows in _T1.items():
    for _m, (_succ, _mtt, _err) in _rows.items():
        _fam = "pyspinw" if _sc.startswith("pyspinw") else "analytic"
        PAPER[f"{_sc}/{_m}"] = {"success": _succ, "measurements_to_threshold": _mtt, "final_error": _err,
                                "ms_per_suggestion": _S1[_fam][_m]}


# ---------------------------------------------------------------------------------------------- the world
class Trace(list):
    """The (H, E, I, sigma) measurements of one run, with the planner time of each suggestion (ms)."""

    def __init__(self, *a):
        super().__init__(*a)
        self.suggest_ms: list[float] = []


@dataclass
class World:
    """One scenario: truth, candidates, instrument model and the noisy measurement."""
    scenario: Scenario
    protocol: Protocol
    truth: Callable[[np.ndarray, np.ndarray], np.ndarray]
    cut: Any
    candidates: Any
    instrument: Any
    notes: list[str] = field(default_factory=list)

    def measure(self, H: float, E: float, rng: np.random.Generator) -> tuple[float, float]:
        lam = max(float(self.truth(np.array([H]), np.array([E]))[0]), 0.0) * COUNTS_PER_UNIT
        counts = float(rng.poisson(lam))
        return counts / COUNTS_PER_UNIT, float(np.sqrt(max(counts, 1.0))) / COUNTS_PER_UNIT


_REGISTRY = None


def _registry():
    global _REGISTRY
    if _REGISTRY is None:
        from tasai.plugins import default_registry
        _REGISTRY = default_registry()
    return _REGISTRY


def make_world(name: str, protocol: Protocol) -> World:
    from tasai.config import InstrumentConfig, ObservationConfig
    from tasai.physics.observation import ObservationModel
    from tasai.physics.tas import TASModel
    from tasai.physics.window import Cut, grid_candidates

    if name in SPINW_SCENARIOS:
        return _spinw_world(SPINW_SCENARIOS[name], protocol)
    sc = SCENARIOS[name]
    model = _registry().create("backend", "analytic", sc.model)
    obs = ObservationModel(model, ObservationConfig(amplitude=sc.amplitude, background=sc.background,
                                                    resolution="none", lineshape="lorentzian"))
    cut = Cut(np.zeros(3), np.array([1.0, 0.0, 0.0]), sc.h_range, sc.e_range)
    params = dict(sc.params)

    def truth(H, E):
        return obs.intensity(params, cut.hkl(H), np.asarray(E, float))

    inst = TASModel(InstrumentConfig(kinematics="none", start=(0.0, 0.0, 0.0, 5.0)), cut_direction=cut.direction)
    cands = grid_candidates(cut, protocol.n_h, protocol.n_e, inst)
    return World(sc, protocol, truth, cut, cands, inst)


def _spinw_world(sc: SpinWScenario, protocol: Protocol) -> World:
    from tasai.config import InstrumentConfig, ObservationConfig
    from tasai.errors import MissingDependencyError
    from tasai.physics.observation import ObservationModel
    from tasai.physics.tas import TASModel
    from tasai.physics.window import Cut, grid_candidates

    try:
        model = _registry().create("backend", "pyspinw", sc.preset)
    except MissingDependencyError:
        raise
    cut = Cut(np.asarray(sc.origin, float), np.array([1.0, 0.0, 0.0]), sc.h_range, sc.e_range)
    # the reference benchmark's spectrometer: Ef 14.7 meV, PG(002), 30' mosaics, 40-40-40-40' horizontal and
    # 120' vertical collimation; the lattice is the spectrum's (3 x 3 x 6 A), not the reference's 4 x 4 x 10
    inst = TASModel(InstrumentConfig(lattice=(3.0, 3.0, 6.0, 90.0, 90.0, 90.0), hcol=(40.0, 40.0, 40.0, 40.0),
                                     start=(sc.origin[0], 0.0, 0.0, 5.0)), cut_direction=cut.direction)
    obs = ObservationModel(model, ObservationConfig(amplitude=sc.amplitude, background=sc.background,
                                                    resolution=protocol.truth_resolution, lineshape="gaussian",
                                                    resolution_order=protocol.truth_order),
                           instrument=inst)
    params = dict(sc.params)
    memo: dict = {}          # the truth at points already asked (the scorer's grid at every check): computed once

    def truth(H, E):
        hkl = cut.hkl(H)
        E = np.asarray(E, float).reshape(-1)
        key = (hkl.tobytes(), E.tobytes())
        if key in memo:
            return memo[key].copy()
        sig = inst.sigma_e(hkl, E)
        if np.any(~np.isfinite(sig)):
            bad = int(np.flatnonzero(~np.isfinite(sig))[0])
            raise ValueError(f"{sc.name}: point H={float(np.asarray(H).reshape(-1)[bad])}, E={E[bad]} is not reachable")
        out = obs.intensity(params, hkl, E, sig)
        if len(memo) < 4096:
            memo[key] = out.copy()
        return out

    cands = grid_candidates(cut, protocol.n_h, protocol.n_e, inst)
    return World(sc, protocol, truth, cut, cands, inst)


def run_policy(world: World, policy, seed: int, rng: np.random.Generator, budget: int, batch: int,
               noise_rng: np.random.Generator) -> Trace:
    """Drive a discovery policy (its generator ``rng``): suggest, measure (noise from ``noise_rng``), append,
    until ``budget`` points."""
    from tasai.instrument import Position
    from tasai.planning.policy import Dataset, LoopContext

    data = Dataset.empty()
    pos = Position(0.0, 0.0, 0.0, 5.0)
    trace = Trace()
    while len(data) < budget:
        ctx = LoopContext(cut=world.cut, data=data, instrument=world.instrument, position=pos, rng=rng,
                          candidates=world.candidates, count_time=60.0, batch=len(trace.suggest_ms),
                          budget_left=budget - len(data))
        t0 = time.perf_counter()
        props = policy.suggest(ctx, min(batch, budget - len(data)))
        trace.suggest_ms.append(1e3 * (time.perf_counter() - t0))
        if not props:
            break
        for p in props:
            I, s = world.measure(p.H, p.E, noise_rng)
            data.append(p.H, p.hkl, p.E, I, s, 60.0, p.phase)
            trace.append((p.H, p.E, I, s))
            pos = Position(*p.hkl, p.E)
    return trace


def _plugin_method(name: str, options_fn: Callable[[Scenario, int], dict]):
    def method(scenario: str, seed: int, rng: np.random.Generator, budget: int, *, noise_rng: np.random.Generator,
               world: World | None = None, batch: int = 1) -> Trace:
        world = world or make_world(scenario, Protocol())
        policy = _registry().create("discovery", name, **options_fn(world.scenario, budget, world.protocol))
        return run_policy(world, policy, seed, rng, budget, batch, noise_rng)
    method.__name__ = f"method_{name}"
    return method


# --------------------------------------------------------------------------- physics-only and hybrid columns
#: broad priors of the candidate parameters, the same for every scenario (chemical-scale guesses, never the
#: truth: the truths are J = 5 (J1 = 5, J2 = 3), D = 0.1, Delta = 2, gamma = 0.5 / 0.1, A2 = 0.5, amplitude
#: 1 / 0.1, background 0.01 / 0.05).  Fits start from the prior means and from draws over the bounds.
CANDIDATE_PRIORS: dict[str, dict[str, float]] = {
    "J": {"min": 0.5, "max": 15.0, "prior_mean": 3.0, "prior_sigma": 4.0},
    "J1": {"min": 0.5, "max": 15.0, "prior_mean": 3.0, "prior_sigma": 4.0},
    "J2": {"min": 0.5, "max": 15.0, "prior_mean": 2.0, "prior_sigma": 4.0},
    "D": {"min": 0.0, "max": 5.0, "prior_mean": 0.5, "prior_sigma": 2.0},
    "Delta": {"min": 0.0, "max": 10.0, "prior_mean": 1.0, "prior_sigma": 4.0},
    "A2": {"min": 0.0, "max": 3.0, "prior_mean": 1.0, "prior_sigma": 1.0},
    "gamma": {"min": 0.02, "max": 5.0, "prior_mean": 1.0, "prior_sigma": 2.0},
    "amplitude": {"min": 0.001, "max": 20.0, "prior_mean": 0.5, "prior_sigma": 5.0},
    "background": {"min": 0.0, "max": 1.0, "prior_mean": 0.1, "prior_sigma": 0.5},
}
#: the distinct Hamiltonian classes of the analytic scenarios (weak_signal and sharp_feature are the
#: single-branch class with D = 0, which its bounds include)
FAMILY = ("blind_single_branch", "blind_two_branches", "blind_gap_mode")
#: the PySpinW rows' family: the two S = 1 AFM chain presets (the gapped one with D = 0 is the single one)
PYSPINW_FAMILY = ("blind_pyspinw_single", "blind_pyspinw_gapped")
#: each truth model's class in its family
TRUE_CLASS = {"blind_weak_signal": "blind_single_branch", "blind_sharp_feature": "blind_single_branch"}
#: classes that contain another one exactly (two_branches with A2 = 0 is the single branch; the gapped chain
#: with D = 0 is the single chain; both within the bounds of :data:`CANDIDATE_PRIORS`): ``truth_absent``
#: removes the true class *and* every class that contains it, else the truth would still be representable
CONTAINS = {"blind_single_branch": ("blind_two_branches",), "blind_pyspinw_single": ("blind_pyspinw_gapped",)}


def candidate_names(scenario, which: str) -> tuple[str, list[str]]:
    """(backend, class names) of the candidates ``which`` = ``own`` (the scenario's class only), ``family``
    (every class of the family, equal priors) or ``truth_absent`` (the family without every class that can
    represent the truth: its own class and the classes containing it, :data:`CONTAINS`)."""
    if isinstance(scenario, SpinWScenario):
        backend, fam, own = "pyspinw", list(PYSPINW_FAMILY), scenario.preset
    else:
        backend, fam, own = "analytic", list(FAMILY), scenario.model
    if which == "own":
        return backend, [own]
    if which == "family":
        return backend, fam
    if which == "truth_absent":
        true = TRUE_CLASS.get(own, own)
        drop = {true, *CONTAINS.get(true, ())}
        return backend, [n for n in fam if n not in drop]
    raise ValueError(f"candidates: unknown choice {which!r} (own, family, truth_absent)")


def halton(n: int, skip: int = 1) -> np.ndarray:
    """The first ``n`` points (after ``skip``) of the 2-D Halton sequence (bases 2 and 3) in [0, 1)^2."""
    out = np.empty((n, 2))
    for j, base in enumerate((2, 3)):
        for i in range(n):
            k, f, x = i + skip, 1.0, 0.0
            while k > 0:
                f /= base
                x += f * (k % base)
                k //= base
            out[i, j] = x
    return out


def seed_points(world: World, n: int) -> list[tuple[float, float]]:
    """``n`` uninformed space-filling (H, E) seed points over the window (Halton, no knowledge of the truth),
    each snapped to the nearest reachable candidate."""
    if n <= 0:
        return []
    u = halton(n)
    (h0, h1), (e0, e1) = world.scenario.h_range, world.scenario.e_range
    c = world.candidates
    out: list[tuple[float, float]] = []
    for a, b in u:
        H, E = h0 + a * (h1 - h0), e0 + b * (e1 - e0)
        d2 = ((c.H - H) / max(h1 - h0, 1e-12)) ** 2 + ((c.E - E) / (e1 - e0)) ** 2
        i = int(np.argmin(d2))
        out.append((float(c.H[i]), float(c.E[i])))
    return list(dict.fromkeys(out))


def candidate_models(world: World, which: str) -> list[dict[str, Any]]:
    """Candidate model tables (:func:`candidate_names`): ``own`` = the scenario's Hamiltonian class only,
    ``family`` = every class of the family (:data:`FAMILY`, :data:`PYSPINW_FAMILY`) with equal priors,
    ``truth_absent`` = the family without the classes that can represent the truth; every parameter unknown,
    free over the broad :data:`CANDIDATE_PRIORS`."""
    backend, names = candidate_names(world.scenario, which)
    if not names:
        raise ValueError(f"{world.scenario.name}: no candidate class left for candidates = {which!r}")
    out = []
    for name in names:
        fm = _registry().create("backend", backend, name)
        params = {k: dict(CANDIDATE_PRIORS[k]) for k in (*fm.param_names, "amplitude", "background")}
        out.append({"name": name.removeprefix("blind_"), "backend": backend, "model": name, "prior": 1.0,
                    "params": params, "frozen_after_discovery": ["background"]})
    return out


def controller_config(world: World, method: str, seed: int, budget: int, protocol: Protocol,
                      candidates: str | None = None):
    """The experiment config of a physics-only or hybrid run on ``world`` (no truth in it: the instrument is
    the benchmark's :class:`WorldDriver`); ``candidates`` overrides ``protocol.candidates``."""
    from tasai.config import apply_overrides, validate_config
    sc = world.scenario
    raw: dict[str, Any] = {
        "run": {"name": f"blind-{sc.name}-{method}", "seed": seed, "budget": budget,
                "batch_size": protocol.controller_batch, "count_time": 60.0},
        "window": {"origin": [float(x) for x in world.cut.origin], "direction": [1.0, 0.0, 0.0],
                   "h_min": sc.h_range[0], "h_max": sc.h_range[1], "e_min": sc.e_range[0], "e_max": sc.e_range[1],
                   "n_h": protocol.n_h, "n_e": protocol.n_e},
        "observation": {"resolution": "none", "lineshape": "lorentzian"},
        # the planner's noise model = the benchmark's: Poisson, 100 counts/s per unit x 60 s = 6000 per unit
        "instrument": {"kinematics": "none", "start": [0.0, 0.0, 0.0, 5.0],
                       "noise": {"kind": "poisson", "counts_per_unit": COUNTS_PER_UNIT / 60.0, "systematic": 0.0}},
        "models": candidate_models(world, candidates or protocol.candidates),
        "refinement": {"policy": "info_rate"},
        "sequencer": {"name": "greedy"},
        "inference": {"mcmc": protocol.controller_mcmc},
    }
    if isinstance(sc, SpinWScenario):  # real kinematics and Cooper-Nathans broadening (the world's TASModel)
        raw["observation"] = {"resolution": "instrument", "lineshape": "gaussian"}
        raw["instrument"].update({"kinematics": "tas", "lattice": [3.0, 3.0, 6.0, 90.0, 90.0, 90.0],
                                  "hcol": [40.0, 40.0, 40.0, 40.0], "start": [sc.origin[0], 0.0, 0.0, 5.0]})
    if method == "physics":
        raw["discovery"] = {"grid_points": 0, "max_points": 0}
        raw["seeds"] = [list(p) for p in seed_points(world, protocol.physics_seeds)]
        raw = apply_overrides(raw, protocol.physics_set)
    elif method == "hybrid":
        raw["discovery"] = {"policy": "enhanced_loggp", "handoff": "auto", "options": dict(protocol.loggp_options),
                            "hand_back": protocol.hybrid_hand_back}
        if protocol.hybrid_mapping:
            raw["mapping"] = {"policy": "map_idw", "options": {"n_ref": protocol.reference_n}}
        raw = apply_overrides(raw, protocol.hybrid_set)
    else:
        raise ValueError(f"unknown controller method {method!r}")
    return validate_config(raw), raw


class WorldDriver(StatefulDriver):
    """The benchmark's world behind the controller's instrument interface: the same truth and the same
    noise (:meth:`World.measure`, from the run's ``noise_rng``) as every other column; the virtual clock uses the
    scenario instrument's motor model.  It also records when each request arrived and returned, so the
    planner's time per batch can be told from the (instantaneous) simulated counting."""
    name = "blind_world"

    def __init__(self, world: World, rng: np.random.Generator):
        self.world, self.rng = world, rng
        self.model = world.instrument
        self._pos = Position(*(float(x) for x in world.cut.origin), 5.0)
        self._clock = 0.0
        self._done: dict[str, Measurement] = {}
        self.stamps: list[tuple[int, float, float]] = []   # (batch, arrived, returned) perf_counter seconds

    def measure(self, request: MeasurementRequest) -> Measurement:
        t_in = time.perf_counter()
        req = request
        if req.id in self._done:
            return self._done[req.id]
        if req.count_time is None or abs(req.count_time - 60.0) > 1e-9:
            raise RequestRefused(f"blind benchmark counts 60 s per point (got count_time={req.count_time})", req.id)
        hkl = np.array([[req.h, req.k, req.l]], float)
        H = float(self.world.cut.H_of(hkl)[0])
        (h0, h1), (e0, e1) = self.world.scenario.h_range, self.world.scenario.e_range
        if not (h0 - 1e-9 <= H <= h1 + 1e-9 and e0 - 1e-9 <= req.E <= e1 + 1e-9):
            raise RequestRefused(f"H={H:.4g}, E={req.E:.4g} outside the scenario window", req.id)
        if not self.model.reachable(hkl, np.array([req.E])).ok[0]:
            raise RequestRefused("point not reachable", req.id)
        move = float(self.model.move_time(self._pos, hkl, np.array([req.E]))[0])
        I, s = self.world.measure(H, float(req.E), self.rng)
        start = self._clock
        self._clock = start + move + 60.0
        self._pos = Position(req.h, req.k, req.l, float(req.E))
        m = Measurement(request_id=req.id, seq=req.seq, run_id=req.run_id, h=req.h, k=req.k, l=req.l, E=req.E,
                        counts=float(round(I * COUNTS_PER_UNIT)), count_time=60.0, intensity=I, sigma=s,
                        exposure=COUNTS_PER_UNIT,
                        move_time=move, started_at=start, finished_at=self._clock, instrument=self.name,
                        provenance=req.provenance)
        self._done[req.id] = m
        self.stamps.append((req.provenance.batch, t_in, time.perf_counter()))
        return m

    def planner_ms(self) -> list[float]:
        """Planner time of each batch after the first (ms): the gaps between a request's return and the next
        request's arrival, summed per batch (inference update + scoring + sequencing).  The first batch's
        gap would include building the controller, so it is left out."""
        out: dict[int, float] = {}
        for (b0, _, r0), (b1, a1, _) in zip(self.stamps, self.stamps[1:]):
            out[b1] = out.get(b1, 0.0) + 1e3 * (a1 - r0)
        return [v for k, v in sorted(out.items()) if k != (self.stamps[0][0] if self.stamps else None)]


def model_error(world: World, cfg, summary: dict[str, Any], protocol: Protocol) -> float | None:
    """The scorer's error formula with the leader's *fitted model map* in place of the inverse-distance
    estimate from the raw data: err = sum |I_fit - I| I / sum I^2 on the same reference grid.  An extra metric
    (the physics columns reconstruct the map through their model); ``final_error`` is the common one."""
    from tasai.inference import build_candidates
    from tasai.planning.scoring import reference_grid
    lead = summary.get("leader")
    if lead is None:
        return None
    cand = next(c for c in build_candidates(cfg, _registry()) if c.name == lead)
    p = dict(cand.fixed)
    p.update(summary.get("frozen") or {})
    p.update({k: v["value"] for k, v in summary["models"][lead]["params"].items()})
    Hr, Er = reference_grid(world.scenario.h_range, world.scenario.e_range, protocol.reference_n)
    hkl = world.cut.hkl(Hr)
    sig = world.instrument.sigma_e(hkl, Er) if cand.obs.obs.resolution != "none" else None
    est = np.maximum(np.asarray(cand.obs.intensity(p, hkl, Er, sig), float).reshape(-1), 0.0)
    tru = np.maximum(np.asarray(world.truth(Hr, Er), float).reshape(-1), 0.0)
    return float(np.sum(np.abs(est - tru) * tru) / (np.sum(tru * tru) + 1e-12))


def _controller_method(method: str, candidates: str | None = None):
    """A physics / hybrid column; ``candidates`` fixes the candidate set (else ``protocol.candidates``)."""
    def fn(scenario: str, seed: int, rng: np.random.Generator, budget: int, *, noise_rng: np.random.Generator,
           world: World | None = None, protocol: Protocol | None = None) -> Trace:
        # the controller derives its planner and inference streams from the same run seed (tasai.run.streams);
        # ``rng`` (that seed's planner child) is not needed here
        from tasai.run.controller import run_experiment
        protocol = protocol or Protocol()
        world = world or make_world(scenario, protocol)
        cfg, _ = controller_config(world, method, seed, budget, protocol, candidates)
        drv = WorldDriver(world, noise_rng)
        res = run_experiment(cfg, instrument=drv)
        trace = Trace()
        for m in res.measurements:
            H = float(world.cut.H_of(np.array([[m.h, m.k, m.l]]))[0])
            trace.append((H, float(m.E), float(m.intensity), float(m.sigma)))
        trace.suggest_ms = drv.planner_ms()
        trace.summary = res.summary
        trace.model_error = model_error(world, cfg, res.summary, protocol)
        return trace
    fn.__name__ = f"method_{method}" + (f"_{candidates}" if candidates else "")

    def unsupported(sc, protocol):
        if sc in SPINW_SCENARIOS and not protocol.controller_pyspinw:
            return "skipped: controller_pyspinw = false (the PySpinW candidates cost about 1-2 min per run)"
        scen = SPINW_SCENARIOS.get(sc) or SCENARIOS.get(sc)
        if scen is not None and not candidate_names(scen, candidates or protocol.candidates)[1]:
            return (f"skipped: no class of the family is left once every class that can represent {sc}'s truth "
                    "is removed")
        return None
    fn.unsupported = unsupported
    return fn

#: method name -> fn(scenario, seed, rng, budget, *, noise_rng) -> Trace of (H, E, I, sigma)
METHODS: dict[str, Callable[..., Trace]] = {
    # grid sized to the budget: round(sqrt(N))^2 nodes (17 x 17 = 289 at N = 300, as the reference)
    "grid": _plugin_method("grid", lambda sc, budget, p: {"n_points": budget}),
    "random": _plugin_method("random", lambda sc, budget, p: {}),
    "enhanced_loggp": _plugin_method("enhanced_loggp", lambda sc, budget, p: dict(p.loggp_options)),
    # not in the paper's Table 1; an ablation (--set methods='["loggp"]'): the same GP without safeguards
    "loggp": _plugin_method("loggp", lambda sc, budget, p: {}),
}
#: methods that cannot run here, with the reason (a plugin may register them with :func:`register_method`)
UNAVAILABLE: dict[str, str] = {}


def register_method(name: str, fn: Callable[..., Trace]) -> None:
    """Add a method ``fn(scenario, seed, rng, budget, *, noise_rng, world=..., batch=..., protocol=...)``:
    ``rng`` is the method's generator, ``noise_rng`` the separate counting-noise generator it must measure
    with (required: a method that takes no ``noise_rng`` is refused); the other keyword arguments are passed
    when ``fn`` accepts them.  ``fn.unsupported(scenario, protocol)``, if present, returns the
    "skipped: ..." reason for scenarios it cannot run, else None."""
    if "noise_rng" not in inspect.signature(fn).parameters:
        raise TypeError(f"blind method {name!r}: fn must take the keyword noise_rng (the counting-noise generator, "
                        "separate from the method's rng)")
    METHODS[name] = fn
    UNAVAILABLE.pop(name, None)


# the controller's columns (paper Table 1 "TAS-AI (physics)" and the hybrid as an extra column)
register_method("physics", _controller_method("physics"))
register_method("hybrid", _controller_method("hybrid"))
# the hybrid with a fixed candidate set, whatever ``candidates`` says: the true class removed (with every class
# containing it), and the scenario's own class only (the old default, a labelled variant)
register_method("hybrid_truth_absent", _controller_method("hybrid", "truth_absent"))
register_method("hybrid_own", _controller_method("hybrid", "own"))


def score_trace(world: World, trace: Trace, protocol: Protocol) -> dict[str, Any]:
    scorer = BlindScorer(world.truth, world.scenario.h_range, world.scenario.e_range, n=protocol.reference_n)
    a = np.asarray([t[:3] for t in trace], float).reshape(-1, 3)
    n = len(a)
    checks = list(range(protocol.check_every, n + 1, protocol.check_every))
    if n and (not checks or checks[-1] != n):
        checks.append(n)
    errs = [(k, scorer(a[:k, 0], a[:k, 1], a[:k, 2])) for k in checks]
    mtt = next((k for k, e in errs if e < protocol.threshold), None)
    ms = trace.suggest_ms
    return {"success": mtt is not None, "measurements_to_threshold": mtt,
            "final_error": errs[-1][1] if errs else None,
            "ms_per_suggestion": float(np.mean(ms)) if ms else None,
            "ms_per_suggestion_median": float(np.median(ms)) if ms else None,
            "n_measurements": n, "errors": [[k, round(e, 6)] for k, e in errs]}


def run(protocol: Protocol, seeds: list[int], progress) -> BenchOutput:
    runs: list[dict] = []
    skipped: dict[str, str] = {}
    notes = [
        "analytic rows: analytic backend blind_* models, no resolution broadening, kinematics='none' (fixed-Q toys, "
        f"Q = (H,0,0)), candidates {protocol.n_h}x{protocol.n_e} over the window, batch {protocol.batch_size} for every method",
        "scorer: 30x30 reference grid, IDW k=8 p=2 d^2=dH^2+dE^2/100; success = error < threshold at a check "
        f"(every {protocol.check_every} measurements and at the end)",
        "paper final_error is the mean over seeds; tasai's column is the median [IQR]",
        "pyspinw rows: pyspinw presets (J1=2.5; J1=3.5, D=0.3 easy axis), Gaussian Cooper-Nathans projected "
        "broadening from the 3x3x6 A lattice of the spectrum, 40-40-40-40' collimation, real fixed-Ef kinematics, "
        "cut Q=(1+H,0,0), H in [0,0.5], E in [1,20] meV (the reference's window and normalisation are not "
        "recorded; these rows are not comparable number-for-number)",
        f"physics / hybrid: tasai.run.controller.run_experiment on the same truth and noise (WorldDriver), batches of "
        f"{protocol.controller_batch}, 60 s counts, candidates '{protocol.candidates}' (broad priors, never the "
        f"truth), info_rate + greedy; physics = {protocol.physics_seeds} uninformed Halton seed points then "
        "physics (discovery off); hybrid = enhanced_loggp grid + active discovery, automatic handoff, then "
        "physics" + ("; then, once the fitted model is decisive, fits and predicts its map to 2 %, the mapping "
                     "phase (map_idw: points where an IDW interpolation of the raw data best reproduces the "
                     "fitted map, with the scorer's k, power, metric and grid; the fitted map only decides where "
                     "to count, the score is still the raw data's; two-point lookahead near the worst-mapped nodes)" if protocol.hybrid_mapping else
                     " to the budget (hybrid_mapping = false)") + "; ms_per_suggestion of these columns is the planner time per batch (inference update + "
        "scoring + sequencing); model_error = the same error formula with the leader's fitted map in place "
        "of the IDW estimate (extra, not in the paper)",
    ]
    for sc in protocol.scenarios:
        if sc not in SCENARIOS and sc not in SPINW_SCENARIOS:
            from tasai.errors import ConfigError
            raise ConfigError("bench.blind.scenarios", f"unknown scenario {sc!r}; choose from "
                                                       f"{list(SCENARIOS) + list(PYSPINW_SCENARIOS)}")
        try:
            world = make_world(sc, protocol)
        except MissingDependencyError as exc:
            for m in protocol.methods:
                skipped[f"{sc}/{m}"] = f"skipped: {exc}"
            continue
        for m in protocol.methods:
            why = getattr(METHODS.get(m), "unsupported", lambda _sc, _p: None)(sc, protocol)
            if why:
                skipped[f"{sc}/{m}"] = why
                continue
            if m not in METHODS:
                if m in UNAVAILABLE:
                    skipped[f"{sc}/{m}"] = f"skipped: {UNAVAILABLE[m]}"
                    continue
                from tasai.errors import ConfigError
                raise ConfigError("bench.blind.methods", f"unknown method {m!r}; choose from "
                                                         f"{list(METHODS) + list(UNAVAILABLE)}")
            for seed in seeds:
                streams = RunStreams(seed)
                rng, noise_rng = streams.planner_rng(), streams.rng("noise")
                t0 = time.perf_counter()
                fn = METHODS[m]
                kw = inspect.signature(fn).parameters
                extra = {k: v for k, v in (("world", world), ("batch", protocol.batch_size), ("protocol", protocol))
                         if k in kw}
                trace = fn(sc, seed, rng, protocol.budget, noise_rng=noise_rng, **extra)
                row = {"policy": f"{sc}/{m}", "scenario": sc, "method": m, "seed": seed}
                row.update(score_trace(world, trace, protocol))
                row["wall_s"] = round(time.perf_counter() - t0, 3)
                if getattr(trace, "model_error", None) is not None:
                    row["model_error"] = trace.model_error
                summ = getattr(trace, "summary", None)
                if summ is not None:  # controller runs: phases and the inference at the end
                    row["phase_counts"] = summ.get("phase_counts")
                    row["leader"] = summ.get("leader")
                    lead = (summ.get("models") or {}).get(summ.get("leader")) or {}
                    row["leader_params"] = {k: v["value"] for k, v in (lead.get("params") or {}).items()}
                    row["frozen"] = summ.get("frozen") or {}
                    if "hand_back" in summ:  # discovery.hand_back: when no candidate fitted, and whether at the end
                        hb = summ["hand_back"]
                        row["handed_back_at"] = [e["n_measurements"] for e in hb["events"]]
                        row["handed_back_at_end"] = hb["active_at_end"]
                runs.append(row)
                progress(f"{sc}/{m} seed {seed}: final error {row['final_error']:.3f}, to threshold "
                         f"{row['measurements_to_threshold']}, {row['ms_per_suggestion']:.2f} ms/suggestion, "
                         f"{time.perf_counter() - t0:.1f} s")
    return BenchOutput(runs=runs, noise_model="poisson: counts ~ Poisson(6000 I); I = counts/6000; sigma = "
                                              "sqrt(max(counts,1))/6000; no systematic floor",
                       metrics=["measurements_to_threshold", "final_error", "ms_per_suggestion", "model_error",
                                "wall_s"],
                       skipped=skipped, notes=notes)


def plot(doc: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scen = list(dict.fromkeys(r["scenario"] for r in doc["runs"]))
    fig, axes = plt.subplots(1, max(1, len(scen)), figsize=(4 * max(1, len(scen)), 3.2), squeeze=False)
    for ax, sc in zip(axes[0], scen):
        for m in dict.fromkeys(r["method"] for r in doc["runs"] if r["scenario"] == sc):
            rows = [r for r in doc["runs"] if r["scenario"] == sc and r["method"] == m]
            ks = np.array([k for k, _ in rows[0]["errors"]])
            E = np.array([[e for _, e in r["errors"]] for r in rows if len(r["errors"]) == len(ks)])
            med = np.median(E, axis=0)
            ax.plot(ks, med, label=m)
            ax.fill_between(ks, np.percentile(E, 25, axis=0), np.percentile(E, 75, axis=0), alpha=0.2)
        ax.axhline(doc["config"]["threshold"], color="k", lw=0.8, ls="--")
        ax.set_title(sc)
        ax.set_xlabel("measurements")
        ax.set_ylabel("reconstruction error")
        ax.set_ylim(0, 1.2)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
