"""The blind benchmark's controller columns (physics-only and hybrid) on tiny budgets."""
from __future__ import annotations

import json

import numpy as np
import pytest

from tasai.run.streams import RunStreams
from tasai.bench.blind import (CANDIDATE_PRIORS, METHODS, SCENARIOS, Protocol, controller_config, make_world,
                               score_trace, seed_points)

SMALL = dict(n_h=21, n_e=21)


def _run(method, scenario, seed, protocol):
    world = make_world(scenario, protocol)
    streams = RunStreams(seed)
    trace = METHODS[method](scenario, seed, streams.planner_rng(), protocol.budget, noise_rng=streams.rng("noise"),
                            world=world, protocol=protocol)
    return world, trace


def _on_grid(world, trace):
    c = world.candidates
    for H, E, _, _ in trace:
        assert np.min(np.abs(c.H - H) + np.abs(c.E - E)) < 1e-9, (H, E)


def test_configs_hold_no_truth():
    p = Protocol()
    for name, sc in SCENARIOS.items():
        world = make_world(name, Protocol(**SMALL))
        for method in ("physics", "hybrid"):
            cfg, raw = controller_config(world, method, 0, 300, p)
            assert "truth" not in raw and cfg.instrument.truth is None
            dump = json.dumps(raw)
            assert "truth" not in dump
            for m in cfg.models:
                assert m.backend == "analytic" and m.model.startswith("blind_")
                for k, pc in m.params.items():
                    assert not pc.fixed and (pc.min, pc.max) == (CANDIDATE_PRIORS[k]["min"], CANDIDATE_PRIORS[k]["max"])
                    truth = {**sc.params, "amplitude": sc.amplitude, "background": sc.background}.get(k)
                    if truth is not None:  # broad bounds around, never a start at, the truth
                        assert pc.prior_mean != truth and pc.min < truth < pc.max
                        assert pc.max - pc.min >= 2 * abs(truth)
        # physics seeds are the same space-filling set for every scenario (scaled to its window)
        s = np.array(seed_points(world, 8))
        assert len(s) == 8 and len(np.unique(s[:, 0])) >= 6


def test_example_config_is_the_bench_hybrid():
    from pathlib import Path
    from tasai.config import load_config
    cfg, _ = load_config(Path(__file__).parent.parent / "examples" / "blind_hybrid.toml")
    world = make_world("single_branch", Protocol())
    # the example is the scenario's own class (the bench's hybrid_own column; the headline gives the family)
    ref, _ = controller_config(world, "hybrid", 0, 300, Protocol(candidates="own"))
    assert [m.model_dump() for m in cfg.models] == [m.model_dump() for m in ref.models]
    for key in ("window", "observation", "discovery", "refinement", "sequencer", "inference", "run", "mapping"):
        assert getattr(cfg, key) == getattr(ref, key), key
    assert cfg.instrument.noise == ref.instrument.noise and cfg.instrument.kinematics == "none"
    sc = SCENARIOS["single_branch"]
    assert cfg.instrument.truth.model == sc.model
    assert cfg.instrument.truth.params == {**sc.params, "amplitude": sc.amplitude, "background": sc.background}


def _truth_summary(world, name):
    sc = world.scenario
    vals = {**sc.params, "amplitude": sc.amplitude, "background": sc.background}
    return {"leader": name, "frozen": {}, "models": {name: {"params": {k: {"value": v} for k, v in vals.items()}}}}


def test_model_error_is_zero_at_the_truth_and_not_elsewhere():
    from tasai.bench.blind import model_error
    p = Protocol(**SMALL)
    world = make_world("gap_mode", p)
    cfg, _ = controller_config(world, "physics", 0, 300, p)
    summ = _truth_summary(world, "gap_mode")
    assert model_error(world, cfg, summ, p) < 1e-12
    summ["models"]["gap_mode"]["params"]["J"]["value"] = 4.0
    assert model_error(world, cfg, summ, p) > 0.3


def test_physics_only_column_runs_through_the_controller():
    p = Protocol(budget=20, **SMALL)
    world, trace = _run("physics", "single_branch", 0, p)
    assert len(trace) == 20
    _on_grid(world, trace)
    assert trace.summary["phase_counts"] == {"seed": 8, "physics": 12}
    assert [tuple(t[:2]) for t in trace[:8]] == seed_points(world, 8)
    assert trace.summary["leader"] == "single_branch"
    # the counts are the benchmark's own noise stream: replaying it over the same points reproduces them
    rng = RunStreams(0).rng("noise")
    for H, E, I, s in trace:
        assert world.measure(H, E, rng) == (I, s)
    r = score_trace(world, trace, p)
    assert [k for k, _ in r["errors"]] == [5, 10, 15, 20] and 0 < r["final_error"] < 2
    assert trace.model_error is not None and np.isfinite(trace.model_error)
    assert len(trace.suggest_ms) >= 2 and all(ms >= 0 for ms in trace.suggest_ms)


