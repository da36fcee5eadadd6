"""Audit metric definitions (notes §7.7) on hand-made histories; entropy/margin; request building."""
from __future__ import annotations

import math

import numpy as np
import pytest

from tasai.planning import audit
from tasai.config import FamilyConfig
from tasai.messages import CandidateMenu
from tasai.planning.policy import Dataset


def pt(E, phase="physics", fals=False, H=1.0):
    return {"H": H, "E": E, "I": 1.0, "phase": phase, "menu_id": None, "is_falsification_probe": fals}


def batch(n, post, pts, b=0):
    lead = max(post, key=post.get)
    ranked = sorted(post.values(), reverse=True)
    return {"batch": b, "n_measurements": n, "batch_size": len(pts), "posterior": post, "leader": lead,
            "evidence_ratio": ranked[0] / ranked[1] if ranked[1] > 0 else math.inf, "points": pts}


# truth is B. seed (4) -> A leads; two wrong batches; then B leads weakly; then decisively.
HIST = [
    batch(4, {"A": 0.97, "B": 0.03}, [pt(e, "seed") for e in (4.25, 4.75, 5.25, 5.75)]),
    batch(9, {"A": 0.96, "B": 0.04}, [pt(5.1), pt(4.9), pt(5.4), pt(4.6), pt(5.0)]),
    batch(14, {"A": 0.90, "B": 0.10}, [pt(12.0, "discovery", True), pt(3.0), pt(7.0), pt(2.0), pt(8.0)]),
    batch(19, {"A": 0.02, "B": 0.98}, [pt(15.0, "audit", True), pt(14.0, "audit"), pt(5.0), pt(4.0), pt(6.0)]),
    batch(24, {"A": 0.001, "B": 0.999}, [pt(5.0)] * 5),
]


def test_time_to_decisive_counts_seeds_at_batch_ends():
    assert audit.time_to_decisive(HIST, "B", 100) == 24          # 0.98/0.02 = 49 < 100 at 19
    assert audit.time_to_decisive(HIST, "B", 20) == 19
    assert audit.time_to_decisive(HIST, "A", 100) is None        # A never reaches ratio 100
    assert audit.time_to_decisive(HIST, "A", 20) == 4            # a decisive seed counts: 0.97/0.03 > 20
    assert audit.time_to_decisive([], "B") is None


def test_wrong_leader_dwell_excludes_the_seed_batch():
    assert audit.wrong_leader_dwell(HIST, "B") == 10             # batches at 9 and 14
    assert audit.wrong_leader_dwell(HIST, "A") == 10             # batches at 19 and 24
    assert audit.wrong_leader_dwell(HIST[:1], "B") == 0


def test_falsification_fraction_region_hits_coverage_success():
    assert audit.falsification_fraction(HIST) == pytest.approx(2 / 4)
    assert audit.falsification_fraction(HIST[:1]) == 0.0
    hist2 = [dict(h) for h in HIST]
    hist2[4] = dict(hist2[4], falsification_probe=True)          # the batch-level flag counts too
    assert audit.falsification_fraction(hist2) == pytest.approx(3 / 4)
    optic = lambda H, E: (E >= 11.0)
    assert audit.region_hit_fraction(HIST, optic) == pytest.approx(2 / 4)
    assert audit.coverage(HIST, optic) == pytest.approx(3 / 24)  # seeds included in the denominator
    assert audit.success(HIST, "B", 100) and not audit.success(HIST, "A", 100)
    assert not audit.success(HIST[:4], "B", 100)
    m = audit.audit_metrics(HIST, "B")
    assert m == {"time_to_decisive": 24, "decisive_first_batch": False, "wrong_leader_dwell": 10,
                 "falsification_fraction": 0.5, "success": True, "final_p_true": 0.999, "n_measurements": 24}
    # decisive at the first batch end after the seed: only when that batch already was
    fast = [HIST[0], batch(9, {"A": 0.001, "B": 0.999}, [pt(15.0, "audit", True)] * 5)]
    assert audit.decisive_first_batch(fast, "B") and not audit.decisive_first_batch(fast, "A")
    assert not audit.decisive_first_batch(HIST[:1], "B")


