"""The two-point lookahead of the ``map_idw`` policy (issue 20 item 3: the blind hybrid stalled at a map error
of ~0.22 because one-point map gains are myopic on a sharp ridge)."""
from __future__ import annotations

import numpy as np
import pytest

from tasai.bench.blind import Protocol, make_world
from tasai.instrument import Position
from tasai.plugins import default_registry
from tasai.planning.policy import Dataset, LoopContext
from tasai.planning.scoring import BlindScorer


class _KnownMap:
    """An inference state whose one model predicts a given map exactly (the planner's fitted model)."""

    def __init__(self, fn):
        self.fn, self.posterior, self.leader = fn, {"m": 1.0}, "m"

    def ranking(self):
        return ["m"]

    def predict(self, name, hkl, E, sig=None):
        return self.fn(np.asarray(hkl, float)[:, 0], np.asarray(E, float))


def _plan(lookahead_nodes: int, n_points: int = 50) -> float:
    """Plan ``n_points`` mapping points in batches of 5 after a 5 x 5 grid on the single-branch map, the map
    standing in for the fitted model and measured without noise; the blind scorer's error at the end."""
    reg = default_registry()
    p = Protocol(n_h=51, n_e=51)
    w = make_world("single_branch", p)
    scorer = BlindScorer(w.truth, w.scenario.h_range, w.scenario.e_range, n=30)
    pol = reg.create("refinement", "map_idw", lookahead_nodes=lookahead_nodes)
    seq = reg.create("sequencer", "greedy")
    data = Dataset.empty()
    c = w.candidates
    for H in np.linspace(0.0, 0.5, 5):
        for E in np.linspace(0.0, 40.0, 5):
            i = int(np.argmin((c.H - H) ** 2 + ((c.E - E) / 80.0) ** 2))
            data.append(c.H[i], c.hkl[i], c.E[i], float(w.truth(c.H[i:i + 1], c.E[i:i + 1])[0]), 0.01, 60.0, "grid")
    state = _KnownMap(w.truth)
    pos = Position(0.0, 0.0, 0.0, 5.0)
    rng = np.random.default_rng(0)
    while len(data) < 25 + n_points:
        ctx = LoopContext(cut=w.cut, data=data, instrument=w.instrument, position=pos, rng=rng, candidates=c,
                          count_time=60.0, inference=state, budget_left=25 + n_points - len(data))
        pool = pol.score(ctx, c)
        for i in seq.plan(ctx, pool, 5):
            pc = pool.candidates
            data.append(pc.H[i], pc.hkl[i], pc.E[i], float(w.truth(pc.H[i:i + 1], pc.E[i:i + 1])[0]), 0.01, 60.0,
                        "mapping")
            pos = Position(*pc.hkl[i], pc.E[i])
    return scorer(np.asarray(data.H), np.asarray(data.E), np.asarray(data.I))


def test_two_point_lookahead_beats_one_point_gains_on_a_ridge():
    """With the exact map as the model, one-point greedy gains stall on the single-branch ridge; valuing a
    point near the worst-mapped nodes as the first of a pair maps it markedly better with the same points."""
    one = _plan(0)
    two = _plan(12)
    assert two < 0.9 * one, (two, one)


def test_lookahead_options_are_validated():
    reg = default_registry()
    with pytest.raises(Exception, match="lookahead_nodes"):
        reg.create("refinement", "map_idw", lookahead_nodes=-1)
