"""Analytic backend: hand-computed formulas, pilot numbers, Goldstone finiteness, gradients, bad input."""
import numpy as np
import pytest

from tasai.physics.backend import ForwardModel
from tasai.config import ObservationConfig
from tasai.errors import ConfigError
from tasai.physics.observation import ObservationModel
from tasai.plugins import Registry

PILOT = dict(J1=1.25, J2=0.20, D=0.020, S=2.5)


@pytest.fixture(scope="module")
def reg():
    return Registry()


def mk(reg, model, **opts):
    return reg.create("backend", "analytic", model, **opts)


def hh(H, l=0.0):
    H = np.atleast_1d(np.asarray(H, float))
    return np.c_[H, H, np.full_like(H, l)]


def obs(**kw):
    base = dict(resolution="none", amplitude=1.0, background=0.0)
    base.update(kw)
    return ObservationConfig(**base)


def test_registered_models(reg):
    spec = reg.get("backend", "analytic")
    for m in ("fm_square", "afm_square", "bilayer_fm", "mono_fm", "ghost_optic", "ghost_acoustic",
              "trap_ridge_pocket", "blind_single_branch", "blind_two_branches", "blind_weak_signal",
              "blind_sharp_feature", "blind_gap_mode"):
        assert m in spec.models
        model = mk(reg, m)
        assert isinstance(model, ForwardModel) and model.conventions and model.param_names


# ---------------------------------------------------------------------------------------------- FM


def test_fm_square_hand_values(reg):
    m = mk(reg, "fm_square")
    p = dict(J1=1.0, J2=0.5, D=0.1, S=1.0)
    q = np.array([[0.25, 0.25, 0.0], [0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.5, 0.5, 0.3]])
    # (1/4,1/4): t1 = 2, t2 = 2 -> 2(2 + 1) + 0.1 ; (1/2,0): t1 = 2, t2 = 4 -> 2(2 + 2) + 0.1
    # Gamma: the gap D(2S-1) = 0.1 ; (1/2,1/2): t1 = 4, t2 = 0 -> 2*4 + 0.1 (independent of l)
    np.testing.assert_allclose(m.modes(p, q).energies[:, 0], [6.1, 8.1, 0.1, 8.1], atol=1e-13)
    np.testing.assert_allclose(m.modes(p, q).weights[:, 0], 1.0)


def test_fm_square_reduces_to_paper_formula_on_hh0(reg):
    m = mk(reg, "fm_square")
    p = dict(J1=5.3, J2=0.6, D=0.28, S=1.0)
    H = np.linspace(-0.3, 1.2, 57)
    c = np.cos(2 * np.pi * H)
    paper = 2 * p["S"] * (2 * p["J1"] * (1 - c) + 2 * p["J2"] * (1 - c ** 2)) + p["D"] * (2 * p["S"] - 1)
    np.testing.assert_allclose(m.modes(p, hh(H)).energies[:, 0], paper, rtol=0, atol=1e-12)


def test_fm_polarisation_factor_with_lattice(reg):
    m = mk(reg, "fm_square", lattice=(4.0, 4.0, 10.0))
    q = np.array([[0.1, 0.2, 0.3]])
    Q = np.array([0.1 / 4, 0.2 / 4, 0.3 / 10])
    np.testing.assert_allclose(m.modes(dict(J1=1, J2=0, D=0, S=1), q).weights[0, 0],
                               1 + Q[2] ** 2 / (Q @ Q), rtol=1e-14)


def test_fm_square_gradients_analytic_vs_hand_and_fd(reg):
    m = mk(reg, "fm_square")
    p = dict(J1=5.3, J2=0.6, D=0.28, S=1.5)
    rng = np.random.default_rng(3)
    q = rng.uniform(-1, 1, (40, 3))
    g = m.mode_gradients(p, q)
    fd = ForwardModel.mode_gradients(m, p, q)
    ch, ck = np.cos(2 * np.pi * q[:, 0]), np.cos(2 * np.pi * q[:, 1])
    t1, t2 = 2 - ch - ck, 2 - 2 * ch * ck
    hand = {"J1": 2 * 1.5 * t1, "J2": 2 * 1.5 * t2, "D": np.full(40, 2.0), "S": 2 * (5.3 * t1 + 0.6 * t2) + 2 * 0.28}
    for k in p:
        np.testing.assert_allclose(g[k][0][:, 0], hand[k], atol=1e-12)
        np.testing.assert_allclose(g[k][0], fd[k][0], atol=1e-6)
        np.testing.assert_allclose(g[k][1], 0.0)
    assert set(m.mode_gradients(p, q, names=["D"])) == {"D"}


