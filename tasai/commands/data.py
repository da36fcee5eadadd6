"""``tasai data FILE|FOLDER... [--json] [--points] [--norm CHANNEL[:VALUE]]``: what tasai reads from facility
files, so a user checks it before fitting.

Per file: the format (found by content), the kind (a triple-axis scan, or an alignment scan of a motor),
the points read, the columns found and the part each plays (h, k, l, E, counts, monitor, time,
temperature, field), the normalisation (the preset the file names, and the intensity's unit), the
instrument (fixed Ei/Ef, monochromator and analyser d, collimation, mosaics, senses), the lattice, the UB
matrix or orientation, the provenance (scan number, command, date) and notes.  Then each point: its file
line, h, k, l, E, counts, the normaliser, the intensity and its sigma (``--points``; the default when one
file is named).  A folder is read whole (recursively); a file in it that no reader claims is listed as
refused, with the reason.  The last line gives the normalisation the files share when they are fitted
together (``--norm`` chooses another).  ``--json`` prints all of it as one JSON document.

A file that cannot be read ends the command with one line naming the file, the line and what was
expected (exit 2)."""
from __future__ import annotations

import json
import sys


def register(sub) -> None:
    p = sub.add_parser("data", help="show what tasai reads from data files or folders (SPICE, ILL, NICOS, ICE, ICP)")
    p.add_argument("paths", nargs="+", metavar="FILE", help="data files or folders")
    p.add_argument("--json", action="store_true", help="print everything as JSON")
    p.add_argument("--points", action="store_true", help="list every point of every file (default: when one file)")
    p.add_argument("--norm", metavar="CHANNEL[:VALUE]",
                   help="normalise to this channel (mcu, monitor, time...) and reference value")
    p.set_defaults(func=run)


def _fmt(v, nd=4) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}g}"
    return str(v)


def describe(scan) -> list[str]:
    """The per-file block of ``tasai data``."""
    out = [f"{scan.path}: {scan.format}, {len(scan)} points"
           + (f", scan {scan.provenance['scan']}" if scan.provenance.get("scan") is not None else "")
           + ("" if scan.is_tas else f" - {scan.reason}; fitting skips it")]
    roles = ", ".join(f"{r}={c}" for r, c in scan.roles.items())
    out.append(f"  columns found: {roles}   ({len(scan.columns)} columns in the file)")
    if scan.norm is not None:
        out.append(f"  normalisation: by {scan.norm.mode} ({scan.norm.channel}), preset {scan.norm.preset:g}: "
                   f"intensity in {scan.norm.unit}   [{scan.norm.origin}]")
    else:
        out.append("  normalisation: not stated by the file and no constant monitor/time column (use --norm)")
    i = scan.instrument
    parts = []
    if i.get("name"):
        parts.append(i["name"])
    if i.get("fixed_energy") is not None:
        parts.append(f"fixed {i.get('fixed') or 'E (side not recorded)'} = {i['fixed_energy']:.4g} meV")
    for role, lab in (("mono", "mono"), ("ana", "ana")):
        if i.get(f"{role}_d") is not None or i.get(role):
            parts.append(f"{lab} {i.get(role) or ''} d={_fmt(i.get(f'{role}_d'))} A".replace("  ", " "))
    if i.get("collimation"):
        parts.append("collimation " + "-".join(_fmt(c) for c in i["collimation"]) if isinstance(i["collimation"], list)
                     else f"collimation {i['collimation']}")
    if i.get("mosaic"):
        parts.append("mosaic " + ", ".join(f"{k} {_fmt(v)}'" for k, v in i["mosaic"].items()))
    if i.get("senses"):
        parts.append("senses " + "".join("+" if s > 0 else "-" for s in i["senses"]))
    out.append("  instrument: " + ("; ".join(parts) if parts else "(nothing recorded)"))
    if scan.lattice:
        L = scan.lattice
        out.append(f"  lattice: a={L['a']:g} b={L['b']:g} c={L['c']:g} A, alpha={L['alpha']:g} beta={L['beta']:g} "
                   f"gamma={L['gamma']:g} deg")
    if scan.ub is not None:
        out.append("  UB: " + " / ".join(" ".join(f"{x:.6g}" for x in row) for row in scan.ub)
                   + f"   [{scan.ub_convention}]")
    if scan.orientation:
        out.append("  orientation: " + ", ".join(f"{k}={v}" for k, v in scan.orientation.items()))
    p = scan.provenance
    prov = [f"{k}={p[k]}" for k in ("command", "date", "time", "scan_title", "title", "experiment_number")
            if p.get(k) not in (None, "")]
    if prov:
        out.append("  provenance: " + "; ".join(prov))
    for n in scan.notes:
        out.append(f"  note: {n}")
    return out


