"""``icp``: NIST NCNR ICP files (the older control system of BT2, BT7, BT9, NG5/SPINS; ``.ng5``, ``.bt9``, ...).

The layout: a first line of quoted and plain fields under a second line naming them (``'scan0003.ng5'
'Jan  1 2000 00:00' 'Q' 250000. 1 'NEUT' 87 'RAW'`` under ``Filename Date Scan Mon Prf Base #pts Type``),
a comment line, then value lines each followed by the line naming them (``Collimation Mosaic Xstal
Orientation``, ``Lattice Parameters``, ``E center Delta E EA fixed M-dsp A-dsp ...``, ``Q (hkl scan
center) Delta Q (hkl) Hfield``), the line naming the data columns and one row per point.

What is read, and from where:

* points: ``Q(x) Q(y) Q(z)`` (r.l.u.), ``E`` (meV), ``Counts``, ``min`` (the count time, in minutes:
  converted to seconds), ``T-act`` (K);
* normalisation: ``Mon`` x ``Prf`` with ``Base``: ``NEUT`` counts every point to that monitor (ICP files do
  not record the monitor per point: a constant column ``Mon`` is added, and a note says so), ``TIME``
  to that many seconds;
* instrument: the collimations (4, arcmin) and mosaics (mono, sample, analyser; arcmin) of the
  ``Collimation Mosaic`` line, ``M-dsp``/``A-dsp`` (A), ``EA fixed`` as the fixed final energy (meV), the
  ``Xstal Orientation`` vectors of the scattering plane;
* lattice: the line before ``Lattice Parameters`` (required);
* provenance: the file name, date, scan type and point count of the first line, the comment line.
"""
from __future__ import annotations

import re
import shlex
from pathlib import Path

import numpy as np

from tasai.api import (DataFileError, DataReader, DataReaderSpec, Normalisation, ScanFile, find_column, hookimpl,
                       lattice_dict, numeric_table)

_FIRST = re.compile(r"^\s*'[^']*'\s+'[^']*'\s+'[^']*'")


def _floats(s: str) -> list[float]:
    out = []
    for t in s.split():
        try:
            out.append(float(t))
        except ValueError:
            return []
    return out


