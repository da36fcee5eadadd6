"""``ice``: NIST NCNR ICE scan files (BT7, BT4, SPINS/NG5 after 2014, MACS's TAS-like files).

The layout: ``#Key value`` header lines (``#ICE``, ``#Filename``, ``#Date``, ``#InstrName``, ``#FixedE``,
``#Lattice``, ``#Orient``, ``#MonoSpacing``, ``#AnaSpacing``, ``#ScanDescr``, ...), ``#Columns`` naming
the columns, then whitespace-separated rows, one per point; some columns hold words (``FLIP`` = ``B``,
a collimator ``N/A``), kept as text.

What is read, and from where:

* points: ``H K L`` (the read-back, r.l.u.; ``QX QY QZ`` when there are no H K L columns), ``E`` (meV),
  ``Detector`` (counts: ``#Signal`` names the column), ``Monitor`` (``#Reference``), ``Time`` (s),
  ``Temp`` (K, ``#TemperatureUnits``), a field column (``Field``, ``H-field``, ``MagField``) when present;
  the angles ``A1``...``A6`` (ILL order, as ICE names them);
* normalisation: ``#ScanDescr ... CountType=Monitor ... Counts=N ... Prefac=P`` counts to the monitor
  N * P (``CountType=Time``: to N seconds); without it, the monitor or time column constant over the scan;
* instrument: ``#InstrName``, ``#FixedE Ef 14.7`` (the fixed side and its energy), ``#MonoSpacing``,
  ``#AnaSpacing``; collimation from the ``PreMonoColl``/``PostMonoColl``/``PreAnaColl``/``PostAnaColl``
  columns when they hold numbers (their first point);
* lattice ``#Lattice`` (required), orientation ``#Orient`` (two vectors of the scattering plane);
* provenance: ``#Filename``, ``#Date``, ``#ExptID``, ``#ExptName``, ``#User``, the scan's ``Title`` and
  ``SubID`` from ``#ScanDescr``, ``#Npoints`` (a file with fewer rows is noted as stopped or cut).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from tasai.api import (DataFileError, DataReader, DataReaderSpec, Normalisation, ScanFile, find_column, hookimpl,
                       infer_normalisation, lattice_dict, mixed_table)


class IceReader(DataReader):
    name = "ice"
    summary = "NIST ICE scan files (BT7, BT4, ...): '#Key value' header and '#Columns'"

    def sniff(self, path: Path, head: str) -> bool:
        return head.startswith("#ICE") or (bool(re.search(r"^#Columns\s", head, re.M))
                                           and bool(re.search(r"^#InstrName\s", head, re.M)))

    def read(self, path: Path) -> ScanFile:
        path = Path(path)
        try:
            lines = path.read_text().splitlines()
        except UnicodeDecodeError as exc:
            raise DataFileError(path, f"not text ({exc.reason} at byte {exc.start}); an ICE file is ASCII") from None
        header: dict[str, tuple[str, int]] = {}
        names = None
        names_line = None
        rows = []
        for i, ln in enumerate(lines):
            if ln.startswith("#"):
                key, _, val = ln[1:].partition(" ")
                key = key.rstrip(":")
                if key == "Columns":
                    names = val.split()
                    names_line = i + 1
                elif key:
                    header.setdefault(key, (val.strip(), i + 1))
            elif ln.strip():
                if names is None:
                    raise DataFileError(path, "a data row before '#Columns' (expected the '#Columns' line naming "
                                              "the columns first)", i + 1)
                rows.append((i + 1, ln))
        if names is None:
            raise DataFileError(path, "no '#Columns' line: the header never names the columns", len(lines) or 1)
        if not rows:
            raise DataFileError(path, "no data rows after '#Columns' (an empty or truncated scan)", len(lines))
        data, text, line_no = mixed_table(path, rows, names)
        notes: list[str] = []
        if text:
            notes.append(f"{len(text)} columns hold words and are kept as text: {', '.join(sorted(text)[:8])}"
                         f"{' ...' if len(text) > 8 else ''}")

        def hv(key):
            return header.get(key, ("", None))

        roles: dict[str, str] = {}
        hkl = [find_column(data, c) for c in ("H", "K", "L")]
        if all(hkl):
            roles.update(h=hkl[0], k=hkl[1], l=hkl[2])
            if all(find_column(data, c) for c in ("QX", "QY", "QZ")):
                notes.append("h, k, l from the read-back columns H K L (QX QY QZ hold the commanded point)")
        else:
            q = [find_column(data, c) for c in ("QX", "QY", "QZ")]
            if all(q):
                roles.update(h=q[0], k=q[1], l=q[2])
        for role, cands in (("E", ("E",)), ("time", ("Time",)), ("temperature", ("Temp", "TemperatureControlReading")),
                            ("field", ("Field", "H-field", "MagField", "Hfield"))):
            c = find_column(data, *cands)
            if c is not None:
                roles[role] = c
        sig = hv("Signal")[0].split()
        ref = hv("Reference")[0].split()
        det = find_column(data, sig[-1]) if sig else None
        roles_counts = det or find_column(data, "Detector", "Counts")
        if roles_counts is None:
            raise DataFileError(path, f"no counts column: '#Signal' names {sig[-1] if sig else 'nothing'} and there "
                                      "is no 'Detector' column", names_line)
        roles["counts"] = roles_counts
        mon = find_column(data, ref[-1]) if ref else None
        mon = mon or find_column(data, "Monitor")
        if mon is not None:
            roles["monitor"] = mon

        descr = dict(kv.split("=", 1) for kv in hv("ScanDescr")[0].split(":") if "=" in kv)
        norm = None
        ctype = descr.get("CountType", "")
        try:
            counts_preset = float(descr.get("Counts", "nan"))
            prefac = float(descr.get("Prefac", "1"))
        except ValueError:
            counts_preset, prefac = float("nan"), 1.0
        if ctype.lower() == "monitor" and mon is not None and counts_preset > 0:
            norm = Normalisation("monitor", mon, counts_preset * prefac,
                                 f"#ScanDescr CountType=Monitor, Counts={counts_preset:g} x Prefac={prefac:g}")
        elif ctype.lower() == "time" and "time" in roles and counts_preset > 0:
            norm = Normalisation("time", roles["time"], counts_preset, f"#ScanDescr CountType=Time, Counts={counts_preset:g}")
        if norm is None:
            norm = infer_normalisation(data, [mon] if mon else [], roles.get("time"),
                                       origin="no CountType in #ScanDescr")
            if norm is not None:
                notes.append(f"normalisation {norm.origin}")

        lat_txt, lat_line = hv("Lattice")
        if not lat_txt:
            raise DataFileError(path, "the header has no '#Lattice a b c alpha beta gamma' line (a triple-axis file "
                                      "needs its lattice)", names_line)
        try:
            lattice = lattice_dict([float(x) for x in lat_txt.split()], path, lat_line)
        except ValueError:
            raise DataFileError(path, f"#Lattice {lat_txt!r}: expected six numbers", lat_line) from None
        orientation = None
        o_txt, o_line = hv("Orient")
        if o_txt:
            try:
                o = [float(x) for x in o_txt.split()]
                orientation = {"a_vector": o[:3], "b_vector": o[3:6],
                               "meaning": "two reciprocal-lattice vectors spanning the scattering plane (r.l.u.)"}
            except ValueError:
                notes.append(f"#Orient {o_txt!r} (line {o_line}) is not six numbers; ignored")

        inst: dict = {"name": hv("InstrName")[0] or None}
        fe = hv("FixedE")[0].split()
        if len(fe) >= 2 and fe[0].lower() in ("ef", "ei"):
            inst["fixed"] = fe[0].capitalize()
            try:
                inst["fixed_energy"] = float(fe[1])
            except ValueError:
                inst["fixed_energy"] = None
            inst["fixed_from"] = "#FixedE"
        for key, role in (("MonoSpacing", "mono_d"), ("AnaSpacing", "ana_d")):
            try:
                inst[role] = float(hv(key)[0])
            except ValueError:
                inst[role] = None
        coll = []
        for c in ("PreMonoColl", "PostMonoColl", "PreAnaColl", "PostAnaColl"):
            if c in data:
                coll.append(float(data[c][0]))
            elif c in text:
                coll.append(text[c][0])
        if coll:
            inst["collimation"] = coll
        if "FLIP" in text or "EIflip" in data:
            inst["polarised"] = True
            notes.append("a polarised measurement (flipper columns present): every point is read as one channel; "
                         f"FLIP = {sorted(set(text.get('FLIP', ['?'])))}")

        prov = {"file": str(path), "format": "ice"}
        for key, name in (("Filename", "filename"), ("Date", "date"), ("ExptID", "experiment_id"),
                          ("ExptName", "experiment"), ("User", "user"), ("Comment", "comment")):
            if hv(key)[0]:
                prov[name] = hv(key)[0]
        if descr.get("Title"):
            prov["title"] = descr["Title"]
        if descr.get("SubID"):
            try:
                prov["scan"] = int(descr["SubID"])
            except ValueError:
                pass
        m = re.search(r"(\d+)$", prov.get("filename", ""))
        if "scan" not in prov and m:
            prov["scan"] = int(m.group(1))
        prov["command"] = hv("ScanDescr")[0] or None
        try:
            npts = int(hv("Npoints")[0])
        except ValueError:
            npts = None
        prov["completed"] = npts is None or npts == len(rows)
        if npts is not None and npts != len(rows):
            notes.append(f"#Npoints says {npts}, the file has {len(rows)} rows: the scan was stopped or cut")
        scan_var = (hv("Scan")[0].split() or [None])[-1]
        kind, reason = "tas", None
        miss = [r for r in ("h", "k", "l", "E") if r not in roles]
        if miss:
            kind, reason = "alignment", f"no {', '.join(miss)} column"
        elif descr.get("JType", hv("ScanType")[0]).upper() not in ("VECTOR", "") and scan_var and \
                scan_var.upper() not in ("QX", "QY", "QZ", "E", "H", "K", "L", "EI", "EF", "Q"):
            kind, reason = "alignment", f"a scan of the motor {scan_var!r} (alignment)"
        angles = {a: c for a in ("a1", "a2", "a3", "a4", "a5", "a6") if (c := find_column(data, a)) is not None}
        out = ScanFile(path=str(path), format="ice", columns=names, data=data, roles=roles, lines=line_no, norm=norm,
                       instrument=inst, lattice=lattice, orientation=orientation, provenance=prov, notes=notes,
                       kind=kind, reason=reason, scan_variable=scan_var, angles=angles, text=text)
        return out


@hookimpl
def tasai_data_readers():
    yield DataReaderSpec(name="ice", factory=IceReader, summary=IceReader.summary, extensions=(".bt7", ".bt4", ".ng5"))
