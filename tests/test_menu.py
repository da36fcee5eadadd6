"""The candidate menu: only vetted, reachable, non-repeated probes; G, sigma, families and flags."""
from __future__ import annotations

import numpy as np
import pytest

from tasai.config import FamilyConfig, MenuConfig, NoiseConfig
from tasai.instrument import InstrumentModel, Position, Reach, Resolution
from tasai.planning.menu import build_menu, competitor_names, menu_competitors, menu_point
from tasai.planning.policy import Dataset
from tasai.physics.window import Cut, make_candidates


class FakeInstrument(InstrumentModel):
    """Refuses E above ``e_max`` (a stand-in for a kinematic limit); simple (H, E) motor model."""

    def __init__(self, e_max=18.0, v_h=0.12, v_e=2.0, overhead=3.0):
        self.e_max, self.v_h, self.v_e, self.overhead = e_max, v_h, v_e, overhead

    def reachable(self, hkl, E):
        ok = np.asarray(E) <= self.e_max
        return Reach(ok, [None if o else f"E above {self.e_max}" for o in ok])

    def angles(self, hkl, E):
        return {}

    def resolution(self, hkl, E):
        n = len(E)
        return Resolution(np.tile(np.eye(4), (n, 1, 1)), ("Qx", "Qy", "E", "Qz"), np.full(n, 0.5), np.full(n, 0.1))

    def move_time(self, start, hkl, E):
        hkl = np.asarray(hkl, float)
        return np.maximum(np.abs(hkl[:, 0] - start.h) / self.v_h, np.abs(np.asarray(E) - start.E) / self.v_e) + self.overhead


def lor(E, E0, A, g=0.5):
    return A * g / ((E - E0) ** 2 + g ** 2)


class FakeState:
    """Ghost-optic-like models: A = acoustic only, B = acoustic + optic at 15, C = acoustic + bump at 10."""

    def __init__(self, posterior):
        self.posterior = posterior
        r = sorted(posterior, key=lambda n: -posterior[n])
        self.leader, self.runner_up = r[0], (r[1] if len(r) > 1 else None)

    def predict(self, name, hkl, E, sigma_e):
        E = np.asarray(E, float)
        base = lor(E, 5.0, 100.0) + 0.1
        if name == "B":
            return base + lor(E, 15.0, 5.0)
        if name == "C":
            return base + lor(E, 10.0, 3.0)
        return base


NOISE = NoiseConfig(kind="gaussian", gaussian_var_slope=0.03, gaussian_var_offset=0.10, gaussian_ref_min=0.1)


def setup(n_e=401, e_max_reach=18.0, measured=(4.25, 4.75, 5.25, 5.75)):
    cut = Cut(np.zeros(3), np.array([1.0, 0.0, 0.0]), (1.0, 1.0), (0.0, 20.0))
    E = np.linspace(0, 20, n_e)
    inst = FakeInstrument(e_max=e_max_reach)
    cands = make_candidates(cut, np.ones(n_e), E, None)  # unfiltered on purpose: the menu must re-check
    data = Dataset.empty()
    for e in measured:
        data.append(1.0, (1.0, 0.0, 0.0), e, 1.0, 0.3, 60.0, "seed")
    return cut, inst, cands, data


def sigma_of(I):
    from tasai.planning.menu import _predict_sigma
    return _predict_sigma(I, 60.0, NOISE)


def test_menu_items_are_reachable_unmeasured_and_bounded():
    cut, inst, cands, data = setup(e_max_reach=14.0)
    cfg = MenuConfig(n_items=8, exclusion_h=0.06, exclusion_e=0.35)
    st = FakeState({"A": 0.9, "B": 0.1})
    m = build_menu(st, cands, data, Position(1, 0, 0, 5), inst, cfg, NOISE, 60.0, 3, "run")
    assert m.id == "run-b003" and m.leader == "A" and m.competitors == ["B"]
    assert 0 < len(m.items) <= 8
    assert [it.id for it in m.items] == [f"D{i:02d}" for i in range(len(m.items))]
    for it in m.items:
        assert it.E <= 14.0                                  # the instrument's veto is re-applied
        assert np.min(np.abs(it.E - data.E)) >= 0.35         # nothing next to a measured point
        assert any(np.isclose(it.E, cands.E))                # drawn from the candidates, never invented
    # the optic peak (15) is unreachable here, so the best rows sit on the optic tail below 14
    assert max(it.G["B"] for it in m.items) > 0


