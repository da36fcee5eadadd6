"""A CIF as the starting point of a magnet description (``tasai magnet FILE.cif --shells N``).

:func:`read_cif` reads the cell, the space group and the atom sites of a CIF (with PyCifRW, a pyspinw
dependency) and expands every site with the CIF's own symmetry operations
(``_space_group_symop_operation_xyz`` / ``_symmetry_equiv_pos_as_xyz``).  :func:`description_from_cif`
keeps the magnetic ions (3d, 4d, 5d, 4f and 5f elements, or the ``ions`` given), guesses each one's spin
from its oxidation state where the CIF gives one (high spin: S = n/2 for d^n, n <= 5, (10 - n)/2 above;
Hund's rules for f^n: S = n/2 up to 7), and writes a description with one isotropic J per distance shell,
J1 ... JN, for the user to edit:

* when the CIF's expanded positions equal the standard setting of its space-group number (what
  ``spacegroup`` in a description expands, :mod:`tasai.physics.spacegroup`), the description lists the
  Wyckoff representatives with ``spacegroup``; otherwise (a non-standard setting) every site, in P1;
* the moments all start along c in one chemical cell, with ``ground_state = "minimize"``: the classical
  ground state of the couplings as written (k = 0 in that cell; set ``propagation`` / ``supercell`` for
  anything else).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from tasai.errors import UsageError

MAGNETIC = set("Ti V Cr Mn Fe Co Ni Cu Zr Nb Mo Tc Ru Rh Pd Ag Hf Ta W Re Os Ir Pt Au "
               "Ce Pr Nd Pm Sm Eu Gd Tb Dy Ho Er Tm Yb U Np Pu Am Cm".split())
_GROUPS = {**{e: (3, 4 + i) for i, e in enumerate("Ti V Cr Mn Fe Co Ni Cu".split())},
           **{e: (4, 4 + i) for i, e in enumerate("Zr Nb Mo Tc Ru Rh Pd Ag".split())},
           **{e: (5, 4 + i) for i, e in enumerate("Hf Ta W Re Os Ir Pt Au".split())}}
_F = {e: i + 1 for i, e in enumerate("Ce Pr Nd Pm Sm Eu Gd Tb Dy Ho Er Tm Yb".split())}   # 4f count of the 3+ ion


@dataclass
class CifAtom:
    label: str
    element: str
    position: tuple[float, float, float]
    oxidation: float | None
    orbit: list[tuple[float, float, float]]


@dataclass
class CifStructure:
    source: str
    lattice: tuple[float, ...]
    spacegroup_number: int | None
    spacegroup_symbol: str | None
    atoms: list[CifAtom]


def _num(s) -> float:
    return float(re.sub(r"\(.*?\)", "", str(s)).strip())


def _op(text: str):
    """'x-y, -y, -z+1/2' -> (R, t)."""
    parts = [p.strip().lower() for p in text.replace("'", "").split(",")]
    if len(parts) != 3:
        raise ValueError(text)
    R = np.zeros((3, 3))
    t = np.zeros(3)
    for i, p in enumerate(parts):
        for sign, term in re.findall(r"([+-]?)([^+-]+)", p.replace(" ", "")):
            s = -1.0 if sign == "-" else 1.0
            if term in "xyz":
                R[i, "xyz".index(term)] += s
            elif term[-1] in "xyz" and term[:-1].replace("*", "").replace(".", "").replace("/", "").isdigit():
                R[i, "xyz".index(term[-1])] += s * float(Fraction(term[:-1].rstrip("*")))
            else:
                t[i] += s * float(Fraction(term))
    return R, t


def _first(block, *keys):
    for k in keys:
        try:
            v = block[k]
        except KeyError:
            continue
        if v not in (None, "?", "."):
            return v
    return None


def read_cif(path: str | Path) -> CifStructure:
    """Cell, space group and symmetry-expanded atom sites of the first data block with a cell."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: no such file")
    try:
        from CifFile import ReadCif
    except ImportError:
        raise UsageError("reading a CIF needs PyCifRW (pip install pycifrw, or pip install 'tasai[pyspinw]')") from None
    try:
        cif = ReadCif(str(path), grammar="auto")
    except Exception as exc:  # noqa: BLE001 - PyCifRW raises its own parse errors
        raise UsageError(f"{path}: not a readable CIF ({type(exc).__name__}: {str(exc).splitlines()[0][:120]})") from None
    for name in cif.keys():
        b = cif[name]
        if _first(b, "_cell_length_a") is None:
            continue
        try:
            lat = tuple(_num(_first(b, k)) for k in ("_cell_length_a", "_cell_length_b", "_cell_length_c",
                                                     "_cell_angle_alpha", "_cell_angle_beta", "_cell_angle_gamma"))
        except (TypeError, ValueError):
            raise UsageError(f"{path}: data block {name!r}: the cell (_cell_length_*, _cell_angle_*) is incomplete") from None
        num = _first(b, "_space_group_it_number", "_symmetry_int_tables_number", "_space_group.it_number")
        sym = _first(b, "_space_group_name_h-m_alt", "_symmetry_space_group_name_h-m")
        ops_text = _first(b, "_space_group_symop_operation_xyz", "_symmetry_equiv_pos_as_xyz",
                          "_space_group_symop.operation_xyz")
        if ops_text is None:
            ops_text = ["x,y,z"]
        if isinstance(ops_text, str):
            ops_text = [ops_text]
        try:
            ops = [_op(o) for o in ops_text]
        except (ValueError, ZeroDivisionError) as exc:
            raise UsageError(f"{path}: cannot read the symmetry operation {exc}") from None
        labels = _first(b, "_atom_site_label")
        if labels is None:
            raise UsageError(f"{path}: data block {name!r} has no _atom_site_label loop")
        if isinstance(labels, str):
            labels = [labels]
        cols = {k: _first(b, k) for k in ("_atom_site_type_symbol", "_atom_site_fract_x", "_atom_site_fract_y",
                                          "_atom_site_fract_z")}
        ox = {}
        tsym, tox = _first(b, "_atom_type_symbol"), _first(b, "_atom_type_oxidation_number")
        if tsym is not None and tox is not None:
            for s, o in zip([tsym] if isinstance(tsym, str) else tsym, [tox] if isinstance(tox, str) else tox):
                try:
                    ox[s] = _num(o)
                except ValueError:
                    pass
        atoms = []
        for i, lab in enumerate(labels):
            def col(k):
                v = cols[k]
                return v if isinstance(v, str) else (v[i] if v is not None else None)
            typ = col("_atom_site_type_symbol") or lab
            m = re.match(r"([A-Z][a-z]?)", typ)
            if not m:
                raise UsageError(f"{path}: atom {lab!r}: cannot tell its element from {typ!r}")
            el = m.group(1)
            oxi = ox.get(typ)
            if oxi is None:
                mm = re.match(r"[A-Z][a-z]?(\d*)([+-])", typ)
                if mm:
                    oxi = (float(mm.group(1) or 1)) * (1 if mm.group(2) == "+" else -1)
            try:
                r = np.array([_num(col(k)) for k in ("_atom_site_fract_x", "_atom_site_fract_y", "_atom_site_fract_z")])
            except (TypeError, ValueError):
                raise UsageError(f"{path}: atom {lab!r}: fractional coordinates missing or not numbers") from None
            orbit: list[np.ndarray] = []
            for R, t in ops:
                q = (R @ r + t) % 1.0
                q[np.isclose(q, 1.0, atol=1e-6)] = 0.0
                if not any(np.all(np.abs(((q - o) + 0.5) % 1.0 - 0.5) < 1e-4) for o in orbit):
                    orbit.append(q)
            atoms.append(CifAtom(lab, el, tuple(float(x) for x in r), oxi, [tuple(float(x) for x in o) for o in orbit]))
        try:
            number = int(_num(num)) if num is not None else None
        except ValueError:
            number = None
        return CifStructure(str(path), lat, number, str(sym).strip() if sym is not None else None, atoms)
    raise UsageError(f"{path}: no data block with a unit cell (_cell_length_a ...)")


