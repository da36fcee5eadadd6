"""Popovici's resolution matrix (tasai.physics.popovici, [instrument.geometry]): the config section, the limits
the theory fixes, and the comparison with independent code.

The peer: rescalculator 2.0.1 has no Popovici that runs on Python 3 (its importable ``TASResolution`` reads
``EXP['method']`` and never uses it; the Popovici branches are in its Python-2 modules rescalc.py,
reslattice.py and respython.py, which do not import).  neutronpy 2.0.0's ``TripleAxisInstrument``
(another ResLib port, ``method = 1``) computes it; it pins numpy < 2, so it is installed with ``--no-deps`` and
run here with two shims for removed APIs (``pkg_resources.require`` for its version string and the
``np.complex`` alias).  Its matrix feeds rescalculator's ``ConvolutionCalculator`` (ResLib ConvRes) for the
convolved scans, so the peer's matrix *and* its convolution are independent of tasai.  A ray trace through the
exact geometry, written here (the end of the file), checks the matrix without ResLib's matrices."""
from __future__ import annotations

import contextlib
import json
import os
import sys
import types
import warnings

import numpy as np
import pytest

from tasai.config import InstrumentConfig, validate_config
from tasai.errors import ConfigError
from tasai.physics import resolution_convolution as rc
from tasai.physics.backend import ForwardModel, Modes
from tasai.physics.popovici import popovici
from tasai.physics.tas import TASModel, cooper_nathans

GAMMA = 0.3
STEEP = {"gap": 3.0, "W": 20.0}
FLAT = {"gap": 3.0, "W": 1.0}
POINTS = [(STEEP, 1.15), (STEEP, 0.85), (STEEP, 1.25), (FLAT, 1.1), (FLAT, 1.3), (FLAT, 1.5)]
#: illustrative thermal-TAS sizes (cm); a cuboid sample (depth along Q) so the sample's rotation is checked
GEOM = {"distances": {"source_mono": 200.0, "mono_sample": 160.0, "sample_ana": 100.0, "ana_detector": 60.0},
        "source": {"width": 6.0, "height": 12.0}, "mono": {"width": 15.0, "height": 15.0, "depth": 0.2},
        "sample": {"shape": "cuboid", "width": 1.0, "depth": 2.0, "height": 2.0},
        "ana": {"width": 15.0, "height": 15.0, "depth": 0.2}, "detector": {"width": 5.0, "height": 15.0},
        "monitor": {"width": 6.0, "height": 12.0}}
BASE = dict(hcol=(48, 40, 40, 120), vcol=(120,) * 4, mono_mosaic=35, ana_mosaic=35, sample_mosaic=30,
            mono_d=3.354, ana_d=3.354, limits={})


class CosMode(ForwardModel):
    name = "cos"
    param_names = ("gap", "W")

    def modes(self, params, hkl):
        h = np.asarray(hkl, float)[:, 0]
        return Modes(params["gap"] + params["W"] * (1 - np.cos(2 * np.pi * h)) / 2, np.ones(len(h)))


def _tas(geom=GEOM, **kw):
    return TASModel(InstrumentConfig(**{**BASE, **kw}, geometry=geom))


def _args(tas, hkl, E):
    k = tas.kinematics(hkl, E)
    return (k.ki, k.kf, k.q, k.theta_m, k.theta_a, k.two_theta, k.phi, tas._alpha, tas._beta, tas._eta,
            tas._eta_s, tas._eta_sv)


def _scaled(geom, f, flat_only=True):
    """The geometry with every size multiplied by f (distances kept)."""
    g = json.loads(json.dumps(geom))
    for part in ("source", "mono", "sample", "ana", "detector", "monitor"):
        for key in ("width", "height", "depth", "diameter"):
            if key in g.get(part, {}):
                g[part][key] *= f
    return g