def test_G_sigma_and_score_follow_the_formula():
    cut, inst, cands, data = setup()
    cfg = MenuConfig(n_items=5, exclusion_e=0.35)
    st = FakeState({"A": 0.95, "B": 0.05})
    m = build_menu(st, cands, data, Position(1, 0, 0, 5), inst, cfg, NOISE, 60.0, 0, "r")
    top = m.items[0]
    assert abs(top.E - 15.0) < 1e-9                          # G peaks on the optic branch
    IA, IB = FakeState({"A": 1}).predict("A", None, np.array([15.0]), None), st.predict("B", None, np.array([15.0]), None)
    sig = float(sigma_of(IA)[0])
    expected = np.sqrt(0.03 * max(IA[0], 0.1) + 0.10)          # the gaussian model, I_ref = the leader's I
    assert np.isclose(sig, expected, rtol=1e-6)
    assert np.isclose(top.sigma, sig)
    assert np.isclose(top.G["B"], (IB[0] - IA[0]) ** 2 / (2 * sig ** 2))
    assert np.isclose(top.score, top.G["B"])                 # move_weight = 0: score = G
    assert top.predicted == pytest.approx({"A": IA[0], "B": IB[0]})
    scores = [it.score for it in m.items]
    assert scores == sorted(scores, reverse=True)
    # the move cost is the instrument model's
    assert np.isclose(top.move_time, inst.move_time(Position(1, 0, 0, 5), np.array([[1.0, 0, 0]]), np.array([15.0]))[0])


def test_diversity_and_move_weight():
    cut, inst, cands, data = setup()
    st = FakeState({"A": 0.95, "B": 0.05})
    m = build_menu(st, cands, data, Position(1, 0, 0, 5), inst, MenuConfig(n_items=6, exclusion_e=0.35, diversity_e=1.0),
                   NOISE, 60.0, 0, "r")
    E = np.array([it.E for it in m.items])
    d = np.abs(E[:, None] - E[None, :]) + np.eye(len(E)) * 99
    assert d.min() >= 1.0
    m2 = build_menu(st, cands, data, Position(1, 0, 0, 5), inst, MenuConfig(n_items=6, exclusion_e=0.35, move_weight=1.0),
                    NOISE, 60.0, 0, "r")
    for it in m2.items:
        assert np.isclose(it.score, max(it.G.values()) / (1 + it.move_time))


def test_families_and_falsification_flag():
    cut, inst, cands, data = setup()
    fams = [FamilyConfig(name="optic", e_min=11.0, falsification=True), FamilyConfig(name="acoustic", e_max=11.0)]
    cfg = MenuConfig(n_items=12, exclusion_e=0.35, families=fams, falsify_z=2.0)
    st = FakeState({"A": 0.95, "B": 0.05})
    m = build_menu(st, cands, data, Position(1, 0, 0, 5), inst, cfg, NOISE, 60.0, 0, "r")
    for it in m.items:
        z = np.sqrt(2 * it.G["B"])
        assert it.family == ("optic" if it.E >= 11 else "acoustic")
        assert it.is_falsification_probe == (it.E >= 11 and z >= 2.0)
    assert any(it.is_falsification_probe for it in m.items)
    # default: one falsification family covering the window
    m0 = build_menu(st, cands, data, Position(1, 0, 0, 5), inst, MenuConfig(exclusion_e=0.35), NOISE, 60.0, 0, "r")
    assert {it.family for it in m0.items} == {"window"}
    assert all(it.is_falsification_probe == (np.sqrt(2 * it.G["B"]) >= 2.0) for it in m0.items)


def test_competitors_runner_up_versus_all():
    cut, inst, cands, data = setup()
    st = FakeState({"A": 0.6, "B": 0.3, "C": 0.1})
    assert competitor_names(st, "runner_up") == ["B"]
    assert competitor_names(st, "all") == ["B", "C"]
    assert competitor_names(FakeState({"A": 0.9, "B": 0.1, "C": 1e-9}), "all") == ["B"]
    with pytest.raises(ValueError, match="runner_up"):
        competitor_names(st, "every")
    m = build_menu(st, cands, data, Position(1, 0, 0, 5), inst, MenuConfig(exclusion_e=0.35), NOISE, 60.0, 0, "r",
                   competitors="all")
    assert m.competitors == ["B", "C"] and all(set(it.G) == {"B", "C"} for it in m.items)
    assert any(abs(it.E - 10.0) < 0.3 for it in m.items)     # C's falsifier is offered too
    m1 = build_menu(st, cands, data, Position(1, 0, 0, 5), inst, MenuConfig(exclusion_e=0.35), NOISE, 60.0, 0, "r")
    assert all(set(it.G) == {"B"} for it in m1.items)