def spin_guess(el: str, ox: float | None) -> float | None:
    """High-spin S of a d^n / Hund's-rule S of an f^n ion from its oxidation state, or None."""
    if ox is None or ox <= 0 or abs(ox - round(ox)) > 1e-6:
        return None
    ox = int(round(ox))
    if el in _GROUPS:
        n = _GROUPS[el][1] - ox    # d electrons: group number - oxidation state
        if not 0 <= n <= 10:
            return None
        return n / 2 if n <= 5 else (10 - n) / 2
    if el in _F:
        n = _F[el] + 3 - ox        # 4f count: Ce3+ f1 ... Yb3+ f13
        if not 0 <= n <= 14:
            return None
        return n / 2 if n <= 7 else (14 - n) / 2
    return None


def description_from_cif(st: CifStructure, shells: int, ions: list[str] | None = None) -> tuple[str, dict]:
    """(TOML text, description table) of a magnet description with one J per distance shell."""
    from tasai.physics import spacegroup as sg
    from tasai.physics.magnet import distance_shells, pair_distances, parse_magnet_description
    want = set(ions) if ions else MAGNETIC
    mag = [a for a in st.atoms if a.element in want]
    if not mag:
        found = sorted({a.element for a in st.atoms})
        raise UsageError(f"{st.source}: no magnetic ion among {found}" + ("" if ions else
                         " (name them with --ions, e.g. --ions " + ",".join(found[:1]) + ")"))
    # the standard setting of the number expands the representatives to exactly the CIF's positions?
    use_sg = None
    if st.spacegroup_number is not None:
        try:
            hall = sg.hall_number(st.spacegroup_number)
            same = True
            for a in mag:
                ours, _ = sg.orbit(a.position, hall)
                if len(ours) != len(a.orbit) or not all(
                        any(np.all(np.abs(((np.asarray(o) - p) + 0.5) % 1.0 - 0.5) < 1e-4) for p in ours) for o in a.orbit):
                    same = False
            if same:
                use_sg = st.spacegroup_number
        except (ValueError, ImportError):
            use_sg = None
    sites, spins = [], {}
    for a in mag:
        S = spin_guess(a.element, a.oxidation)
        spins[a.label] = S
        if use_sg is not None:
            sites.append({"name": a.label, "position": list(a.position), "S": S if S is not None else 1.0,
                          "direction": [0.0, 0.0, 1.0]})
        else:
            for k, pos in enumerate(a.orbit):
                sites.append({"name": f"{a.label}_{k + 1}" if len(a.orbit) > 1 else a.label, "position": list(pos),
                              "S": S if S is not None else 1.0, "direction": [0.0, 0.0, 1.0]})
    positions = [p for a in mag for p in a.orbit]
    try:
        ds = distance_shells(st.lattice, positions, shells)
    except ValueError:
        raise UsageError(f"{st.source}: could not find {shells} distance shells") from None
    pairs = pair_distances(st.lattice, positions, ds[-1] + 2e-3)
    counts = [sum(1 for t in pairs if abs(t[0] - d) <= 1e-3) for d in ds]
    table = {"lattice": list(st.lattice), "params": [f"J{i + 1}" for i in range(shells)],
             "sites": sites, "couplings": [{"shell": i + 1, "J": f"J{i + 1}"} for i in range(shells)],
             "ground_state": "minimize"}
    if use_sg is not None:
        table["spacegroup"] = int(use_sg)
    desc = parse_magnet_description(table, where=st.source)    # the table we write must be valid
    n_cell = len(desc.magnetic_sites())
    lines = [f"# Magnet description written by `tasai magnet {Path(st.source).name} --shells {shells}` from",
             f"# {st.source}" + (f" ({st.spacegroup_symbol}, No. {st.spacegroup_number})" if st.spacegroup_number else ""),
             "# EDIT IT: the couplings are one isotropic J per distance shell (J > 0 antiferromagnetic, each bond",
             "# once), the spins are guessed from the oxidation states, the moments start along c and the ground",
             "# state is minimised in one chemical cell (k = 0: set propagation / supercell for other orders).",
             "# Conventions and every other key: docs/magnets.md.", ""]
    lines.append(f"lattice = [{', '.join(repr(float(x)) for x in st.lattice)}]")
    if use_sg is not None:
        lines.append(f"spacegroup = {int(use_sg)}                 # the sites below are Wyckoff representatives")
    else:
        lines.append("# (the CIF's setting is not the standard one of its space group: every site listed, P1)")
    lines.append(f"params = [{', '.join(repr(p) for p in table['params'])}]")
    lines.append('ground_state = "minimize"')
    lines.append('single_ion = "renormalized"       # only matters once you add [[anisotropy]]')
    lines.append("")
    for s in sites:
        a = next(x for x in mag if s["name"] == x.label or s["name"].startswith(x.label + "_"))
        guess = spins[a.label]
        lines += ["[[sites]]", f"name = {s['name']!r}", f"position = [{', '.join(f'{x:.6g}' for x in s['position'])}]",
                  f"S = {s['S']!r}" + (f"                          # {a.element}, oxidation {a.oxidation:+g}: S guessed"
                                        if guess is not None else "                          # EDIT: no oxidation state in the CIF"),
                  "direction = [0.0, 0.0, 1.0]", ""]
    for i, (d, c) in enumerate(zip(ds, counts)):
        lines += ["[[couplings]]", f"shell = {i + 1}                             # {d:.4f} A, "
                  f"{c} bonds per cell ({2 * c / n_cell:.3g} neighbours per site)", f'J = "J{i + 1}"', ""]
    lines += ["# [[anisotropy]]                   # e.g. an easy axis along c on every site of an orbit:",
              f"# site = {mag[0].label!r}" + ("" if use_sg is not None else "   (one entry per site in P1)"),
              "# axis = [0.0, 0.0, 1.0]", '# D = "D"                          # and add "D" to params']
    return "\n".join(lines) + "\n", table
