"""Latency of the 4-D resolution convolution (rows for ``tasai bench latency``), beside rescalculator's own.

The mode is the pilot truth (analytic ``afm_square`` J1=1.25, J2=0.2, D=0.02, S=2.5) with an intrinsic
Lorentzian HWHM of 0.3 meV (rescalculator's quadrature over the four dimensions needs a finite line width),
on the pilot instrument (Ef 14.7 meV, PG(002), 80-40-40-80, mosaics 30').  All rows in one process:

* ``intensity, projected`` / ``linearised`` / ``sampled`` at the same 1000 (Q, E) points of the pilot cut
  (:mod:`tasai.physics.observation` with ``observation.resolution`` set to each form; the projected σ_E and
  the kernels precomputed as the planner caches them).  Goal of the linearised row: at most 2x the projected
  row's median.
* ``convolution, 100 points``: constant-Q scans (4 Q x 25 E through the mode) convolved by tasai's sampled form
  (``resolution_norm = "r0"``, ResLib's normalisation) and by rescalculator 2.0.1's ``ConvolutionCalculator``
  (ResLib ConvRes, 'fixed' method) at several accuracies.  Each row carries ``error``: the largest deviation
  from a brute-force 4-D Monte Carlo over the ellipsoid (2·10⁵ samples, not timed) relative to the largest
  intensity.  The goal of the sampled row is 1/10 of the fastest rescalculator accuracy whose error is no
  larger than tasai's (``speedup`` = that ratio, goal ≥ 10).

Row format as :mod:`tasai.bench.latency_physics`.
"""
from __future__ import annotations

import numpy as np

from tasai.bench.latency_physics import _points, _row, _time

GAMMA = 0.3           # meV, the intrinsic Lorentzian HWHM of the timed mode
PEER_ACCURACIES = ((5, 0), (7, 0), (10, 0))


def _setup():
    from tasai.config import builtin_config, validate_config
    from tasai.physics.tas import TASModel
    from tasai.plugins import default_registry
    cfg = validate_config(builtin_config("pilot"))
    tas = TASModel(cfg.instrument, cut_direction=cfg.window.direction)
    t = cfg.instrument.truth
    fwd = default_registry().create("backend", t.backend, t.model, **t.backend_options)
    phys = {k: float(v) for k, v in t.params.items() if k in fwd.param_names}
    return cfg, tas, fwd, phys


def _scans(tas, fwd, phys):
    """4 constant-Q scans x 25 energies through the mode (all reachable)."""
    H = np.array([0.62, 0.75, 1.2, 1.35])
    hkl0 = np.c_[H, H, 0 * H]
    w = fwd.modes(phys, hkl0).energies[:, 0]
    hkl = np.repeat(hkl0, 25, axis=0)
    E = (w[:, None] + np.linspace(-4.0, 4.0, 25)[None, :]).ravel()
    ok = tas.reachable_mask(hkl, E)
    if not ok.all():
        raise RuntimeError(f"latency_resolution: {int((~ok).sum())} scan points unreachable")
    return hkl, E


