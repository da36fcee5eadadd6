"""``ill``: ILL TAS ASCII files (IN8, IN20, ThALES, ... and instruments that write the same layout, like FLEX).

The layout: a block of ``RRRR``/``AAAA``/``VVVV`` lines, then ``KEY_: ...`` header lines (``INSTR:``,
``FILE_:``, ``DATE_:``, ``TITLE:``, ``COMND:``, ``POSQE:``, ``STEPS:``, ``PARAM:``, ``VARIA:``,
``ZEROS:``), then ``DATA_:``, one line naming the columns and one row per point.  ``PARAM``, ``VARIA``,
``ZEROS``, ``POSQE`` and ``STEPS`` lines hold ``NAME= value,`` pairs.

What is read, and from where:

* points: ``QH QK QL EN`` (r.l.u., meV; ``POSQE: UN=THz`` is converted to meV), ``CNTS`` (counts),
  ``M1`` (monitor), ``TIME`` (s), ``TT`` (sample temperature; ``TRT`` when there is no ``TT``), ``MAG``
  (field) when present; the angles ``A1``...``A6``;
* normalisation: the preset of the command (``COMND: ... MN 10000000`` counts to the monitor M1, ``TI 60``
  to the time), else ``PARAM: MN=``/``TI=``, else the M1 or TIME column that is constant over the scan;
* instrument: ``INSTR``, ``DM``/``DA`` (mono/analyser d, A), ``FX`` (1: fixed ki, 2: fixed kf) with ``KFIX``
  (1/A) as the fixed energy, ``SM SS SA`` (senses), ``ALF1-4``/``BET1-4`` (horizontal and vertical
  collimation, arcmin), ``ETAM ETAA ETAS`` (mosaics, arcmin);
* lattice ``AS BS CS AA BB CC`` (required), orientation ``AX AY AZ`` and ``BX BY BZ`` (the scattering plane);
* provenance: ``FILE_`` (scan number), ``DATE_``, ``TITLE``, ``USER_``, ``LOCAL``, ``EXPNO``, ``COMND``,
  and whether the file ends with ``Finished at``.

A header value the instrument could not print (``MN=**********``) is skipped with a note.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from tasai.api import (DataFileError, DataReader, DataReaderSpec, Normalisation, ScanFile, energy_from_k, find_column,
                       hookimpl, infer_normalisation, lattice_dict, numeric_table)

_KEY = re.compile(r"^([A-Z][A-Z0-9_]{3}[A-Z_0-9]):(.*)$")
_PAIR = re.compile(r"([A-Za-z][A-Za-z0-9_]*)\s*=\s*([^,=]*?)\s*(?:,|$)")
PAIRED = ("PARAM", "VARIA", "ZEROS", "POSQE", "STEPS")
THZ_TO_MEV = 4.135667


class IllReader(DataReader):
    name = "ill"
    summary = "ILL TAS ASCII files (PARAM:/VARIA:/POSQE:/DATA_: blocks; also FLEX and other non-ILL instruments)"

    def sniff(self, path: Path, head: str) -> bool:
        if head.startswith("RRRRRRRR"):
            return True
        keys = set(re.findall(r"^(PARAM|VARIA|POSQE|STEPS|COMND|INSTR|DATA_):", head, re.M))
        return len(keys) >= 3

    def read(self, path: Path) -> ScanFile:
        path = Path(path)
        try:
            lines = path.read_text().splitlines()
        except UnicodeDecodeError as exc:
            raise DataFileError(path, f"not text ({exc.reason} at byte {exc.start}); an ILL file is ASCII") from None
        header: dict[str, list[tuple[int, str]]] = {}
        pairs: dict[str, tuple[str, int]] = {}
        notes: list[str] = []
        data_at = None
        for i, ln in enumerate(lines):
            m = _KEY.match(ln)
            if not m:
                continue
            key, rest = m.group(1), m.group(2)
            if key == "DATA_":
                data_at = i
                break
            header.setdefault(key, []).append((i + 1, rest.strip()))
            if key in PAIRED:
                for name, val in _PAIR.findall(rest):
                    pairs.setdefault(f"{key}.{name}", (val.strip(), i + 1))
        if data_at is None:
            raise DataFileError(path, "no 'DATA_:' line: the header never reaches the data (a truncated file?)",
                                len(lines) or 1)
        j = data_at + 1
        while j < len(lines) and not lines[j].strip():
            j += 1
        if j >= len(lines):
            raise DataFileError(path, "'DATA_:' is not followed by a line naming the columns (a truncated file?)",
                                data_at + 1)
        names = lines[j].split()
        names_line = j + 1
        rows = []
        end_line = None
        for k in range(j + 1, len(lines)):
            ln = lines[k]
            if not ln.strip():
                continue
            if re.match(r"^\s*[-+]?\d", ln):
                rows.append((k + 1, ln))
            else:
                end_line = (k + 1, ln.strip())
                break
        if not rows:
            raise DataFileError(path, "no data rows after the column names (an empty or truncated scan)", names_line)
        data, line_no = numeric_table(path, rows, names)

        def num(key: str, default=None):
            v = pairs.get(key)
            if v is None:
                return default
            try:
                return float(v[0])
            except ValueError:
                return default

        for key, (val, at) in pairs.items():
            if key.split(".")[0] in ("PARAM", "VARIA", "ZEROS") and val:
                try:
                    float(val)
                except ValueError:
                    notes.append(f"{key.replace('.', ': ')}={val} (line {at}) is not a number; ignored")

        # lattice
        lat_keys = ("PARAM.AS", "PARAM.BS", "PARAM.CS", "PARAM.AA", "PARAM.BB", "PARAM.CC")
        missing = [k.split(".")[1] for k in lat_keys if k not in pairs]
        if missing:
            raise DataFileError(path, f"the header has no lattice: PARAM {', '.join(missing)} missing (expected "
                                      "'PARAM: AS=..., BS=..., CS=...' and 'PARAM: AA=..., BB=..., CC=...')",
                                data_at + 1)
        lat_vals = [num(k) for k in lat_keys]
        if any(v is None for v in lat_vals):
            raise DataFileError(path, f"lattice PARAM AS BS CS AA BB CC: {lat_vals}: expected six numbers",
                                pairs["PARAM.AS"][1])
        lattice = lattice_dict(lat_vals, path, pairs["PARAM.AS"][1])
        orientation = None
        if all(f"PARAM.{c}" in pairs for c in ("AX", "AY", "AZ", "BX", "BY", "BZ")):
            orientation = {"a_vector": [num(f"PARAM.A{c}") for c in "XYZ"],
                           "b_vector": [num(f"PARAM.B{c}") for c in "XYZ"],
                           "meaning": "two reciprocal-lattice vectors spanning the scattering plane (r.l.u.)"}

        # units of the energy column
        unit = (pairs.get("POSQE.UN", ("meV", 0))[0] or "meV").strip()
        roles: dict[str, str] = {}
        for role, cands in (("h", ("QH",)), ("k", ("QK",)), ("l", ("QL",)), ("E", ("EN",)), ("counts", ("CNTS",)),
                            ("monitor", ("M1",)), ("time", ("TIME",)), ("temperature", ("TT", "TRT")),
                            ("field", ("MAG",))):
            c = find_column(names, *cands)
            if c is not None:
                roles[role] = c
        if "counts" not in roles:
            raise DataFileError(path, f"no 'CNTS' column among {' '.join(names)}: ILL files keep the counts there",
                                names_line)
        if "E" in roles and unit.lower() == "thz":
            data[roles["E"]] = data[roles["E"]] * THZ_TO_MEV
            notes.append(f"EN in THz (POSQE UN=THz) converted to meV (x {THZ_TO_MEV})")
        elif unit.lower() not in ("mev", ""):
            notes.append(f"POSQE UN={unit}: energy unit not known to tasai; EN is taken as given")

        # normalisation
        comnd = " ".join(t for _, t in header.get("COMND", []))
        norm = None
        toks = comnd.split()
        for a, b in zip(toks, toks[1:]):
            if a.upper() in ("MN", "TI"):
                try:
                    val = float(b)
                except ValueError:
                    continue
                if a.upper() == "MN" and "monitor" in roles:
                    norm = Normalisation("monitor", roles["monitor"], val, f"command: {a} {b}")
                elif a.upper() == "TI" and "time" in roles:
                    norm = Normalisation("time", roles["time"], val, f"command: {a} {b}")
        if norm is None:
            mn, ti = num("PARAM.MN"), num("PARAM.TI")
            if mn and "monitor" in roles:
                norm = Normalisation("monitor", roles["monitor"], mn, "PARAM: MN")
            elif ti and "time" in roles:
                norm = Normalisation("time", roles["time"], ti, "PARAM: TI")
        if norm is None:
            norm = infer_normalisation(data, [roles["monitor"]] if "monitor" in roles else [], roles.get("time"),
                                       origin="no MN/TI preset in the command")
            if norm is not None:
                notes.append(f"normalisation {norm.origin}")

        # instrument
        inst: dict = {"name": (header.get("INSTR", [(0, "")])[0][1] or None)}
        inst["mono_d"], inst["ana_d"] = num("PARAM.DM"), num("PARAM.DA")
        fx, kfix = num("PARAM.FX"), num("PARAM.KFIX")
        inst["fixed"] = {1.0: "Ei", 2.0: "Ef"}.get(fx)
        inst["fixed_k"] = kfix
        inst["fixed_energy"] = round(energy_from_k(kfix), 6) if kfix else None
        if inst["fixed"]:
            inst["fixed_from"] = f"PARAM FX={fx:g}, KFIX={kfix:g} 1/A"
        senses = [num(f"PARAM.{s}") for s in ("SM", "SS", "SA")]
        if all(s is not None for s in senses):
            inst["senses"] = [int(np.sign(s)) for s in senses]
        alf = [num(f"PARAM.ALF{i}") for i in range(1, 5)]
        bet = [num(f"PARAM.BET{i}") for i in range(1, 5)]
        if any(a is not None for a in alf):
            inst["collimation"] = alf
        if any(b is not None for b in bet):
            inst["collimation_vertical"] = bet
        mos = {k: num(f"PARAM.{p}") for k, p in (("mono", "ETAM"), ("sample", "ETAS"), ("ana", "ETAA"))}
        inst["mosaic"] = {k: v for k, v in mos.items() if v is not None} or None

        prov = {"file": str(path), "format": "ill"}
        for key, name in (("FILE_", "file_number"), ("DATE_", "date"), ("TITLE", "title"), ("USER_", "user"),
                          ("LOCAL", "local_contact"), ("EXPNO", "experiment_number"), ("COMND", "command")):
            if header.get(key) and header[key][0][1]:
                prov[name] = header[key][0][1]
        try:
            prov["scan"] = int(prov.get("file_number", ""))
        except ValueError:
            pass
        prov["completed"] = bool(end_line and end_line[1].lower().startswith("finished"))
        if not prov["completed"]:
            notes.append("no 'Finished at' line after the data: the scan may have been cut off or is still running")

        steps = {k.split(".")[1]: v for k, (v, _) in pairs.items() if k.startswith("STEPS.")}
        moving = []
        for k, v in steps.items():
            try:
                if float(v) != 0:
                    moving.append(k[1:] if k.startswith("D") and len(k) > 1 else k)
            except ValueError:
                pass
        scan_var = moving[0] if moving else None
        kind, reason = "tas", None
        miss = [r for r in ("h", "k", "l", "E") if r not in roles]
        if miss:
            kind, reason = "alignment", f"no {', '.join({'h': 'QH', 'k': 'QK', 'l': 'QL', 'E': 'EN'}[r] for r in miss)} column"
        elif moving and not any(m.upper() in ("QH", "QK", "QL", "EN", "KI", "KF", "EI", "EF") for m in moving):
            kind, reason = "alignment", f"a scan of the motor {'/'.join(moving)} (alignment)"
        angles = {a: c for a in ("a1", "a2", "a3", "a4", "a5", "a6") if (c := find_column(names, a)) is not None}
        return ScanFile(path=str(path), format="ill", columns=names, data=data, roles=roles, lines=line_no, norm=norm,
                        instrument=inst, lattice=lattice, orientation=orientation, provenance=prov, notes=notes,
                        kind=kind, reason=reason, scan_variable=scan_var, angles=angles)


@hookimpl
def tasai_data_readers():
    yield DataReaderSpec(name="ill", factory=IllReader, summary=IllReader.summary, extensions=("", ".dat"))
