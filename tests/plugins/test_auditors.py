"""Deterministic auditors: shared action space, menu-only injections, ranking, router thresholds."""
from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tasai.planning.audit import RouterThresholds, deterministic_choice, mode_run_length, router_mode
from tasai.errors import ConfigError
from tasai.messages import AuditRequest, CandidateMenu, MenuItem, RecentPoint
from tasai.plugins import Registry, get_plugin_manager


@pytest.fixture(scope="module")
def reg():
    return Registry(get_plugin_manager(load_entrypoints=False))


def item(i, G, fals=False, score=None, E=1.0):
    return MenuItem(id=f"D{i:02d}", h=1.0, k=0.0, l=0.0, E=E, family="f", move_time=3.0, G=G,
                    score=max(G.values()) if score is None else score, sigma=0.3, is_falsification_probe=fals)


def request(items, *, leader="A", competitors=("B",), max_inject=2, batch_size=5, last_mode=None, since=0,
            entropy=0.05, margin=0.9, coverage=0.5, recent=(), posterior=None):
    menu = CandidateMenu(id="m", batch=1, leader=leader, competitors=list(competitors), items=list(items))
    return AuditRequest(run_id="r", batch=1, batch_size=batch_size, n_measurements=9, budget=30, max_inject=max_inject,
                        allowed_modes=["loggp_active", "physics"], last_mode=last_mode, points_since_loggp=since,
                        posterior=posterior or {"A": 0.9, "B": 0.1}, entropy=entropy, margin=margin, coverage=coverage,
                        ambiguity="x", window={"E": [0, 20]}, recent=list(recent), menu=menu)


def test_all_rules_registered_with_options(reg):
    assert {"max_disagreement", "max_disagreement_all", "hybrid_router", "none", "loggp_only"} <= set(reg.names("auditor"))
    for name in ("max_disagreement", "max_disagreement_all", "hybrid_router", "none", "loggp_only"):
        assert reg.get("auditor", name).options is not None
    with pytest.raises(ConfigError, match="auditor:hybrid_router.options.entropy_min"):
        reg.create("auditor", "hybrid_router", entropy_min=-1)
    with pytest.raises(ConfigError, match="mode_rule"):
        reg.create("auditor", "max_disagreement", mode_rule="sometimes")
    a = reg.create("auditor", "max_disagreement", router={"margin_min": 0.5}, mode_rule="hybrid_router")
    assert a.thresholds.margin_min == 0.5 and a.thresholds.entropy_min == 0.20


def test_max_disagreement_ranks_falsifiers_first_then_G(reg):
    items = [item(0, {"B": 50.0}), item(1, {"B": 3.0}, fals=True), item(2, {"B": 9.0}, fals=True), item(3, {"B": 1.0})]
    d = reg.create("auditor", "max_disagreement").decide(request(items))
    assert d.auditor == "max_disagreement" and d.mode == "physics"
    assert d.inject_ids == ["D02", "D01"]
    d1 = reg.create("auditor", "max_disagreement").decide(request(items, max_inject=1))
    assert d1.inject_ids == ["D02"]
    d0 = reg.create("auditor", "max_disagreement").decide(request(items, max_inject=0))
    assert d0.inject_ids == []
    # never more than the batch
    assert len(reg.create("auditor", "max_disagreement").decide(request(items, max_inject=3, batch_size=1)).inject_ids) == 1


def test_top_two_versus_all_competitors(reg):
    # row D00 separates A from the runner-up B a little; D01 separates A from the third model C strongly
    items = [item(0, {"B": 0.6, "C": 0.4}), item(1, {"B": 0.01, "C": 18.0}), item(2, {"B": 0.3, "C": 0.2})]
    req = request(items, competitors=("B", "C"), posterior={"A": 0.45, "B": 0.40, "C": 0.15}, max_inject=1)
    assert reg.create("auditor", "max_disagreement").decide(req).inject_ids == ["D00"]
    assert reg.create("auditor", "max_disagreement_all").decide(req).inject_ids == ["D01"]
    assert reg.create("auditor", "max_disagreement_all").menu_competitors == "all"
    assert reg.create("auditor", "max_disagreement").menu_competitors == "runner_up"


def test_min_G_and_empty_menu(reg):
    items = [item(0, {"B": 0.0}), item(1, {"B": 0.04})]
    assert reg.create("auditor", "max_disagreement").decide(request(items)).inject_ids == ["D01"]
    assert reg.create("auditor", "max_disagreement", min_G=0.05).decide(request(items)).inject_ids == []
    d = reg.create("auditor", "max_disagreement").decide(request([]))
    assert d.inject_ids == [] and d.mode == "physics" and "no menu row" in d.reason


def test_none_and_loggp_only(reg):
    items = [item(0, {"B": 50.0}, fals=True)]
    d = reg.create("auditor", "none").decide(request(items))
    assert (d.mode, d.inject_ids, d.auditor) == ("physics", [], "none")
    d = reg.create("auditor", "loggp_only").decide(request(items))
    assert (d.mode, d.inject_ids, d.auditor) == ("loggp_active", [], "loggp_only")