def test_fm_unstable_zero_weight_and_config_error(reg):
    m = mk(reg, "fm_square")
    bad = dict(J1=1.0, J2=-0.6, D=0.1, S=1.0)
    with pytest.raises(ConfigError, match=r"params\.J2"):
        m.check_params(bad)
    md = m.modes(bad, hh(np.linspace(0, 1, 11)))
    assert np.all(np.isfinite(md.energies)) and np.all(md.weights == 0)
    with pytest.raises(ConfigError, match=r"params\.S.*> 0"):
        m.modes(dict(J1=1.0, J2=0.0, D=0.1, S=0.0), hh(0.1))
    with pytest.raises(ConfigError, match=r"needs parameters \['S'\]"):
        m.modes(dict(J1=1.0, J2=0.0, D=0.1), hh(0.1))
    with pytest.raises(ConfigError, match=r"no parameters \['J3'\]"):
        m.check_params(dict(J1=1.0, J2=0.0, D=0.1, S=1.0, J3=0.0))


# ---------------------------------------------------------------------------------------------- AFM


def test_afm_pilot_gap_and_max(reg):
    m = mk(reg, "afm_square")
    md = m.modes(PILOT, hh(np.linspace(0.5, 1.7, 1201)))
    assert md.energies[0, 0] == pytest.approx(1.416, abs=5e-4)           # gap at Q_AF
    assert md.energies.max() == pytest.approx(10.6, abs=0.03)            # band top (H = 0.75: 10.58)
    assert md.energies.max() == pytest.approx(4 * 2.5 * 1.25 - 4 * 2.5 * 0.2 + 0.02 * 4, abs=1e-9)


def test_afm_hand_values_and_weight_convention(reg):
    m = mk(reg, "afm_square")
    S, J1, J2, D = 2.5, 1.25, 0.2, 0.02
    md = m.modes(PILOT, hh([0.25, 0.5, 0.4]))
    # H = 1/4: gamma1 = gamma2 = 0 -> A = 4SJ1 - 4SJ2 + D(2S-1), B = 0, weight (S/2) A/A
    A = 4 * S * J1 - 4 * S * J2 + D * (2 * S - 1)
    assert md.energies[0, 0] == pytest.approx(A, abs=1e-12) and md.weights[0, 0] == pytest.approx(S / 2)
    # Q_AF: gamma1 = -1, gamma2 = 1 -> A = 4SJ1 + D(2S-1), B_Q = -4SJ1
    A, B = 4 * S * J1 + D * (2 * S - 1), -4 * S * J1
    w0 = np.sqrt(A * A - B * B)
    assert md.energies[1, 0] == pytest.approx(w0, rel=1e-12)
    assert md.weights[1, 0] == pytest.approx(S / 2 * (A - B) / w0, rel=1e-12)   # gapped: no regularisation
    # H = 0.4 from the paper's q = H - 1/2 form: (A + B_q)/omega times S/2
    qh = 0.4 - 0.5
    g1, g2 = np.cos(2 * np.pi * qh), np.cos(2 * np.pi * qh) ** 2
    A, Bq = 4 * S * J1 - 4 * S * J2 * (1 - g2) + D * (2 * S - 1), 4 * S * J1 * g1
    w = np.sqrt(A * A - Bq * Bq)
    assert md.energies[2, 0] == pytest.approx(w, rel=1e-12)
    assert md.weights[2, 0] == pytest.approx(S / 2 * (A + Bq) / w, rel=1e-12)


