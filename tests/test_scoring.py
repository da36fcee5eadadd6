"""The blind-reconstruction scorer against hand-computed cases."""
import numpy as np
import pytest

from tasai.planning.scoring import BlindScorer, idw_estimate, reconstruction_error, reference_grid


def test_reference_grid_includes_endpoints_h_major():
    H, E = reference_grid((0, 0.5), (0, 40), 30)
    assert len(H) == 900
    assert H[0] == 0 and H[-1] == 0.5 and E[0] == 0 and E[-1] == 40
    assert np.all(H[:30] == 0) and np.allclose(E[:30], np.linspace(0, 40, 30))


def test_no_observations_gives_zero_estimate_and_error_one():
    H, E = reference_grid((0, 1), (0, 10), 4)
    I = 1.0 + H
    assert np.all(idw_estimate([], [], [], H, E) == 0)
    assert reconstruction_error([], [], [], I, H, E) == pytest.approx(1.0)


def test_two_points_hand_computed():
    # ref (0,0): d2 = 0.1^2 = 0.01 to obs 1, 10^2/100 = 1 to obs 2; weights 1/d^2 = 100 and 1
    est = idw_estimate([0.1, 0.0], [0.0, 10.0], [1.0, 3.0], [0.0], [0.0])
    assert est[0] == pytest.approx((100 * 1.0 + 1 * 3.0) / 101)
    # power 4: weights 1/d^4 = 1e4 and 1
    est4 = idw_estimate([0.1, 0.0], [0.0, 10.0], [1.0, 3.0], [0.0], [0.0], power=4)
    assert est4[0] == pytest.approx((1e4 * 1.0 + 3.0) / (1e4 + 1))


def test_exact_hit_returns_the_observation():
    est = idw_estimate([0.2, 0.3, 0.2], [5.0, 5.0, 5.0], [7.0, 1.0, 9.0], [0.2, 0.25], [5.0, 5.0])
    assert est[0] == 7.0  # first coinciding observation
    assert est[1] == pytest.approx((7 + 1 + 9) / 3)  # all three at dH = 0.05: equal weights


def test_only_k_nearest_are_used():
    Ho = np.r_[np.full(8, 0.01), 5.0, 6.0]
    Eo = np.zeros(10)
    Io = np.r_[np.full(8, 2.0), 1e6, 1e6]
    assert idw_estimate(Ho, Eo, Io, [0.0], [0.0], k=8)[0] == pytest.approx(2.0)
    assert idw_estimate(Ho, Eo, Io, [0.0], [0.0], k=10)[0] > 2.0


def test_error_formula_and_clipping():
    # truth [1, 2] (and a negative one clipped to 0); estimate from exact hits [0.5, 3, -1 -> clipped 0]
    H = np.array([0.0, 1.0, 2.0])
    E = np.zeros(3)
    truth = np.array([1.0, 2.0, -4.0])
    err = reconstruction_error(H, E, [0.5, 3.0, -1.0], truth, H, E)
    assert err == pytest.approx((0.5 * 1 + 1.0 * 2 + 0.0) / (1 + 4 + 1e-12))
    perfect = reconstruction_error(H, E, truth, truth, H, E)
    assert perfect == 0.0


def test_blind_scorer_binds_truth():
    f = lambda H, E: 1.0 + 0 * H
    s = BlindScorer(f, (0, 1), (0, 10), n=5)
    assert s([0.5], [5.0], [1.0]) == pytest.approx(0.0)
    assert s([], [], []) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="differ in length"):
        s([0.1, 0.2], [1.0], [1.0])


# ------------------------------------------------------------------------------------------ blind benchmark
def test_blind_truths_match_the_reference_formulas():
    from tasai.bench.blind import Protocol, make_world
    H = np.linspace(0, 0.5, 7)
    E = np.linspace(0, 40, 7)
    L = lambda x, g: g / np.pi / (x ** 2 + g ** 2)
    w1 = 2 * 5 * (1 - np.cos(2 * np.pi * H))
    expect = {
        "single_branch": 0.01 + L(E - w1 - 0.1, 0.5),
        "two_branches": 0.01 + L(E - w1 - 0.1, 0.5) + 0.5 * L(E - 2 * 3 * (1 - np.cos(2 * np.pi * H)) - 5.1, 0.5),
        "weak_signal": 0.05 + 0.1 * L(E - w1, 0.5),
        "sharp_feature": 0.01 + L(E - w1, 0.1),
        "gap_mode": 0.01 + L(E - np.sqrt(4 + (10 * np.sin(np.pi * H)) ** 2), 0.5),
    }
    p = Protocol(n_h=5, n_e=5)
    for name, ref in expect.items():
        np.testing.assert_allclose(make_world(name, p).truth(H, E), ref, rtol=1e-10, err_msg=name)


def test_blind_benchmark_small_run():
    from tasai.bench import summarise
    from tasai.bench.blind import Protocol, run
    p = Protocol(budget=20, scenarios=["weak_signal", "pyspinw_single"], methods=["grid", "random", "physics"],
                 n_h=21, n_e=21, controller_pyspinw=False)
    out = run(p, [0, 1], lambda m: None)
    s = summarise(out)
    assert set(s) >= {"weak_signal/grid", "weak_signal/random", "weak_signal/physics", "pyspinw_single/grid"}
    assert s["pyspinw_single/physics"]["skipped"].startswith("skipped:")  # controller_pyspinw=False
    for r in out.runs:
        assert r["n_measurements"] == 20 and [k for k, _ in r["errors"]] == [5, 10, 15, 20]
        assert (r["measurements_to_threshold"] is not None) == r["success"]
    # random runs with different seeds differ; grid is seed-independent apart from the noise
    rr = [r for r in out.runs if r["method"] == "random"]
    assert rr[0]["errors"] != rr[1]["errors"]


def test_pyspinw_blind_world_is_reachable_and_physical():
    from tasai.bench.blind import Protocol, make_world
    w = make_world("pyspinw_single", Protocol(n_h=11, n_e=20))
    assert len(w.candidates) == 11 * 20                       # the whole window is kinematically reachable
    assert np.all((w.candidates.sigma_e > 0.1) & (w.candidates.sigma_e < 3.0))
    # S = 1 AFM chain: omega = 2 S J1 |sin(2 pi h)| = 5 meV at h = 1.25 (H = 0.25)
    E = np.linspace(1, 20, 381)
    I = w.truth(np.full_like(E, 0.25), E)
    assert abs(E[np.argmax(I)] - 5.0) < 0.2