def _rp(phase):
    return RecentPoint(h=1, k=0, l=0, E=1, intensity=1, sigma=1, phase=phase)


def test_router_thresholds_in_order():
    th = RouterThresholds()
    calm = dict(entropy=0.05, margin=0.9, coverage=0.5, last_mode="physics", recent=[_rp("physics")] * 5)
    assert router_mode(request([], since=0, **calm))[0] == "physics"
    assert router_mode(request([], since=6, **calm))[0] == "loggp_active"          # forced every 6 points
    assert router_mode(request([], since=5, **calm))[0] == "physics"
    assert router_mode(request([], **{**calm, "entropy": 0.20}))[0] == "loggp_active"
    assert router_mode(request([], **{**calm, "entropy": 0.199}))[0] == "physics"
    assert router_mode(request([], **{**calm, "coverage": 0.099}))[0] == "loggp_active"
    assert router_mode(request([], **{**calm, "coverage": 0.10}))[0] == "physics"
    assert router_mode(request([], **{**calm, "margin": 0.349}))[0] == "loggp_active"
    assert router_mode(request([], **{**calm, "margin": 0.35}))[0] == "physics"
    # minimum run length: a one-point physics run is held even when a trigger fires
    short = dict(calm, recent=[_rp("discovery"), _rp("physics")], batch_size=1)
    assert mode_run_length(request([], **short)) == 1
    mode, why = router_mode(request([], since=9, **{**short, "entropy": 0.9}))
    assert mode == "physics" and "hold" in why
    # a loggp run: trailing discovery points, the injected audit point belongs to the run
    lg = request([], last_mode="loggp_active", recent=[_rp("seed"), _rp("physics"), _rp("audit"), _rp("discovery")])
    assert mode_run_length(lg) == 2
    # before the first audited batch the run is physics of length batch_size
    assert mode_run_length(request([], last_mode=None, batch_size=1)) == 1
    assert router_mode(request([], last_mode=None, batch_size=1, entropy=0.9))[0] == "physics"
    assert router_mode(request([], last_mode=None, batch_size=5, entropy=0.9))[0] == "loggp_active"
    # custom thresholds are honoured
    assert router_mode(request([], **{**calm, "margin": 0.5}), RouterThresholds(margin_min=0.6))[0] == "loggp_active"


def test_hybrid_router_plugin_and_shared_mode(reg):
    items = [item(0, {"B": 50.0}, fals=True)]
    req = request(items, last_mode="physics", recent=[_rp("physics")] * 5, coverage=0.0)
    d = reg.create("auditor", "hybrid_router").decide(req)
    assert d.mode == "loggp_active" and d.inject_ids == [] and d.auditor == "hybrid_router"
    assert reg.create("auditor", "hybrid_router", coverage_min=0.0).decide(req).mode == "physics"
    d = reg.create("auditor", "max_disagreement", mode_rule="hybrid_router").decide(req)
    assert d.mode == "loggp_active" and d.inject_ids == ["D00"]
    assert reg.create("auditor", "max_disagreement").decide(req).mode == "physics"


def test_deterministic_choice_matches_plugins(reg):
    """A wiring test: the committee's fallback (deterministic_choice) and the auditor plugins share one rule
    implementation; this guards the names and default options that connect them."""
    items = [item(0, {"B": 1.0}), item(1, {"B": 9.0}, fals=True)]
    req = request(items)
    for rule in ("max_disagreement", "max_disagreement_all", "hybrid_router", "none", "loggp_only"):
        a = reg.create("auditor", rule).decide(req)
        b = deterministic_choice(req, rule)
        assert (a.mode, a.inject_ids, a.auditor) == (b.mode, b.inject_ids, b.auditor)
    assert deterministic_choice(req).auditor == "max_disagreement"
    with pytest.raises(ValueError, match="unknown deterministic rule"):
        deterministic_choice(req, "oracle")


gvals = st.floats(min_value=0, max_value=1e6, allow_nan=False)


@settings(max_examples=150, deadline=None)
@given(rows=st.lists(st.tuples(gvals, gvals, st.booleans(), gvals), max_size=12),
       max_inject=st.integers(0, 4), batch=st.integers(1, 6), rule=st.sampled_from(
           ["max_disagreement", "max_disagreement_all", "hybrid_router", "none", "loggp_only"]),
       since=st.integers(0, 12), ent=st.floats(0, 1.1), mar=st.floats(0, 1), cov=st.floats(0, 1))
def test_never_off_menu(rows, max_inject, batch, rule, since, ent, mar, cov):
    items = [item(i, {"B": gb, "C": gc}, fals=f, score=s) for i, (gb, gc, f, s) in enumerate(rows)]
    req = request(items, competitors=("B", "C"), max_inject=max_inject, batch_size=batch, since=since,
                  entropy=ent, margin=mar, coverage=cov, last_mode="physics", recent=[_rp("physics")] * 3)
    d = deterministic_choice(req, rule)
    ids = {it.id for it in items}
    assert set(d.inject_ids) <= ids
    assert len(d.inject_ids) == len(set(d.inject_ids)) <= min(max_inject, batch)
    assert d.mode in req.allowed_modes and d.auditor == rule