def _brute_mc(fwd, phys, kernel, n=200_000, seed=12345, chunk=20_000):
    """The reference: Monte Carlo over the full 4-D ellipsoid, Lorentzian lines at X0 + Δ."""
    rng = np.random.default_rng(seed)
    L = np.linalg.cholesky(kernel.cov)
    acc = np.zeros(len(kernel))
    for _ in range(n // chunk):
        z = rng.standard_normal((chunk, 4))
        d = np.einsum("nij,sj->nsi", L, z)
        q = kernel.hkl[:, None, :] + np.einsum("nij,nsj->nsi", kernel.to_hkl, d[..., [0, 1, 3]])
        m = fwd.modes(phys, q.reshape(-1, 3))
        x = (kernel.E[:, None] + d[..., 2])[..., None] - m.energies.reshape(len(kernel), chunk, -1)
        lor = GAMMA / np.pi / (x ** 2 + GAMMA ** 2)
        acc += np.sum(np.sum(m.weights.reshape(len(kernel), chunk, -1) * lor, axis=2), axis=1)
    return acc / (n // chunk * chunk) * kernel.r0_volume


def _peer(cfg, fwd, phys, hkl, E):
    """rescalculator's ConvolutionCalculator on the same scans: ``{accuracy: (callable, result)}``."""
    from lattice_calculator import Lattice
    from rescalculator import ConvolutionCalculator, TASResolution
    c = cfg.instrument
    n = len(E)
    exp = {"efixed": c.efixed, "infin": -1, "dir1": 1, "dir2": 1, "hcol": np.array(c.hcol, float),
           "vcol": np.array(c.vcol, float), "mono": {"tau": "pg(002)", "mosaic": c.mono_mosaic},
           "ana": {"tau": "pg(002)", "mosaic": c.ana_mosaic},
           "sample": {"mosaic": c.sample_mosaic, "vmosaic": c.sample_vmosaic or c.sample_mosaic},
           "horifoc": -1, "moncor": 1}
    a, b, cc = c.lattice[:3]
    # its convolution indexes the frame vectors per point: the orientation is given once per point
    lat = Lattice(a=a, b=b, c=cc, alpha=90, beta=90, gamma=90, orient1=np.tile([list(c.orient1)], (n, 1)),
                  orient2=np.tile([list(c.orient2)], (n, 1)))
    lat.npts = n
    calc = ConvolutionCalculator(TASResolution(lat, backend="numpy"), backend="numpy")

    def sqw(H, K, L, W, p):
        m = fwd.modes(phys, np.c_[H, K, L])
        lor = GAMMA / np.pi / ((W[:, None] - m.energies) ** 2 + GAMMA ** 2)
        return np.sum(m.weights * lor, axis=1)[None, :]

    def conv(acc):
        return calc.convolve(sqw, None, hkl[:, 0], hkl[:, 1], hkl[:, 2], E, [exp] * n, {}, method="fixed",
                             accuracy=acc)
    return conv


def rows() -> list[dict]:
    from tasai.config import ObservationConfig
    from tasai.physics import resolution_convolution as rc
    from tasai.physics.observation import ObservationModel

    cfg, tas, fwd, phys = _setup()
    hkl, E = _points(1000)
    ok = tas.reachable_mask(hkl, E)
    hkl, E = hkl[ok], E[ok]
    base = cfg.observation.model_copy(update={"linewidth": GAMMA, "lineshape": "lorentzian"})
    sig = tas.sigma_e(hkl, E)
    params = {**phys, "amplitude": base.amplitude, "background": base.background}
    out: list[dict] = []
    obs = {}
    for form in ("projected", "linearised", "sampled"):
        o = ObservationConfig.model_validate({**base.model_dump(), "resolution": form})
        obs[form] = ObservationModel(fwd, o, instrument=tas)
        obs[form].intensity(params, hkl, E, sig)          # the kernel cache filled, as in a planner's loop
    detail = f"{len(E)} points of the pilot cut, analytic afm_square, Lorentzian HWHM {GAMMA} meV"
    proj = _row(f"intensity, projected, {len(E)} points", lambda: obs["projected"].intensity(params, hkl, E, sig),
                50, None, None, detail=detail)
    out.append(proj)
    goal = 2.0 * proj["ms"] if proj.get("ms") else None
    out.append(_row(f"intensity, linearised 4-D convolution, {len(E)} points",
                    lambda: obs["linearised"].intensity(params, hkl, E), 50, goal, None,
                    detail=detail + "; goal: 2x the projected row"))
    out.append(_row(f"intensity, sampled 4-D convolution (6x6x1 nodes), {len(E)} points",
                    lambda: obs["sampled"].intensity(params, hkl, E), 10, None, None, detail=detail))

    # the peer comparison on constant-Q scans, errors against a brute-force Monte Carlo
    sh, sE = _scans(tas, fwd, phys)
    k = rc.resolution_kernel(tas, sh, sE)
    ref = _brute_mc(fwd, phys, k)
    scale = float(np.max(ref))

    def err(y):
        return float(np.max(np.abs(np.asarray(y, float) - ref)) / scale)

    def ours():
        return rc.convolved_spectrum(fwd, phys, rc.resolution_kernel(tas, sh, sE), "sampled", GAMMA, norm="r0")
    t_ours = _time(ours, 10)
    e_ours = err(ours())
    peer_rows = []
    try:
        conv = _peer(cfg, fwd, phys, sh, sE)
        for acc in PEER_ACCURACIES:
            y = conv(acc)
            t = _time(lambda acc=acc: conv(acc), 3, warmup=0)
            peer_rows.append({"component": f"peer rescalculator 2.0.1 ConvRes (fixed, accuracy {list(acc)}), "
                                           f"{len(sE)} points", **t, "goal_ms": None, "paper_ms": None,
                              "repeats": 3, "error": err(y),
                              "detail": f"{(2 * acc[0] + 1) ** 3} quadrature nodes per point (x, y, E), Qz at the "
                                        "centre; error vs brute-force 4-D Monte Carlo (2e5 samples)"})
    except ImportError as exc:
        peer_rows.append({"component": "peer rescalculator ConvRes", "ms": None, "p90": None, "goal_ms": None,
                          "paper_ms": None, "skipped": f"skipped: {exc}"})
    match = [r for r in peer_rows if r.get("ms") is not None and r["error"] <= e_ours]
    ref_row = min(match, key=lambda r: r["ms"]) if match else max(
        (r for r in peer_rows if r.get("ms") is not None), key=lambda r: r["ms"], default=None)
    speedup = ref_row["ms"] / t_ours["ms"] if ref_row else None
    out.append({"component": f"convolution, tasai sampled (6x6x1 nodes), {len(sE)} points", **t_ours,
                "goal_ms": ref_row["ms"] / 10.0 if ref_row else None, "paper_ms": None, "repeats": 10,
                "error": e_ours, "speedup": speedup,
                "speedup_vs": ref_row["component"] if ref_row else None,
                "detail": ("vs the fastest rescalculator accuracy at least as accurate" if match else
                           "no rescalculator accuracy tried is as accurate; vs its most accurate")
                + "; error vs brute-force 4-D Monte Carlo (2e5 samples); goal: 10x faster"})
    out.extend(peer_rows)
    return out


if __name__ == "__main__":  # pragma: no cover
    for r in rows():
        print({k: v for k, v in r.items() if k in ("component", "ms", "cpu_ms", "goal_ms", "error", "speedup")})
