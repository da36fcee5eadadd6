"""``tasai resolution [CONFIG] --at h,k,l,E [--at ...] [--json] [--plot FILE] [--set key=value]``.

Per point: reachable or the reason (the failed check or limit), spectrometer angles A1..A6 (degrees), the
resolution matrix (``resolution_method``: Popovici's when the config has ``[instrument.geometry]``, else
Cooper-Nathans'; the same in the JSON's ``instrument`` block; a Gaussian ``exp(-1/2 X^T M X)``, axes
``(Qx, Qy, E, Qz)``: Qx ∥ Q, Qy ⊥ Q in the scattering plane, Qz vertical, in Å⁻¹, E in meV; so M is in Å², Å/meV and 1/meV²),
``fwhm_e_projected`` (the broadening tasai uses) and ``fwhm_e_slice`` (fixed-Q width), and R0.
With no CONFIG the built-in pilot's instrument is used.  Negative coordinates: ``--at=-1,0,0,5``.

``--plot FILE`` draws, for each reachable point, the resolution ellipsoid's three projections as ResLib and
Takin users know them: Qx–E, Qy–E and Qx–Qy (ΔQ in Å⁻¹ from the point, E in meV), each with the half-maximum
contour of the projection (the other two variables integrated out: filled) and of the slice through the
point (the other two at zero: dashed), and the candidate models' dispersion through the point (each
``[[models]]`` entry at its start values: ``value``, else ``prior_mean``, else the midpoint of its bounds) -
along Qx and along Qy in the energy panels, its iso-energy line at the point's E in the Qx–Qy panel.
"""
from __future__ import annotations

import json
import math


