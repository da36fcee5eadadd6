"""Discovery policies: grid, random, bare and enhanced Log-GP."""
import numpy as np
import pytest

from tasai.config import InstrumentConfig
from tasai.errors import UsageError
from tasai.instrument import Position
from tasai.plugins import Registry, get_plugin_manager
from tasai.planning.policy import Dataset, LoopContext, Proposal
from tasai.physics.tas import TASModel
from tasai.physics.window import Cut, grid_candidates
from tasai_plugins.policies.basic import boustrophedon_nodes, grid_shape
from tasai_plugins.policies.loggp import EnhancedLogGPPolicy, decile_clamp, taper_weight

POLICIES = ("grid", "random", "loggp", "enhanced_loggp")


@pytest.fixture(scope="module")
def reg():
    return Registry(get_plugin_manager(load_entrypoints=False))


@pytest.fixture(scope="module")
def world():
    cut = Cut(np.zeros(3), np.array([1.0, 0, 0]), (0.0, 0.5), (0.0, 40.0))
    inst = TASModel(InstrumentConfig(kinematics="none"), cut_direction=cut.direction)
    cands = grid_candidates(cut, 31, 41, inst)
    return cut, inst, cands


def truth(H, E):
    return 0.01 + 0.5 / np.pi / ((E - 10 * (1 - np.cos(2 * np.pi * H)) - 0.1) ** 2 + 0.25)


def ctx_for(world, data, rng, planned=()):
    cut, inst, cands = world
    return LoopContext(cut=cut, data=data, instrument=inst, position=Position(0, 0, 0, 5.0), rng=rng,
                       candidates=cands, count_time=60.0, planned=list(planned))


def measure(data, p, rng):
    c = rng.poisson(truth(p.H, p.E) * 6000)
    data.append(p.H, p.hkl, p.E, c / 6000, np.sqrt(max(c, 1)) / 6000, 60.0, p.phase)


def drive(world, policy, n, seed, batch=1):
    rng = np.random.default_rng(seed)
    data = Dataset.empty()
    props = []
    while len(data) < n:
        ps = policy.suggest(ctx_for(world, data, rng), min(batch, n - len(data)))
        assert ps
        for p in ps:
            props.append(p)
            measure(data, p, rng)
    return data, props


def test_registered_with_options(reg):
    for name in POLICIES:
        assert reg.get("discovery", name).options is not None
    with pytest.raises(UsageError, match="taper"):
        reg.create("discovery", "enhanced_loggp", taper="sideways")
    with pytest.raises(UsageError, match="grid_points"):
        reg.create("discovery", "enhanced_loggp", grid_points=-1)
    # the bare variant's taper is an option (the reference's bilayer explorer), off by default; a bad value
    # and an unknown option are still refused
    assert reg.create("discovery", "loggp").opt.taper == "none"
    with pytest.raises(UsageError, match="taper"):
        reg.create("discovery", "loggp", taper="sideways")
    assert reg.create("discovery", "loggp").opt.target == "none"       # targeting is opt-in
    with pytest.raises(UsageError, match="target"):
        reg.create("discovery", "loggp", target="truth")
    with pytest.raises(UsageError):
        reg.create("discovery", "loggp", clamp="decile")     # the bare variant has no clamp
    with pytest.raises(UsageError):
        reg.create("discovery", "loggp", grid_points=5)      # ... and no grid


@pytest.mark.parametrize("name", POLICIES)
def test_inside_candidates_no_repeats_deterministic(reg, world, name):
    _, _, cands = world
    d1, p1 = drive(world, reg.create("discovery", name), 45, seed=3, batch=3)
    d2, p2 = drive(world, reg.create("discovery", name), 45, seed=3, batch=3)
    keys = {(h, e) for h, e in zip(cands.H, cands.E)}
    assert all((p.H, p.E) in keys for p in p1)
    assert len({(p.H, p.E) for p in p1}) == len(p1)            # never re-measures a candidate
    assert [(p.H, p.E) for p in p1] == [(p.H, p.E) for p in p2]
    assert all(p.policy == name for p in p1)
    assert all(p.phase in ("grid", "discovery") for p in p1)