def test_hybrid_column_discovers_then_hands_off():
    p = Protocol(budget=40, hybrid_set=["discovery.grid_points=10", "discovery.options.grid_points=10",
                                        "discovery.max_points=20"], candidates="own", **SMALL)
    world, trace = _run("hybrid", "single_branch", 1, p)
    assert len(trace) == 40
    _on_grid(world, trace)
    pc = trace.summary["phase_counts"]
    assert pc["grid"] == 10 and 5 <= pc.get("discovery", 0) <= 10
    # after the handoff: physics, then (the model decisive and precise) the mapping phase to the budget
    assert pc["physics"] >= 1 and pc["physics"] + pc.get("mapping", 0) == 40 - 10 - pc["discovery"]
    phases = [ph["phase"] for ph in trace.summary["phases"]]
    assert phases[-1] == "mapping" and phases.index("physics") < phases.index("mapping")
    assert "seed" not in pc
    assert set(trace.summary["frozen"]) == {"background"}
    # with 40 points on a bright branch the fitted exchange is close (truth J = 5, prior mean 3, bounds 0.5-15)
    J = trace.summary["models"]["single_branch"]["params"]["J"]["value"]
    assert abs(J - 5.0) < 0.25
    assert trace.model_error < 0.3


def test_harness_rows_and_skips():
    from tasai.bench import summarise
    from tasai.bench.blind import run
    p = Protocol(budget=15, scenarios=["weak_signal"], methods=["physics", "hybrid"], candidates="own", **SMALL)
    out = run(p, [0], lambda m: None)
    s = summarise(out)
    off = Protocol(controller_pyspinw=False)
    for m in ("physics", "hybrid"):   # the slow PySpinW rows of these columns can be skipped, with a reason
        assert METHODS[m].unsupported("pyspinw_single", off).startswith("skipped:")
        assert METHODS[m].unsupported("pyspinw_single", p) is None and METHODS[m].unsupported("weak_signal", off) is None
    rows = {r["method"]: r for r in out.runs}
    assert set(rows) == {"physics", "hybrid"}
    for r in rows.values():
        assert r["n_measurements"] == 15 and [k for k, _ in r["errors"]] == [5, 10, 15]
        assert r["wall_s"] > 0 and r["model_error"] is not None and r["phase_counts"]
    assert rows["hybrid"]["phase_counts"] == {"grid": 15}     # the coarse grid (25) is not done at N = 15
    assert s["weak_signal/physics"]["final_error"]["n"] == 1


def test_driver_counts_like_the_world_and_refuses_other_count_times():
    from tasai.bench.blind import COUNTS_PER_UNIT, WorldDriver
    from tasai.errors import RequestRefused
    from tasai.messages import MeasurementRequest, Provenance
    world = make_world("gap_mode", Protocol(**SMALL))

    def req(i, E, t=60.0, H=0.25):
        return MeasurementRequest(id=f"r{i}", seq=i, run_id="t", h=H, k=0.0, l=0.0, E=E, count_time=t,
                                  provenance=Provenance(phase="physics", policy="test", batch=0))
    drv = WorldDriver(world, np.random.default_rng(3))
    m = drv.measure(req(0, 4.5))
    assert drv.measure(req(0, 4.5)) is m                      # idempotent by id, no new count
    I, s = world.measure(0.25, 4.5, np.random.default_rng(3))
    assert (m.intensity, m.sigma, m.counts) == (I, s, round(I * COUNTS_PER_UNIT))
    assert m.finished_at == m.move_time + 60.0
    with pytest.raises(RequestRefused):
        drv.measure(req(1, 4.5, t=30.0))
    with pytest.raises(RequestRefused):
        drv.measure(req(2, 31.0))                             # gap_mode window is E in [0, 30]
    with pytest.raises(RequestRefused):
        drv.measure(req(3, 4.0, H=0.6))


@pytest.mark.slow
def test_pyspinw_physics_column_fits_the_chain():
    p = Protocol(budget=20, n_h=11, n_e=20)
    world, trace = _run("physics", "pyspinw_single", 0, p)
    assert len(trace) == 20
    _on_grid(world, trace)
    assert trace.summary["phase_counts"] == {"seed": 8, "physics": 12}
    fit = trace.summary["models"]["pyspinw_single"]["params"]["J1"]   # truth 2.5, prior mean 3, bounds 0.5-15
    assert abs(fit["value"] - 2.5) < 0.1
    from tasai.bench.blind import model_error                         # resolution-broadened fitted map
    cfg, _ = controller_config(world, "physics", 0, 20, p)
    assert model_error(world, cfg, _truth_summary(world, "pyspinw_single"), p) < 1e-9
    assert trace.model_error < 0.2


@pytest.mark.slow  # ~1 min: one full N = 300 hybrid run
def test_hybrid_maps_the_single_branch_below_the_threshold():
    """Issue 20 item 3: the hybrid's map of the single branch stalled at error 0.245 for seed 1 (one-point map
    gains); with the two-point lookahead of map_idw it maps below 0.20 within the 300-point budget."""
    p = Protocol()
    world, trace = _run("hybrid", "single_branch", 1, p)
    row = score_trace(world, trace, p)
    assert row["n_measurements"] == 300
    assert row["success"] and row["final_error"] < 0.16, row["final_error"]


