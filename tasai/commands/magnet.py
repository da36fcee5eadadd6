"""``tasai magnet FILE``: a magnet description from a CIF, or what a description expands to.

* ``tasai magnet FILE.cif --shells N [--ions Mn,Fe] [--out FILE.toml] [--force]`` writes a description
  with one isotropic J per distance shell (:func:`tasai.data.cif.description_from_cif`) for the user to
  edit: the cell, the space group (or every site in P1 for a non-standard setting), the magnetic sites
  with spins guessed from their oxidation states, and J1 ... JN.  Without ``--out`` it is written next to
  the working directory as ``<cif name>.toml``; an existing file is never overwritten without ``--force``.
* ``tasai magnet FILE.toml [--shells N] [--params J1=1,J2=0.1] [--json]`` validates a description and
  prints its expanded form: the magnetic sites of the cell (orbits expanded), every bond with its length
  and coupling entry, the first N distance shells of the crystal and, with ``--params``, the classical
  ground state energy (and the minimised k of a spiral) at those values.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def register(sub) -> None:
    p = sub.add_parser("magnet", help="write a magnet description from a CIF (--shells N), or show what a "
                                      "description expands to")
    p.add_argument("file", help="a CIF (.cif) or a magnet description (.toml / .py)")
    p.add_argument("--shells", type=int, default=None, metavar="N",
                   help="CIF: one J per distance shell, N shells (default 3); description: list N shells")
    p.add_argument("--ions", default=None, metavar="EL,EL", help="CIF: the magnetic elements (default: every "
                                                                  "3d/4d/5d/4f/5f element)")
    p.add_argument("--out", default=None, metavar="FILE.toml", help="CIF: where to write the description")
    p.add_argument("--force", action="store_true", help="CIF: overwrite --out if it exists")
    p.add_argument("--params", default=None, metavar="K=V,...", help="description: parameter values for the "
                                                                     "ground-state energy")
    p.add_argument("--json", action="store_true", help="description: print the expanded form as JSON")
    p.set_defaults(func=run)


def _params(text: str, names) -> dict[str, float]:
    from tasai.errors import UsageError
    out = {}
    for part in filter(None, (x.strip() for x in text.split(","))):
        k, sep, v = part.partition("=")
        if not sep:
            raise UsageError(f"--params: {part!r} is not NAME=VALUE")
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise UsageError(f"--params: {k.strip()} = {v!r} is not a number") from None
    missing = [n for n in names if n not in out]
    extra = [k for k in out if k not in names]
    if missing or extra:
        raise UsageError(f"--params: the description takes {list(names)}" +
                         (f"; missing {missing}" if missing else "") + (f"; unknown {extra}" if extra else ""))
    return out


def run(args) -> int:
    from tasai.errors import UsageError
    path = Path(args.file)
    if args.shells is not None and not 1 <= args.shells <= 20:
        raise UsageError(f"--shells: {args.shells} must be between 1 and 20")
    if path.suffix.lower() == ".cif":
        from tasai.data.cif import description_from_cif, read_cif
        if args.params or args.json:
            raise UsageError("--params / --json apply to a description, not to a CIF")
        ions = [x.strip() for x in args.ions.split(",") if x.strip()] if args.ions else None
        text, table = description_from_cif(read_cif(path), args.shells or 3, ions)
        out = Path(args.out) if args.out else Path(path.stem + ".toml")
        if out.suffix != ".toml":
            raise UsageError(f"--out: {out} must end in .toml (a magnet description)")
        if out.exists() and not args.force:
            raise UsageError(f"--out: {out} exists; pass --force to overwrite it")
        from tasai.commands import check_output_path
        check_output_path(out, "--out")
        tmp = out.with_name(out.name + ".tmp")
        tmp.write_text(text)
        tmp.replace(out)
        sites = len(table["sites"])
        print(f"wrote {out}: {sites} magnetic site{'s' if sites != 1 else ''}"
              + (f" (space group {table['spacegroup']})" if "spacegroup" in table else " (P1)")
              + f", couplings J1..J{args.shells or 3} by distance shell; edit it, then use it as "
                f"backend_options.description")
        return 0
    if args.ions or args.out or args.force:
        raise UsageError("--ions / --out / --force apply to a CIF")
    from tasai.physics.magnet import parse_magnet_description
    d = parse_magnet_description(str(path), where=str(path))
    sites = d.magnetic_sites()
    names = [s.name for s in sites]
    report = {"sites": [{"name": s.name, "position": list(s.position), "S": s.S, "direction": list(s.direction)}
                        for s in sites],
              "bonds": [{"from": names[b.i], "to": names[b.j], "offset": list(b.offset), "distance": round(b.distance, 6),
                         "coupling": b.entry, "symmetry_image": b.rot is not None} for b in d.bonds()],
              "supercell": list(d.supercell_size()), "rotating_frame": d.uses_rotating_frame(),
              "params": list(d.params)}
    if args.shells:
        report["shells"] = [{"distance": round(dist, 6), "bonds": len(bs)} for dist, bs in d.shell_table(args.shells)]
    if args.params is not None:
        from tasai.physics.groundstate import minimise
        p = _params(args.params, d.params)
        gs = minimise(d, p)
        report["ground_state"] = {"energy_meV_per_cell": gs["energy"],
                                  "k": None if gs["k"] is None else [float(x) for x in gs["k"]],
                                  "directions": {n: [[round(float(x), 6) for x in v] for v in
                                                     np.asarray(u).reshape(-1, 3)]
                                                 for n, u in gs["directions"].items()}}
    if args.json:
        json.dump(report, sys.stdout, indent=1, default=float)
        print()
        return 0
    print(f"{path}: {len(sites)} magnetic sites in the cell"
          + (f", space group {d.spacegroup}" if d.spacegroup is not None else "")
          + f"; magnetic cell {'x'.join(map(str, report['supercell']))}"
          + ("; spiral in the rotating frame" if report["rotating_frame"] else ""))
    for s in report["sites"]:
        print(f"  {s['name']:<10} at ({', '.join(f'{x:.4g}' for x in s['position'])})  S = {s['S']}  "
              f"moment along ({', '.join(f'{x:.3g}' for x in s['direction'])})")
    by = {}
    for b in report["bonds"]:
        by.setdefault(b["coupling"], []).append(b)
    for e, bs in by.items():
        c = d.couplings[e]
        what = c.J if d.is_heisenberg(e) else "matrix"
        ds = sorted({round(b["distance"], 4) for b in bs})
        print(f"  couplings[{e}] ({what}): {len(bs)} bonds at {', '.join(f'{x:.4f}' for x in ds)} A"
              + (f" ({sum(b['symmetry_image'] for b in bs)} generated by symmetry)" if d.spacegroup is not None else ""))
    for i, sh in enumerate(report.get("shells", [])):
        print(f"  shell {i + 1}: {sh['distance']:.4f} A, {sh['bonds']} bonds per cell")
    if "ground_state" in report:
        g = report["ground_state"]
        print(f"  classical ground state: {g['energy_meV_per_cell']:.6g} meV per cell"
              + (f", k = ({', '.join(f'{x:.6g}' for x in g['k'])})" if g["k"] is not None else ""))
        for n, vs in g["directions"].items():
            print(f"    {n:<10} " + "  ".join(f"({', '.join(f'{x:.4g}' for x in v)})" for v in vs[:8])
                  + (" ..." if len(vs) > 8 else ""))
    return 0