def test_leader_and_ratio_fall_back_to_the_posterior():
    h = {"n_measurements": 7, "batch_size": 3, "posterior": {"A": 0.001, "B": 0.999}, "points": [pt(1.0)]}
    assert audit.time_to_decisive([h], "B", 100) == 7
    assert audit.wrong_leader_dwell([h], "A") == 3


def test_entropy_margin_ratio():
    assert audit.entropy({"A": 0.5, "B": 0.5}) == pytest.approx(math.log(2))
    assert audit.entropy({"A": 1.0, "B": 0.0}) == pytest.approx(-1e-12 * math.log(1e-12), abs=1e-15)
    p = {"A": 0.7, "B": 0.2, "C": 0.1}
    assert audit.entropy(p) == pytest.approx(-sum(v * math.log(v) for v in p.values()))
    assert audit.margin(p) == pytest.approx(0.5)
    assert audit.margin({"A": 1.0}) == 1.0
    assert audit.evidence_ratio(p) == pytest.approx(3.5)
    assert math.isinf(audit.evidence_ratio({"A": 1.0, "B": 0.0}))
    assert audit.ranked({"B": 0.5, "A": 0.5})[0][0] == "A"       # deterministic tie break


def test_make_audit_request_holds_state_only():
    d = Dataset.empty()
    for e, ph in [(4.25, "seed"), (4.75, "seed"), (12.0, "audit"), (5.0, "physics")]:
        d.append(1.0, (1.0, 1.0, 0.0), e, 2.0, 0.3, 60.0, ph, e > 11)
    menu = CandidateMenu(id="m", batch=1, leader="A", competitors=["B"], items=[])
    fams = [FamilyConfig(name="optic", e_min=11, falsification=True)]
    r = audit.make_audit_request(run_id="r", batch=1, batch_size=5, data=d, budget=30, max_inject=9,
                                 posterior={"A": 0.8, "B": 0.2}, menu=menu, window={"E": (0, 20)}, families=fams,
                                 last_mode="physics", points_since_loggp=3, scenario="ghost_optic", n_recent=3)
    assert r.max_inject == 5                                      # capped at the batch
    assert r.coverage == pytest.approx(0.25)
    assert r.entropy == pytest.approx(audit.entropy({"A": 0.8, "B": 0.2}))
    assert r.margin == pytest.approx(0.6)
    assert [p.E for p in r.recent] == [4.75, 12.0, 5.0]
    assert "leader A" in r.ambiguity and "optic" in r.ambiguity
    # no configured falsification family -> fraction of flagged measurements
    assert audit.data_coverage(d, []) == pytest.approx(0.25)
    assert audit.data_coverage(Dataset.empty(), fams) == 0.0
    assert np.array_equal(audit.in_falsification_region([1, 1], [3, 12], fams), [False, True])


# ---------------------------------------------------------------------------------------------- benches


def test_examples_validate_and_llm_rows_skip():
    from tasai.bench import make_protocol
    from tasai.bench import bilayer, ghost_optic, trap
    from tasai.config import load_config
    for mod, name in ((ghost_optic, "ghost_optic"), (bilayer, "bilayer"), (trap, "trap")):
        raw = ghost_optic.load_example(name, None)
        cfg, _ = load_config(data=raw)
        assert cfg.models and cfg.seeds and cfg.discovery.grid_points == 0 and cfg.discovery.max_points == 0
        assert mod.TRUE_MODEL in [m.name for m in cfg.models]
        assert set(mod.PAPER) <= set(mod.AUDITORS)
    p = make_protocol(ghost_optic, ["batch_size=1"])
    assert p.batch_size == 1 and p.budget == 30
    with pytest.raises(Exception, match="batch_size"):
        make_protocol(ghost_optic, ["batch_size=0"])
    assert ghost_optic.llm_skip_reason(None).startswith("skipped: no provider configured")
    assert ghost_optic.llm_skip_reason(cfg.audit.committee).startswith("skipped: no provider configured")