class IcpReader(DataReader):
    name = "icp"
    summary = "NIST ICP files (.ng5, .bt9, ...): a quoted first line, labelled header lines, one row per point"

    def sniff(self, path: Path, head: str) -> bool:
        ls = head.splitlines()
        return len(ls) > 1 and bool(_FIRST.match(ls[0])) and "Filename" in ls[1] and "Mon" in ls[1]

    def read(self, path: Path) -> ScanFile:
        path = Path(path)
        try:
            lines = path.read_text().splitlines()
        except UnicodeDecodeError as exc:
            raise DataFileError(path, f"not text ({exc.reason} at byte {exc.start}); an ICP file is ASCII") from None
        if len(lines) < 3:
            raise DataFileError(path, "an ICP file needs its two first lines and a header (a truncated file?)",
                                len(lines) or 1)
        try:
            first = shlex.split(lines[0])
        except ValueError:
            raise DataFileError(path, "the first line's quotes do not pair up", 1) from None
        labels = lines[1].split()
        info = dict(zip(["Filename", "Date", "Scan", "Mon", "Prf", "Base", "#pts", "Type"], first))
        notes: list[str] = []

        def after_label(label: str):
            """The value line just before the line that starts with ``label`` (ICP puts labels under values)."""
            for i, ln in enumerate(lines[2:], start=2):
                if ln.strip().startswith(label):
                    return _floats(lines[i - 1]), i
            return None, None

        # the data: the last label line whose next line is numeric and every later line numeric
        start = None
        for i in range(len(lines) - 1, 1, -1):
            if not _floats(lines[i]) and lines[i].strip():
                start = i
                break
        if start is None or start + 1 >= len(lines):
            raise DataFileError(path, "no line naming the data columns followed by data rows (a truncated file?)",
                                len(lines))
        names = lines[start].split()
        rows = [(k + 1, lines[k]) for k in range(start + 1, len(lines)) if lines[k].strip()]
        if not rows:
            raise DataFileError(path, "no data rows after the column names (an empty or truncated scan)", start + 1)
        data, line_no = numeric_table(path, rows, names)

        lat, lat_i = after_label("Lattice Parameters")
        if lat is None:
            raise DataFileError(path, "the header has no lattice (expected a line of a b c alpha beta gamma above "
                                      "'Lattice Parameters in real space')", start + 1)
        lattice = lattice_dict(lat[:6], path, lat_i)
        inst: dict = {"name": Path(info.get("Filename", path.name)).suffix.lstrip(".").upper() or None}
        cm, cm_i = after_label("Collimation")
        orientation = None
        if cm and len(cm) >= 7:
            inst["collimation"] = cm[:4]
            inst["mosaic"] = {"mono": cm[4], "sample": cm[5], "ana": cm[6]}
            if len(cm) >= 14:          # h1 k1 l1, the angle between the two, h2 k2 l2
                orientation = {"a_vector": cm[7:10], "b_vector": cm[11:14],
                               "meaning": "two reciprocal-lattice vectors spanning the scattering plane (r.l.u.)"}
        en, en_i = after_label("E center")
        if en and len(en) >= 5:
            inst["mono_d"], inst["ana_d"] = en[3], en[4]
            if en[2] > 0:
                inst["fixed"], inst["fixed_energy"], inst["fixed_from"] = "Ef", en[2], "'EA fixed' (analyser energy)"
            else:
                inst["fixed"], inst["fixed_energy"] = None, None
                notes.append("'EA fixed' is 0: the fixed energy is not recorded")
        qc, qc_i = after_label("Q (hkl")

        roles: dict[str, str] = {}
        for role, cands in (("h", ("Q(x)", "QX")), ("k", ("Q(y)", "QY")), ("l", ("Q(z)", "QZ")), ("E", ("E",)),
                            ("counts", ("Counts", "Cnts")), ("time", ("min",)), ("temperature", ("T-act", "TEMP"))):
            c = find_column(names, *cands)
            if c is not None:
                roles[role] = c
        if "counts" not in roles:
            raise DataFileError(path, f"no 'Counts' column among {' '.join(names)}", start + 1)
        try:
            mon, prf = float(info.get("Mon", "nan")), float(info.get("Prf", "1"))
        except ValueError:
            mon, prf = float("nan"), 1.0
        base = info.get("Base", "").upper()
        norm = None
        if base == "NEUT" and mon > 0:
            preset = mon * prf
            data["Mon"] = np.full(len(rows), preset)
            names = names + ["Mon"]
            roles["monitor"] = "Mon"
            norm = Normalisation("monitor", "Mon", preset, f"first line: Mon {mon:g} x Prf {prf:g}, Base NEUT")
            notes.append(f"every point counted to the monitor preset {preset:g} (ICP records no per-point monitor; "
                         "column 'Mon' added)")
        elif base == "TIME" and mon > 0 and "time" in roles:
            norm = Normalisation("time", roles["time"], mon * prf, f"first line: Mon {mon:g} x Prf {prf:g}, Base TIME")
        else:
            notes.append(f"Base {base or '(none)'}: the normalisation is not known (use --norm)")

        prov = {"file": str(path), "format": "icp", "filename": info.get("Filename"), "date": info.get("Date"),
                "scan_type": info.get("Scan"), "title": lines[2].strip()}
        m = re.search(r"(\d+)", Path(info.get("Filename", "")).stem)
        if m:
            prov["scan"] = int(m.group(1))
        if qc and len(qc) >= 7:
            prov["q_center"], prov["q_step"], prov["hfield"] = qc[:3], qc[3:6], qc[6]
        try:
            npts = int(info.get("#pts", ""))
        except ValueError:
            npts = None
        prov["completed"] = npts is None or npts == len(rows)
        if npts is not None and npts != len(rows):
            notes.append(f"the first line says {npts} points, the file has {len(rows)}: the scan was stopped or cut")
        kind, reason = "tas", None
        miss = [r for r in ("h", "k", "l", "E") if r not in roles]
        if miss:
            kind, reason = "alignment", f"a scan of type {info.get('Scan')!r} with no {', '.join(miss)} column"
        return ScanFile(path=str(path), format="icp", columns=names, data=data, roles=roles, lines=line_no, norm=norm,
                        instrument=inst, lattice=lattice, orientation=orientation, provenance=prov, notes=notes,
                        kind=kind, reason=reason, scan_variable=info.get("Scan"))


@hookimpl
def tasai_data_readers():
    yield DataReaderSpec(name="icp", factory=IcpReader, summary=IcpReader.summary,
                         extensions=(".ng5", ".bt2", ".bt7", ".bt9", ".ng1"))
