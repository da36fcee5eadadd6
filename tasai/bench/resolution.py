"""``tasai bench resolution``: the 4-D resolution convolution against independent code (issue 26).

Constant-Q energy scans through a steep mode (``ω = 3 + 20 (1 - cos 2πh) / 2`` meV, up to 40 meV Å along a*)
and a flat one (the same with a 1 meV band) on the thermal TAS of ``notes/peer-libraries.md`` section 2 (HB-3
like: Ef 14.7 meV, PG(002) mono/analyser 35', sample 30', collimation 48-40-40-120', vertical 120', a = b = 4,
c = 10 Å), Lorentzian HWHM 0.3 meV, three Q each (the steep mode on both sides of h = 1 and at its inflection
point).  Per scan and method, the centre of mass, the FWHM (linear interpolation) and the integral, by

* ``tasai sampled`` / ``tasai linearised`` (:mod:`tasai.physics.resolution_convolution`, ResLib's normalisation
  ``resolution_norm = "r0"``),
* ``rescalculator`` 2.0.1's ``ConvolutionCalculator`` (ResLib ConvRes, 'fixed' method, accuracy (15, 0)),
* ``monte carlo``: a brute-force Monte Carlo over the full 4-D ellipsoid written here (``mc_samples`` draws of
  ΔX ~ N(0, M⁻¹), the Lorentzian cross-section at X0 + ΔX, times rescalculator-equivalent ``R0 (2π)²/√det M``).

The same six scans with Popovici's matrix (``[instrument.geometry]``, the illustrative thermal-TAS sizes of
:data:`GEOMETRY`, which ``examples/popovici.toml`` also uses): ``popovici: tasai sampled`` / ``linearised``
against ``popovici: peer``, neutronpy 2.0.0's Popovici matrix (``method = 1``; rescalculator 2.0.1 has no
Popovici that runs on Python 3) convolved by rescalculator's ``ConvolutionCalculator``, and against the Monte
Carlo over the Popovici ellipsoid.  Both sides normalise R0 to the source (ResLib's ``moncor = 0``): ResLib's
monitor window differs from tasai's (docs/resolution.md).  Each Popovici row also carries
``d_cov_vs_peer``, the largest relative difference of the covariance's diagonal from neutronpy's, and
``d_fwhm_vs_cooper_nathans``, how much narrower the Popovici scan is than the Cooper-Nathans one.

Each tasai row carries its deviations from rescalculator and from the Monte Carlo (centre in units of the
FWHM, FWHM and integral relative); ``success`` = all three within 2 % of rescalculator.  ``--plot`` draws the
focusing pair: the steep mode's constant-Q scans at h = 1 ± 0.15, projected, linearised and sampled, with
rescalculator's points.
"""
from __future__ import annotations

import contextlib

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.bench import BenchOutput
from tasai.physics.backend import ForwardModel, Modes

NAME = "resolution"
PAPER: dict = {}
GAMMA = 0.3
STEEP = {"gap": 3.0, "W": 20.0}
FLAT = {"gap": 3.0, "W": 1.0}
POINTS = [("steep", 1.15), ("steep", 0.85), ("steep", 1.25), ("flat", 1.1), ("flat", 1.3), ("flat", 1.5)]
#: Popovici's sizes and distances (cm): illustrative values of a thermal TAS, not any instrument's as-built
#: dimensions; a cuboid sample (depth along Q) so the sample's turn with Q is exercised
GEOMETRY = {"distances": {"source_mono": 200.0, "mono_sample": 160.0, "sample_ana": 100.0, "ana_detector": 60.0},
            "source": {"width": 6.0, "height": 12.0}, "mono": {"width": 15.0, "height": 15.0, "depth": 0.2},
            "sample": {"shape": "cuboid", "width": 1.0, "depth": 2.0, "height": 2.0},
            "ana": {"width": 15.0, "height": 15.0, "depth": 0.2}, "detector": {"width": 5.0, "height": 15.0},
            "monitor": {"width": 6.0, "height": 12.0}}


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid")
    n_e: int = Field(default=41, ge=11, le=401, description="energies per constant-Q scan")
    half_range: float = Field(default=8.0, gt=0, description="meV either side of the mode at the scan's Q")
    peer_accuracy: tuple[int, int] = (15, 0)
    mc_samples: int = Field(default=100_000, ge=1000)
    tolerance: float = Field(default=0.02, gt=0)


