"""Benchmarks of the inference engine: protocol defaults match the spec, metric definitions are pinned on
the recorded traces, and short runs of each benchmark drive the real components."""
from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("tasai_plugins.backends.analytic")

from tasai.bench import load, make_protocol, summarise  # noqa: E402
from tasai.plugins import default_registry  # noqa: E402


def test_refinement_protocol_matches_spec():
    mod = load("refinement")
    p = mod.Protocol()
    assert p.truth == {"J1": 5.3, "J2": 0.6, "D": 0.28, "S": 1.0}
    assert (p.count_time, p.v_h, p.v_e, p.overhead, p.threshold, p.budget) == (10.0, 0.01, 0.5, 3.0, 0.05, 18)
    assert (p.rate, p.background) == (20.0, 0.01)
    assert p.policies == ["tasai", "random", "grid", "loggp", "tasai_adaptive"]
    assert p.prior_mean != {k: p.truth[k] for k in ("J1", "J2", "D")}        # never started at the truth
    assert mod.PAPER["tasai"]["time_to_threshold_s"] == 205.0
    pr = make_protocol(mod, ["budget=6", "policies=[\"tasai\"]"])
    assert pr.budget == 6 and pr.policies == ["tasai"]


def test_refinement_rows_share_one_map_engine_whose_priors_are_not_the_truth():
    from tasai.bench.refinement import Protocol, Scenario
    p = Protocol()
    assert p.prior_in_fit is True
    for k in ("J1", "J2", "D"):      # the prior is a belief of the experimenter, about 1 sigma off the truth
        assert abs(p.prior_mean[k] - p.truth[k]) > 0.5 * p.prior_sigma[k]
    sc = Scenario(p, 0, 0, default_registry())
    assert sc.engine.cfg.prior_in_fit is True
    off = Scenario(Protocol(prior_in_fit=False), 0, 0, default_registry())
    assert off.engine.cfg.prior_in_fit is False


def test_seeds_come_from_the_prior_not_the_truth():
    from tasai.bench.refinement import Protocol, Scenario, omega_fm
    p = Protocol()
    sc = Scenario(p, 0, 0, default_registry())
    idx = sc.seed_points()
    prior = dict(p.prior_mean, S=1.0)
    for i, h, de in zip(idx, p.seed_h, p.seed_de):
        assert sc.cands.H[i] == pytest.approx(h, abs=0.006)
        assert sc.cands.E[i] == pytest.approx(omega_fm(prior, [h])[0] + de, abs=0.13)


def test_planner_nuisances_are_drawn_from_priors_never_from_the_truth():
    """Issue 29: the planner's amplitude, background, linewidth and temperature are drawn per seed from priors not
    centred on the truth (one spawned child each), the instrument keeps simulating the truth's, amplitude and
    background are fitted; nuisance = 'truth' is the old set-up."""
    from tasai.bench.refinement import NUISANCE_PRIORS, Protocol, Scenario, planner_nuisance
    p = Protocol()
    assert p.nuisance == "prior"
    truth = {"amplitude": p.amplitude, "background": p.background, "linewidth": p.linewidth,
             "temperature": p.temperature}
    for k, v in NUISANCE_PRIORS.items():
        assert v["median"] != truth[k]
    draws = [planner_nuisance(p.nuisance_priors, s) for s in range(6)]
    assert all(d != draws[0] for d in draws[1:])
    for k in truth:
        assert len({d[k] for d in draws}) == 6 and all(d[k] != truth[k] for d in draws)
    # the draws do not move with the truth: another truth, the same planner values
    other = Protocol(amplitude=3.0, background=0.2, linewidth=1.1, temperature=20.0)
    sc, sc2 = Scenario(p, 2, 0, default_registry()), Scenario(other, 2, 1, default_registry())
    assert sc.planner_nuisance == sc2.planner_nuisance == draws[2]
    assert sc.obs.obs.amplitude == draws[2]["amplitude"] and sc.obs.obs.linewidth == draws[2]["linewidth"]
    assert sc.obs.obs.temperature == draws[2]["temperature"]
    assert (sc.obs_cfg.amplitude, sc.obs_cfg.linewidth) == (p.amplitude, p.linewidth)   # the instrument's truth
    m = sc.model
    assert m.free == ["J1", "J2", "D", "amplitude", "background"]
    assert m.prior_mean["amplitude"] == draws[2]["amplitude"] and m.prior_mean["background"] == draws[2]["background"]
    old = Scenario(Protocol(nuisance="truth"), 2, 0, default_registry())
    assert old.planner_nuisance is None and old.model.free == ["J1", "J2", "D"]
    assert old.obs.obs.amplitude == p.amplitude and old.obs.obs.linewidth == p.linewidth


