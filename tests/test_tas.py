"""TAS kinematics, angles, Cooper-Nathans resolution (vs the independent peer rescalculator 2.0.1), motors."""
from __future__ import annotations

import numpy as np
import pytest

from tasai.config import InstrumentConfig, MotorConfig
from tasai.errors import ConfigError
from tasai.instrument import AXES, Position
from tasai.physics.tas import HBAR2_2M, TASModel, b_matrix

WIDE = {"a1": (-90, 90), "a2": (-180, 180), "a3": (-180, 180), "a4": (-180, 180), "a5": (-90, 90), "a6": (-180, 180)}
PILOT = dict(hcol=(80, 40, 40, 80), mono_mosaic=30, ana_mosaic=30, sample_mosaic=30)
PEER = dict(hcol=(48, 40, 40, 120), mono_mosaic=35, ana_mosaic=35, sample_mosaic=30)


def _grid():
    H = np.repeat([0.3, 0.4, 0.5, 0.6, 0.7, 1.0, 1.3, 1.6], 6)
    E = np.tile([-4.0, 2.0, 5.0, 10.0, 15.0, 25.0], 8)
    return H, E


def _rescalc(cfg: InstrumentConfig, H, K, L, E):
    rc = pytest.importorskip("rescalculator")
    lc = pytest.importorskip("lattice_calculator")
    sm, ss, sa = cfg.senses
    f = -ss  # rescalculator's sample sense is fixed at -1: mirror the whole instrument onto that
    exp = {"efixed": cfg.efixed, "infin": -1 if cfg.fixed == "ef" else 1, "dir1": sm * f, "dir2": sa * f,
           "hcol": np.array(cfg.hcol, float), "vcol": np.array(cfg.vcol, float),
           "mono": {"tau": "pg(002)", "mosaic": cfg.mono_mosaic}, "ana": {"tau": "pg(002)", "mosaic": cfg.ana_mosaic},
           "sample": {"mosaic": cfg.sample_mosaic, "vmosaic": cfg.sample_mosaic}, "horifoc": -1, "moncor": 1}
    a, b, c = cfg.lattice[:3]
    lat = lc.Lattice(a=a, b=b, c=c, alpha=90, beta=90, gamma=90, orient1=np.array([[1, 0, 0]]),
                     orient2=np.array([[0, 1, 0]]))
    lat.npts = len(H)
    R0, RMS = rc.TASResolution(lat, backend="numpy").ResMatS(H, K, L, E, [exp] * len(H))
    RMS = np.moveaxis(np.asarray(RMS), 2, 0)
    return np.asarray(R0).ravel(), RMS


def _peer_closes(cfg, H, K, L, E):
    """rescalculator silently clips non-closing triangles: recompute its own closure test from its constants."""
    a, b, c = cfg.lattice[:3]
    q = 2 * np.pi * np.sqrt((H / a) ** 2 + (K / b) ** 2 + (L / c) ** 2)
    ei, ef = (cfg.efixed + E, np.full_like(E, cfg.efixed)) if cfg.fixed == "ef" else (np.full_like(E, cfg.efixed), cfg.efixed - E)
    with np.errstate(invalid="ignore"):
        ki, kf = np.sqrt(ei / 2.072), np.sqrt(ef / 2.072)
        cos2t = (ki ** 2 + kf ** 2 - q ** 2) / (2 * ki * kf)
    return (ei > 0) & (ef > 0) & (np.abs(cos2t) <= 1)


@pytest.mark.parametrize("extra", [PILOT, PEER, dict(PEER, senses=(1, 1, 1)), dict(PILOT, fixed="ei"),
                                   dict(PILOT, senses=(-1, 1, -1), efixed=13.5)])