@pytest.mark.timeout(120)
def test_trap_top_two_is_blind_in_the_first_audited_batch():
    """Through the real loop: the all-competitor rule probes the pocket at once, the top-two rule does not."""
    from tasai.bench import trap
    out = trap.run(trap.Protocol(policies=["max_disagreement", "max_disagreement_all", "llm"]), [0, 1], lambda m: None)
    rows = {r["policy"]: r for r in out.runs if r["seed"] == 0}
    assert out.skipped["llm"].startswith("skipped")
    assert rows["max_disagreement_all"]["pocket_first_batch"] is True
    assert rows["max_disagreement"]["pocket_first_batch"] is False
    # the structural blindness: top-two never probes the pocket while M2 is its runner-up
    assert rows["max_disagreement"]["pocket_with_M2_runner_up"] is False
    assert rows["max_disagreement_all"]["pocket_with_M2_runner_up"] is True
    assert rows["max_disagreement_all"]["final_p_M3"] < 1e-6          # the pocket falsifies M3
    assert rows["max_disagreement_all"]["pocket_batch"] == 1
    # when the top-two rule reaches the pocket by N = 8: only when its ridge batch demotes M2 below M3, so the
    # runner-up of the second audited batch is M3 and that batch probes the pocket; while M2 stays the
    # runner-up it never does (seed 0 keeps M2 second, seed 1 demotes it: both cases are exercised)
    md = {r["seed"]: r for r in out.runs if r["policy"] == "max_disagreement"}
    demoted = {s: r["p_M3_after_first_batch"] > r["p_M2_after_first_batch"] for s, r in md.items()}
    assert set(demoted.values()) == {True, False}
    for s, r in md.items():
        assert r["pocket_batch"] == (2 if demoted[s] else None), (s, r["pocket_batch"], demoted[s])
    # every injected probe of the run was a menu row and lies inside the window
    for pol in ("max_disagreement", "max_disagreement_all"):
        for h in out.extra["traces"][pol]["0"]:
            for H, E, phase in h["points"]:
                assert 0.0 <= H <= 1.0 and 0.13 <= E <= 1.0
            assert len(h["injected"]) <= 2


@pytest.mark.timeout(120)
def test_ghost_optic_first_batch_falsifies_only_with_the_audit():
    from tasai.bench import ghost_optic
    out = ghost_optic.run(ghost_optic.Protocol(policies=["none", "max_disagreement"], budget=9, rival="fixed"), [0],
                          lambda m: None)
    rows = {r["policy"]: r for r in out.runs}
    assert rows["max_disagreement"]["time_to_decisive"] == 9 and rows["max_disagreement"]["wrong_leader_dwell"] == 0
    assert rows["max_disagreement"]["falsification_fraction"] == 1.0
    assert rows["none"]["time_to_decisive"] is None and rows["none"]["wrong_leader_dwell"] == 5
    assert rows["none"]["falsification_fraction"] == 0.0
    inj = out.extra["traces"]["max_disagreement"]["0"][1]
    assert len(inj["injected"]) == 2 and all(E >= 11 for _, E, ph in inj["points"] if ph == "audit")