# ---------------------------------------------------------------------------- issue 29: family, truth absent, hand-back
def test_candidate_sets_family_truth_absent_own():
    """``family`` = every class with equal priors; ``truth_absent`` drops the true class and every class that
    contains it exactly (two_branches with A2 = 0 is the single branch), so no candidate can represent the truth."""
    from tasai.bench.blind import FAMILY, SPINW_SCENARIOS, candidate_models, candidate_names
    for name, sc in SCENARIOS.items():
        world = make_world(name, Protocol(**SMALL))
        fam = candidate_models(world, "family")
        assert [m["model"] for m in fam] == list(FAMILY) and len({m["prior"] for m in fam}) == 1
        assert [m["model"] for m in candidate_models(world, "own")] == [sc.model]
        absent = candidate_names(sc, "truth_absent")[1]
        assert absent and sc.model not in absent
    assert candidate_names(SCENARIOS["two_branches"], "truth_absent")[1] == ["blind_single_branch", "blind_gap_mode"]
    for name in ("single_branch", "weak_signal", "sharp_feature"):
        assert candidate_names(SCENARIOS[name], "truth_absent")[1] == ["blind_gap_mode"]
    assert candidate_names(SPINW_SCENARIOS["pyspinw_gapped"], "truth_absent")[1] == ["blind_pyspinw_single"]
    assert candidate_names(SPINW_SCENARIOS["pyspinw_single"], "truth_absent")[1] == []   # nothing left: skipped
    assert METHODS["hybrid_truth_absent"].unsupported("pyspinw_single", Protocol()).startswith("skipped:")
    assert METHODS["hybrid_truth_absent"].unsupported("gap_mode", Protocol()) is None


class _Fit:
    def __init__(self, per, exp=1.0, dof=50, hi=1.6):
        self.quality = {"statistic": "deviance", "per_dof": per, "expected_per_dof": exp, "dof": dof,
                        "range": [exp - (hi - exp), hi]}


class _State:
    def __init__(self, **fits):
        self.fits = fits


def test_no_candidate_fits_rule():
    """Every model must be well above its noise range (>= ratio x expected and above the 2-sd range) for the
    verdict; one fitting model, or too few dof, is no verdict."""
    from tasai.run.controller import no_candidate_fits
    assert no_candidate_fits(_State(a=_Fit(40.0), b=_Fit(3.5)), 3.0, 10)[0]
    assert not no_candidate_fits(_State(a=_Fit(40.0), b=_Fit(1.1)), 3.0, 10)[0]       # b fits
    assert not no_candidate_fits(_State(a=_Fit(40.0), b=_Fit(2.5)), 3.0, 10)[0]       # b above range, not 3x
    assert not no_candidate_fits(_State(a=_Fit(40.0, dof=5)), 3.0, 10)[0]             # too few dof
    # a low-count fit: expected deviance per point well under 1, so 3x of it is what counts
    assert no_candidate_fits(_State(a=_Fit(1.4, exp=0.4, hi=0.6)), 3.0, 10)[0]
    assert not no_candidate_fits(_State(), 3.0, 10)[0]
    bad, detail = no_candidate_fits(_State(a=_Fit(40.0)), 3.0, 10)
    assert "deviance per dof 40" in detail and "expected 1" in detail


def test_hybrid_hands_back_when_the_true_class_is_absent():
    """gap_mode with the gap class removed: the single and two-branch fits are far outside the counting noise,
    the run log says so and the rest of the budget is model-agnostic discovery (enhanced Log-GP); without the
    rule the batches after the handoff are physics."""
    hs = ["discovery.grid_points=10", "discovery.options.grid_points=10", "discovery.max_points=15",
          "discovery.misfit_min_dof=5", "inference.n_starts=1"]   # one start per fit: a fast test
    p = Protocol(budget=25, hybrid_set=hs, candidates="truth_absent", **SMALL)
    world, trace = _run("hybrid", "gap_mode", 0, p)
    hb = trace.summary["hand_back"]
    assert hb["active_at_end"] and len(hb["events"]) == 1
    at = hb["events"][0]["n_measurements"]
    assert at == 15 and "deviance per dof" in hb["events"][0]["detail"]
    last = trace.summary["phases"][-1]
    assert last["phase"] == "discovery" and last["start"] == 10 and last["end"] == 25   # no physics batch at all
    assert set(trace.summary["phase_counts"]) == {"grid", "discovery"}
    assert trace.summary["stop_reason"] == "budget"


def test_hybrid_with_the_true_class_does_not_hand_back():
    hs = ["discovery.grid_points=10", "discovery.options.grid_points=10", "discovery.max_points=15",
          "discovery.misfit_min_dof=5", "inference.n_starts=1"]   # one start per fit: a fast test
    p = Protocol(budget=30, hybrid_set=hs, candidates="own", **SMALL)
    _, trace = _run("hybrid", "gap_mode", 0, p)
    assert trace.summary["hand_back"] == {"active_at_end": False, "events": []}
    assert trace.summary["phase_counts"].get("discovery", 0) == 5
    assert trace.summary["phase_counts"]["physics"] + trace.summary["phase_counts"].get("mapping", 0) == 15