def test_a_optimal_trace_over_the_targeted_parameters_only():
    """With amplitude and background fitted, info_rate's a_params = (J1, J2, D) scores the trace of their block,
    not of every free parameter's (other units); without fitted nuisances it changes nothing."""
    from tasai.bench.refinement import Protocol, Scenario
    reg = default_registry()
    for nz, same in (("prior", False), ("truth", True)):
        sc = Scenario(Protocol(nuisance=nz), 0, 0, reg)
        for i in sc.seed_points():
            sc.measure(i, "seed", "seed")
        ctx = sc.ctx()
        a = reg.create("refinement", "info_rate", criterion="a_optimal", a_params=["J1", "J2", "D"]).score(ctx, sc.cands)
        b = reg.create("refinement", "info_rate", criterion="a_optimal").score(ctx, sc.cands)
        assert np.allclose(a.info, b.info) == same
        assert np.all(np.isfinite(a.info)) and a.info.max() > 0


def test_refinement_metrics_are_defined_on_the_trace():
    from tasai.bench.refinement import Protocol, run_policy
    p = Protocol(budget=9)
    r = run_policy("tasai", p, 0, default_registry(), stream=0)
    tr = r["trace"]
    assert [x["n"] for x in tr] == list(range(1, 10))
    # rms is RMS over (J1, J2, D) of (fit - truth)
    x = tr[-1]
    assert x["rms"] == pytest.approx(math.sqrt(np.mean([(x[k] - p.truth[k]) ** 2 for k in ("J1", "J2", "D")])))
    # time is the instrument clock: cumulative (move + count)
    assert tr[-1]["t"] == pytest.approx(sum(y["move"] for y in tr) + 10.0 * len(tr))
    hits = [y for y in tr if y["n"] >= 4 and y["rms"] <= p.threshold]
    if hits:
        assert r["measurements_to_threshold"] == hits[0]["n"] and r["time_to_threshold_s"] == hits[0]["t"]
        assert r["success"]
    else:
        assert r["measurements_to_threshold"] is None and not r["success"]
    assert r["final_rms"] == tr[-1]["rms"]


def test_refinement_adaptive_row_counts_for_the_policy_chosen_times():
    """tasai_adaptive: every physics point is counted for a time from the info_rate menu (the seeds for the
    protocol's 10 s), and the clock is still the sum of moves and the times actually counted."""
    from tasai.bench.refinement import Protocol, run_policy
    p = Protocol(budget=8, adaptive_policy_options={"count_times": [4.0, 10.0, 30.0]})
    r = run_policy("tasai_adaptive", p, 0, default_registry(), stream=0)
    tr = r["trace"]
    assert [y["count"] for y in tr[:3]] == [10.0, 10.0, 10.0]
    assert all(y["count"] in (4.0, 10.0, 30.0) for y in tr[3:])
    assert any(y["count"] != 10.0 for y in tr[3:])          # the menu is used, not the fixed time
    assert tr[-1]["t"] == pytest.approx(sum(y["move"] + y["count"] for y in tr))
    fixed = run_policy("tasai", p, 0, default_registry(), stream=0)
    assert all(y["count"] == 10.0 for y in fixed["trace"])


def test_refinement_baselines_share_the_action_space():
    from tasai.bench.refinement import Protocol, run_policy
    p = Protocol(budget=5)
    for name in ("random", "grid"):
        r = run_policy(name, p, 1, default_registry(), stream=1)
        assert len(r["trace"]) == 5
        assert all(p.h_min - 1e-9 <= y["H"] <= p.h_max + 1e-9 and p.e_min - 1e-9 <= y["E"] <= p.e_max + 1e-9
                   for y in r["trace"])