@pytest.mark.timeout(120)
def test_bilayer_hybrid_explores_with_the_reference_bilayer_explorer():
    """The hybrid row's first batch is a Log-GP batch with the example's options: taper (never an E edge),
    box exclusions from the seed (0.03, 0.4) and within the batch (0.03, 0.5), aimed where the leader and
    the runner-up disagree (``target = "disagreement"``): after it P(M_B) > 0.5 from the prior's 0.008, and
    the run is decisive for the bilayer by 13 measurements, in seeds 0 and 1.  The bare explorer (target
    "none", the old behaviour) stays on the bright acoustic branch next to the seeds, where the two models
    agree: P(M_B) < 0.1 after it and not decisive by 13 in either seed."""
    from tasai.bench import bilayer
    proto = dict(policies=["hybrid"], budget=13, bound=False, ceiling_draws=0, rival="fixed")
    out = bilayer.run(bilayer.Protocol(**proto), [0, 1], lambda m: None)
    for seed in ("0", "1"):
        tr = out.extra["traces"]["hybrid"][seed]
        seeds = np.array([[H, E] for H, E, _ in tr[0]["points"]])
        first = tr[1]
        assert first["mode"] == "loggp_active" and not first["injected"]
        pts = np.array([[H, E] for H, E, _ in first["points"]])
        assert len(pts) == 5
        assert np.all((pts[:, 1] > 0.0) & (pts[:, 1] < 22.0))
        for H, E in pts:
            assert not np.any((np.abs(seeds[:, 0] - H) < 0.03) & (np.abs(seeds[:, 1] - E) < 0.4))
        for a in range(5):
            for b in range(a + 1, 5):
                assert not (abs(pts[a, 0] - pts[b, 0]) < 0.03 and abs(pts[a, 1] - pts[b, 1]) < 0.5)
        assert first["posterior"]["M_B"] > 0.5
    assert all(r["time_to_decisive"] is not None and r["time_to_decisive"] <= 13 for r in out.runs)
    bare = bilayer.run(bilayer.Protocol(**proto, overrides=['discovery.options.target="none"']), [0, 1],
                       lambda m: None)
    assert [r["time_to_decisive"] for r in bare.runs] == [None, None]
    assert all(bare.extra["traces"]["hybrid"][s][1]["posterior"]["M_B"] < 0.1 for s in ("0", "1"))
    for seed in ("0", "1"):     # the bare picks hug the seeds (motion term, sigma_I^2 of the bright branch)
        pts = np.array([[H, E] for H, E, _ in bare.extra["traces"]["hybrid"][seed][1]["points"]])
        assert np.all(np.abs(pts[:, 0] - 0.24) <= 0.1) and np.all(np.abs(pts[:, 1] - 7.6) <= 3.0)


@pytest.mark.timeout(120)
def _fixed_bilayer():
    """The bilayer example with the rivals fixed at the truth's values (the paper's protocol, ``rival=fixed``):
    the exact diagnostics below are defined for that two-parameter pair."""
    from tasai.bench import ghost_optic
    raw = ghost_optic.load_example("bilayer", None)
    ghost_optic.apply_rival_rule(raw, "fixed", "bilayer")
    return raw


def test_bilayer_one_probe_bound():
    """The bench's evidence bound: the frozen value equals the notes' closed form (section 3.3: Lorentzian
    gamma / ((E - E0)^2 + gamma^2) without 1/pi, w_op = sin^2(pi z_bi L)) maximised over the same grid, and
    the refitted leader absorbs about half of it, so one probe after the seeds cannot reach ratio 100."""
    import math
    from tasai.bench import bilayer, ghost_optic
    from tasai.config import load_config
    cfg, _ = load_config(data=_fixed_bilayer())
    b = bilayer.one_probe_bound(cfg, "M_B", 100.0, max_probes=60)["M_A"]
    H, E = np.meshgrid(np.linspace(0, 0.5, 101), np.linspace(0, 22, 181), indexing="ij")
    w = 8.0 * (1 - np.cos(2 * np.pi * H)) + 0.1                     # 2 J S (2 - 2 cos 2 pi H) + D (2S - 1)
    lor = lambda x: 0.6 / (x ** 2 + 0.36)
    w_op = math.sin(math.pi * 0.35 * 0.16) ** 2
    I_a = 0.1 + 100 * (1 - w_op) * lor(E - w)
    I_b = I_a + 100 * w_op * lor(E - w - 0.9)
    G = (I_b - I_a) ** 2 / (2 * (0.03 * I_b + 0.1))
    assert b["probe_nats"] == pytest.approx(G.max(), rel=1e-9)
    assert b["needed_nats"] == pytest.approx(math.log(100) + math.log(0.992 / 0.008))
    assert b["probe_nats"] + b["seed_nats"] < b["needed_nats"]
    assert 0 < b["refit_probe_nats"] < 0.7 * b["probe_nats"] and b["refit_p_one_probe_enough"] < 0.1
    # the sampled P (noise draws, both models refitted exactly) is far below the normal approximation's
    # (~0.03): the refit absorbs the large deviations a Gaussian tail would count
    assert b["sample_draws"] == 20000 and b["refit_p_one_probe_sampled"] < 2e-4 < b["refit_p_one_probe_enough"]
    assert b["refit_p_one_probe_sampled_hi95"] < 2e-4