def _scan(params, h0, half=8.0, n=41):
    w0 = float(CosMode().modes(params, np.array([[h0, 0, 0]])).energies[0, 0])
    return np.tile([h0, 0.0, 0.0], (n, 1)), np.linspace(w0 - half, w0 + half, n)


def _stats(E, y):
    A = np.trapezoid(y, E)
    c = np.trapezoid(y * E, E) / A
    hm = y.max() / 2
    i = np.flatnonzero(y >= hm)
    lo = E[i[0] - 1] + (hm - y[i[0] - 1]) * (E[i[0]] - E[i[0] - 1]) / (y[i[0]] - y[i[0] - 1])
    hi = E[i[-1]] + (hm - y[i[-1]]) * (E[i[-1] + 1] - E[i[-1]]) / (y[i[-1] + 1] - y[i[-1]])
    return c, hi - lo, A


# ---------------------------------------------------------------------------------------------- config


def test_the_section_switches_the_method_and_is_validated():
    assert TASModel(InstrumentConfig(**BASE)).resolution_method == "cooper-nathans"
    tas = _tas()
    assert tas.resolution_method == "popovici" and tas.describe()["geometry"]["mono"]["width"] == 15.0
    bad = [({"mono": {**GEOM["mono"], "width": -3.0}}, "instrument.geometry.mono.width"),
           ({"distances": {k: v for k, v in GEOM["distances"].items() if k != "sample_ana"}},
            "instrument.geometry.distances.sample_ana"),
           ({"sample": {"shape": "cylindrical", "width": 1.0, "height": 2.0}}, "instrument.geometry.sample.diameter"),
           ({"sample": {"shape": "sphere", "diameter": 1.0, "height": 2.0}}, "instrument.geometry.sample.shape"),
           ({"ana": {**GEOM["ana"], "rh": 0.0}}, "instrument.geometry.ana.rh"),
           ({"source": {"width": 6.0, "height": 12.0, "shape": "circular"}}, "instrument.geometry.source"),
           ({"detector": {"width": 5.0, "height": 15.0, "widht": 5.0}}, "instrument.geometry.detector.widht")]
    for change, key in bad:
        data = {"instrument": {"geometry": {**GEOM, **change}}, "window": {"origin": [1, 0, 0],
                "direction": [1, 0, 0], "h_min": 0, "h_max": 1, "e_min": 1, "e_max": 10}}
        with pytest.raises(ConfigError) as e:
            validate_config(data)
        assert str(e.value).startswith(key), (key, str(e.value))
    with pytest.raises(ConfigError, match="width.*-3"):
        validate_config({"instrument": {"geometry": {**GEOM, "mono": {**GEOM["mono"], "width": -3.0}}},
                         "window": {"origin": [1, 0, 0], "direction": [1, 0, 0], "h_min": 0, "h_max": 1,
                                    "e_min": 1, "e_max": 10}})


def test_vectorised_over_points_equals_point_by_point():
    tas = _tas()
    hkl = np.array([[1.15, 0, 0], [1.3, 0.2, 0], [0.9, -0.3, 0]])
    E = np.array([7.0, 4.0, 10.0])
    M, ve, R0 = popovici(*_args(tas, hkl, E), tas.geometry, want_r0=True)
    for i in range(3):
        Mi, vi, Ri = popovici(*_args(tas, hkl[i:i + 1], E[i:i + 1]), tas.geometry, want_r0=True)
        assert Mi[0] == pytest.approx(M[i], rel=1e-10) and Ri[0] == pytest.approx(R0[i], rel=1e-10)


# ---------------------------------------------------------------------------------------------- theory