def test_discrimination_metric_definition():
    from tasai.bench.discrimination import Protocol, run_policy
    p = Protocol(budget=8)
    r = run_policy("tasai", p, 0, default_registry(), stream=0)
    tr = r["trace"]
    assert len(tr) == 8 and tr[5]["boundary"]                # the six seeds close one batch
    first = next((y for y in tr if y["boundary"] and y["leader"] == "J1J2" and y["ratio"] >= 100), None)
    # the locating scan is counted: 45 energies (0.5-44.5 meV, 1 meV steps) at each of the six seed H
    assert r["locating_measurements"] == 6 * 45
    assert r["measurements_after_locating"] == (first["n"] if first else None)
    assert r["measurements_to_decisive"] == (6 * 45 + first["n"] if first else None)
    if first:   # beam time from nothing: the scan's 270 x 5 s counts, the points' 30 s counts, and the moves
        assert r["beam_time_to_decisive_h"] == pytest.approx(first["clock_s"] / 3600)
        assert first["clock_s"] > 270 * 5 + first["n"] * 30
    assert r["success"] == bool(first and first["n"] <= 8)
    sign = 1 if tr[-1]["leader"] == "J1J2" else -1
    assert r["log10_final_ratio"] == pytest.approx(sign * tr[-1]["ln_ratio"] / math.log(10))
    sign8 = 1 if tr[7]["leader"] == "J1J2" else -1
    assert r["log10_ratio_at_within"] == pytest.approx(sign8 * tr[7]["ln_ratio"] / math.log(10))
    # seeds are located from data: on the observed branch, within a scan step of the true peak region
    from tasai.bench.refinement import omega_fm
    w = omega_fm(p.truth, p.seed_h)
    assert np.all(np.abs(np.array(r["seed_E"]) - w) <= 2.0)


def test_coverage_fraction_and_rows():
    from tasai.bench.coverage import coverage_of
    assert coverage_of([(0, 1), (2, 3), (0.5, 0.6)], 0.55) == pytest.approx(2 / 3)
    assert math.isnan(coverage_of([], 1.0))


@pytest.mark.slow
def test_coverage_runs_two_seeds():
    mod = load("coverage")
    out = mod.run(mod.Protocol(mcmc_steps=200, mcmc_walkers=16), [0, 1], lambda m: None)
    s = summarise(out)
    assert set(s) == {"laplace", "mcmc"}
    assert sorted((r["policy"], r["seed"]) for r in out.runs) == [("laplace", 0), ("laplace", 1), ("mcmc", 0),
                                                                    ("mcmc", 1)]
    for row in out.runs:
        assert isinstance(row["covered_J1"], bool) and row["width_J1"] > 0
    k = sum(r["covered_J1"] for r in out.runs if r["policy"] == "laplace")
    assert s["laplace"]["covered_J1"]["count"] == f"{k}/2" and s["laplace"]["covered_J1"]["seeds"] == [0, 1]


def test_latency_rows_have_the_contract_keys():
    from tasai.bench.latency_inference import rows
    rs = rows(repeats=3)
    names = [r["component"] for r in rs]
    assert "physics suggestion (1000 candidates)" in names and "local fit" in names
    for r in rs:
        assert {"component", "ms", "p90", "goal_ms", "paper_ms"} <= set(r)
        assert r["ms"] is None or r["ms"] > 0


def _default_refinement_row(seeds, **kw):
    """The refinement bench's headline planner (``Protocol()`` defaults: the protocol's fixed 10 s) over
    ``seeds``: (median time to threshold with never = inf, successes).  The issue-20 targets below were set on
    the truth's nuisance values (``nuisance = "truth"``, the set-up before issue 29), and are checked there."""
    from tasai.bench.refinement import Protocol, run
    p = Protocol(policies=["tasai"], **kw)
    out = run(p, list(seeds), lambda m: None)
    t = [math.inf if r["time_to_threshold_s"] is None else r["time_to_threshold_s"] for r in out.runs]
    assert all(y["count"] == p.count_time for r in out.runs for y in r["trace"])      # fixed 10 s, every point
    return float(np.median(t)), sum(r["success"] for r in out.runs)


def test_refinement_default_row_reaches_the_threshold_on_every_seed_0_4_within_170_s():
    """Issue 20: the default refinement planner (A-optimal info_rate, greedy, fixed 10 s) reaches RMS <= 0.05 meV
    on all of seeds 0-4 with a median <= 170 s of instrument time (the paper's d_optimal default: 4/5, seed 2
    never)."""
    from tasai.bench.refinement import Protocol
    assert Protocol().policy_options.get("criterion") == "a_optimal"
    m, k = _default_refinement_row(range(5), nuisance="truth")
    assert k == 5 and m <= 170.0


@pytest.mark.slow
def test_refinement_default_row_on_seeds_0_19_within_170_s():
    """The same target judged on seeds 0-19 (the d_optimal default: 178 s, 16/20)."""
    m, k = _default_refinement_row(range(20), nuisance="truth")
    assert k >= 19 and m <= 170.0