def test_cn_energy_widths_match_rescalculator(extra):
    cfg = InstrumentConfig(limits=WIDE, e_limits=(-50, 100), **extra)
    m = TASModel(cfg)
    H, E = _grid()
    hkl = np.c_[H, H, 0 * H]
    res = m.resolution(hkl, E, r0=True)
    closes = _peer_closes(cfg, H, H, 0 * H, E)
    # unreachable points agree: both say the triangle does not close (no motor limits in play here)
    assert np.array_equal(res.ok, closes)
    assert closes.sum() >= 20 and (~closes).sum() >= 5
    R0, RMS = _rescalc(cfg, H[closes], H[closes], 0 * H[closes], E[closes])
    ref_proj = 2.3548 * np.sqrt(np.linalg.inv(RMS)[:, 2, 2])
    ref_slice = 2.3548 / np.sqrt(RMS[:, 2, 2])
    np.testing.assert_allclose(res.fwhm_e_projected[closes], ref_proj, rtol=0.01)
    np.testing.assert_allclose(res.fwhm_e_slice[closes], ref_slice, rtol=0.01)
    # the whole matrix, frame-independently: eigenvalues, and the E and Qz diagonal
    np.testing.assert_allclose(np.linalg.eigvalsh(res.matrix[closes]), np.linalg.eigvalsh(RMS), rtol=0.01)
    np.testing.assert_allclose(res.matrix[closes][:, 3, 3], RMS[:, 3, 3], rtol=0.01)
    np.testing.assert_allclose(res.r0[closes], R0, rtol=0.01)
    assert np.all(np.isnan(res.fwhm_e_projected[~closes]))
    # the reported widths are what the matrix says
    Minv = np.linalg.inv(res.matrix[closes])
    np.testing.assert_allclose(res.fwhm_e_projected[closes], 2.354820045 * np.sqrt(Minv[:, 2, 2]), rtol=1e-9)


def test_senses_matter_for_the_slice_not_the_projection():
    H = np.array([0.6, 1.0, 1.3])
    E = np.array([5.0, 10.0, 8.0])
    hkl = np.c_[H, H, 0 * H]
    w = TASModel(InstrumentConfig(limits=WIDE, **PEER)).resolution(hkl, E)
    u = TASModel(InstrumentConfig(limits=WIDE, senses=(1, 1, 1), **PEER)).resolution(hkl, E)
    np.testing.assert_allclose(w.fwhm_e_projected, u.fwhm_e_projected, rtol=1e-12)
    assert np.max(np.abs(w.fwhm_e_slice / u.fwhm_e_slice - 1)) > 0.05


# notes (peer-libraries.md §2): 48-40-40-120, mosaic 35', fixed Ef 14.7, (H, H, 0); projection [slice]
NOTES = [(0.3, 2, 1.342, 0.078), (0.3, 5, 1.517, 0.109), (0.4, 10, 1.886, 0.196), (0.5, 2, 1.342, 0.125),
         (0.6, 15, 2.337, 0.344), (0.7, 10, 1.886, 0.285), (1.3, 2, 1.342, 0.322), (1.3, 15, 2.337, 0.372)]


def test_notes_table_values():
    m = TASModel(InstrumentConfig(**PEER))
    H = np.array([r[0] for r in NOTES])
    E = np.array([r[1] for r in NOTES], float)
    res = m.resolution(np.c_[H, H, 0 * H], E)
    np.testing.assert_allclose(res.fwhm_e_projected, [r[2] for r in NOTES], atol=0.002)
    np.testing.assert_allclose(res.fwhm_e_slice, [r[3] for r in NOTES], atol=0.002)
    # the notes' n/a cells: triangle does not close
    r = m.reachable(np.array([[0.3, 0.3, 0], [0.5, 0.5, 0]]), [10.0, 15.0])
    assert not r.ok.any()
    assert all("scattering triangle does not close" in s for s in r.reasons)


def test_axes_and_shapes_and_vectorised():
    m = TASModel(InstrumentConfig())
    H = np.linspace(0.5, 1.5, 200)
    E = np.linspace(1, 20, 200)
    res = m.resolution(np.c_[H, H, 0 * H], E)
    assert res.axes == AXES == ("Qx", "Qy", "E", "Qz")
    assert res.matrix.shape == (200, 4, 4)
    np.testing.assert_allclose(res.matrix, np.transpose(res.matrix, (0, 2, 1)))
    assert np.all(np.linalg.eigvalsh(res.matrix) > 0)
    one = m.resolution(np.array([[H[17], H[17], 0]]), [E[17]])
    np.testing.assert_allclose(one.matrix[0], res.matrix[17], rtol=1e-12)
    # Qz decouples in plane for a flat analyser/mono: no in-plane/out-of-plane correlation
    np.testing.assert_allclose(res.matrix[:, 0, 3], 0, atol=1e-9)
    s = m.sigma_e(np.c_[H, H, 0 * H], E)
    np.testing.assert_allclose(s, res.fwhm_e_projected / 2.354820045)