def test_large_sizes_approach_cooper_nathans_and_finite_sizes_only_sharpen():
    """Flat crystals: sizes x 1000 give Cooper-Nathans' matrix and R0; at the real sizes the Popovici
    covariance is inside the Cooper-Nathans one (C_CN - C_Pop positive semi-definite) and strictly smaller
    along some axis; an 'optimal' vertically focusing monochromator breaks the ordering along Qz and
    raises the source-normalised R0 (more neutrons on the sample, coarser vertical resolution)."""
    hkl = np.array([[1.15, 0, 0], [0.85, 0, 0], [1.5, 0.3, 0]])
    E = np.array([7.0, 12.0, 5.0])
    cn_tas = TASModel(InstrumentConfig(**BASE))
    cn = cn_tas.resolution(hkl, E, r0=True)
    big = _tas(_scaled(GEOM, 1000.0)).resolution(hkl, E, r0=True)
    assert np.max(np.abs(big.matrix - cn.matrix) / np.abs(cn.matrix).max(axis=(1, 2))[:, None, None]) < 1e-3
    assert big.r0 == pytest.approx(cn.r0, rel=1e-3)
    tas = _tas()
    pop = tas.resolution(hkl, E, r0=True)
    c_cn, c_pop = np.linalg.inv(cn.matrix), np.linalg.inv(pop.matrix)
    for a, b in zip(c_cn, c_pop):
        ev = np.linalg.eigvalsh(a - b)
        assert ev.min() > -1e-9 * np.abs(ev).max()
        assert ev.max() > 0.05 * np.max(np.diag(a))             # a real difference: some width shrinks by > 5 %
    assert np.all(pop.fwhm_e_projected < cn.fwhm_e_projected)
    foc = _tas({**GEOM, "mono": {**GEOM["mono"], "rv": "optimal"}})
    c_foc = np.linalg.inv(foc.resolution(hkl, E).matrix)
    assert np.all(c_foc[:, 3, 3] > 1.05 * c_pop[:, 3, 3])         # vertical focusing relaxes Qz
    r_flat = popovici(*_args(tas, hkl, E), tas.geometry, want_r0=True, monitor=False)[2]
    r_foc = popovici(*_args(foc, hkl, E), foc.geometry, want_r0=True, monitor=False)[2]
    assert np.all(r_foc > 1.2 * r_flat)


# ---------------------------------------------------------------------------------------------- the peer


@contextlib.contextmanager
def _neutronpy_shims():
    # always the stub while neutronpy imports: a real pkg_resources.require would refuse its numpy < 2 pin
    saved = sys.modules.get("pkg_resources")
    stub = types.ModuleType("pkg_resources")
    stub.require = lambda name: [types.SimpleNamespace(version="2.0.0")]
    sys.modules["pkg_resources"] = stub
    had_complex = hasattr(np, "complex")
    if not had_complex:
        np.complex = complex
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        if saved is None:
            sys.modules.pop("pkg_resources", None)
        else:
            sys.modules["pkg_resources"] = saved
        if not had_complex:
            del np.complex


def _neutronpy_instrument(moncor=1):
    """neutronpy's TAS with the same collimation, mosaics, senses (mono +, sample -, analyser +) and GEOM."""
    with _neutronpy_shims():
        try:
            from neutronpy import Instrument
            from neutronpy.crystal import Sample
            from neutronpy.instrument.tas_instrument import _Dummy
        except Exception as exc:  # not installed (pip install --no-deps neutronpy==2.0.0), or it does not import
            if os.environ.get("CI") == "true":       # the test command installs it: in CI a skip would hide a loss
                pytest.fail(f"neutronpy 2.0.0 is not usable in CI: {exc!r}")
            pytest.skip(f"neutronpy 2.0.0 is not usable here: {exc!r}")
    g = GEOM
    s = g["sample"]
    samp = Sample(4, 4, 10, 90, 90, 90, u=[1, 0, 0], v=[0, 1, 0], mosaic=30, vmosaic=30, direct=-1,
                  width=s["width"], depth=s["depth"], height=s["height"], shape="rectangular")
    ins = Instrument(14.7, samp, hcol=[48, 40, 40, 120], vcol=[120] * 4, mono="PG(002)", mono_mosaic=35,
                     ana="PG(002)", ana_mosaic=35)
    ins.mono.dir, ins.ana.dir, ins.infin, ins.method, ins.moncor = 1, 1, -1, 1, moncor
    d = g["distances"]
    ins.arms = [d["source_mono"], d["mono_sample"], d["sample_ana"], d["ana_detector"], d["mono_sample"]]
    for obj, part in ((ins.mono, "mono"), (ins.ana, "ana")):
        obj.width, obj.height, obj.depth = g[part]["width"], g[part]["height"], g[part]["depth"]
    for attr, part, kind in (("guide", "source", "Guide"), ("detector", "detector", "Detector"),
                             ("monitor", "monitor", "Monitor")):
        o = _Dummy(kind)
        o.width, o.height = g[part]["width"], g[part]["height"]
        setattr(ins, attr, o)
    return ins