def point_rows(pts) -> list[str]:
    if not pts:
        return []
    unit = (pts[0].get("source") or {}).get("norm", {}).get("unit") or ""
    head = (f"  {'line':>5} {'h':>8} {'k':>8} {'l':>8} {'E':>8} {'counts':>9} {'norm':>10} {'T(K)':>7}  "
            f"intensity ± sigma{f' ({unit})' if unit else ''}")
    rows = [head]
    for p in pts:
        s = p.get("source") or {}
        nv = (s.get("norm") or {}).get("value")
        rows.append(f"  {s.get('line', '-'):>5} {p['h']:>8.4f} {p['k']:>8.4f} {p['l']:>8.4f} {p['E']:>8.4f} "
                    f"{p['counts']:>9g} {_fmt(nv):>10} {_fmt(s.get('temperature')):>7}  "
                    f"{p['intensity']:.4g} ± {p['sigma']:.3g}")
    return rows


def run(args) -> int:
    from tasai.data.datafile import read_any
    from tasai.data.readers import common_normalisation, scan_points
    from tasai.errors import UsageError
    scans, sets, refused = read_any(args.paths)
    tas = [s for s in scans if s.is_tas]
    norm = None
    norm_err = None
    if tas:
        try:
            norm = common_normalisation(tas, args.norm)
        except UsageError as exc:   # shown, not fatal: each file is still described with its own
            norm_err = str(exc)
    points = {id(s): scan_points(s, norm or s.norm) if s.is_tas and (norm or s.norm) else [] for s in scans}
    for st in sets:
        for i, p in enumerate(st.points):
            p.setdefault("source", {"line": i + 1})
    show_points = args.points or (len(scans) + len(sets) == 1 and not refused)
    n_tas = sum(len(points[id(s)]) for s in tas)
    if args.json:
        doc = {"files": [], "tables": [], "refused": [{"file": r.path, "reason": r.reason} for r in refused],
               "normalisation": norm.as_dict() if norm else None, "normalisation_error": norm_err}
        for s in scans:
            d = s.as_dict(points=True)
            d["measurements"] = points[id(s)]
            doc["files"].append(d)
        for st in sets:
            doc["tables"].append({"file": st.source, "format": st.format, "n_points": len(st), "unit": st.unit,
                                  "notes": st.notes, "points": st.points})
        doc["n_files"] = len(scans) + len(sets)
        doc["n_points"] = n_tas + sum(len(st) for st in sets)
        json.dump(doc, sys.stdout, indent=1, default=float)
        print()
        return 0
    for s in scans:
        for ln in describe(s):
            print(ln)
        if show_points:
            for ln in point_rows(points[id(s)]):
                print(ln)
    for st in sets:
        print(f"{st.source}: {st.format}, {len(st)} points" + (f", intensity in {st.unit}" if st.unit else ""))
        for n in st.notes:
            print(f"  note: {n}")
        if show_points:
            for ln in point_rows(st.points):
                print(ln)
    for r in refused:
        print(f"{r.path}: refused - {r.reason}")
    n_align = len(scans) - len(tas)
    n_all = len(scans) + len(sets) + len(refused)
    print(f"{n_all} files: {len(scans) + len(sets)} read ({len(tas)} triple-axis scans, {n_align} alignment"
          + (f", {len(sets)} NXtas/tables" if sets else "") + f"), {len(refused)} refused; "
          f"{n_tas + sum(len(st) for st in sets)} triple-axis points")
    if norm is not None:
        print(f"fitted together: intensities in {norm.unit} (by {norm.mode}, {norm.origin})")
    elif norm_err:
        print(f"fitted together: {norm_err}")
    if not show_points and (scans or sets):
        print("(--points lists every point; --json gives everything)")
    return 0