class CosMode(ForwardModel):
    """``ω = gap + W (1 - cos 2πh) / 2`` meV along a*, unit weight (the benchmark's own dispersion)."""
    name = "cos"
    param_names = ("gap", "W")

    def modes(self, params, hkl):
        h = np.asarray(hkl, float)[:, 0]
        return Modes(params["gap"] + params["W"] * (1 - np.cos(2 * np.pi * h)) / 2, np.ones(len(h)))


def instrument(geometry=None):
    from tasai.config import InstrumentConfig
    from tasai.physics.tas import TASModel
    return TASModel(InstrumentConfig(name="thermal TAS (HB-3 like)", hcol=(48, 40, 40, 120), vcol=(120,) * 4,
                                     mono_mosaic=35, ana_mosaic=35, sample_mosaic=30, mono_d=3.354, ana_d=3.354,
                                     limits={}, geometry=geometry))


def source_r0(tas, hkl, E):
    """Popovici's R0 normalised to the source (ResLib's moncor = 0), (N,)."""
    from tasai.physics.popovici import popovici
    k = tas.kinematics(hkl, E)
    return popovici(k.ki, k.kf, k.q, k.theta_m, k.theta_a, k.two_theta, k.phi, tas._alpha, tas._beta, tas._eta,
                    tas._eta_s, tas._eta_sv, tas.geometry, want_r0=True, monitor=False)[2]


@contextlib.contextmanager
def _neutronpy_shims():
    """neutronpy 2.0.0 on numpy 2: its version string needs ``pkg_resources.require`` and its scattering
    triangle the removed ``np.complex`` alias; both only for the duration of the call."""
    import sys
    import types
    import warnings
    # always the stub while neutronpy imports: a real pkg_resources.require would refuse its numpy < 2 pin
    saved = sys.modules.get("pkg_resources")
    stub = types.ModuleType("pkg_resources")
    stub.require = lambda name: [types.SimpleNamespace(version="2.0.0")]
    sys.modules["pkg_resources"] = stub
    had = hasattr(np, "complex")
    if not had:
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
        if not had:
            del np.complex


def neutronpy_popovici(geom=GEOMETRY):
    """A function (|Q| (N,), E (N,)) -> (R0 source-normalised, M (N, 4, 4) in (Qx, Qy, E, Qz)) by neutronpy 2.0.0's
    Popovici, for the bench's instrument; None when neutronpy is not usable."""
    try:
        with _neutronpy_shims():
            from neutronpy import Instrument
            from neutronpy.crystal import Sample
            from neutronpy.instrument.tas_instrument import _Dummy
    except Exception:
        return None
    s, d = geom["sample"], geom["distances"]
    samp = Sample(4, 4, 10, 90, 90, 90, u=[1, 0, 0], v=[0, 1, 0], mosaic=30, vmosaic=30, direct=-1,
                  width=s["width"], depth=s["depth"], height=s["height"], shape="rectangular")
    ins = Instrument(14.7, samp, hcol=[48, 40, 40, 120], vcol=[120] * 4, mono="PG(002)", mono_mosaic=35,
                     ana="PG(002)", ana_mosaic=35)
    ins.mono.dir, ins.ana.dir, ins.infin, ins.method, ins.moncor = 1, 1, -1, 1, 0
    ins.arms = [d["source_mono"], d["mono_sample"], d["sample_ana"], d["ana_detector"], d["mono_sample"]]
    for obj, part in ((ins.mono, "mono"), (ins.ana, "ana")):
        obj.width, obj.height, obj.depth = (geom[part][k] for k in ("width", "height", "depth"))
    for attr, part, kind in (("guide", "source", "Guide"), ("detector", "detector", "Detector"),
                             ("monitor", "monitor", "Monitor")):
        o = _Dummy(kind)
        o.width, o.height = geom[part]["width"], geom[part]["height"]
        setattr(ins, attr, o)
    perm = [0, 1, 3, 2]

    def calc(q, E):
        with _neutronpy_shims():
            R0, RM = ins.calc_resolution_in_Q_coords(np.asarray(q, float), np.asarray(E, float))
        return np.asarray(R0, float), np.asarray(RM, float)[:, perm][:, :, perm]
    return calc


def scan(tas, params, h0, half, n):
    w0 = float(CosMode().modes(params, np.array([[h0, 0, 0]])).energies[0, 0])
    E = np.linspace(w0 - half, w0 + half, n)
    hkl = np.tile([h0, 0.0, 0.0], (n, 1))
    if not tas.reachable_mask(hkl, E).all():
        raise RuntimeError(f"resolution bench: scan at h={h0} not reachable")
    return hkl, E