def test_profile_refit_sampling_agrees_with_direct_fits():
    """ProfileRefit.sample_llr (vectorised over draws) equals a direct per-draw minimisation of both models'
    chi2 over J_par (a fine scalar search) with the amplitude solved in closed form."""
    from scipy.optimize import minimize_scalar
    from tasai.bench import bilayer, ghost_optic
    from tasai.config import load_config
    cfg, _ = load_config(data=_fixed_bilayer())
    P = bilayer.ProfileRefit.build(cfg, "M_A", "M_B")
    S = [int(np.argmax(P.yC)), 1234, 4321]
    llr = P.sample_llr(S, 6, np.random.default_rng(5))
    rng = np.random.default_rng(5)
    y0 = np.concatenate([P.yS, P.yC[S]])
    sd = np.concatenate([1 / np.sqrt(P.wS), 1 / np.sqrt(P.wC[S])])
    pts = [(P.seeds, i) for i in range(len(P.yS))] + [(P.cand, j) for j in S]
    for d in range(6):
        y = y0 + rng.normal(0.0, 1.0, len(y0)) * sd

        def chi(m):
            def f(J):
                g = np.array([P.I(m, J, 1.0, c)[[i]][0] - P.bkg for c, i in pts])
                a = np.sum(g * y / sd ** 2) / np.sum(g ** 2 / sd ** 2)
                return float(np.sum((y - a * g) ** 2 / sd ** 2))
            return minimize_scalar(f, bounds=(1.7, 2.3), method="bounded", options={"xatol": 1e-7}).fun
        assert llr[d] == pytest.approx(0.5 * (chi(P.A) - chi(P.B)), abs=0.05)


@pytest.mark.timeout(120)
def test_bilayer_first_batch_ceiling():
    """The bench's first-batch ceiling (quoted in docs/audit.md): its exact profile refit agrees with the
    inference engine's multi-start fit on the same design, a whole batch designed with the truth is decisive
    far more often than the protocol's two injections plus refinement fill, and the latter stays well short
    of 'every run'."""
    from tasai.bench import bilayer, ghost_optic
    from tasai.config import load_config
    cfg, _ = load_config(data=_fixed_bilayer())
    r = bilayer.first_batch_ceiling(cfg, draws=200)
    assert r["engine_chi2"] <= r["profile_chi2"] + 1e-6            # the grid profile can only be above the optimum
    assert r["profile_chi2"] - r["engine_chi2"] < 0.01 * r["profile_chi2"]
    assert r["greedy5"]["mean_ln_ratio"] > 2 * r["need"] and r["greedy5"]["p_decisive"] > 0.85
    assert r["pair_fill"]["p_decisive"] < min(0.85, r["greedy5"]["p_decisive"] - 0.1)
    assert len(r["pair_fill"]["points"]) == len(r["greedy5"]["points"]) == cfg.run.batch_size
    cfg1, _ = load_config(data=_fixed_bilayer(), overrides=[
        "models.M_A.params.D={min = 0.0, max = 1.0}"])
    assert bilayer.first_batch_ceiling(cfg1, draws=10) is None      # not the two-parameter pair it is exact for