def test_menu_competitors_choice_and_edge_cases():
    class Aud:
        menu_competitors = "all"
    assert menu_competitors(MenuConfig(), Aud()) == "all"
    assert menu_competitors(MenuConfig(), object()) == "runner_up"
    assert menu_competitors(MenuConfig(competitors="runner_up"), Aud()) == "runner_up"
    cut, inst, cands, data = setup()
    single = FakeState({"A": 1.0})
    m = build_menu(single, cands, data, Position(1, 0, 0, 5), inst, MenuConfig(), NOISE, 60.0, 0, "r")
    assert m.items == [] and m.competitors == []
    # everything measured already -> empty menu, not an error
    cut, inst, cands, data = setup(n_e=11, measured=list(np.linspace(0, 20, 11)))
    m = build_menu(FakeState({"A": 0.5, "B": 0.5}), cands, data, Position(1, 0, 0, 5), inst, MenuConfig(), NOISE, 60.0, 0, "r")
    assert m.items == []


def test_planned_points_are_excluded_and_menu_point_lookup():
    cut, inst, cands, data = setup()
    st = FakeState({"A": 0.95, "B": 0.05})
    m = build_menu(st, cands, data, Position(1, 0, 0, 5), inst, MenuConfig(exclusion_e=0.35), NOISE, 60.0, 0, "r",
                   planned=[(1.0, 15.0)])
    assert all(abs(it.E - 15.0) >= 0.35 for it in m.items)
    H, E, hkl = menu_point(m, "D00", cut)
    assert H == pytest.approx(1.0) and E == m.items[0].E
    with pytest.raises(KeyError, match="not on menu"):
        menu_point(m, "D99", cut)


def test_menu_is_vectorised_fast():
    import time
    cut = Cut(np.zeros(3), np.array([1.0, 1.0, 0.0]), (0.0, 0.5), (0.0, 20.0))
    HH, EE = np.meshgrid(np.linspace(0, 0.5, 101), np.linspace(0, 20, 181), indexing="ij")
    cands = make_candidates(cut, HH.ravel(), EE.ravel(), None)
    data = Dataset.empty()
    for h, e in zip(np.linspace(0, 0.5, 60), np.linspace(1, 19, 60)):
        data.append(h, (h, h, 0), e, 1.0, 0.3, 60.0, "physics")
    st = FakeState({"A": 0.6, "B": 0.3, "C": 0.1})
    inst = FakeInstrument(e_max=30)
    t0 = time.perf_counter()
    m = build_menu(st, cands, data, Position(0, 0, 0, 5), inst, MenuConfig(exclusion_h=0.03, exclusion_e=0.4), NOISE,
                   60.0, 0, "r", competitors="all")
    dt = time.perf_counter() - t0
    assert len(m.items) == 12
    assert dt < 0.5, dt


def test_contrast_is_the_menu_formula():
    """tasai.planning.menu.contrast (also used to label exploration picks) gives each menu row's G, prediction and sigma."""
    from tasai.planning.menu import contrast
    cut, inst, cands, data = setup()
    st = FakeState({"A": 0.6, "B": 0.3, "C": 0.1})
    m = build_menu(st, cands, data, Position(1, 0, 0, 5), inst, MenuConfig(n_items=6, exclusion_e=0.35,
                                                                          competitors="all"),
                   NOISE, 60.0, 0, "r", competitors="all")
    hkl = np.array([[it.h, it.k, it.l] for it in m.items])
    E = np.array([it.E for it in m.items])
    G, pred, sigma = contrast(st, ["A", "B", "C"], hkl, E, np.zeros(len(E)), NOISE, 60.0)
    assert G.shape == (2, len(E)) and pred.shape == (3, len(E))
    for i, it in enumerate(m.items):
        assert G[0, i] == pytest.approx(it.G["B"], rel=1e-12) and G[1, i] == pytest.approx(it.G["C"], rel=1e-12)
        assert sigma[i] == pytest.approx(it.sigma, rel=1e-12)
        assert pred[0, i] == pytest.approx(it.predicted["A"], rel=1e-12)
    dI = pred[1] - pred[0]
    assert np.allclose(G[0], dI ** 2 / (2 * sigma ** 2))          # no fits: no predictive variance