def test_kinematics_by_hand():
    m = TASModel(InstrumentConfig())
    k = np.sqrt(14.7 / HBAR2_2M)
    assert HBAR2_2M == pytest.approx(2.072142)
    kin = m.kinematics(np.array([[1.0, 0, 0]]), [5.0])
    assert kin.kf[0] == pytest.approx(k)
    assert kin.ki[0] == pytest.approx(np.sqrt(19.7 / 2.072142))
    assert kin.q[0] == pytest.approx(2 * np.pi / 4)
    ang = m.angles(np.array([[1.0, 0, 0], [1.0, 1.0, 0], [0, 2.0, 0]]), [0.0, 0.0, 0.0])
    th = np.degrees(np.arcsin((2 * np.pi / 3.355) / (2 * k)))
    np.testing.assert_allclose(ang["a1"], th)
    np.testing.assert_allclose(ang["a2"], 2 * th)
    np.testing.assert_allclose(ang["a5"], th)
    np.testing.assert_allclose(ang["a6"], 2 * th)
    q = 2 * np.pi * np.array([0.25, np.sqrt(2) * 0.25, 0.5])
    ts = np.degrees(np.arcsin(q / (2 * k)))
    np.testing.assert_allclose(ang["a4"], -2 * ts)  # sample sense -1
    # elastic: Q is at 90 - theta_s from k_i; A3 subtracts the angle of Q from orient1 (0, 45, 90 degrees)
    np.testing.assert_allclose(ang["a3"], (90 - ts) - np.array([0, 45, 90]))


def test_angles_inelastic_and_oblique_lattice():
    cfg = InstrumentConfig(lattice=(4.0, 4.0, 10.0, 90, 90, 120), limits=WIDE)
    m = TASModel(cfg)
    B = b_matrix(cfg.lattice)
    # hexagonal a* = 2/(a sqrt 3), angle between a* and b* is 60 degrees
    assert np.linalg.norm(B[:, 0]) == pytest.approx(2 / (4 * np.sqrt(3)))
    cosg = B[:, 0] @ B[:, 1] / np.linalg.norm(B[:, 0]) / np.linalg.norm(B[:, 1])
    assert cosg == pytest.approx(0.5)
    kin = m.kinematics(np.array([[1.0, 1.0, 0]]), [8.0])
    assert kin.q[0] == pytest.approx(2 * np.pi * np.sqrt(3) * 2 / (4 * np.sqrt(3)))
    ki, kf, q = kin.ki[0], kin.kf[0], kin.q[0]
    a = m.angles(np.array([[1.0, 1.0, 0]]), [8.0])
    two = np.degrees(np.arccos((ki ** 2 + kf ** 2 - q ** 2) / (2 * ki * kf)))
    assert a["a4"][0] == pytest.approx(-two)
    # Q = ki - kf: the lab angle of Q from ki, rebuilt from the triangle
    tt = np.radians(a["a4"][0])
    kfv = kf * np.array([np.cos(tt), np.sin(tt)])
    qv = np.array([ki, 0.0]) - kfv
    phi = np.degrees(np.arctan2(qv[1], qv[0]))
    assert a["a3"][0] == pytest.approx(phi - 30.0)  # (1,1,0) is 30 degrees from a* in the hexagonal plane


def test_reachable_reasons_name_the_check():
    m = TASModel(InstrumentConfig())
    hkl = np.array([[0.1, 0.1, 0], [2.4, 2.4, 0], [1, 1, 0], [0.5, 0.5, 0.3], [1, 1, 0], [0.5, 0.5, 0]])
    E = np.array([10.0, 5.0, 70.0, 5.0, -16.0, 5.0])
    r = m.reachable(hkl, E)
    assert r.ok.tolist() == [False, False, False, False, False, True]
    assert r.reasons[0].startswith("scattering triangle does not close: |Q|=") and "< |ki-kf|=" in r.reasons[0]
    assert "A4=" in r.reasons[1] and "outside [-130, 130]" in r.reasons[1]
    assert "e_limits" in r.reasons[2] and "70" in r.reasons[2]
    assert "scattering plane" in r.reasons[3]
    assert r.reasons[5] is None
    # a mono that cannot reflect: d = 1 Å needs ki > pi Å-1, i.e. Ei > 20.45 meV
    m2 = TASModel(InstrumentConfig(mono_d=1.0, e_limits=(-50, 50)))
    r2 = m2.reachable(np.array([[1, 1, 0]]), [2.0])
    assert r2.reasons[0].startswith("mono Bragg condition impossible")
    # a motor limit
    m3 = TASModel(InstrumentConfig(limits={**InstrumentConfig().limits, "a3": (-10.0, 10.0)}))
    r3 = m3.reachable(np.array([[1, 0, 0]]), [0.0])
    assert "A3=" in r3.reasons[0] and "[-10, 10]" in r3.reasons[0]
    np.testing.assert_array_equal(m.reachable_mask(hkl, E), r.ok)
    # fixed Ei: energy transfer above Ei is impossible
    m4 = TASModel(InstrumentConfig(fixed="ei", efixed=14.7))
    r4 = m4.reachable(np.array([[1, 1, 0]]), [20.0])
    assert "final energy Ef=" in r4.reasons[0]