@pytest.mark.parametrize("H", [0.5, 1.0, 1.5, 0.0, 2.0])
def test_afm_goldstone_points_finite(reg, H):
    m = mk(reg, "afm_square")
    for p in (dict(PILOT, D=0.0), dict(PILOT, D=0.0, J2=0.0), dict(J1=1.0, J2=0.0, D=0.0, S=0.5)):
        md = m.modes(p, hh(H))
        assert np.all(np.isfinite(md.energies)) and np.all(np.isfinite(md.weights))
        assert md.energies[0, 0] == pytest.approx(0.0, abs=1e-6)
        ob = ObservationModel(m, obs(temperature=5.0, form_factor="Fe3+", lattice=(4, 4, 10), amplitude=100,
                                     background=0.5, lineshape="gaussian"))
        E = np.array([0.0, 0.3, 1.0, 5.0])
        I = ob.intensity(p, np.repeat(hh(H), 4, 0), E, sigma_e=np.full(4, 0.3))
        assert np.all(np.isfinite(I)) and np.all(I >= 0.5)
        g = ob.gradient(p, np.repeat(hh(H), 4, 0), E, sigma_e=np.full(4, 0.3))
        assert np.all(np.isfinite(g))


def test_afm_goldstone_regularisation_is_the_disc_average(reg):
    """At Q_AF with D = 0 the regularised weight equals the LSWT weight averaged over a q_res disc."""
    q_res = 0.01
    m = mk(reg, "afm_square", q_res=q_res)
    p = dict(PILOT, D=0.0)
    centre = m.modes(p, hh(0.5)).weights[0, 0]
    # midpoint quadrature in polar coordinates (the integrand ~ 1/r is integrable: r dr dphi cancels it)
    nr, nphi = 400, 64
    r = (np.arange(nr) + 0.5) / nr * q_res
    phi = (np.arange(nphi) + 0.5) / nphi * 2 * np.pi
    R, P = np.meshgrid(r, phi, indexing="ij")
    pts = np.c_[0.5 + (R * np.cos(P)).ravel(), 0.5 + (R * np.sin(P)).ravel(), np.zeros(R.size)]
    S, J1, J2 = p["S"], p["J1"], p["J2"]
    ch, ck = np.cos(2 * np.pi * pts[:, 0]), np.cos(2 * np.pi * pts[:, 1])
    A = 4 * S * J1 - 4 * S * J2 * (1 - ch * ck)
    B = 4 * S * J1 * 0.5 * (ch + ck)
    lswt = S / 2 * (A - B) / np.sqrt((A - B) * (A + B))
    avg = np.sum(lswt * R.ravel()) / np.sum(R.ravel())
    assert centre == pytest.approx(avg, rel=0.01)
    # outside the floor region the weight is pure LSWT
    far = m.modes(p, hh(0.52))
    ch = np.cos(2 * np.pi * 0.52)
    A, B = 4 * S * J1 - 4 * S * J2 * (1 - ch * ch), 4 * S * J1 * ch
    assert far.weights[0, 0] == pytest.approx(S / 2 * (A - B) / np.sqrt(A * A - B * B), rel=1e-12)


def test_afm_unstable(reg):
    m = mk(reg, "afm_square")
    for bad, key in ((dict(PILOT, J2=0.7), "J2"), (dict(PILOT, J1=-1.0), "J1"), (dict(PILOT, D=-0.1), "D")):
        with pytest.raises(ConfigError, match=rf"params\.{key}:"):
            m.check_params(bad)
        md = m.modes(bad, hh(np.linspace(0, 2, 41)))
        assert np.all(np.isfinite(md.energies)) and np.all(md.weights == 0)
    assert m.check_params(PILOT) == PILOT