def _peer_matrix(ins, q, E):
    """neutronpy's (R0, M) at |Q| (Å⁻¹) and E, M in tasai's axis order (Qx, Qy, E, Qz)."""
    with _neutronpy_shims():
        R0, RM = ins.calc_resolution_in_Q_coords(np.asarray(q, float), np.asarray(E, float))
    P = [0, 1, 3, 2]
    return np.asarray(R0, float), np.asarray(RM, float)[:, P][:, :, P]


def test_matrix_and_widths_match_neutronpy_popovici():
    """At the six points of the steep and flat modes: the covariance's diagonal (the widths) within 0.1 %,
    the whole matrix within 0.1 % of its largest entry, and the source-normalised R0 within 0.1 %
    (ResLib uses hbar²/2m = 2.072 meV Å², tasai 2.072142).  With the monitor correction R0 differs by a
    documented factor: ResLib couples the monitor's height into the horizontal angle and no monitor
    coordinate into the vertical one."""
    tas = _tas()
    hkl = np.array([[h0, 0.0, 0.0] for _, h0 in POINTS])
    E = np.array([float(CosMode().modes(p, np.array([[h0, 0, 0]])).energies[0, 0]) for p, h0 in POINTS])
    res = tas.resolution(hkl, E, r0=True)
    q = tas.kinematics(hkl, E).q
    ins = _neutronpy_instrument(moncor=0)
    R0p, Mp = _peer_matrix(ins, q, E)
    for M, P in zip(res.matrix, Mp):
        assert np.diag(np.linalg.inv(M)) == pytest.approx(np.diag(np.linalg.inv(P)), rel=1e-3)
        assert np.max(np.abs(M - P)) < 1e-3 * np.max(np.abs(P))
    r0_src = popovici(*_args(tas, hkl, E), tas.geometry, want_r0=True, monitor=False)[2]
    assert r0_src == pytest.approx(R0p, rel=1e-3)
    R0m, _ = _peer_matrix(_neutronpy_instrument(moncor=1), q, E)
    ratio = res.r0 / R0m
    assert np.all(np.abs(ratio - ratio.mean()) < 0.01 * ratio.mean())     # one factor of the monitor's window


