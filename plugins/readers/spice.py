"""``spice``: HFIR SPICE scan files (``HB3_exp0813_scan0050.dat``: HB-1, HB-1A, HB-3, CG-4C...).

A SPICE file is a ``# key = value`` header, ``# col_headers =`` followed by one ``#`` line naming the
columns, whitespace-separated rows (one per point), and a ``#`` trailer (``Sum of Counts``, ``Center of
Mass``, ``... scan completed.`` or ``scan stopped!!``).

What is read, and from where:

* points: ``h``, ``k``, ``l``, ``e`` (r.l.u., meV), ``detector`` (counts), ``time`` (s), the preset's
  monitor channel (``mcu`` or ``monitor``), the sample temperature (the first of ``tsample``, ``sample``,
  ``vti``, ``coldtip`` that reads above 0 K on every point, else ``temp``, which on HFIR's sample
  environment is often the set point), the field (``magfield``, ``field``, ``hfield``) when recorded;
* normalisation: ``preset_type = normal`` with ``preset_channel`` and ``preset_value``; a ``countfile``
  preset names neither, and the monitor (``mcu``, then ``monitor``) or ``time`` column that is constant
  over the scan is taken as the preset (a note says so);
* instrument: the name from the file name (``HB3_exp...``), ``monochromator``/``analyzer`` crystal and
  their d-spacing from the crystal name (PG002 = 3.355 A), ``collimation`` (arcmin, ``48-40-40-120``),
  ``sense`` (``-+-``: monochromator, sample, analyser), ``samplemosaic`` (arcmin); the fixed energy from
  the command (``ef 14.7`` / ``ei 14.7``) else from the ``ef``/``ei`` column that is constant while the
  other varies (both constant: an elastic scan, the fixed side is not recorded);
* lattice: ``latticeconstants`` (required: a TAS file without its lattice is refused); UB: ``ubmatrix``
  (row-major, SPICE's convention: UB (h, k, l) = Q / 2 pi in the sample frame, 1/A), with ``mode``,
  ``plane_normal`` and ``ubconf`` as the orientation;
* provenance: ``scan``, ``date``, ``time``, ``command``, ``scan_title``, ``experiment``,
  ``experiment_number``, ``proposal``, ``samplename``, ``def_x``, and whether the scan completed.

A scan of a motor (``def_x`` not one of h, k, l, e, q, ei, ef: ``s1``, ``a1``, a slit), or one without
h, k, l, e columns, is read as kind "alignment": ``tasai data`` shows it, fitting skips it.  The angles
m1, m2, s1, s2, a1, a2 are kept as tasai's a1 ... a6 (monochromator, sample, analyser).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from tasai.api import (DataFileError, DataReader, DataReaderSpec, Normalisation, ScanFile, constant, crystal_d, find_column,
                       hookimpl, infer_normalisation, lattice_dict, numeric_table)

_KV = re.compile(r"^#\s*([A-Za-z_][A-Za-z0-9_]*)\s*=\s?(.*)$")
TEMPERATURE_COLUMNS = ("tsample", "sample", "vti", "coldtip")
FIELD_COLUMNS = ("magfield", "field", "hfield", "b_field")
#: scan variables of a reciprocal-space (or energy) scan; anything else (s1, a1, sgl, slits) is alignment
Q_SCAN_VARIABLES = ("h", "k", "l", "e", "q", "ei", "ef", "qh", "qk", "ql", "en")
#: SPICE's spectrometer angles in tasai's a1..a6 order (m1, m2 monochromator; s1, s2 sample; a1, a2 analyser)
SPICE_ANGLES = {"a1": "m1", "a2": "m2", "a3": "s1", "a4": "s2", "a5": "a1", "a6": "a2"}


class SpiceReader(DataReader):
    name = "spice"
    summary = "HFIR SPICE scan files (.dat): '# key = value' header, '# col_headers', one row per point"

    def sniff(self, path: Path, head: str) -> bool:
        return bool(re.search(r"^#\s*col_headers\s*=", head, re.M)) or (
            bool(re.search(r"^#\s*scan\s*=\s*\d+\s*$", head, re.M)) and bool(re.search(r"^#\s*def_x\s*=", head, re.M)))

    def read(self, path: Path) -> ScanFile:
        path = Path(path)
        try:
            text = path.read_text()
        except UnicodeDecodeError as exc:
            raise DataFileError(path, f"not UTF-8 text ({exc.reason} at byte {exc.start}); a SPICE file is text") from None
        lines = text.splitlines()
        header: dict[str, str] = {}
        where: dict[str, int] = {}
        names: list[str] | None = None
        names_line = None
        rows: list[tuple[int, str]] = []
        trailer: list[tuple[int, str]] = []
        i = 0
        while i < len(lines):
            ln = lines[i]
            no = i + 1
            if ln.startswith("#"):
                m = _KV.match(ln)
                if names is None and m and m.group(1) == "col_headers":
                    if i + 1 >= len(lines) or not lines[i + 1].startswith("#"):
                        raise DataFileError(path, "'# col_headers =' must be followed by a '#' line naming the "
                                                  "columns", no)
                    names = lines[i + 1][1:].split()
                    names_line = no + 1
                    i += 2
                    continue
                if names is None:
                    if m:
                        header[m.group(1)] = m.group(2).strip()
                        where[m.group(1)] = no
                else:
                    trailer.append((no, ln[1:].strip()))
            elif ln.strip():
                if names is None:
                    raise DataFileError(path, "a data row before '# col_headers =' (expected the '# key = value' "
                                              "header first)", no)
                rows.append((no, ln))
            i += 1
        if names is None:
            raise DataFileError(path, "no '# col_headers =' line: the header never names the columns",
                                len(lines) or 1)
        if not names:
            raise DataFileError(path, "the column-name line after '# col_headers =' is empty", names_line)
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise DataFileError(path, f"columns named twice: {dup}", names_line)
        if not rows:
            raise DataFileError(path, "no data rows after the column names (an empty or truncated scan)",
                                len(lines))
        data, line_no = numeric_table(path, rows, names)
        notes: list[str] = []

        roles: dict[str, str] = {}
        for role, cands in (("h", ("h",)), ("k", ("k",)), ("l", ("l",)), ("E", ("e",)), ("counts", ("detector",)),
                            ("time", ("time",))):
            c = find_column(names, *cands)
            if c is not None:
                roles[role] = c
        if "counts" not in roles:
            raise DataFileError(path, f"no 'detector' column among the col_headers ({' '.join(names[:8])} ...): "
                                      "SPICE keeps the counts there", names_line)

        # normalisation
        ptype = header.get("preset_type", "").strip().lower()
        chan = header.get("preset_channel", "").strip()
        norm = None
        if chan:
            col = find_column(names, chan)
            if col is None:
                raise DataFileError(path, f"preset_channel = {chan!r} but there is no such column", where["preset_channel"])
            try:
                pval = float(header.get("preset_value", ""))
            except ValueError:
                raise DataFileError(path, f"preset_value = {header.get('preset_value')!r}: expected a number",
                                    where.get("preset_value", where["preset_channel"])) from None
            if not pval > 0:
                raise DataFileError(path, f"preset_value = {pval:g}: expected > 0", where.get("preset_value"))
            if col.lower() == "time":
                norm = Normalisation("time", col, pval, f"header: preset_channel = {chan}, preset_value = {pval:g}")
            elif col.lower() == "detector":
                notes.append(f"preset on the detector ({pval:g} counts): normalised by the monitor instead")
            else:
                norm = Normalisation("monitor", col, pval, f"header: preset_channel = {chan}, preset_value = {pval:g}")
        if norm is None:
            norm = infer_normalisation(data, [c for c in ("mcu", "monitor") if c in data],
                                       "time" if "time" in data else None,
                                       origin=f"preset_type = {ptype or '(none)'} names no channel")
            if norm is not None:
                notes.append(f"normalisation {norm.origin}")
        if norm is not None:
            if norm.mode == "monitor":
                roles["monitor"] = norm.channel
        if "monitor" not in roles and find_column(names, "monitor"):
            roles["monitor"] = find_column(names, "monitor")

        for c in TEMPERATURE_COLUMNS:
            col = find_column(names, c)
            if col is not None and np.all(data[col] > 0):
                roles["temperature"] = col
                break
        else:
            col = find_column(names, "temp")
            if col is not None:
                roles["temperature"] = col
                notes.append("temperature from 'temp' (no sample sensor column reads above 0 K; 'temp' may be "
                             "the set point)")
        col = find_column(names, *FIELD_COLUMNS)
        if col is not None:
            roles["field"] = col

        # lattice, UB, orientation
        if "latticeconstants" not in header:
            raise DataFileError(path, "the header has no '# latticeconstants = a,b,c,alpha,beta,gamma' line "
                                      "(a triple-axis file needs its lattice)", names_line - 1)
        lat_line = where["latticeconstants"]
        try:
            vals = [float(x) for x in header["latticeconstants"].split(",")]
        except ValueError:
            raise DataFileError(path, f"latticeconstants = {header['latticeconstants']!r}: expected six numbers "
                                      "a,b,c,alpha,beta,gamma", lat_line) from None
        lattice = lattice_dict(vals, path, lat_line)
        ub = None
        if header.get("ubmatrix"):
            try:
                u = [float(x) for x in header["ubmatrix"].split(",")]
            except ValueError:
                u = []
            if len(u) != 9:
                raise DataFileError(path, f"ubmatrix = {header['ubmatrix']!r}: expected nine numbers (row-major 3x3)",
                                    where["ubmatrix"])
            ub = np.array(u).reshape(3, 3).tolist()
        orientation = {k: header[k] for k in ("mode", "ubconf") if header.get(k)}
        if header.get("plane_normal"):
            try:
                orientation["plane_normal"] = [float(x) for x in header["plane_normal"].split(",")]
            except ValueError:
                orientation["plane_normal"] = header["plane_normal"]

        # instrument
        inst: dict = {}
        m = re.match(r"^([A-Z]{2}\d+[A-Z]?)_exp", path.name, re.I)
        inst["name"] = m.group(1).upper() if m else None
        for key, role in (("monochromator", "mono"), ("analyzer", "ana")):
            if header.get(key):
                inst[role] = header[key]
                d = crystal_d(header[key])
                inst[f"{role}_d"] = d
                if d is None:
                    notes.append(f"{key} = {header[key]!r}: d-spacing of this crystal not known to tasai")
        fixed, efix, fsrc = _fixed_energy(header.get("command", ""), data, names)
        inst["fixed"], inst["fixed_energy"] = fixed, efix
        if fsrc:
            inst["fixed_from"] = fsrc
        if header.get("collimation"):
            try:
                inst["collimation"] = [float(x) for x in re.split(r"[-,\s]+", header["collimation"].strip()) if x]
            except ValueError:
                inst["collimation"] = header["collimation"]
        mos = {}
        if header.get("samplemosaic"):
            try:
                mos["sample"] = float(header["samplemosaic"])
            except ValueError:
                pass
        inst["mosaic"] = mos or None
        sense = header.get("sense", "").strip()
        if sense and set(sense) <= {"+", "-"}:
            inst["senses"] = [1 if s == "+" else -1 for s in sense]

        prov = {"file": str(path), "format": "spice"}
        for k in ("scan", "date", "time", "command", "scan_title", "experiment", "experiment_number", "proposal",
                  "samplename", "users", "local_contact", "def_x", "def_y"):
            if k in header:
                prov[k] = header[k]
        try:
            prov["scan"] = int(prov["scan"])
        except (KeyError, ValueError):
            pass
        end = [t for _, t in trailer if "scan completed" in t or "scan stopped" in t]
        prov["completed"] = bool(end) and "completed" in end[-1]
        if end and not prov["completed"]:
            notes.append(f"the scan was stopped after {len(rows)} points ({end[-1]!r})")
        elif not end:
            notes.append("no 'scan completed' line at the end: the scan may have been cut off or is still running")

        kind, reason = "tas", None
        missing = [r for r in ("h", "k", "l", "E") if r not in roles]
        scan_var = header.get("def_x") or None
        if missing:
            kind = "alignment"
            reason = (f"a scan of {scan_var!r} with no {', '.join('e' if r == 'E' else r for r in missing)} "
                      f"column{'s' if len(missing) > 1 else ''} (alignment)")
        elif scan_var and scan_var.lower() not in Q_SCAN_VARIABLES:
            kind = "alignment"
            reason = f"a scan of the motor {scan_var!r} (alignment: def_x = {scan_var})"
        angles = {t: c for t, s in SPICE_ANGLES.items() if (c := find_column(names, s)) is not None}
        return ScanFile(path=str(path), format="spice", columns=names, data=data, roles=roles, lines=line_no,
                        norm=norm, instrument=inst, lattice=lattice, ub=ub,
                        ub_convention="SPICE: UB (h,k,l) = Q/2pi in the sample frame, 1/A, row-major" if ub else None,
                        orientation=orientation or None, provenance=prov, notes=notes, kind=kind, reason=reason,
                        scan_variable=scan_var, angles=angles)


def _fixed_energy(command: str, data: dict, names: list[str]):
    m = re.search(r"\b(ef|ei)\s+([-+0-9.eE]+)", command)
    if m:
        try:
            return m.group(1).capitalize(), float(m.group(2)), "command"
        except ValueError:
            pass
    ef, ei = find_column(names, "ef"), find_column(names, "ei")
    cef = constant(data[ef], 1e-4) if ef else False
    cei = constant(data[ei], 1e-4) if ei else False
    if ef and cef and not (ei and cei):
        return "Ef", float(np.median(data[ef])), "column 'ef' is constant"
    if ei and cei and not (ef and cef):
        return "Ei", float(np.median(data[ei])), "column 'ei' is constant"
    if ef and ei and cef and cei:
        return None, float(np.median(data[ef])), "elastic: 'ei' and 'ef' both constant, the fixed side is not recorded"
    return None, None, None


@hookimpl
def tasai_data_readers():
    yield DataReaderSpec(name="spice", factory=SpiceReader, summary=SpiceReader.summary, extensions=(".dat",))