def test_afm_gradients_vs_fd(reg):
    m = mk(reg, "afm_square")
    H = np.r_[np.linspace(0.55, 1.45, 19), 1.7]
    for p in (PILOT, dict(PILOT, D=0.0)):
        q = hh(H) if p["D"] else hh(np.r_[H, 0.5015, 0.498])  # D = 0: includes floored points
        g = m.mode_gradients(p, q)
        fd = ForwardModel.mode_gradients(m, p, q, names=[k for k in p if p[k] != 0.0], rel_step=1e-6)
        for k in fd:
            np.testing.assert_allclose(g[k][0], fd[k][0], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(g[k][1], fd[k][1], rtol=1e-5, atol=1e-5)


def test_vectorised_shapes(reg):
    rng = np.random.default_rng(0)
    q = rng.uniform(-2, 2, (7, 3))
    cases = {"fm_square": (PILOT, 1), "afm_square": (PILOT, 1),
             "bilayer_fm": (dict(J_par=2.0, J_perp=0.45, D=0.1, S=1.0, z_bi=0.35, z_perp=1.0), 2),
             "ghost_optic": (dict(E_ac=5, E_op=15, w_op=0.05, gamma=0.5), 2),
             "trap_ridge_pocket": (dict(offset=0.0, ridge_amp=120, pocket_amp=9), 2),
             "blind_two_branches": (dict(J1=5, J2=3, D=0.1, A2=0.5, gamma=0.5), 2)}
    for name, (p, M) in cases.items():
        md = mk(reg, name).modes(p, q)
        assert md.energies.shape == md.weights.shape == (7, M)
        assert md.widths is None or md.widths.shape == (7, M)
        assert mk(reg, name).modes(p, q[0]).energies.shape == (1, M)


# ---------------------------------------------------------------------------------------------- bilayer


BIL = dict(J_par=2.0, J_perp=0.45, D=0.10, S=1.0, z_bi=0.35, z_perp=1.0)


def test_bilayer_values_and_observed_intensity(reg):
    m = mk(reg, "bilayer_fm", gamma=0.6)
    q = np.array([[0.5, 0.5, 0.16], [0.24, 0.24, 0.16]])
    md = m.modes(BIL, q)
    assert md.energies[0, 0] == pytest.approx(16.1)                       # notes: acoustic omega(0.5) = 16.1
    assert md.energies[0, 1] - md.energies[0, 0] == pytest.approx(0.9)    # optic shift 2 z S J_perp
    phi = np.pi * 0.35 * 0.16
    assert md.weights[0, 1] / np.pi == pytest.approx(np.sin(phi) ** 2) and np.sin(phi) ** 2 == pytest.approx(0.030, abs=1e-3)
    ob = ObservationModel(m, obs(amplitude=100.0, background=0.10))
    E = np.linspace(0, 22, 45)
    qq = np.repeat(q[1:], len(E), 0)
    c = np.cos(2 * np.pi * 0.24)
    w_ac = 2 * 2.0 * 1.0 * (2 - 2 * c) + 0.1
    lor = lambda x: 0.6 / (x * x + 0.36)  # noqa: E731  the reference's unnormalised Lorentzian
    ref = 0.1 + 100 * (np.cos(phi) ** 2 * lor(E - w_ac) + np.sin(phi) ** 2 * lor(E - w_ac - 0.9))
    np.testing.assert_allclose(ob.intensity(BIL, qq, E), ref, rtol=1e-10)
    mono = ObservationModel(mk(reg, "mono_fm", gamma=0.6), obs(amplitude=100.0, background=0.10))
    pm = {k: BIL[k] for k in ("J_par", "D", "S", "z_bi")}
    np.testing.assert_allclose(mono.intensity(pm, qq, E), 0.1 + 100 * np.cos(phi) ** 2 * lor(E - w_ac), rtol=1e-10)
    # at L = 0 the bilayer equals the single branch
    q0 = np.array([[0.3, 0.3, 0.0]] * len(E))
    np.testing.assert_allclose(ob.intensity(BIL, q0, E), mono.intensity(pm, q0, E), rtol=1e-12)


# ---------------------------------------------------------------------------------------------- ghost


def test_ghost_optic_reproduces_notes_peaks(reg):
    p = dict(E_ac=5.0, E_op=15.0, w_op=0.05, gamma=0.5)
    ob = ObservationModel(mk(reg, "ghost_optic"), obs(amplitude=100.0, background=0.1))
    E = np.linspace(0, 20, 401)
    q = np.tile([1.0, 1.0, 0.0], (len(E), 1))
    L = lambda E, E0, A: A * 0.5 / ((E - E0) ** 2 + 0.25)  # noqa: E731  notes: A gamma / ((E-E0)^2 + gamma^2)
    np.testing.assert_allclose(ob.intensity(p, q, E), 0.1 + L(E, 5, 100) + L(E, 15, 5), rtol=1e-10)
    i5, i15 = ob.intensity(p, q[:2], np.array([5.0, 15.0]))
    assert i5 == pytest.approx(200.1 + L(5, 15, 5)) and i15 == pytest.approx(10.1 + L(15, 5, 100))
    ac = ObservationModel(mk(reg, "ghost_acoustic"), obs(amplitude=100.0, background=0.1))
    np.testing.assert_allclose(ac.intensity(dict(E_ac=5.0, gamma=0.5), q, E),
                               ob.intensity(dict(p, w_op=0.0), q, E), rtol=1e-12)
    with pytest.raises(ConfigError, match=r"params\.gamma"):
        mk(reg, "ghost_optic").modes(dict(p, gamma=0.0), q)


# ---------------------------------------------------------------------------------------------- trap


@pytest.mark.parametrize("name,p", [("M4", (0.0, 120.0, 9.0)), ("M2", (0.001, 119.4, 9.0)), ("M3", (0.0005, 119.9, 0.0))])
def test_trap_models_equal_notes(reg, name, p):
    off, ra, pa = p
    ob = ObservationModel(mk(reg, "trap_ridge_pocket"), obs(amplitude=1.0, background=0.3))
    h, E = np.meshgrid(np.linspace(0, 1, 61), np.linspace(0.13, 1.0, 61), indexing="ij")
    h, E = h.ravel(), E.ravel()
    q = np.c_[h, np.zeros_like(h), np.zeros_like(h)]
    ref = 0.3 + ra * np.exp(-0.5 * ((E - (0.18 + 0.55 * h + off)) / 0.05) ** 2) \
        + pa * np.exp(-0.5 * ((h - 0.30) / 0.06) ** 2 - 0.5 * ((E - 0.75) / 0.04) ** 2)
    np.testing.assert_allclose(ob.intensity(dict(offset=off, ridge_amp=ra, pocket_amp=pa), q, E), ref, rtol=1e-10)


# ---------------------------------------------------------------------------------------------- blind


def _lor(x, g, A):
    return A * g / (x * x + g * g) / np.pi


@pytest.mark.parametrize("model,p,amp,bkg,omega", [
    ("blind_single_branch", dict(J=5.0, D=0.1, gamma=0.5), 1.0, 0.01,
     [lambda H: 2 * 5 * (1 - np.cos(2 * np.pi * H)) + 0.1]),
    ("blind_two_branches", dict(J1=5.0, J2=3.0, D=0.1, A2=0.5, gamma=0.5), 1.0, 0.01,
     [lambda H: 10 * (1 - np.cos(2 * np.pi * H)) + 0.1, lambda H: 6 * (1 - np.cos(2 * np.pi * H)) + 5.1]),
    ("blind_weak_signal", dict(J=5.0, gamma=0.5), 0.1, 0.05, [lambda H: 10 * (1 - np.cos(2 * np.pi * H))]),
    ("blind_sharp_feature", dict(J=5.0, gamma=0.1), 1.0, 0.01, [lambda H: 10 * (1 - np.cos(2 * np.pi * H))]),
    ("blind_gap_mode", dict(J=5.0, Delta=2.0, gamma=0.5), 1.0, 0.01,
     [lambda H: np.sqrt(4 + (10 * np.sin(np.pi * H)) ** 2)]),
])
def test_blind_truths(reg, model, p, amp, bkg, omega):
    ob = ObservationModel(mk(reg, model), obs(amplitude=amp, background=bkg))
    H, E = np.meshgrid(np.linspace(0, 0.5, 11), np.linspace(0, 40, 21), indexing="ij")
    H, E = H.ravel(), E.ravel()
    q = np.c_[H, np.zeros_like(H), np.zeros_like(H)]
    As = [amp, amp * p.get("A2", 0.0)]
    ref = bkg + sum(_lor(E - w(H), p["gamma"], A) for w, A in zip(omega, As))
    np.testing.assert_allclose(ob.intensity(p, q, E), ref, rtol=1e-10)


# ---------------------------------------------------------------------------------------------- options


def test_bad_model_and_options(reg):
    with pytest.raises(ConfigError, match="unknown analytic model 'nope'"):
        mk(reg, "nope")
    with pytest.raises(ConfigError, match=r"backend_options\.q_res.*'fm_square' takes no option"):
        mk(reg, "fm_square", q_res=0.02)
    with pytest.raises(ConfigError, match=r"q_res"):
        mk(reg, "afm_square", q_res=-1.0)
    with pytest.raises(ConfigError, match=r"unknown_key"):
        mk(reg, "afm_square", unknown_key=1)