def stats(E, y):
    """(centre of mass, FWHM by linear interpolation, integral)."""
    y = np.asarray(y, float)
    A = float(np.trapezoid(y, E))
    c = float(np.trapezoid(y * E, E) / A)
    hm = y.max() / 2
    i = np.flatnonzero(y >= hm)
    lo = E[i[0] - 1] + (hm - y[i[0] - 1]) * (E[i[0]] - E[i[0] - 1]) / (y[i[0]] - y[i[0] - 1])
    hi = E[i[-1]] + (hm - y[i[-1]]) * (E[i[-1] + 1] - E[i[-1]]) / (y[i[-1] + 1] - y[i[-1]])
    return c, float(hi - lo), A


def brute_mc(model, params, kernel, n, seed=0, chunk=20_000):
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(kernel.cov)
    acc = np.zeros(len(kernel))
    done = 0
    while done < n:
        m_ = min(chunk, n - done)
        z = rng.standard_normal((m_, 4))
        d = np.einsum("nij,sj->nsi", L, z)
        q = kernel.hkl[:, None, :] + np.einsum("nij,nsj->nsi", kernel.to_hkl, d[..., [0, 1, 3]])
        m = model.modes(params, q.reshape(-1, 3))
        x = (kernel.E[:, None] + d[..., 2])[..., None] - m.energies.reshape(len(kernel), m_, -1)
        acc += np.sum(np.sum(m.weights.reshape(len(kernel), m_, -1) * GAMMA / np.pi / (x ** 2 + GAMMA ** 2),
                             axis=2), axis=1)
        done += m_
    return acc / n * kernel.r0_volume


def peer(params, hkl, E, accuracy, matrices=None):
    """rescalculator's ConvolutionCalculator on the scan (None when rescalculator is not installed); with
    ``matrices`` (a :func:`neutronpy_popovici` function) it convolves those matrices instead of its own
    Cooper-Nathans ones (source-normalised R0)."""
    try:
        from lattice_calculator import Lattice
        from rescalculator import ConvolutionCalculator, TASResolution
    except ImportError:
        return None
    n = len(E)
    exp = {"efixed": 14.7, "infin": -1, "dir1": 1, "dir2": 1, "hcol": np.array([48, 40, 40, 120.0]),
           "vcol": np.array([120.0] * 4), "mono": {"tau": "pg(002)", "mosaic": 35},
           "ana": {"tau": "pg(002)", "mosaic": 35}, "sample": {"mosaic": 30, "vmosaic": 30}, "horifoc": -1,
           "moncor": 1}
    # its convolution indexes the frame vectors per point: the orientation is given once per point
    lat = Lattice(a=4.0, b=4.0, c=10.0, alpha=90, beta=90, gamma=90, orient1=np.tile([[1.0, 0, 0]], (n, 1)),
                  orient2=np.tile([[0, 1.0, 0]], (n, 1)))
    lat.npts = n

    def sqw(H, K, L, W, p):
        om = p["gap"] + p["W"] * (1 - np.cos(2 * np.pi * H)) / 2
        return (GAMMA / np.pi / ((W - om) ** 2 + GAMMA ** 2))[None, :]

    res = TASResolution(lat, backend="numpy")
    if matrices is not None:
        class _Given(TASResolution):
            def ResMat_vectorized(self, Q, W, EXP):
                R0, M = matrices(np.asarray(Q, float), np.asarray(W, float))
                return R0, np.moveaxis(M, 0, 2)             # ResLib's (4, 4, N), axes (Qx, Qy, E, Qz)
        res = _Given(lat, backend="numpy")
        exp = {**exp, "moncor": 0}
    cc = ConvolutionCalculator(res, backend="numpy")
    return cc.convolve(sqw, None, hkl[:, 0], hkl[:, 1], hkl[:, 2], E, [exp] * n, params, method="fixed",
                       accuracy=tuple(accuracy))


def _dev(a, b):
    (ca, wa, Aa), (cb, wb, Ab) = a, b
    return {"d_centre_fwhm": abs(ca - cb) / wb, "d_fwhm": wa / wb - 1.0, "d_integral": Aa / Ab - 1.0}