# ------------------------------------------------------------------------------ refit-aware falsification value


def _bilayer_after_seeds():
    """The bilayer example's engine fitted to its three seeds, measured without noise from the truth."""
    from tasai.bench.ghost_optic import load_example
    from tasai.config import load_config
    from tasai.inference import InferenceEngine, build_candidates
    from tasai.physics.observation import truth_observation
    from tasai.physics.window import grid_candidates
    from tasai.bench.ghost_optic import apply_rival_rule
    raw = load_example("bilayer", None)
    apply_rival_rule(raw, "fixed", "bilayer")     # the paper's pair: the closed form below needs it
    cfg, _ = load_config(data=raw)
    t = cfg.instrument.truth
    truth = truth_observation(cfg)
    cut = Cut.from_config(cfg.window)
    seeds = make_candidates(cut, np.array([s[0] for s in cfg.seeds]), np.array([s[1] for s in cfg.seeds]), None)
    I = truth.intensity(dict(t.params), seeds.hkl, seeds.E, seeds.sigma_e)
    data = Dataset.empty()
    for i in range(len(I)):
        data.append(seeds.H[i], seeds.hkl[i], seeds.E[i], I[i], sigma_of(I[i:i + 1])[0], 60.0, "seed")
    models = build_candidates(cfg)
    eng = InferenceEngine(models, cfg.inference, np.random.default_rng(0))
    st = eng.update(data, np.zeros(len(I)))
    return cfg, eng, st, data, grid_candidates(cut, 26, 45, None), models


def test_added_point_chi2_is_the_refitted_minimum():
    """Against an independent global minimisation (scipy, 60 starts over the bounds) of the same chi2 with
    the point added, and the closed form for a fixed hypothesis."""
    from scipy.optimize import minimize
    cfg, eng, st, data, cands, models = _bilayer_after_seeds()
    m = next(x for x in models if x.name == "M_A")
    hkl = np.array([[0.065, 0.065, 0.16], [0.24, 0.24, 0.16], [0.46, 0.46, 0.16]])
    E = np.array([1.833, 8.6, 16.87])
    y = st.predict("M_B", hkl, E, np.zeros(3))
    s = sigma_of(y)
    got = eng.added_point_chi2("M_A", data, np.zeros(len(data)), hkl, E, y, s)
    lo, hi, _, _ = m.arrays()
    rng = np.random.default_rng(1)
    for i in range(3):
        Hk, Ek, Ik, Sk = (np.vstack([data.hkl, hkl[i:i + 1]]), np.append(data.E, E[i]), np.append(data.I, y[i]),
                          np.append(data.sigma, s[i]))

        def chi2(x, Hk=Hk, Ek=Ek, Ik=Ik, Sk=Sk):
            p = {**m.fixed, **dict(zip(m.free, x))}
            return float(np.sum(((Ik - m.obs.intensity(p, Hk, Ek, np.zeros(len(Ek)))) / Sk) ** 2))
        best = min(minimize(chi2, lo + (hi - lo) * rng.uniform(size=len(lo)), bounds=list(zip(lo, hi)),
                            method="L-BFGS-B").fun for _ in range(60))
        f = st.fits["M_A"]
        p0 = {**m.fixed, **f.values}
        c0 = float(np.sum(((data.I - m.obs.intensity(p0, data.hkl, data.E, np.zeros(len(data)))) / data.sigma) ** 2))
        assert got[i] == pytest.approx(best - c0, rel=2e-3, abs=2e-3)
        assert got[i] > 0
    # the seeds alone cannot pin the monolayer's J_par - amplitude trade: at the low-H optic point the
    # refitted leader absorbs far more than the linear (Laplace) predictive variance says
    from tasai.planning.menu import contrast
    G, _, _ = contrast(st, ["M_A", "M_B"], hkl[:1], E[:1], np.zeros(1), NOISE, 60.0)
    assert 0.5 * got[0] < 0.75 * G[0, 0]
    # fixed hypothesis: exact
    fixed = type(m)(name="F", obs=m.obs, free=[], bounds={}, fixed={**m.fixed, **f.values}, prior=1.0)
    eng._by_name["F"] = fixed
    I_f = m.obs.intensity(fixed.fixed, hkl, E, np.zeros(3))
    assert np.allclose(eng.added_point_chi2("F", data, None, hkl, E, y, s), ((y - I_f) / s) ** 2)