def test_kinematics_none_skips_tas_checks():
    m = TASModel(InstrumentConfig(kinematics="none"))
    r = m.reachable(np.array([[0.0, 0, 0], [9, 9, 9]]), [5.0, 100.0])
    assert r.ok.tolist() == [True, False] and "e_limits" in r.reasons[1]
    assert np.all(m.sigma_e(np.array([[0.0, 0, 0]]), [5.0]) == 0)


def test_simple_motor_model():
    cfg = InstrumentConfig(motors=MotorConfig(model="simple", v_h=0.12, v_e=2.0, overhead=3.0))
    m = TASModel(cfg, cut_direction=(1, 1, 0))
    start = Position(0.5, 0.5, 0.0, 5.0)
    t = m.move_time(start, np.array([[0.8, 0.8, 0], [0.5, 0.5, 0], [0.5, 0.5, 0], [1.7, 1.7, 0]]), [5.0, 5.0, 25.0, 6.0])
    np.testing.assert_allclose(t, [0.3 / 0.12 + 3, 3.0, 10.0 + 3, 1.2 / 0.12 + 3])
    # no cut: the largest |dh|, |dk|, |dl| (same for the (H,H,0) cut)
    m0 = TASModel(cfg)
    np.testing.assert_allclose(m0.move_time(start, np.array([[0.8, 0.8, 0]]), [5.0]), [0.3 / 0.12 + 3])
    legs = m.path_move_times(start, np.array([[0.8, 0.8, 0], [0.8, 0.8, 0], [0.5, 0.5, 0]]), [5.0, 9.0, 9.0])
    np.testing.assert_allclose(legs, [0.3 / 0.12 + 3, 2 + 3, 0.3 / 0.12 + 3])


def test_angle_motor_model():
    speeds = {"a1": 0.5, "a2": 1.0, "a3": 1.0, "a4": 1.0, "a5": 0.5, "a6": 1.0}
    cfg = InstrumentConfig(motors=MotorConfig(model="angles", speeds=speeds, settle=1.0))
    m = TASModel(cfg)
    p0 = np.array([[1.0, 1.0, 0]])
    a0 = {k: v[0] for k, v in m.angles(p0, [5.0]).items()}
    start = Position(1.0, 1.0, 0.0, 5.0)
    # pure A3/A4 move at constant E: only a3, a4 move
    p1 = np.array([[1.2, 1.2, 0]])
    a1 = {k: v[0] for k, v in m.angles(p1, [5.0]).items()}
    exp = max(abs(a1["a3"] - a0["a3"]), abs(a1["a4"] - a0["a4"])) / 1.0 + 2 * 1.0
    assert m.move_time(start, p1, [5.0])[0] == pytest.approx(exp)
    # energy change at fixed Ef moves the monochromator: a1 at 0.5 deg/s is slow
    a2 = {k: v[0] for k, v in m.angles(p0, [15.0]).items()}
    moved = [k for k in a0 if abs(a2[k] - a0[k]) > 1e-9]
    exp2 = max(abs(a2[k] - a0[k]) / speeds[k] for k in moved) + len(moved)
    assert m.move_time(start, p0, [15.0])[0] == pytest.approx(exp2)
    assert m.move_time(start, p0, [5.0])[0] == pytest.approx(0.0)
    # acceleration (trapezoid) can only make it slower
    cfg2 = InstrumentConfig(motors=MotorConfig(model="angles", speeds=speeds, settle=1.0, accel={k: 0.5 for k in speeds}))
    assert TASModel(cfg2).move_time(start, p0, [15.0])[0] > exp2
    # unreachable target: infinite time; the parked start Q = 0 is usable
    assert np.isinf(m.move_time(start, np.array([[0.05, 0.05, 0]]), [20.0])[0])
    assert np.isfinite(m.move_time(Position(0, 0, 0, 5.0), p0, [5.0])[0])


def test_bad_config_errors():
    with pytest.raises(ConfigError, match="orient2"):
        TASModel(InstrumentConfig(orient1=(1, 0, 0), orient2=(2, 0, 0)))
    with pytest.raises(ConfigError, match="senses"):
        TASModel(InstrumentConfig(senses=(1, 0, 1)))
    with pytest.raises(ConfigError, match="limits.a7"):
        TASModel(InstrumentConfig(limits={"a7": (0.0, 1.0)}))
    with pytest.raises(ConfigError, match="speeds"):
        TASModel(InstrumentConfig(motors=MotorConfig(model="angles", speeds={"a1": 1.0})))


