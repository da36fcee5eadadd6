"""Independent random streams: no planner generator may equal (or replay) a noise generator.

Every generator made while a run executes is recorded at birth (its first raw draws, taken from a copy),
then classified by where it is used: the generator of every :class:`tasai.planning.policy.LoopContext` (what policies
and sequencers draw from) and of every inference engine is *planner-side*; the generator handed to
:func:`tasai.physics.noise.sample` (the simulated instrument) or to the blind benchmark's ``World.measure`` is
*noise*.  For the pilot and for each benchmark that draws noise (blind, refinement, discrimination,
coverage, ghost-optic, bilayer, trap - scheduling and mcts draw no noise), run on a tiny budget, no
planner generator may be a noise generator or start with the same draws as one, and no noise generator may
be the bare run seed's stream.
"""
from __future__ import annotations

import copy

import numpy as np
import pytest

from tasai.run.streams import CHILDREN, RunStreams

K = 4   # raw 64-bit draws compared per generator


def _draws(g: np.random.Generator) -> tuple[int, ...]:
    return tuple(int(x) for x in copy.deepcopy(g).bit_generator.random_raw(K))


class Streams:
    """Records generators at birth and classifies them by use."""

    def __init__(self, monkeypatch):
        import tasai.inference as inf
        import tasai.physics.noise as noise_mod
        import tasai.planning.policy as pol
        from tasai.bench import blind

        self.born: dict[int, tuple[np.random.Generator, tuple[int, ...]]] = {}
        self.planner: dict[int, tuple[str, np.random.Generator]] = {}
        self.noise: dict[int, tuple[str, np.random.Generator]] = {}
        real_rng = np.random.default_rng

        def default_rng(*a, **k):
            g = real_rng(*a, **k)
            self.born.setdefault(id(g), (g, _draws(g)))
            return g
        monkeypatch.setattr(np.random, "default_rng", default_rng)

        ctx_init = pol.LoopContext.__init__

        def loop_context(obj, *a, **k):
            ctx_init(obj, *a, **k)
            self._see(self.planner, "LoopContext.rng", obj.rng)
        monkeypatch.setattr(pol.LoopContext, "__init__", loop_context)

        eng_init = inf.InferenceEngine.__init__

        def engine(obj, models, cfg, rng, *a, **k):
            self._see(self.planner, "InferenceEngine rng", rng)
            eng_init(obj, models, cfg, rng, *a, **k)
        monkeypatch.setattr(inf.InferenceEngine, "__init__", engine)

        sample = noise_mod.sample

        def noisy(I, t, cfg, rng, *a, **k):
            self._see(self.noise, "noise.sample rng", rng)
            return sample(I, t, cfg, rng, *a, **k)
        monkeypatch.setattr(noise_mod, "sample", noisy)

        measure = blind.World.measure

        def world_measure(obj, H, E, rng):
            self._see(self.noise, "blind World.measure rng", rng)
            return measure(obj, H, E, rng)
        monkeypatch.setattr(blind.World, "measure", world_measure)

    def _see(self, table, where, g):
        if isinstance(g, np.random.Generator) and id(g) not in table:
            self.born.setdefault(id(g), (g, _draws(g)))     # made before recording began: its state when seen
            table[id(g)] = (where, g)

    def check(self, seeds=(0,)):
        assert self.planner, "no planner generator was seen: the run did not plan"
        assert self.noise, "no noise generator was seen: the run did not count"
        noise = {self.born[i][1]: where for i, (where, _) in self.noise.items()}
        shared = [where for i, (where, _) in self.planner.items() if i in self.noise]
        assert not shared, f"a planner generator is also the noise generator: {shared}"
        same = [(where, noise[self.born[i][1]]) for i, (where, _) in self.planner.items()
                if self.born[i][1] in noise]
        assert not same, f"planner generators start with a noise generator's draws: {same[:3]}"
        bare = {_draws(np.random.Generator(np.random.PCG64(s))) for s in seeds}
        assert not bare & set(noise), "a noise generator is the bare run seed's stream"


@pytest.fixture
def streams(monkeypatch):
    return Streams(monkeypatch)


def test_run_streams_are_spawned_children_that_collide_with_no_integer_seed():
    s = RunStreams(7)
    kids = {name: _draws(s.rng(name)) for name in CHILDREN}
    assert len(set(kids.values())) == len(CHILDREN)
    assert kids["noise"] == _draws(np.random.default_rng(np.random.SeedSequence(7).spawn(4)[0]))
    plain = {_draws(np.random.default_rng(k)) for k in ([7], [7, 0], [7, 1], [7, 2], [7, 3], [7, 0, 0], 0, 1, 2)}
    assert not plain & set(kids.values())
    # request seq's noise: the seq-th child of the noise child, random access, distinct per seq
    assert _draws(s.noise_rng(3)) == _draws(np.random.default_rng(s.seq("noise").spawn(4)[3]))
    per_req = {_draws(s.noise_rng(q)) for q in range(50)}
    assert len(per_req) == 50 and not per_req & {_draws(s.planner_rng()), _draws(s.inference_rng())}
    assert _draws(RunStreams(7).planner_rng(2, 5)) == _draws(s.planner_rng(2, 5)) != _draws(s.planner_rng(5, 2))
    with pytest.raises(ValueError):
        RunStreams(-1)
    with pytest.raises(ValueError):
        s.rng("nonsense")


def test_pilot_planner_and_noise_streams_are_independent(streams):
    from tasai.config import load_config
    from tasai.run.controller import run_experiment
    cfg, _ = load_config(None, ["run.budget=12", "discovery.grid_points=6", "discovery.max_points=8",
                                "discovery.min_active=1", "audit.auditor=\"max_disagreement\""])
    res = run_experiment(cfg)
    assert len(res.measurements) == 12
    streams.check()


BENCHES = {
    "ghost-optic": ["budget=9", "policies=[\"loggp\", \"max_disagreement\"]"],
    "bilayer": ["budget=8", "policies=[\"hybrid\", \"max_disagreement\"]", "bound=false", "ceiling_draws=0"],
    "trap": ["budget=6", "policies=[\"none\", \"max_disagreement_all\"]"],
    "refinement": ["budget=5", "policies=[\"tasai\", \"random\"]", "n_h=12", "n_e=30"],
    "discrimination": ["budget=8", "policies=[\"tasai\", \"random\", \"end_to_end\"]", "e2e_budget=12",
                       "e2e_grid_points=4", "n_h=12", "n_e=30"],
    "coverage": ["refinement.budget=5", "refinement.n_h=12", "refinement.n_e=30", "mcmc_steps=50",
                 "mcmc_walkers=8", "min_seeds=1"],
    "blind": ["budget=10", "scenarios=[\"single_branch\"]", "methods=[\"random\", \"enhanced_loggp\", \"physics\"]",
              "n_h=15", "n_e=15"],
    "pilot": ["budget=12", "variants=[\"non-llm\"]",
              "overrides=[\"discovery.grid_points=6\", \"discovery.max_points=8\", \"discovery.min_active=1\"]"],
}


@pytest.mark.parametrize("name", sorted(BENCHES))
def test_bench_planner_and_noise_streams_are_independent(name, streams):
    from tasai.bench import run_benchmark
    _, out, _ = run_benchmark(name, [1], BENCHES[name])
    assert out.runs
    streams.check(seeds=(1,))