@pytest.mark.parametrize("name", ("loggp", "enhanced_loggp"))
def test_fresh_instance_reproduces_choices(reg, world, name):
    """Resume: a new policy given the same data makes the same choice as the one that ran all along."""
    pol = reg.create("discovery", name)
    data, _ = drive(world, pol, 40, seed=1)
    rng_a, rng_b = np.random.default_rng(9), np.random.default_rng(9)
    a = pol.suggest(ctx_for(world, data, rng_a), 4)
    fresh = reg.create("discovery", name)
    fresh.load_state_dict(pol.state_dict())
    b = fresh.suggest(ctx_for(world, data, rng_b), 4)
    assert [(p.H, p.E, p.score) for p in a] == [(p.H, p.E, p.score) for p in b]


def test_random_uses_ctx_rng(reg, world):
    pol = reg.create("discovery", "random")
    a = pol.suggest(ctx_for(world, Dataset.empty(), np.random.default_rng(0)), 5)
    b = pol.suggest(ctx_for(world, Dataset.empty(), np.random.default_rng(0)), 5)
    c = pol.suggest(ctx_for(world, Dataset.empty(), np.random.default_rng(1)), 5)
    assert [(p.H, p.E) for p in a] == [(p.H, p.E) for p in b] != [(p.H, p.E) for p in c]


def test_planned_points_are_avoided(reg, world):
    _, _, cands = world
    pol = reg.create("discovery", "grid", n_points=9)
    first = pol.suggest(ctx_for(world, Dataset.empty(), np.random.default_rng(0)), 3)
    nxt = pol.suggest(ctx_for(world, Dataset.empty(), np.random.default_rng(0), planned=first), 3)
    assert not {(p.H, p.E) for p in first} & {(p.H, p.E) for p in nxt}


def test_boustrophedon_checkerboard():
    assert grid_shape(25, True) == (7, 7) and grid_shape(26, True) == (9, 9) and grid_shape(300, False) == (17, 17)
    H, E = boustrophedon_nodes((0, 1), (0, 2), 3, 3, True)
    # rows of constant E, alternating H direction, (i + j) even only
    assert list(zip(H, E)) == [(0, 0), (1, 0), (0.5, 1), (0, 2), (1, 2)]
    H, E = boustrophedon_nodes((0, 1), (0, 1), 3, 2, False)
    assert list(H) == [0, 0.5, 1, 1, 0.5, 0]


def test_grid_policy_order_then_maximin(reg, world):
    pol = reg.create("discovery", "grid", n_points=4)
    data, props = drive(world, pol, 6, seed=0)
    assert [(p.H, p.E) for p in props[:4]] == [(0.0, 0.0), (0.5, 0.0), (0.5, 40.0), (0.0, 40.0)]
    assert all(p.phase == "grid" for p in props)
    # maximin fill after the 4 corners: the centre of the window first
    assert (props[4].H, props[4].E) == (0.25, 20.0)


def test_taper_values():
    u = np.array([0.0, 0.05, 0.1, 0.5, 0.9, 0.95, 1.0, 0.025])
    w = taper_weight(u, 0.1)
    np.testing.assert_allclose(w[:7], [0, 0.5, 1, 1, 1, 0.5, 0], atol=1e-12)
    assert w[7] == pytest.approx(0.5 * (1 - np.cos(np.pi * 0.25)))


def test_enhanced_grid_phase_then_active(reg, world):
    pol = reg.create("discovery", "enhanced_loggp", grid_points=25)
    data, props = drive(world, pol, 30, seed=0)
    assert [p.phase for p in props] == ["grid"] * 25 + ["discovery"] * 5
    # active picks avoid the tapered edges: w(E) = 0 at both energy limits
    assert all(0 < p.E < 40 for p in props[25:])


def test_ellipse_exclusion_uses_candidate_resolution(world):
    cut, inst, cands = world
    c2 = cands.subset(np.arange(len(cands)))
    c2.sigma_e = np.where(c2.H < 0.25, 2.0, 0.0)   # 6 meV half-axis on the left, the 1.2 meV floor on the right
    pol = EnhancedLogGPPolicy(grid_points=0)
    data = Dataset.empty()
    for h, e in [(0.1, 20.0), (0.4, 20.0)]:
        data.append(h, cut.hkl([h])[0], e, 0.2, 0.01, 60.0, "discovery")
    ctx = LoopContext(cut=cut, data=data, instrument=inst, position=Position(0, 0, 0, 5), rng=np.random.default_rng(0),
                      candidates=c2, count_time=60.0)
    d = pol.ellipse_dmin(ctx)
    def at(h, e):
        return d[np.flatnonzero(np.isclose(c2.H, h) & np.isclose(c2.E, e))[0]]
    assert at(0.1, 25.0) < 1 and at(0.1, 27.0) > 1                 # |dE| 5 < 6 consumed, 7 > 6 free
    assert at(0.4, 21.0) < 1 and at(0.4, 22.0) > 1                 # floor 0.03 * 40 = 1.2 meV
    assert at(0.1 + 1 / 60, 20.0) > 1 and at(0.1, 20.0) == 0   # H half-axis 0.03 * 0.5 = 0.015 < spacing 1/60
    ok, how = pol.eligible(ctx, np.zeros(len(c2), bool), [], 1)
    assert not ok[np.flatnonzero(np.isclose(c2.H, 0.1) & np.isclose(c2.E, 24.0))[0]]
    props = pol.suggest(ctx, 6)
    for p in props:
        for h, e in [(0.1, 20.0), (0.4, 20.0)]:
            ae = 6.0 if p.H < 0.25 else 1.2
            assert ((p.H - h) / 0.015) ** 2 + ((p.E - e) / ae) ** 2 >= 1