def register(sub) -> None:
    p = sub.add_parser("resolution", help="kinematics, angles and the resolution matrix (Cooper-Nathans, or Popovici with [instrument.geometry]) at given points")
    p.add_argument("config", nargs="?", help="experiment TOML (default: the built-in pilot)")
    p.add_argument("--at", action="append", default=[], metavar="H,K,L,E",
                   help="a point in r.l.u. and meV (repeatable; use --at=-1,0,0,5 for a leading minus)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--plot", metavar="FILE", help="draw the ellipsoid's projections with the candidates' dispersion "
                   "(PNG/PDF/SVG; needs matplotlib)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    p.set_defaults(func=run)


def parse_point(text: str) -> tuple[float, float, float, float]:
    from tasai.errors import UsageError
    parts = [s.strip() for s in str(text).split(",")]
    try:
        vals = tuple(float(s) for s in parts)
    except ValueError:
        vals = ()
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise UsageError(f"--at: {text!r} is not a point; give four finite numbers h,k,l,E (e.g. --at 0.5,0.5,0,5)")
    return vals  # type: ignore[return-value]


def _num(x):
    x = float(x)
    return x if math.isfinite(x) else None


def evaluate(model, points) -> list[dict]:
    import numpy as np
    from tasai.instrument import AXES
    pts = np.asarray(points, float).reshape(-1, 4)
    hkl, E = pts[:, :3], pts[:, 3]
    reach = model.reachable(hkl, E)
    res = model.resolution(hkl, E, r0=True)
    ang = model.angles(hkl, E)
    kin = model.kinematics(hkl, E) if model.kinematics_kind == "tas" else None
    out = []
    for i in range(len(E)):
        ok = bool(reach.ok[i])
        row = {"h": float(hkl[i, 0]), "k": float(hkl[i, 1]), "l": float(hkl[i, 2]), "E": float(E[i]),
               "reachable": ok, "reason": reach.reasons[i], "axes": list(AXES),
               "angles": {m: _num(v[i]) for m, v in ang.items()} if ok else None,
               "matrix": [[_num(x) for x in r] for r in res.matrix[i]] if ok else None,
               "fwhm_e_projected": _num(res.fwhm_e_projected[i]) if ok else None,
               "fwhm_e_slice": _num(res.fwhm_e_slice[i]) if ok else None,
               "r0": _num(res.r0[i]) if ok and res.r0 is not None else None,
               "resolution_method": getattr(model, "resolution_method", None) if ok else None}
        if kin is not None:
            row.update({"ki": _num(kin.ki[i]), "kf": _num(kin.kf[i]), "q": _num(kin.q[i])})
        out.append(row)
    return out


def run(args) -> int:
    from tasai.config import load_config
    from tasai.errors import UsageError
    from tasai.physics.tas import TASModel
    if not args.at:
        raise UsageError("resolution: give at least one point with --at h,k,l,E")
    points = [parse_point(a) for a in args.at]
    if args.plot:
        from tasai.commands import check_output_path
        check_output_path(args.plot, "--plot")
    cfg, _ = load_config(args.config, list(args.set))
    model = TASModel(cfg.instrument, cut_direction=cfg.window.direction if cfg.window is not None else None)
    rows = evaluate(model, points)
    if args.plot:
        if model.kinematics_kind == "none":
            raise UsageError("--plot: instrument.kinematics = 'none' has no spectrometer and so no resolution "
                             "ellipsoid to draw")
        n = plot(cfg, model, points, args.plot)
        if not args.json:
            print(f"wrote {args.plot} ({n} point{'s' if n != 1 else ''})")
    if args.json:
        print(json.dumps({"instrument": model.describe(), "units": UNITS, "points": rows}, indent=2))
        return 0
    ins = cfg.instrument
    print(f"instrument {ins.name}: fixed {ins.fixed.upper()}={ins.efixed:g} meV, hcol {'-'.join(f'{c:g}' for c in ins.hcol)} "
          f"(arc min), mosaic {ins.mono_mosaic:g}'/{ins.sample_mosaic:g}'/{ins.ana_mosaic:g}' (mono/sample/analyser, "
          f"arc min), senses {tuple(ins.senses)}, |A4| >= {ins.min_abs_a4:g}°")
    print(f"resolution: {'Popovici (sizes and distances of [instrument.geometry], cm)' if ins.geometry is not None else 'Cooper-Nathans (no [instrument.geometry] section)'}")
    print(FRAME)
    for r in rows:
        head = f"(h, k, l) = ({r['h']:g}, {r['k']:g}, {r['l']:g}) r.l.u., E = {r['E']:g} meV"
        if not r["reachable"]:
            print(f"{head}: unreachable: {r['reason']}")
            continue
        a = r["angles"]
        print(f"{head}: reachable  ki={r['ki']:.4f} Å⁻¹  kf={r['kf']:.4f} Å⁻¹  |Q|={r['q']:.4f} Å⁻¹"
              if "ki" in r else f"{head}: reachable")
        print("  angles  " + "  ".join(f"{m.upper()}={v:.3f}°" if v is not None else f"{m.upper()}=n/a" for m, v in a.items()))
        print(f"  FWHM_E projected {r['fwhm_e_projected']:.4f} meV   slice {r['fwhm_e_slice']:.4f} meV"
              + (f"   R0 {r['r0']:.4g} (relative)" if r["r0"] is not None else ""))
        if r["matrix"][0][0] is not None:
            print("  M (rows/columns Qx, Qy, E, Qz):")
            for row in r["matrix"]:
                print("    " + " ".join(f"{x:12.5g}" for x in row))
    return 0


#: the units of the JSON output's numbers
UNITS = {"h,k,l": "r.l.u.", "E": "meV", "angles": "degrees", "ki,kf,q": "1/Angstrom",
         "matrix": "axes (Qx, Qy, E, Qz): Qx along Q, Qy perpendicular to Q in the scattering plane, Qz vertical; "
                   "entries in Angstrom^2 (Q-Q), Angstrom/meV (Q-E), 1/meV^2 (E-E)",
         "fwhm_e_projected,fwhm_e_slice": "meV", "r0": "relative (ResLib normalisation)"}

#: printed once above the points: what the matrix and R0 mean
FRAME = ("frame: X = (dQx, dQy, dE, dQz) from the point; Qx along Q, Qy perpendicular to Q in the scattering "
         "plane, Qz vertical (Å⁻¹), E in meV.\n"
         "M: R(X) = R0 exp(-1/2 X^T M X); entries in Å² (Q-Q), Å/meV (Q-E), 1/meV² (E-E).  "
         "R0: the prefactor in ResLib's normalisation (monitor, Chesser-Axe, kf/ki), relative units "
         "for comparing points of one instrument.")


# ---------------------------------------------------------------------------------------------- the figure

_HALF = 2.0 * math.log(2.0)      # xᵀ A x at half maximum of exp(-½ xᵀ A x)


def _ellipse(A, n=200):
    """Points (2, n) of the half-maximum contour xᵀ A x = 2 ln 2 of a 2x2 precision matrix A."""
    import numpy as np
    w, V = np.linalg.eigh(A)
    t = np.linspace(0.0, 2.0 * np.pi, n)
    return V @ (np.sqrt(_HALF / w)[:, None] * np.stack([np.cos(t), np.sin(t)]))


def candidate_curves(cfg, registry=None):
    """[(name, ForwardModel, params)] of the config's candidate models at their start values."""
    if registry is None:
        from tasai.plugins import default_registry
        registry = default_registry()
    out = []
    for mc in cfg.models:
        fwd = registry.create("backend", mc.backend, mc.model, **mc.backend_options)
        vals, _ = mc.start_values()
        out.append((mc.name, fwd, {k: vals[k] for k in fwd.param_names if k in vals}))
    return out


def plot(cfg, model, points, path: str, registry=None) -> int:
    """The figure of ``--plot`` (see the module doc); returns the number of points drawn."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        from tasai.errors import MissingDependencyError
        raise MissingDependencyError("--plot needs matplotlib (pip install matplotlib)") from None
    import numpy as np
    from tasai.errors import UsageError
    from tasai.physics.resolution_convolution import resolution_kernel
    pts = np.asarray(points, float).reshape(-1, 4)
    ok = model.reachable_mask(pts[:, :3], pts[:, 3])
    if not ok.any():
        raise UsageError("--plot: none of the points is reachable (see the table above for the reasons)")
    pts = pts[ok]
    k = resolution_kernel(model, pts[:, :3], pts[:, 3])
    res = model.resolution(pts[:, :3], pts[:, 3])
    cands = candidate_curves(cfg, registry)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, axes = plt.subplots(len(pts), 3, figsize=(13, 3.9 * len(pts)), squeeze=False)
    # (horizontal, vertical) axis indices into (Qx, Qy, E, Qz) and labels
    panels = [((0, 2), "ΔQx ∥ Q (Å⁻¹)", "E (meV)"), ((1, 2), "ΔQy ⊥ Q (Å⁻¹)", "E (meV)"),
              ((0, 1), "ΔQx ∥ Q (Å⁻¹)", "ΔQy ⊥ Q (Å⁻¹)")]
    for i, (h, kk, l, E0) in enumerate(pts):
        M = res.matrix[i]
        C = k.cov[i]
        for j, ((a, b), xl, yl) in enumerate(panels):
            ax = axes[i, j]
            proj = np.linalg.inv(C[np.ix_([a, b], [a, b])])          # the other two integrated out
            sl = M[np.ix_([a, b], [a, b])]                            # the other two at zero
            off = np.array([0.0, E0 if b == 2 else 0.0])[:, None]
            pe, se = _ellipse(proj) + off, _ellipse(sl) + off
            ax.fill(pe[0], pe[1], color="0.75", alpha=0.6, lw=0, label="projection (FWHM)")
            ax.plot(pe[0], pe[1], color="0.35", lw=1.0)
            ax.plot(se[0], se[1], "k--", lw=1.0, label="slice (FWHM)")
            span = 1.6 * np.max(np.abs(pe - off), axis=1)
            for c, (name, fwd, par) in enumerate(cands):
                col = colours[c % len(colours)]
                if b == 2:           # the dispersion along this Q axis through the point
                    t = np.linspace(-span[0], span[0], 121)
                    hkl = np.array([h, kk, l])[None, :] + t[:, None] * k.to_hkl[i][:, a][None, :]
                    m = fwd.modes(par, hkl)
                    for jm in range(m.energies.shape[1]):
                        e = np.where(m.weights[:, jm] > 0, m.energies[:, jm], np.nan)
                        ax.plot(t, e, color=col, lw=1.4, label=name if jm == 0 else None)
                else:                # the iso-energy line at E0 in the Qx-Qy plane
                    gx = np.linspace(-span[0], span[0], 81)
                    gy = np.linspace(-span[1], span[1], 81)
                    X, Y = np.meshgrid(gx, gy)
                    hkl = (np.array([h, kk, l])[None, :] + X.reshape(-1, 1) * k.to_hkl[i][:, 0][None, :]
                           + Y.reshape(-1, 1) * k.to_hkl[i][:, 1][None, :])
                    m = fwd.modes(par, hkl)
                    for jm in range(m.energies.shape[1]):
                        Z = m.energies[:, jm].reshape(X.shape)
                        if np.nanmin(Z) < E0 < np.nanmax(Z):
                            ax.contour(X, Y, Z, levels=[E0], colors=[col], linewidths=1.4)
                    ax.plot([], [], color=col, lw=1.4, label=f"{name}: ω = {E0:g} meV")
            ax.set_xlim(-span[0], span[0])
            if b == 2:
                ax.set_ylim(E0 - span[1], E0 + span[1])
            else:
                ax.set_ylim(-span[1], span[1])
            ax.axhline(E0 if b == 2 else 0.0, color="0.8", lw=0.6, zorder=0)
            ax.axvline(0.0, color="0.8", lw=0.6, zorder=0)
            ax.set_xlabel(xl)
            ax.set_ylabel(yl)
            if j == 0:
                ax.set_title(f"Q = ({h:g}, {kk:g}, {l:g}) r.l.u., E = {E0:g} meV", fontsize=10, loc="left")
            if j == 2:
                ax.set_title(f"FWHM_E projected {res.fwhm_e_projected[i]:.3g} meV, slice "
                             f"{res.fwhm_e_slice[i]:.3g} meV", fontsize=9, loc="right")
            if i == 0:
                ax.legend(fontsize=7, loc="best")
    ins = cfg.instrument
    method = "Popovici" if ins.geometry is not None else "Cooper-Nathans"
    fig.suptitle(f"{method} resolution: {ins.name}, fixed {ins.fixed.upper()} = {ins.efixed:g} meV, "
                 f"hcol {'-'.join(f'{c:g}' for c in ins.hcol)}'; candidates at their start values", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return len(pts)