def _peer_scan(params, hkl, E, accuracy=(15, 0)):
    """neutronpy's Popovici matrix (source-normalised R0) convolved by rescalculator's ConvolutionCalculator."""
    pytest.importorskip("rescalculator")
    from lattice_calculator import Lattice
    from rescalculator import ConvolutionCalculator, TASResolution
    ins = _neutronpy_instrument(moncor=0)
    n = len(E)
    lat = Lattice(a=4.0, b=4.0, c=10.0, alpha=90, beta=90, gamma=90, orient1=np.tile([[1.0, 0, 0]], (n, 1)),
                  orient2=np.tile([[0, 1.0, 0]], (n, 1)))
    lat.npts = n

    class PopoviciResolution(TASResolution):
        def ResMat_vectorized(self, Q, W, EXP):
            R0, M = _peer_matrix(ins, np.asarray(Q, float), np.asarray(W, float))
            return R0, np.moveaxis(M, 0, 2)                     # ResLib's (4, 4, N), axes (Qx, Qy, E, Qz)

    def sqw(H, K, L, W, p):
        om = p["gap"] + p["W"] * (1 - np.cos(2 * np.pi * H)) / 2
        return (GAMMA / np.pi / ((W - om) ** 2 + GAMMA ** 2))[None, :]

    exp = {"efixed": 14.7, "infin": -1, "dir1": 1, "dir2": 1, "hcol": np.array([48, 40, 40, 120.0]),
           "vcol": np.array([120.0] * 4), "mono": {"tau": "pg(002)", "mosaic": 35},
           "ana": {"tau": "pg(002)", "mosaic": 35}, "sample": {"mosaic": 30, "vmosaic": 30}, "moncor": 0}
    cc = ConvolutionCalculator(PopoviciResolution(lat, backend="numpy"), backend="numpy")
    return cc.convolve(sqw, None, hkl[:, 0], hkl[:, 1], hkl[:, 2], E, [exp] * n, params, method="fixed",
                       accuracy=accuracy)


@pytest.mark.parametrize("params,h0", POINTS)
def test_convolved_scans_match_the_peer(params, h0):
    """Constant-Q scans through the steep and the flat mode with the Popovici ellipsoid: centre (in units of
    the FWHM), FWHM and integrated intensity of tasai's sampled form within 2 % of neutronpy's matrix
    convolved by rescalculator's ConvRes (both source-normalised, moncor = 0)."""
    tas = _tas()
    hkl, E = _scan(params, h0)
    ref = np.asarray(_peer_scan(params, hkl, E), float)
    k = rc.resolution_kernel(tas, hkl, E)
    k.r0 = popovici(*_args(tas, hkl, E), tas.geometry, want_r0=True, monitor=False)[2]
    ours = rc.convolved_spectrum(CosMode(), params, k, "sampled", GAMMA, norm="r0")
    (ca, wa, Aa), (cb, wb, Ab) = _stats(E, ours), _stats(E, ref)
    assert abs(ca - cb) <= 0.02 * wb and abs(wa / wb - 1) <= 0.02 and abs(Aa / Ab - 1) <= 0.02, \
        ((ca, wa, Aa), (cb, wb, Ab))