def test_bare_loggp_has_no_taper(reg, world):
    """Bare Log-GP with data in the interior goes for the edges/corners the taper would suppress."""
    pol = reg.create("discovery", "loggp")
    rng = np.random.default_rng(0)
    data = Dataset.empty()
    cut = world[0]
    for h in (0.15, 0.25, 0.35):
        for e in (10.0, 20.0, 30.0):
            data.append(h, cut.hkl([h])[0], e, 0.05, 0.005, 60.0, "grid")
    p = pol.suggest(ctx_for(world, data, rng), 1)[0]
    assert p.E in (0.0, 40.0) or p.H in (0.0, 0.5)


def test_motion_term_prefers_nearby(reg, world):
    far = reg.create("discovery", "enhanced_loggp", grid_points=0)
    near = reg.create("discovery", "enhanced_loggp", grid_points=0, motion_weight=5.0)
    data, _ = drive(world, reg.create("discovery", "grid", n_points=16), 16, seed=0)
    rng = np.random.default_rng(0)
    ctx = ctx_for(world, data, rng)
    ctx.position = Position(0.5, 0, 0, 38.0)
    pf, pn = far.suggest(ctx, 1)[0], near.suggest(ctx, 1)[0]
    mt = lambda p: world[1].move_time(ctx.position, np.array([p.hkl]), np.array([p.E]))[0]
    assert mt(pn) <= mt(pf)


def test_decile_clamp():
    assert decile_clamp(np.ones(5)) is None
    I = np.r_[np.full(80, 0.01), np.linspace(0.1, 1.0, 20)]
    bkg, tau = decile_clamp(I)
    assert bkg == pytest.approx(0.01)
    assert 0.01 < tau < 1.0


@pytest.mark.parametrize("name", POLICIES)
def test_fixed_q_window(reg, name):
    """A 1-D energy scan (h_min == h_max, as the ghost-optic toy) works for every policy."""
    cut = Cut(np.zeros(3), np.array([1.0, 0, 0]), (0.3, 0.3), (0.0, 20.0))
    inst = TASModel(InstrumentConfig(kinematics="none"), cut_direction=cut.direction)
    cands = grid_candidates(cut, 1, 401, inst)
    pol = reg.create("discovery", name, **({"n_points": 10} if name == "grid" else {}))
    rng = np.random.default_rng(0)
    data = Dataset.empty()
    seen = []
    for _ in range(8):
        ctx = LoopContext(cut=cut, data=data, instrument=inst, position=Position(0.3, 0, 0, 5.0), rng=rng,
                          candidates=cands, count_time=60.0)
        for p in pol.suggest(ctx, 2):
            assert p.H == 0.3 and 0 <= p.E <= 20
            seen.append(p.E)
            I = 0.1 + 100 * 0.5 / np.pi / ((p.E - 5) ** 2 + 0.25)
            data.append(p.H, p.hkl, p.E, I, np.sqrt(I / 60), 60.0, p.phase)
    assert len(set(seen)) == len(seen) == 16