def run(protocol: Protocol, seeds, progress) -> BenchOutput:
    from tasai.physics import resolution_convolution as rc
    tas = instrument()
    model = CosMode()
    runs, skipped, notes = [], {}, []
    scans = {}
    for kind, h0 in POINTS:
        params = STEEP if kind == "steep" else FLAT
        progress(f"resolution: {kind} mode at h = {h0}")
        hkl, E = scan(tas, params, h0, protocol.half_range, protocol.n_e)
        k = rc.resolution_kernel(tas, hkl, E)
        ys = {"tasai sampled": rc.convolved_spectrum(model, params, k, "sampled", GAMMA, norm="r0"),
              "tasai linearised": rc.convolved_spectrum(model, params, k, "linearised", GAMMA, norm="r0"),
              "monte carlo": brute_mc(model, params, k, protocol.mc_samples)}
        ref = peer(params, hkl, E, protocol.peer_accuracy)
        if ref is not None:
            ys["rescalculator"] = np.asarray(ref, float)
        scans[(kind, h0)] = (E, ys)
        st = {m: stats(E, y) for m, y in ys.items()}
        for m, (c, w, A) in st.items():
            row = {"policy": f"{kind} h={h0:g}: {m}", "seed": 0, "mode": kind, "h": h0, "method": m,
                   "centre": c, "fwhm": w, "integral": A}
            if m.startswith("tasai"):
                for other, tag in (("rescalculator", "peer"), ("monte carlo", "mc")):
                    if other in st:
                        row.update({f"{key}_vs_{tag}": v for key, v in _dev(st[m], st[other]).items()})
                if "rescalculator" in st:
                    d = _dev(st[m], st["rescalculator"])
                    row["success"] = bool(d["d_centre_fwhm"] <= protocol.tolerance
                                          and abs(d["d_fwhm"]) <= protocol.tolerance
                                          and abs(d["d_integral"]) <= protocol.tolerance)
            runs.append(row)
    # Popovici: the same scans with the geometry's matrix, against neutronpy's matrix in rescalculator's ConvRes
    ptas = instrument(GEOMETRY)
    npop = neutronpy_popovici()
    for kind, h0 in POINTS:
        params = STEEP if kind == "steep" else FLAT
        progress(f"resolution: Popovici, {kind} mode at h = {h0}")
        hkl, E = scan(ptas, params, h0, protocol.half_range, protocol.n_e)
        k = rc.resolution_kernel(ptas, hkl, E)
        k.r0 = source_r0(ptas, hkl, E)
        ys = {"tasai sampled": rc.convolved_spectrum(model, params, k, "sampled", GAMMA, norm="r0"),
              "tasai linearised": rc.convolved_spectrum(model, params, k, "linearised", GAMMA, norm="r0"),
              "monte carlo": brute_mc(model, params, k, protocol.mc_samples)}
        d_cov = None
        if npop is not None:
            ref = peer(params, hkl, E, protocol.peer_accuracy, matrices=npop)
            if ref is not None:
                ys["peer"] = np.asarray(ref, float)
            _, Mp = npop(ptas.kinematics(hkl, E).q, E)
            cp, ct = np.linalg.inv(Mp), k.cov
            d_cov = float(np.max(np.abs(np.diagonal(ct, axis1=1, axis2=2) / np.diagonal(cp, axis1=1, axis2=2) - 1)))
        scans[(f"popovici-{kind}", h0)] = (E, ys)
        st = {m: stats(E, y) for m, y in ys.items()}
        cn_fwhm = next(r["fwhm"] for r in runs if r["mode"] == kind and r["h"] == h0 and r["method"] == "tasai sampled")
        for m, (c, w, A) in st.items():
            row = {"policy": f"popovici {kind} h={h0:g}: {m}", "seed": 0, "mode": kind, "h": h0,
                   "method": f"popovici: {m}", "centre": c, "fwhm": w, "integral": A}
            if m.startswith("tasai"):
                if m == "tasai sampled":
                    row["d_fwhm_vs_cooper_nathans"] = w / cn_fwhm - 1.0
                if d_cov is not None:
                    row["d_cov_vs_peer"] = d_cov
                for other, tag in (("peer", "peer"), ("monte carlo", "mc")):
                    if other in st:
                        row.update({f"{key}_vs_{tag}": v for key, v in _dev(st[m], st[other]).items()})
                if "peer" in st:
                    d = _dev(st[m], st["peer"])
                    row["success"] = bool(d["d_centre_fwhm"] <= protocol.tolerance
                                          and abs(d["d_fwhm"]) <= protocol.tolerance
                                          and abs(d["d_integral"]) <= protocol.tolerance)
            runs.append(row)
    if npop is None:
        skipped["popovici: peer"] = ("skipped: neutronpy 2.0.0 is not usable (pip install --no-deps "
                                     "neutronpy==2.0.0)")
    notes.append("Popovici rows: GEOMETRY of tasai/bench/resolution.py (illustrative thermal-TAS sizes, cm; cuboid "
                 "sample); peer = neutronpy 2.0.0's Popovici matrix (method = 1) convolved by rescalculator's "
                 "ConvolutionCalculator; R0 normalised to the source on both sides (moncor = 0): ResLib couples the "
                 "monitor's height into the horizontal angle, tasai its width (docs/resolution.md); rescalculator "
                 "2.0.1 has no runnable Popovici (its TASResolution ignores EXP['method']; the Popovici code is in "
                 "its Python-2 modules)")
    if not any(r["method"] == "rescalculator" for r in runs):
        skipped["rescalculator"] = "skipped: rescalculator is not installed (pip install rescalculator)"
    notes += [f"Lorentzian HWHM {GAMMA} meV; {protocol.n_e} energies over ±{protocol.half_range:g} meV; "
              f"rescalculator ConvolutionCalculator (ResLib ConvRes 'fixed', accuracy "
              f"{list(protocol.peer_accuracy)}); Monte Carlo {protocol.mc_samples} draws over the 4-D ellipsoid",
              "normalisation: ResLib's (R(X) = R0 exp(-X'MX/2)); success = centre within 2 % of the FWHM, FWHM and "
              "integral within 2 % of rescalculator",
              "rescalculator's legacy convres.py / convres_sma.py (ConvResSMA) are Python 2 (print statements, "
              "implicit relative imports) and do not import on Python 3; its ConvolutionCalculator needs the "
              "lattice's orientation given once per point (orient1/orient2 tiled to N rows)"]
    extra = {"scans": {f"{k}:{h}": {"E": E.tolist(), **{m: np.asarray(y).tolist() for m, y in ys.items()}}
                       for (k, h), (E, ys) in scans.items()}}
    # the focusing pair with the projected form, for the plot
    for h0 in (1.15, 0.85):
        hkl, E = scan(tas, STEEP, h0, 10.0, 81)
        k = rc.resolution_kernel(tas, hkl, E)
        sig = tas.sigma_e(hkl, E)
        prof = rc.line_profile(E - CosMode().modes(STEEP, hkl).energies[:, 0], sig, GAMMA, "lorentzian")
        extra[f"focusing:{h0}"] = {
            "E": E.tolist(), "projected": (prof * k.r0_volume).tolist(),
            "linearised": rc.convolved_spectrum(model, STEEP, k, "linearised", GAMMA, norm="r0").tolist(),
            "sampled": rc.convolved_spectrum(model, STEEP, k, "sampled", GAMMA, norm="r0").tolist(),
            "tilt": float((k.cov[40, 2, :2] @ np.linalg.inv(k.cov[40, :2, :2])) @ rc.mode_slopes(
                model, STEEP, k.subset(slice(40, 41)))[0, 0, :2])}
    return BenchOutput(runs=runs, noise_model="none (expected intensities)",
                       metrics=["centre", "fwhm", "integral", "d_centre_fwhm_vs_peer", "d_fwhm_vs_peer",
                                "d_integral_vs_peer", "d_centre_fwhm_vs_mc", "d_fwhm_vs_mc", "d_integral_vs_mc",
                                "d_cov_vs_peer", "d_fwhm_vs_cooper_nathans"],
                       skipped=skipped, notes=notes, extra=extra)