def test_trap_runner_up_switch_probability_matches_monte_carlo():
    """The trap bench's diagnostic against sampling the noise, with the ridge/pocket written out from the
    notes (section 3.5) rather than taken from the backend."""
    from tasai.bench import ghost_optic, trap
    from tasai.config import load_config
    cfg, _ = load_config(data=ghost_optic.load_example("trap", None))
    pts = [(0.72, 0.58), (0.82, 0.64), (0.42, 0.42), (0.50, 0.46), (0.70, 0.522), (0.383, 0.348)]
    out = trap.runner_up_switch(cfg, pts)
    h, E = np.array(pts).T

    def model(off, ridge, pocket):
        return (0.3 + ridge * np.exp(-0.5 * ((E - (0.18 + 0.55 * h + off)) / 0.05) ** 2)
                + pocket * np.exp(-0.5 * ((h - 0.30) / 0.06) ** 2 - 0.5 * ((E - 0.75) / 0.04) ** 2))
    I4, I2, I3 = model(0, 120, 9), model(0.001, 119.4, 9), model(0.0005, 119.9, 0)
    y = I4 + 1.5 * np.random.default_rng(0).standard_normal((200_000, len(pts)))
    ll = {k: -np.sum((y - I) ** 2, axis=1) / (2 * 1.5 ** 2) for k, I in (("M2", I2), ("M3", I3))}
    frac = np.mean(np.log(0.15) + ll["M3"] > np.log(0.40) + ll["M2"])
    assert out["p_switch"] == pytest.approx(frac, abs=0.005)
    assert out["expected_gain_nats"]["M2"] == pytest.approx(np.sum((I4 - I2) ** 2) / (2 * 1.5 ** 2))
    assert 0.5 < out["p_switch"] < 0.8


def test_zero_information_refinement_abstains(tmp_path):
    """Fixed hypotheses and contrast_weight 0 leave the refinement policy nothing to rank: the planner
    abstains - one warning event naming the policy, then the run stops after the seeds with reason
    no_information - instead of letting the sequencer's tie-break (the window corner h = 0, E = 0.13) pass
    for a choice.  With a contrast term the same run measures its whole budget."""
    from tasai.bench.ghost_optic import load_example
    from tasai.config import load_config
    from tasai.run.controller import run_experiment
    from tasai.data.runlog import read_records
    cfg, _ = load_config(data=load_example("trap", None), overrides=["audit.auditor=none"])
    run_experiment(cfg, out=tmp_path / "a")
    warn = [r["data"] for r in read_records(tmp_path / "a") if r["kind"] == "event" and r["data"]["type"] == "warning"]
    assert len(warn) == 1 and warn[0]["data"]["event"] == "no_information"
    assert "info_rate" in warn[0]["data"]["detail"] and "abstains" in warn[0]["data"]["detail"]
    recs = read_records(tmp_path / "a")
    meas = [r for r in recs if r["kind"] == "measurement"]
    assert len(meas) == len(cfg.seeds) == 4              # the seeds only: no tie-break point measured
    assert all(abs(m["data"]["h"]) > 1e-9 or m["data"]["E"] > 0.2 for m in meas)
    stops = [r["data"]["data"] for r in recs if r["kind"] == "event" and r["data"]["type"] == "stopped"]
    assert len(stops) == 1 and stops[0]["reason"] == "no_information" and stops[0]["n_measurements"] == 4
    cfg, _ = load_config(data=load_example("trap", None), overrides=["refinement.options.contrast_weight=1.0",
                                                                      "audit.auditor=none"])
    res = run_experiment(cfg, out=tmp_path / "b")
    assert not [r for r in read_records(tmp_path / "b") if r["kind"] == "event" and r["data"]["type"] == "warning"]
    assert len(res.measurements) == cfg.run.budget