def test_resolution_derived_h_half_axis():
    """Along (H,H,0) through the origin Q is parallel to the cut, so sigma_H = sqrt((M^-1)_QxQx) / |q_d|."""
    from tasai.config import builtin_config, validate_config
    cfg = validate_config(builtin_config("pilot"))
    cut = Cut.from_config(cfg.window)
    tas = TASModel(cfg.instrument, cut_direction=cut.direction)
    c = grid_candidates(cut, 9, 8, tas)
    ctx = LoopContext(cut=cut, data=Dataset.empty(), instrument=tas, position=Position(0, 0, 0, 5),
                      rng=np.random.default_rng(0), candidates=c, count_time=60.0)
    pol = EnhancedLogGPPolicy(exclusion_h_mode="resolution", exclusion_h=1e-3)
    s = pol.sigma_h(ctx)
    C = np.linalg.inv(tas.resolution(c.hkl, c.E).matrix)
    qd = np.linalg.norm(tas.q_sample(cut.direction.reshape(1, 3))[0])
    np.testing.assert_allclose(s, np.sqrt(C[:, 0, 0]) / qd, rtol=1e-10)
    ah, ae = pol.half_axes(ctx)
    np.testing.assert_allclose(ah, np.maximum(1e-3, 3 * s))
    np.testing.assert_allclose(ae, np.maximum(0.03 * (30 - 0.5), 3 * c.sigma_e))
    # a kinematics-free toy has no resolution: a clear error, not a silent fallback
    toy = TASModel(InstrumentConfig(kinematics="none"), cut_direction=cut.direction)
    ctx.instrument = toy
    with pytest.raises(UsageError, match="exclusion_h_mode"):
        EnhancedLogGPPolicy(exclusion_h_mode="resolution").sigma_h(ctx)


# ------------------------------------------------------------------------------------ bare Log-GP options


def interior_data(world):
    cut = world[0]
    data = Dataset.empty()
    for h in (0.15, 0.25, 0.35):
        for e in (10.0, 20.0, 30.0):
            data.append(h, cut.hkl([h])[0], e, 0.05, 0.005, 60.0, "grid")
    return data


def test_bare_taper_keeps_picks_off_the_energy_edges(reg, world):
    """The same data that sends the plain bare explorer to an edge (test above): with the energy taper the
    pick is inside the untapered E range's support (weight 0 at E = 0 and 40)."""
    pol = reg.create("discovery", "loggp", taper="energy")
    p = pol.suggest(ctx_for(world, interior_data(world), np.random.default_rng(0)), 1)[0]
    assert 0.0 < p.E < 40.0


def test_bare_delta_variance_score(reg, world):
    """score = "delta_variance": the pick maximises s^2 e^(2 mu) (the linearised sigma_I^2) and reports it."""
    pol = reg.create("discovery", "loggp", score="delta_variance", epsilon=0.1)
    data, _ = drive(world, reg.create("discovery", "grid", n_points=16), 16, seed=0)
    ctx = ctx_for(world, data, np.random.default_rng(0))
    p = pol.suggest(ctx, 1)[0]
    _, cache = pol.fitted_cache(ctx)
    mu, var = cache.latent()
    s = np.where(taken_mask_for(ctx), -np.inf, var * np.exp(2 * mu))
    j = int(np.argmax(s))
    assert (p.H, p.E) == (ctx.candidates.H[j], ctx.candidates.E[j])
    assert p.score == pytest.approx(s[j], rel=1e-9)
    plain = reg.create("discovery", "loggp", epsilon=0.1).suggest(ctx, 1)[0]
    assert plain.score == pytest.approx(var[np.flatnonzero((ctx.candidates.H == plain.H)
                                                           & (ctx.candidates.E == plain.E))[0]], rel=1e-9)


def taken_mask_for(ctx):
    from tasai_plugins.policies.basic import taken_mask
    return taken_mask(ctx)


def test_bare_motion_term_prefers_nearby(reg, world):
    data, _ = drive(world, reg.create("discovery", "grid", n_points=16), 16, seed=0)
    ctx = ctx_for(world, data, np.random.default_rng(0))
    ctx.position = Position(0.5, 0, 0, 38.0)
    pf = reg.create("discovery", "loggp").suggest(ctx, 1)[0]
    pn = reg.create("discovery", "loggp", motion_weight=5.0).suggest(ctx, 1)[0]
    mt = lambda p: world[1].move_time(ctx.position, np.array([p.hkl]), np.array([p.E]))[0]
    assert mt(pn) < mt(pf)