def plot(output, path: str) -> None:
    """The focusing pair: constant-Q scans through the steep mode at h = 1.15 and 0.85."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    extra = output["extra"] if isinstance(output, dict) else output.extra
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, h0 in zip(axes, (1.15, 0.85)):
        d = extra[f"focusing:{h0}"]
        E = np.asarray(d["E"])
        for key, style in (("projected", "0.5"), ("linearised", "C1"), ("sampled", "C0")):
            y = np.asarray(d[key])
            w = stats(E, y)[1]
            ax.plot(E, y, color=style, lw=1.6 if key == "sampled" else 1.2,
                    ls="--" if key == "projected" else "-", label=f"{key} (FWHM {w:.2f} meV)")
        peer_scan = extra["scans"].get(f"steep:{h0}")
        if peer_scan and "rescalculator" in peer_scan:
            Ep, yp = np.asarray(peer_scan["E"]), np.asarray(peer_scan["rescalculator"])
            ax.plot(Ep, yp, "k.", ms=4, label=f"rescalculator ConvRes (FWHM {stats(Ep, yp)[1]:.2f} meV)")
        side = "focusing" if d["tilt"] > 0 else "defocusing"
        ax.set_title(f"Q = ({h0:g}, 0, 0): {side} side (slope·tilt {d['tilt']:+.3g})", fontsize=10)
        ax.set_xlabel("E (meV)")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("intensity (ResLib normalisation, per monitor)")
    fig.suptitle("steep mode ω = 3 + 10 (1 - cos 2πh) meV, Lorentzian HWHM 0.3 meV, thermal TAS 48-40-40-120', "
                 "Ef 14.7 meV", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
