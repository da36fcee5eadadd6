"""``nicos``: NICOS ASCII scan files (MLZ's PUMA, PANDA, ... and any NICOS with the ``AsciiScanfileSink``).

The layout: ``### NICOS data file``, ``#  key : value`` header lines grouped under ``### ...`` titles
(``info``, ``number``, ``Sample_lattice``, ``tas_scanmode``, ...), ``### Scan data``, a ``#`` line naming
the columns and a ``#`` line with their units, both tab-separated with ``;`` between the moved devices
and the detector channels, then one row per point and ``### End of NICOS data file``.

What is read, and from where:

* points: ``h k l E`` (the ``tas`` device's columns, r.l.u. and meV), the counts (the detector channel
  of unit ``cts`` that is not a monitor: ``ctr1``, ``det1``, ...), the monitor (``mon``, ``mon1``...),
  the time (``t``, ``timer``, unit ``s``), a temperature (``Ts``, ``T``, ``T_sample``...) and a field
  (``B``, ``field``...) column when scanned or recorded; the angles ``mth mtt sth stt ath att``;
* normalisation: the preset of the command in ``info`` (``t=0.5`` counts by time, ``mon=800`` or
  ``mon1=...`` to the monitor), else the monitor or time column constant over the scan;
* instrument: ``tas_instrument``, ``tas_scanmode`` (CKF: fixed kf, CKI: fixed ki) with
  ``tas_scanconstant`` (1/A) as the fixed energy, ``mono_dvalue``/``ana_dvalue`` (A), ``tas_collimation``
  (arcmin), ``mono_mosaic``/``ana_mosaic``/``Sample_mosaic`` (converted to arcmin),
  ``tas_scatteringsense`` (mono, sample, analyser);
* lattice ``Sample_lattice`` and ``Sample_angles`` (required), orientation ``Sample_orient1``,
  ``Sample_orient2``, ``Sample_psi0``;
* provenance: ``number`` (scan), ``filename``, ``info`` (the command), the creation date, ``Exp_proposal``,
  ``Exp_title``, ``Exp_users``, and whether the file ends with ``### End of NICOS data file``.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np

from tasai.api import (DataFileError, DataReader, DataReaderSpec, Normalisation, ScanFile, energy_from_k, find_column,
                       hookimpl, infer_normalisation, lattice_dict, mixed_table)

NICOS_ANGLES = {"a1": "mth", "a2": "mtt", "a3": "sth", "a4": "stt", "a5": "ath", "a6": "att"}
TEMPERATURE = ("Ts", "T_sample", "Tsample", "T", "Tc", "temperature", "sT")
FIELD = ("B", "field", "B_field", "Bz", "magfield")


def _numbers(text: str) -> list[float]:
    return [float(x) for x in re.findall(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?", text)]


class NicosReader(DataReader):
    name = "nicos"
    summary = "NICOS ASCII scan files (### NICOS data file; tab-separated, ';' between devices and detectors)"

    def sniff(self, path: Path, head: str) -> bool:
        return head.startswith("### NICOS data file")

    def read(self, path: Path) -> ScanFile:
        path = Path(path)
        try:
            lines = path.read_text().splitlines()
        except UnicodeDecodeError as exc:
            raise DataFileError(path, f"not text ({exc.reason} at byte {exc.start}); a NICOS scan file is text") from None
        header: dict[str, tuple[str, int]] = {}
        scan_at = None
        for i, ln in enumerate(lines):
            if ln.startswith("### Scan data"):
                scan_at = i
                break
            if ln.startswith("#") and not ln.startswith("###") and ":" in ln:
                k, _, v = ln[1:].partition(":")
                header.setdefault(k.strip(), (v.strip(), i + 1))
        if scan_at is None:
            raise DataFileError(path, "no '### Scan data' line: the header never reaches the data (a truncated "
                                      "file?)", len(lines) or 1)
        if scan_at + 2 >= len(lines) or not lines[scan_at + 1].startswith("#"):
            raise DataFileError(path, "'### Scan data' must be followed by a '#' line naming the columns and one "
                                      "with their units", scan_at + 1)
        raw_names = [c.strip() for c in lines[scan_at + 1][1:].split("\t")]
        raw_units = [c.strip() for c in lines[scan_at + 2][1:].split("\t")]
        names_line = scan_at + 2
        keep = [j for j, c in enumerate(raw_names) if c != ";"]
        names = [raw_names[j] for j in keep]
        units = {raw_names[j]: (raw_units[j] if j < len(raw_units) else "") for j in keep}
        rows, ended = [], False
        for k in range(scan_at + 3, len(lines)):
            ln = lines[k]
            if ln.startswith("### End of NICOS data file"):
                ended = True
                break
            if not ln.strip() or ln.startswith("#"):
                continue
            cells = [c for j, c in enumerate(ln.split("\t")) if j in set(keep)] if "\t" in ln else None
            if cells is None:
                raise DataFileError(path, "a data row without tabs (NICOS separates its columns with tabs)", k + 1)
            rows.append((k + 1, "\t".join(cells)))
        if not rows:
            raise DataFileError(path, "no data rows after the column names (an empty or truncated scan)", names_line)
        data, text, line_no = mixed_table(path, rows, names, sep="\t")
        notes: list[str] = []

        def hv(key):
            return header.get(key, ("", None))

        after = set(raw_names[raw_names.index(";") + 1:]) if ";" in raw_names else set()
        roles: dict[str, str] = {}
        for r in ("h", "k", "l", "E"):
            c = find_column(data, r)
            if c is not None:
                roles[r] = c
        mons = [c for c in names if c in data and re.match(r"^mon\d*$", c, re.I)]
        dets = [c for c in names if c in data and c in after and units.get(c) == "cts" and c not in mons]
        dets = dets or [c for c in names if c in data and re.match(r"^(ctr|det|cnts)\d*$", c, re.I)]
        if not dets:
            raise DataFileError(path, f"no detector column (a channel of unit 'cts' after ';' that is not a monitor) "
                                      f"among {' '.join(names)}", names_line)
        roles["counts"] = dets[0]
        if len(dets) > 1:
            notes.append(f"several detector channels ({', '.join(dets)}): counts from {dets[0]!r}")
        if mons:
            roles["monitor"] = mons[0]
        tcol = next((c for c in names if c in data and c.lower() in ("t", "timer", "time") and units.get(c) in ("s", "")), None)
        if tcol:
            roles["time"] = tcol
        # NICOS device names are case-sensitive: "t" is the timer, "T" a temperature
        c = next((n for n in TEMPERATURE if n in data), None)
        if c is not None:
            roles["temperature"] = c
        c = next((n for n in FIELD if n in data), None)
        if c is not None:
            roles["field"] = c

        info = hv("info")[0]
        norm = None
        m = re.search(r"\b(t|mon\d*)\s*=\s*([-+0-9.eE]+)", info)
        if m:
            key, val = m.group(1), float(m.group(2))
            if key == "t" and tcol:
                norm = Normalisation("time", tcol, val, f"command (info): {m.group(0)}")
            else:
                col = find_column(data, key) or (mons[0] if mons else None)
                if col:
                    norm = Normalisation("monitor", col, val, f"command (info): {m.group(0)}")
                    roles["monitor"] = col
        if norm is None:
            norm = infer_normalisation(data, mons, tcol, origin="no preset in the command")
            if norm is not None:
                notes.append(f"normalisation {norm.origin}")

        lat_txt, lat_line = hv("Sample_lattice")
        ang_txt, _ = hv("Sample_angles")
        if not lat_txt:
            raise DataFileError(path, "the header has no 'Sample_lattice : (a, b, c) A' line (a triple-axis file needs "
                                      "its lattice)", scan_at + 1)
        abc, angs = _numbers(lat_txt), _numbers(ang_txt) or [90.0, 90.0, 90.0]
        lattice = lattice_dict(abc[:3] + angs[:3], path, lat_line)
        orientation = {}
        for key, name in (("Sample_orient1", "a_vector"), ("Sample_orient2", "b_vector")):
            if hv(key)[0]:
                orientation[name] = _numbers(hv(key)[0])[:3]
        if hv("Sample_psi0")[0]:
            orientation["psi0_deg"] = (_numbers(hv("Sample_psi0")[0]) or [None])[0]

        inst: dict = {"name": hv("tas_instrument")[0] or None}
        mode = hv("tas_scanmode")[0].upper()
        kc = (_numbers(hv("tas_scanconstant")[0]) or [None])[0]
        if mode in ("CKF", "CKI") and kc:
            inst["fixed"] = "Ef" if mode == "CKF" else "Ei"
            inst["fixed_k"] = kc
            inst["fixed_energy"] = round(energy_from_k(kc), 6)
            inst["fixed_from"] = f"tas_scanmode = {mode}, tas_scanconstant = {kc:g} 1/A"
        elif mode:
            notes.append(f"tas_scanmode = {mode}: not a constant-ki/kf mode; the fixed energy is not recorded")
        for key, role in (("mono_dvalue", "mono_d"), ("ana_dvalue", "ana_d")):
            v = _numbers(hv(key)[0])
            inst[role] = v[0] if v else None
        if hv("tas_collimation")[0]:
            inst["collimation"] = _numbers(hv("tas_collimation")[0])
        mos = {}
        for key, role in (("mono_mosaic", "mono"), ("Sample_mosaic", "sample"), ("ana_mosaic", "ana")):
            txt = hv(key)[0]
            v = _numbers(txt)
            if v:
                mos[role] = v[0] * 60.0 if txt.rstrip().endswith("deg") else v[0]
        inst["mosaic"] = mos or None
        if hv("tas_scatteringsense")[0]:
            try:
                inst["senses"] = [int(x) for x in ast.literal_eval(hv("tas_scatteringsense")[0])]
            except (ValueError, SyntaxError, TypeError):
                inst["senses"] = _numbers(hv("tas_scatteringsense")[0])

        prov = {"file": str(path), "format": "nicos"}
        try:
            prov["scan"] = int(hv("number")[0])
        except ValueError:
            pass
        for key, name in (("filename", "filename"), ("info", "command"), ("Exp_proposal", "proposal"),
                          ("Exp_title", "title"), ("Exp_users", "users"), ("Sample_samplename", "samplename")):
            if hv(key)[0]:
                prov[name] = hv(key)[0]
        m = re.match(r"### NICOS data file, created at (.*)$", lines[0])
        if m:
            prov["date"] = m.group(1).strip()
        prov["completed"] = ended
        if not ended:
            notes.append("no '### End of NICOS data file' line: the scan may have been cut off or is still running")
        moved = [c for c in raw_names[:raw_names.index(";")]] if ";" in raw_names else []
        kind, reason = "tas", None
        miss = [r for r in ("h", "k", "l", "E") if r not in roles]
        if miss:
            kind = "alignment"
            reason = f"a scan of {'/'.join(moved) or 'a device'} with no {', '.join(miss)} column"
        scan_var = moved[0] if moved else None
        angles = {a: c for a, n in NICOS_ANGLES.items() if (c := find_column(data, n)) is not None}
        return ScanFile(path=str(path), format="nicos", columns=names, data=data, roles=roles, lines=line_no, norm=norm,
                        instrument=inst, lattice=lattice, orientation=orientation or None, provenance=prov,
                        notes=notes, kind=kind, reason=reason, scan_variable=scan_var, angles=angles, text=text)


@hookimpl
def tasai_data_readers():
    yield DataReaderSpec(name="nicos", factory=NicosReader, summary=NicosReader.summary, extensions=(".dat",))