def test_vectorised_motor_paths_match_the_per_leg_loop():
    from tasai.instrument import InstrumentModel
    rng = np.random.default_rng(3)
    H = rng.uniform(0.5, 1.7, 25)
    E = rng.uniform(0.5, 12, 25)
    hkl = np.c_[H, H, 0 * H]
    for model in ("simple", "angles"):
        m = TASModel(InstrumentConfig(motors=MotorConfig(model=model, accel={"a3": 2.0})), cut_direction=(1, 1, 0))
        start = Position(0.5, 0.5, 0.0, 5.0)
        fast = m.path_move_times(start, hkl, E)
        slow = InstrumentModel.path_move_times(m, start, hkl, E)  # the kernel's reference loop
        np.testing.assert_allclose(fast, slow, rtol=1e-12)
        one = np.array([m.move_time(start, hkl[i:i + 1], E[i:i + 1])[0] for i in range(5)])
        np.testing.assert_allclose(m.move_time(start, hkl[:5], E[:5]), one, rtol=1e-12)


def test_resolution_nan_outside_motor_limits():
    lim = {**InstrumentConfig().limits, "a4": (-40.0, 40.0)}
    m = TASModel(InstrumentConfig(limits=lim))
    res = m.resolution(np.array([[1.0, 1.0, 0], [0.6, 0.6, 0]]), [5.0, 5.0])
    assert res.ok.tolist() == [False, True]
    assert np.isnan(res.fwhm_e_projected[0]) and np.isfinite(res.fwhm_e_projected[1])
    assert np.isnan(m.sigma_e(np.array([[1.0, 1.0, 0]]), [5.0])[0])


def test_direct_beam_is_unreachable_and_the_refusal_names_the_limit():
    """(0.05, 0, 0, 0) closes its triangle at A4 = -1.69 deg: the detector would sit in the direct beam."""
    hkl, E = np.array([[0.05, 0, 0], [0.5, 0.5, 0]]), np.array([0.0, 5.0])
    m = TASModel(InstrumentConfig())
    assert InstrumentConfig().min_abs_a4 == 4.0
    r = m.reachable(hkl, E)
    assert r.ok.tolist() == [False, True]
    assert "A4=-1.69°" in r.reasons[0] and "direct beam" in r.reasons[0] and "min_abs_a4 = 4°" in r.reasons[0]
    np.testing.assert_array_equal(m.reachable_mask(hkl, E), r.ok)
    assert np.isnan(m.resolution(hkl, E).fwhm_e_projected[0])
    # configurable: a smaller limit lets it through, a larger one refuses more
    m0 = TASModel(InstrumentConfig(min_abs_a4=1.0))
    assert m0.reachable(hkl, E).ok.tolist() == [True, True]
    assert m0.angles(hkl, E)["a4"][0] == pytest.approx(-1.69, abs=0.005)
    a4 = abs(float(m.angles(hkl, E)["a4"][1]))
    mbig = TASModel(InstrumentConfig(min_abs_a4=a4 + 0.1))
    assert mbig.reachable_mask(hkl, E).tolist() == [False, False]
    with pytest.raises(Exception, match="min_abs_a4"):
        InstrumentConfig(min_abs_a4=-1.0)


def test_direct_beam_limit_trims_the_pilot_window_edge_only():
    """In the pilot's window only the points where the triangle barely closes (|Q| ~ |ki - kf|) go."""
    from tasai.config import load_config
    cfg, _ = load_config(None, [])
    w = cfg.window
    H, E = np.meshgrid(np.linspace(w.h_min, w.h_max, w.n_h), np.linspace(w.e_min, w.e_max, w.n_e))
    hkl = np.asarray(w.origin) + H.ravel()[:, None] * np.asarray(w.direction)
    with_limit = TASModel(cfg.instrument).reachable_mask(hkl, E.ravel())
    without = TASModel(cfg.instrument.model_copy(update={"min_abs_a4": 0.0})).reachable_mask(hkl, E.ravel())
    gone = without & ~with_limit
    assert not np.any(with_limit & ~without) and 0 < gone.sum() < 0.01 * without.sum()
    kin = TASModel(cfg.instrument).kinematics(hkl[gone], E.ravel()[gone])
    np.testing.assert_array_less(kin.q - np.abs(kin.ki - kin.kf), 0.2)