def test_cli_resolution_json_reports_the_method(tmp_path, capsys):
    from tasai.cli import main
    from tasai.config import builtin_config, to_toml
    data = builtin_config("pilot")
    data["instrument"]["geometry"] = GEOM
    p = tmp_path / "pop.toml"
    p.write_text(to_toml(data))
    assert main(["resolution", str(p), "--at", "1.15,0,0,7", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["instrument"]["resolution_method"] == "popovici"
    assert out["points"][0]["resolution_method"] == "popovici"
    cfg = TASModel(validate_config(data).instrument)
    assert np.allclose(out["points"][0]["matrix"], cfg.resolution(np.array([[1.15, 0, 0]]), np.array([7.0])).matrix[0])
    data["instrument"].pop("geometry")
    p.write_text(to_toml(data))
    assert main(["resolution", str(p), "--at", "1.15,0,0,7", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["points"][0]["resolution_method"] == "cooper-nathans"


def test_mirrored_senses_mirror_the_matrix():
    """Every scattering sense flipped (HB-3's -+- against +-+), with curved crystals and a cuboid sample: the
    same matrix with Qy -> -Qy and the same R0 (signs of the angles, the sample's turn and the curvatures)."""
    g = {**GEOM, "mono": {**GEOM["mono"], "rv": "optimal", "rh": 300.0}, "ana": {**GEOM["ana"], "rh": "optimal"}}
    hkl = np.array([[1.15, 0.2, 0], [0.85, 0, 0], [1.5, 0.3, 0]])
    E = np.array([7.0, 12.0, 5.0])
    a = _tas(g).resolution(hkl, E, r0=True)
    b = _tas(g, senses=(-1, 1, -1)).resolution(hkl, E, r0=True)
    F = np.diag([1.0, -1.0, 1.0, 1.0])
    assert np.max(np.abs(F @ a.matrix @ F - b.matrix)) < 1e-9 * np.abs(a.matrix).max()
    assert b.r0 == pytest.approx(a.r0, rel=1e-9)
    assert np.max(np.abs(_tas().resolution(hkl, E).matrix - a.matrix)) > 0.01 * np.abs(a.matrix).max()


def test_the_docs_geometry_block_validates():
    import re
    import tomllib
    from pathlib import Path
    text = (Path(__file__).resolve().parents[1] / "docs" / "resolution.md").read_text()
    blocks = [tomllib.loads(b) for b in re.findall(r"```toml\n(.*?)```", text, re.S) if "geometry" in b]
    assert blocks
    for b in blocks:
        tas = TASModel(InstrumentConfig(**BASE, geometry=b["instrument"]["geometry"]))
        assert tas.resolution_method == "popovici"
        assert np.all(np.isfinite(tas.resolution(np.array([[1.2, 0, 0]]), np.array([5.0])).matrix))


# ---------------------------------------------------------------------------------------------- a ray trace

_HB, _FW, _ARC = 2.072142, 2.0 * np.sqrt(2.0 * np.log(2.0)), np.pi / (180 * 60)


def _rot(v, a):
    c, s = np.cos(a), np.sin(a)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _ray_trace_cov(tas, hkl, E, geom, n=200_000, seed=0):
    """Weighted covariance (4, 4) of (dQx, dQy, dE, dQz) over exact neutron paths through the geometry, by
    adaptive importance sampling of the 13 crossing coordinates (tempered, Gaussian proposals fitted to the
    weighted samples; the proposal only sets the variance, the weights make the estimate exact)."""
    k = tas.kinematics(np.atleast_2d(hkl), np.atleast_1d(E))
    ki0, kf0, q0 = float(k.ki[0]), float(k.kf[0]), float(k.q[0])
    thm, tha, tt = float(k.theta_m[0]), float(k.theta_a[0]), float(k.two_theta[0])
    d = geom["distances"]
    L0, L1, L2, L3 = d["source_mono"], d["mono_sample"], d["sample_ana"], d["ana_detector"]
    z = np.array([0.0, 0.0, 1.0])
    u0 = np.array([1.0, 0.0, 0.0]); u1 = _rot(u0, 2 * thm); u2 = _rot(u1, tt); u3 = _rot(u2, 2 * tha)
    M0 = np.zeros(3); S0 = M0 - L0 * u0; X0 = M0 + L1 * u1; A0 = X0 + L2 * u2; D0 = A0 + L3 * u3
    gm = _unit(u1 - u0); ga = _unit(u3 - u2)
    Q0 = ki0 * u1 - kf0 * u2
    qx = _unit(Q0); qy = np.cross(z, qx)
    E0 = _HB * (ki0 ** 2 - kf0 ** 2)
    c = tas.config
    sa_ = np.asarray(c.hcol, float) * _ARC / _FW
    sb_ = np.asarray(c.vcol, float) * _ARC / _FW
    eta = np.array([c.mono_mosaic, c.mono_vmosaic or c.mono_mosaic, c.ana_mosaic, c.ana_vmosaic or c.ana_mosaic]) * _ARC / _FW
    src, det, mono, ana, samp = (geom[p] for p in ("source", "detector", "mono", "ana", "sample"))
    fs = 16.0 if src.get("shape") == "circular" else 12.0
    fd = 16.0 if det.get("shape") == "circular" else 12.0
    cub = samp.get("shape", "cylindrical") == "cuboid"
    # the 13 coordinates: (axis vector, origin, prior sigma); the prior is the shapes' second moments
    axes = [(np.cross(z, u0), S0, src["width"] / np.sqrt(fs)), (z, S0, src["height"] / np.sqrt(fs)),
            (gm, M0, mono["depth"] / np.sqrt(12)), (np.cross(z, gm), M0, mono["width"] / np.sqrt(12)),
            (z, M0, mono["height"] / np.sqrt(12)),
            (qx if cub else u0, X0, (samp["depth"] / np.sqrt(12)) if cub else samp["diameter"] / 4),
            (qy if cub else np.cross(z, u0), X0, (samp["width"] / np.sqrt(12)) if cub else samp["diameter"] / 4),
            (z, X0, samp["height"] / np.sqrt(12)),
            (ga, A0, ana["depth"] / np.sqrt(12)), (np.cross(z, ga), A0, ana["width"] / np.sqrt(12)),
            (z, A0, ana["height"] / np.sqrt(12)),
            (np.cross(z, u3), D0, det["width"] / np.sqrt(fd)), (z, D0, det["height"] / np.sqrt(fd))]
    prior_sd = np.array([a[2] for a in axes])
    groups = [(0, 2), (2, 5), (5, 8), (8, 11), (11, 13)]

    def inv_r(r):
        return 0.0 if r is None else 1.0 / r

    def evaluate(U):
        P = []
        for lo, hi in groups:
            p = axes[lo][1] + sum(U[:, j:j + 1] * axes[j][0] for j in range(lo, hi))
            P.append(p)
        v = [_unit(P[i + 1] - P[i]) for i in range(4)]
        loglik = np.zeros(len(U))
        for i, ui in enumerate((u0, u1, u2, u3)):
            a = np.arctan2(v[i] @ np.cross(z, ui), v[i] @ ui)
            b = np.arcsin(np.clip(v[i][:, 2], -1, 1))
            loglik -= 0.5 * (a / sa_[i]) ** 2 + 0.5 * (b / sb_[i]) ** 2
        for vin, vout, gn, yy, zz, xtal, eh, ev in ((v[0], v[1], gm, U[:, 3], U[:, 4], mono, eta[0], eta[1]),
                                                   (v[2], v[3], ga, U[:, 9], U[:, 10], ana, eta[2], eta[3])):
            greq = _unit(vout - vin)
            nloc = _unit(gn - yy[:, None] * inv_r(xtal.get("rh")) * np.cross(z, gn)
                        - zz[:, None] * inv_r(xtal.get("rv")) * z)
            h = (np.arctan2(greq @ np.cross(z, gn), greq @ gn) - np.arctan2(nloc @ np.cross(z, gn), nloc @ gn))
            t = np.arcsin(np.clip(greq[:, 2], -1, 1)) - np.arcsin(np.clip(nloc[:, 2], -1, 1))
            loglik -= 0.5 * (h / eh) ** 2 + 0.5 * (t / ev) ** 2
        ki = d_m / np.linalg.norm(v[1] - v[0], axis=1)
        kf = d_a / np.linalg.norm(v[3] - v[2], axis=1)
        dQ = ki[:, None] * v[1] - kf[:, None] * v[2] - Q0
        X = np.stack([dQ @ qx, dQ @ qy, _HB * (ki ** 2 - kf ** 2) - E0, dQ @ z], axis=1)
        return loglik, X

    d_m, d_a = tas.tau_m, tas.tau_a
    rng = np.random.default_rng(seed)
    mu, cov = np.zeros(13), np.diag(prior_sd ** 2)
    for beta, m, inflate in ((0.05, n // 4, 1.0), (0.2, n // 4, 1.0), (0.5, n // 4, 1.0), (1.0, n // 4, 1.0),
                             (1.0, n, 1.5)):
        Lc = np.linalg.cholesky(cov * inflate)
        Z = rng.standard_normal((m, 13))
        U = mu + Z @ Lc.T
        logq = -0.5 * np.sum(Z ** 2, axis=1) - np.sum(np.log(np.diag(Lc)))
        logprior = -0.5 * np.sum((U / prior_sd) ** 2, axis=1)
        loglik, X = evaluate(U)
        lw = logprior + beta * loglik - logq
        w = np.exp(lw - lw.max())
        w /= w.sum()
        mu = w @ U
        cov = (w[:, None] * (U - mu)).T @ (U - mu) + 1e-12 * np.eye(13)
    ess = 1.0 / np.sum(w ** 2)
    mean = w @ X
    cx = (w[:, None] * (X - mean)).T @ (X - mean)
    cx[1, 1] += (q0 * tas._eta_s) ** 2
    cx[3, 3] += (q0 * tas._eta_sv) ** 2
    return cx, mean, ess


_CURVED = {**GEOM, "mono": {**GEOM["mono"], "rv": 120.0, "rh": 400.0}, "ana": {**GEOM["ana"], "rh": 250.0},
           "sample": {"shape": "cylindrical", "diameter": 1.5, "height": 2.0},
           "source": {"width": 5.0, "height": 5.0, "shape": "circular"}}


@pytest.mark.parametrize("geom,senses,hkl,E", [(GEOM, (1, -1, 1), [1.15, 0, 0], 7.0),
                                               (GEOM, (1, -1, 1), [1.5, 0.3, 0], 4.0),
                                               (_CURVED, (-1, 1, -1), [1.15, 0, 0], 7.0),
                                               ("optimal", (1, -1, 1), [0.85, 0, 0], 12.0)],
                         ids=["flat-cuboid", "flat-cuboid-off-axis", "curved-cylinder-mirrored", "optimal-mono-rv"])
def test_matrix_matches_an_exact_geometry_ray_trace(geom, senses, hkl, E):
    """The covariance of (Q, E) over exact neutron paths - points drawn on source, crystals, sample and detector
    with the shapes' second moments, straight flights between them, Gaussian collimator transmissions of the
    exact angles, Bragg's law k = tau / |v_out - v_in| on each crystal and the mosaic weight of the block
    rotation between the required scattering vector and the local normal of the (curved) crystal - written
    here from the geometry, not from Popovici's matrices.  Widths within 1.5 %, correlations within 0.02; the
    curved case is > 5 % away from the flat matrix (so the check sees the curvatures)."""
    if geom == "optimal":
        tas0 = _tas(GEOM, senses=senses)
        th = float(tas0.kinematics(np.array([hkl]), np.array([E])).theta_m[0])
        L0, L1 = GEOM["distances"]["source_mono"], GEOM["distances"]["mono_sample"]
        rv = 2 * L0 * L1 * abs(np.sin(th)) / (L0 + L1)
        ours = _tas({**GEOM, "mono": {**GEOM["mono"], "rv": "optimal"}}, senses=senses)
        geom = {**GEOM, "mono": {**GEOM["mono"], "rv": rv}}
    else:
        ours = _tas(geom, senses=senses)
    cov, mean, ess = _ray_trace_cov(ours, hkl, E, geom, n=50_000, seed=3)
    assert ess > 5_000
    C = np.linalg.inv(ours.resolution(np.array([hkl]), np.array([E])).matrix[0])
    sd, sd_rt = np.sqrt(np.diag(C)), np.sqrt(np.diag(cov))
    assert sd_rt == pytest.approx(sd, rel=0.015)
    corr = lambda c: c / np.outer(np.sqrt(np.diag(c)), np.sqrt(np.diag(c)))    # noqa: E731
    assert np.max(np.abs(corr(cov) - corr(C))) < 0.02
    if geom is _CURVED:
        flat = {**geom, "mono": GEOM["mono"], "ana": GEOM["ana"]}
        C_flat = np.linalg.inv(_tas(flat, senses=senses).resolution(np.array([hkl]), np.array([E])).matrix[0])
        assert np.max(np.abs(sd_rt / np.sqrt(np.diag(C_flat)) - 1)) > 0.05
