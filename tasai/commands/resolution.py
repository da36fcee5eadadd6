"""``tasai resolution [CONFIG] --at h,k,l,E [--at ...] [--json] [--set key=value]``.

Per point: reachable or the reason (the failed check or limit), spectrometer angles A1..A6 (degrees), the
Cooper-Nathans matrix (Gaussian ``exp(-1/2 X^T M X)``, axes ``(Qx, Qy, E, Qz)``: Qx ∥ Q, Qy ⊥ Q in the
scattering plane, Qz vertical, in Å⁻¹, E in meV; so M is in Å², Å/meV and 1/meV²),
``fwhm_e_projected`` (the broadening tasai uses) and ``fwhm_e_slice`` (fixed-Q width), and R0.
With no CONFIG the built-in pilot's instrument is used.  Negative coordinates: ``--at=-1,0,0,5``.
"""
from __future__ import annotations

import json
import math


def register(sub) -> None:
    p = sub.add_parser("resolution", help="kinematics, angles and Cooper-Nathans resolution at given points")
    p.add_argument("config", nargs="?", help="experiment TOML (default: the built-in pilot)")
    p.add_argument("--at", action="append", default=[], metavar="H,K,L,E",
                   help="a point in r.l.u. and meV (repeatable; use --at=-1,0,0,5 for a leading minus)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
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
               "r0": _num(res.r0[i]) if ok and res.r0 is not None else None}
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
    cfg, _ = load_config(args.config, list(args.set))
    model = TASModel(cfg.instrument, cut_direction=cfg.window.direction)
    rows = evaluate(model, points)
    if args.json:
        print(json.dumps({"instrument": model.describe(), "units": UNITS, "points": rows}, indent=2))
        return 0
    ins = cfg.instrument
    print(f"instrument {ins.name}: fixed {ins.fixed.upper()}={ins.efixed:g} meV, hcol {'-'.join(f'{c:g}' for c in ins.hcol)} "
          f"(arc min), mosaic {ins.mono_mosaic:g}'/{ins.sample_mosaic:g}'/{ins.ana_mosaic:g}' (mono/sample/analyser, "
          f"arc min), senses {tuple(ins.senses)}, |A4| >= {ins.min_abs_a4:g}°")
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
         "R0: Cooper-Nathans prefactor in ResLib's normalisation (monitor, Chesser-Axe, kf/ki), relative units "
         "for comparing points of one instrument.")
