"""The FM toy scenario shared by the ``refinement``, ``discrimination`` and ``coverage`` benchmarks.

A square-lattice FM (registry backend ``analytic`` / ``fm_square``) along (H,H,0) is measured with the
registry driver ``simulated_tas`` (``kinematics = "none"``, simple motors, Poisson noise) on a fixed-Q toy
observation (Lorentzian, no resolution).  :class:`FMScenario` holds one seeded run: the driver, the cut and
its candidate grid, the inference engine over the benchmark's candidate models, the dataset and a trace.
:func:`run_policies` is the benchmarks' loop over policies x seeds.

The benchmark protocol object supplies the physical settings (``truth``, ``amplitude``, ``background``,
``temperature``, ``linewidth``, ``rate``, ``count_time``, ``budget`` and the window ``h_min``, ``h_max``,
``e_min``, ``e_max``, ``n_h``, ``n_e``); the benchmark supplies what differs: the policy's stream index, the
motors and start, and the candidate models.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np


class FMScenario:
    """One seeded run of the FM toy: instrument, candidates, engine, dataset and trace."""

    def __init__(self, proto, seed: int, registry, *, stream: int, run_id: str, motors,
                 start: tuple[float, float, float, float], models: Callable[[Any], list], inference,
                 log: Callable[[str, dict], None] | None = None, engine_options: dict | None = None,
                 planner_nuisance: dict[str, float] | None = None):
        """``models(obs) -> [CandidateModel, ...]`` builds the candidates on the scenario's observation
        model; ``inference`` is an :class:`tasai.config.InferenceConfig`; ``motors`` a ``MotorConfig``;
        ``engine_options`` are keyword options of :class:`tasai.inference.InferenceEngine` (e.g. ``explore``).
        ``planner_nuisance`` (amplitude, background, linewidth, temperature) are the values of the *planner's*
        observation model (its fixed values, and the defaults of fitted amplitude / background); None = the
        protocol's, i.e. the truth's own (the set-up before issue 29).  The instrument always simulates the
        protocol's (the truth's)."""
        from tasai.config import InstrumentConfig, NoiseConfig, ObservationConfig, TruthConfig, WindowConfig
        from tasai.inference import InferenceEngine
        from tasai.physics.observation import ObservationModel
        from tasai.planning.policy import Dataset
        from tasai.run.streams import RunStreams
        from tasai.physics.window import Cut, grid_candidates

        self.proto = proto
        self.reg = registry
        # independent streams of the run seed (tasai.run.streams): the driver counts with the seed's noise child
        # (shared by every policy: the same noise for each row), the policy and the engine get their own
        # children, one per policy ``stream``
        streams = RunStreams(seed)
        self.rng = streams.planner_rng(stream)
        self.engine_rng = streams.inference_rng(stream)
        # the truth's observation (the simulated instrument's), and the planner's (its own nuisance values)
        self.obs_cfg = ObservationConfig(amplitude=proto.amplitude, background=proto.background,
                                         temperature=proto.temperature, linewidth=proto.linewidth,
                                         lineshape="lorentzian", resolution="none")
        self.planner_nuisance = dict(planner_nuisance) if planner_nuisance is not None else None
        self.planner_obs_cfg = self.obs_cfg if planner_nuisance is None else self.obs_cfg.model_copy(
            update={k: float(planner_nuisance[k]) for k in ("amplitude", "background", "temperature", "linewidth")})
        self.window = WindowConfig(origin=(0, 0, 0), direction=(1, 1, 0), h_min=proto.h_min, h_max=proto.h_max,
                                   e_min=proto.e_min, e_max=proto.e_max, n_h=proto.n_h, n_e=proto.n_e)
        self.noise = NoiseConfig(kind="poisson", counts_per_unit=proto.rate, systematic=0.0)
        icfg = InstrumentConfig(kinematics="none", motors=motors, noise=self.noise, start=start,
                                truth=TruthConfig(backend="analytic", model="fm_square", params=dict(proto.truth)))
        self.driver = registry.get("instrument", "simulated_tas").factory(
            icfg, observation=self.obs_cfg, seed=seed, registry=registry, window=self.window)
        self.cut = Cut.from_config(self.window)
        self.cands = grid_candidates(self.cut, proto.n_h, proto.n_e, self.driver.model)
        self.fwd = registry.create("backend", "analytic", "fm_square")
        self.obs = ObservationModel(self.fwd, self.planner_obs_cfg)
        self.models = list(models(self.obs))
        self.events: list[tuple[str, dict]] = []
        self.engine = InferenceEngine(self.models, inference, self.engine_rng,
                                      log=log if log is not None else (lambda t, d: self.events.append((t, d))),
                                      **(engine_options or {}))
        self.data = Dataset.empty()
        self.state = None
        self.trace: list[dict[str, Any]] = []
        self.run_id = run_id
        self._seq = 0
        #: count time per planned candidate index when a policy chose it (adaptive count time), else the
        #: protocol's ``count_time``
        self.count_times: dict[int, float] = {}

    # ------------------------------------------------------------------------------------------ loop

    def request(self, hkl, E: float, t: float, phase: str, policy: str):
        """Measure at (hkl, E) for ``t`` s (sequence numbers count every request, so noise is reproducible)."""
        from tasai.messages import MeasurementRequest, Provenance
        req = MeasurementRequest(id=f"{self.run_id}-{self._seq}", seq=self._seq, run_id=self.run_id,
                                 h=float(hkl[0]), k=float(hkl[1]), l=float(hkl[2]), E=float(E), count_time=t,
                                 provenance=Provenance(phase=phase, policy=policy))
        self._seq += 1
        return self.driver.measure(req)

    def measure(self, i: int, phase: str, policy: str, boundary: bool = True):
        """Measure candidate ``i`` for its planned count time (the protocol's unless a policy chose one), add it to the data and update the fits;
        returns the measurement (the caller appends its own trace row)."""
        c = self.cands
        t = self.count_times.pop(int(i), self.proto.count_time)
        m = self.request(c.hkl[i], c.E[i], t, phase, policy)
        self.data.append(float(c.H[i]), (m.h, m.k, m.l), m.E, m.intensity, m.sigma, m.count_time, phase,
                         counts=m.counts, exposure=m.exposure)
        self.state = self.engine.update(self.data, np.zeros(len(self.data)), batch_boundary=boundary)
        return m

    def nearest(self, H: float, E: float) -> int:
        """The candidate nearest to (H, E) in grid-step units."""
        c = self.cands
        p = self.proto
        dh = (p.h_max - p.h_min) / max(p.n_h - 1, 1)
        de = (p.e_max - p.e_min) / max(p.n_e - 1, 1)
        return int(np.argmin(((c.H - H) / dh) ** 2 + ((c.E - E) / de) ** 2))

    def ctx(self):
        from tasai.instrument import Position
        from tasai.planning.policy import LoopContext
        p = self.driver.position()
        return LoopContext(cut=self.cut, data=self.data, instrument=self.driver.model,
                           position=Position(p.h, p.k, p.l, p.E), rng=self.rng, candidates=self.cands,
                           count_time=self.proto.count_time, batch=len(self.data),
                           budget_left=self.proto.budget - len(self.data), inference=self.state,
                           options={"noise": self.noise})


def physics_chooser(sc: FMScenario, policy, sequencer):
    """``choose(n) -> [candidate index]``: score the candidates with a refinement ``policy`` (the ``tasai``
    rows use the registry's ``info_rate``) and plan ``n`` points with ``sequencer``."""
    def choose(n=1):
        ctx = sc.ctx()
        pool = policy.score(ctx, sc.cands)
        idx = [int(i) for i in sequencer.plan(ctx, pool, n)]
        if pool.count_time is not None:  # the policy's count time per point (adaptive count time)
            ct = np.broadcast_to(np.asarray(pool.count_time, float).reshape(-1), (len(sc.cands),))
            sc.count_times.update({i: float(ct[i]) for i in idx})
        return idx
    return choose


def run_policies(policies: list[str], seeds: list[int], progress, run_policy) -> tuple[list[dict], dict[str, str]]:
    """``run_policy(name, seed, stream)`` for every policy (stream = its index) and seed; a policy whose
    run returns a string is skipped with that reason.  Returns (runs, skipped)."""
    runs, skipped = [], {}
    for k, name in enumerate(policies):
        for seed in seeds:
            progress(f"{name} seed {seed}")
            r = run_policy(name, seed, k)
            if isinstance(r, str):
                skipped[name] = r
                break
            runs.append(r)
    return runs, skipped


def noise_config(proto):
    from tasai.config import NoiseConfig
    return NoiseConfig(kind="poisson", counts_per_unit=proto.rate, systematic=0.0)