def test_menu_refit_rows_rescore_with_the_refitted_leader():
    from tasai.planning.menu import predictive_variance
    cfg, eng, st, data, cands, models = _bilayer_after_seeds()
    inst = FakeInstrument(e_max=100.0)
    calls = []

    def refit(name, hkl, E, y, sigma, sigma_e):
        calls.append((name, len(E)))
        return eng.added_point_chi2(name, data, np.zeros(len(data)), hkl, E, y, sigma, sigma_e)

    base = MenuConfig(n_items=6, exclusion_h=0.03, exclusion_e=0.4, diversity_h=0.03, diversity_e=0.5,
                      falsify_z=0.316, refit_rows=0)
    lin = build_menu(st, cands, data, Position(0.24, 0.24, 0.16, 7.6), inst, base, NOISE, 60.0, 1, "r", refit=refit)
    assert not calls                                               # refit_rows = 0: the linear formula only
    cfg_r = base.model_copy(update={"refit_rows": 16})
    ref = build_menu(st, cands, data, Position(0.24, 0.24, 0.16, 7.6), inst, cfg_r, NOISE, 60.0, 1, "r", refit=refit)
    assert calls == [("M_A", 16)]                                  # the leader, refitted on 16 rows
    assert len(ref.items) == 6 and ref.leader == "M_A"
    for it in ref.items:                                           # each row's G is the refitted value
        hkl = np.array([[it.h, it.k, it.l]])
        y = np.array([it.predicted["M_B"]])
        s = np.sqrt(sigma_of(y) ** 2 + predictive_variance(st, "M_B", hkl, np.array([it.E]), np.zeros(1)))
        d = eng.added_point_chi2("M_A", data, np.zeros(len(data)), hkl, np.array([it.E]), y, s)
        assert it.G["M_B"] == pytest.approx(0.5 * d[0], rel=1e-9)
    assert max(it.G["M_B"] for it in ref.items) < max(it.G["M_B"] for it in lin.items)
    assert [it.G["M_B"] for it in ref.items] == sorted((it.G["M_B"] for it in ref.items), reverse=True)
    # a leader without free parameters keeps the linear value (the controller's refit returns None)
    same = build_menu(st, cands, data, Position(0.24, 0.24, 0.16, 7.6), inst, cfg_r, NOISE, 60.0, 1, "r",
                      refit=lambda *a: None)
    assert [(i.h, i.E, i.G) for i in same.items] == [(i.h, i.E, i.G) for i in lin.items]


class FittedState(FakeState):
    """FakeState with fits: A's intensity gradient (1, E/10) with covariance diag(0.5, 0.2), B's (2, 0)
    with diag(0.3, 1): the menu's predictive variances are known in closed form."""

    class _Fit:
        def __init__(self, cov):
            self.cov, self.cov_plan, self.free = np.asarray(cov, float), None, ["a", "b"]

    def __init__(self, posterior):
        super().__init__(posterior)
        self.fits = {"A": self._Fit(np.diag([0.5, 0.2])), "B": self._Fit(np.diag([0.3, 1.0]))}

    def gradient(self, name, hkl, E, sigma_e):
        E = np.asarray(E, float)
        return np.c_[np.ones_like(E), E / 10.0] if name == "A" else np.c_[np.full_like(E, 2.0), np.zeros_like(E)]


def test_predictive_variance_enters_g_as_stated():
    cut, inst, cands, data = setup()
    st = FittedState({"A": 0.9, "B": 0.1})
    on = build_menu(st, cands, data, Position(1, 0, 0, 5), inst, MenuConfig(n_items=6, exclusion_e=0.35), NOISE,
                    60.0, 0, "r")
    off = build_menu(st, cands, data, Position(1, 0, 0, 5), inst,
                     MenuConfig(n_items=6, exclusion_e=0.35, predictive_variance=False), NOISE, 60.0, 0, "r")
    for it in on.items:
        IA, IB = it.predicted["A"], it.predicted["B"]
        vA = 0.5 + 0.2 * (it.E / 10.0) ** 2
        vB = 0.3 * 4.0
        s2 = 0.03 * max(IA, 0.1) + 0.10
        assert it.G["B"] == pytest.approx((IB - IA) ** 2 / (2 * (s2 + vA + vB)), rel=1e-9)
    for it in off.items:
        s2 = 0.03 * max(it.predicted["A"], 0.1) + 0.10
        assert it.G["B"] == pytest.approx((it.predicted["B"] - it.predicted["A"]) ** 2 / (2 * s2), rel=1e-9)
    assert on.items[0].G["B"] < off.items[0].G["B"]