def test_bare_box_exclusions(reg, world):
    """No pick inside the (0.03, 4) box of a measured point, no two picks of a batch (or a pick and a planned
    point) inside the (0.05, 6) batch box; without the boxes the same data gives picks inside them."""
    data = interior_data(world)
    cut = world[0]
    planned = [Proposal(H=0.45, E=5.0, hkl=tuple(cut.hkl([0.45])[0]), phase="audit")]
    ctx = ctx_for(world, data, np.random.default_rng(0), planned=planned)
    boxed = reg.create("discovery", "loggp", exclusion_h=0.03, exclusion_e=4.0, batch_exclusion_h=0.05,
                       batch_exclusion_e=6.0).suggest(ctx, 6)
    assert len(boxed) == 6
    for p in boxed:
        assert not np.any((np.abs(data.H - p.H) < 0.03) & (np.abs(data.E - p.E) < 4.0))
    pts = [(p.H, p.E) for p in boxed] + [(0.45, 5.0)]
    for a in range(len(pts)):
        for b in range(a + 1, len(pts)):
            assert not (abs(pts[a][0] - pts[b][0]) < 0.05 and abs(pts[a][1] - pts[b][1]) < 6.0)
    plain = reg.create("discovery", "loggp").suggest(ctx, 6)
    close = [(a, b) for i, a in enumerate(plain) for b in plain[i + 1:]
             if abs(a.H - b.H) < 0.05 and abs(a.E - b.E) < 6.0]
    near = [p for p in plain if np.any((np.abs(data.H - p.H) < 0.03) & (np.abs(data.E - p.E) < 4.0))]
    assert close or near


class TwoModelState:
    """Leader A (flat 1.0) and runner-up B (flat 1.0 plus a bump of height 3 at E = 20): the contrast is large
    only near E = 20 (no fits, so no predictive variance)."""
    posterior = {"A": 0.9, "B": 0.1}
    leader, runner_up = "A", "B"
    fits: dict = {}

    def predict(self, name, hkl, E, sigma_e):
        E = np.asarray(E, float)
        return 1.0 + (3.0 * np.exp(-0.5 * ((E - 20.0) / 2.0) ** 2) if name == "B" else np.zeros_like(E))


def test_bare_falsify_z_labels_without_moving_picks(reg, world):
    from tasai.config import NoiseConfig
    data, _ = drive(world, reg.create("discovery", "grid", n_points=16), 16, seed=0)
    ctx = ctx_for(world, data, np.random.default_rng(0))
    ctx.options = {"noise": NoiseConfig(kind="gaussian", gaussian_sigma=0.5)}
    plain = reg.create("discovery", "loggp").suggest(ctx, 12)
    assert not any(p.is_falsification_probe for p in plain)          # no state: nothing is labelled
    ctx.inference = TwoModelState()
    labelled = reg.create("discovery", "loggp", falsify_z=2.0).suggest(ctx, 12)
    assert [(p.H, p.E) for p in labelled] == [(p.H, p.E) for p in plain]   # annotation only
    for p in labelled:
        z = 3.0 * np.exp(-0.5 * ((p.E - 20.0) / 2.0) ** 2) / 0.5       # |dI| / sigma = sqrt(2 G)
        assert p.is_falsification_probe == (z >= 2.0)
    flags = [p.is_falsification_probe for p in labelled]
    assert any(flags) and not all(flags)                               # both outcomes are exercised


def test_targeted_loggp_is_the_bare_explorer_without_a_runner_up(reg, world):
    """``target = "disagreement"`` needs a leader and a runner-up; in discovery (no inference state) the
    choices are the bare explorer's, bit for bit."""
    _, p_bare = drive(world, reg.create("discovery", "loggp"), 20, seed=4, batch=4)
    _, p_tgt = drive(world, reg.create("discovery", "loggp", target="disagreement"), 20, seed=4, batch=4)
    assert [(p.H, p.E) for p in p_tgt] == [(p.H, p.E) for p in p_bare]


def test_joint_contrast_gain():
    """The batch contrast of the targeted Log-GP: one point alone gives the menu's G = d^2 / 2 (sigma^2 + u^2);
    a second point whose disagreement one parameter shift explains adds little; an independent one adds its G."""
    from tasai_plugins.policies.loggp import _JointContrast
    d = np.array([2.0, 2.0, 2.0])
    sigma = np.array([1.0, 1.0, 1.0])
    U = np.array([[3.0, 0.0], [3.0, 0.0], [0.0, 0.0]])     # points 0 and 1 share a parameter direction
    jc = _JointContrast(d, sigma, U)
    g0 = jc.gain([])
    assert np.allclose(g0, d ** 2 / (2 * (sigma ** 2 + (U ** 2).sum(1))))
    g = jc.gain([0])
    assert g[1] < 0.5 * g0[1] and np.isclose(g[2], g0[2])
    assert np.all(jc.gain([0, 1, 2]) >= 0)
