"""Data measured elsewhere: read facility scan files, an NXtas file or a plain table into tasai's points.

``load_data(paths, ...)`` reads any number of files and folders of every format: the facility formats
(HFIR SPICE, ILL, NICOS, NIST ICE and ICP, and any ``reader`` plugin's, found by content:
:mod:`tasai.data.readers`), NXtas and tables.  The facility files of one call share one normalisation
(:func:`tasai.data.readers.common_normalisation`: counts per the preset the files name), alignment scans
(a motor scan) are skipped with a note, and a file in a folder that no reader claims is listed as refused.
Facility formats and NXtas/tables cannot be mixed in one call (their intensities are in different units).
``load_points(path, ...)`` is the same for one path.  Every point keeps the file's (h, k, l, E) as
recorded - nothing is projected here - and its raw counts with the normaliser (``monitor`` or
``count_time``, and ``source["norm"]``).

``load_points(path, cfg)`` returns a :class:`PointSet` whose ``points`` are measurement records (the
``Measurement`` fields: h, k, l, E, counts, count_time, monitor, intensity, sigma, angles, provenance, ...).

**NXtas** (HDF5; any file NeXus tools write, e.g. tasai's ``run.nxs``): the first NXentry; qh, qk, ql, en of its
NXsample, the counts of its NXdetector (``data``), the NXmonitor (``mode``, ``preset``, ``data``, optional
``count_time``).  The intensity is tasai's own ``NXdata/intensity`` with ``intensity_errors`` when present
(a tasai file reads back exactly); otherwise counts / count time (timer mode) or counts / monitor (monitor
mode), with the detector's ``data_errors`` (or NXdata ``errors``) / the same normalisation, else the Poisson
sqrt(max(counts, 1)).  Spectrometer angles and tasai's per-point provenance (NXprocess ``tasai``) come along
when present.

**Tables** (CSV, or TSV when the header holds a tab; ``#`` lines are comments): a header row naming the
columns, case-insensitive, units in brackets ignored (``E (meV)``):

=============  ================================================================
h, k, l        ``h``/``qh``, ``k``/``qk``, ``l``/``ql`` (r.l.u.)                 required
E              ``E``/``en``/``energy``/``dE`` (meV energy transfer)              required
counts         ``counts``/``cnts``/``detector``                                 counts or intensity
intensity      ``intensity``/``I``/``signal``                                   counts or intensity
sigma          ``sigma``/``error``/``err``/``dI``: the one-sigma error of the    required with intensity
               intensity column if there is one, else of the counts column
count time     ``count_time``/``time``/``t``/``seconds`` (s)                    count time or monitor
monitor        ``monitor``/``mon`` (monitor counts)                             count time or monitor
phase          optional (tasai phase names), else ``seed``
=============  ================================================================

The intensity column is used as given; without one the intensity is counts / count time (counts / monitor
when there is no count time).  Rows without a count time get the config's ``run.count_time`` as a nominal one.
Every imported point has provenance ``policy = "imported"`` (phase from the file, else ``seed``).

A bad file raises :class:`tasai.errors.UsageError` (exit 2) naming the file, the row (and line) or the HDF5
field, the value and what is allowed.
"""
from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tasai.errors import UsageError

PHASES = ("seed", "grid", "discovery", "physics", "audit", "refinement", "mapping")
ALIASES = {
    "h": ("h", "qh"), "k": ("k", "qk"), "l": ("l", "ql"),
    "E": ("e", "en", "energy", "de", "deltae"),
    "counts": ("counts", "cnts", "detector"),
    "intensity": ("intensity", "i", "signal"),
    "sigma": ("sigma", "error", "err", "di", "errors"),
    "count_time": ("count_time", "counttime", "time", "t", "seconds"),
    "monitor": ("monitor", "mon"),
    "phase": ("phase",),
}
HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


@dataclass
class PointSet:
    points: list[dict[str, Any]]
    source: str
    format: str                      # "nxtas" | "csv" | "tsv" | a reader's name ("spice", ...) | "mixed"
    notes: list[str] = field(default_factory=list)
    files: list[str] = field(default_factory=list)       # every file the points came from
    scans: list[Any] = field(default_factory=list)       # the facility files read (tasai.data.readers.ScanFile)
    refused: list[Any] = field(default_factory=list)     # files of a folder that no reader claimed, with reasons
    norm: Any = None                                     # the shared Normalisation of the facility files
    unit: str | None = None                              # the intensities' unit, when known

    def __len__(self) -> int:
        return len(self.points)


def _fill_exposures(points: list[dict]) -> None:
    """Points that state neither an exposure nor its absence (tasai's own NXtas intensities, a table with both
    counts and intensity) get the one their integer counts imply over the whole file
    (:func:`tasai.inference.likelihood.infer_exposure`), so the record written from them keeps it."""
    idx = [i for i, p in enumerate(points) if "exposure" not in p]
    if not idx:
        return
    from tasai.inference.likelihood import infer_exposure
    c = np.array([points[i]["counts"] for i in idx], float)
    integer = np.abs(c - np.round(c)) <= 1e-9
    e = infer_exposure(np.where(integer, c, np.nan), [points[i]["intensity"] for i in idx],
                       [points[i]["count_time"] or np.nan for i in idx])
    for i, v in zip(idx, e):
        if math.isfinite(v):
            points[i]["exposure"] = float(v)


def _all_numbers(cells: list[str]) -> bool:
    try:
        [float(c) for c in cells if c]
    except ValueError:
        return False
    return True


def _is_hdf5(path: Path) -> bool:
    with open(path, "rb") as f:
        return f.read(8) == HDF5_SIGNATURE


def _looks_like_table(path: Path, strict: bool = False) -> bool:
    """A delimited text table (tasai's CSV/TSV): a header row with commas or tabs naming at least one column
    tasai knows (or a first row of numbers, which the table reader then names as a missing header).
    ``strict`` (a file found in a folder): the header must name h, k, l and E columns."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for ln in f:
                if ln.strip() and not ln.lstrip().startswith("#"):
                    if not ("," in ln or "\t" in ln):
                        return False
                    cells = [c.strip() for c in ln.replace("\t", ",").split(",")]
                    names = {_norm_name(c) for c in cells}
                    if strict:
                        return all(names & set(ALIASES[k]) for k in ("h", "k", "l", "E"))
                    known = {a for v in ALIASES.values() for a in v}
                    return bool(names & known) or _all_numbers(cells)
    except OSError:
        return False
    return not strict            # only comments (or nothing): the table reader names it an empty table


def read_any(paths, count_time: float = 60.0, registry=None) -> tuple[list, list[PointSet], list]:
    """Every file of ``paths`` (folders expanded) read as what it is: facility scan files (a reader claims
    them by content) as :class:`tasai.data.readers.ScanFile`, NXtas files and tables as :class:`PointSet`;
    files of a folder that nothing claims are refused with the reason.  A named file nothing claims is an
    error (one line, exit 2)."""
    from tasai.data.readers import DataFileError, Refused, expand_paths, sniff, unknown_format
    for p in paths:
        if not Path(p).exists():
            raise UsageError(f"--data: {p}: no such file or folder")
    scans, sets, refused = [], [], []
    for path, named in expand_paths(paths):
        if _is_hdf5(path):
            sets.append(_load_nxtas(path))
            continue
        r = sniff(path, registry)
        if r is not None:
            sc = r.read(path)
            sc.provenance.setdefault("file", str(path))
            sc.provenance.setdefault("format", sc.format)
            scans.append(sc)
        elif _looks_like_table(path, strict=not named):
            sets.append(_load_table(path, count_time))
        elif named:
            raise DataFileError(path, unknown_format(path, registry))
        else:
            refused.append(Refused(str(path), unknown_format(path, registry)))
    return scans, sets, refused


def config_overrides(ps: PointSet, cfg) -> list[str]:
    """Where the config's ``[instrument]`` differs from what the facility files say (the config wins for the
    fit's physics - |Q|, the resolution, the energies - and the files' values are kept with the points):
    one line each, for the fit's and the run's output."""
    out: list[str] = []
    tas = [s for s in ps.scans if s.is_tas]
    if not tas:
        return out
    inst = cfg.instrument
    lats = {tuple(round(s.lattice[k], 4) for k in ("a", "b", "c", "alpha", "beta", "gamma")) for s in tas if s.lattice}
    mine = tuple(round(float(x), 4) for x in inst.lattice)
    for lat in sorted(lats):
        if lat != mine:
            n = sum(1 for s in tas if s.lattice and tuple(round(s.lattice[k], 4) for k in
                                                            ("a", "b", "c", "alpha", "beta", "gamma")) == lat)
            out.append(f"the config's lattice {list(mine)} overrides the lattice {list(lat)} of {n} file"
                       f"{'s' if n > 1 else ''}")
    for s in tas:
        fx, e = s.instrument.get("fixed"), s.instrument.get("fixed_energy")
        if fx and e and (fx.lower() != inst.fixed or abs(float(e) - inst.efixed) > 1e-3):
            out.append(f"the config's fixed {inst.fixed.capitalize()} = {inst.efixed:g} meV overrides {s.path}'s "
                       f"{fx} = {e:g} meV")
            break
    return out


def load_points(path: str | Path, count_time: float = 60.0, run_id: str = "imported", norm: str | None = None,
                registry=None) -> PointSet:
    """Read ``path`` (a facility scan file, NXtas, CSV/TSV, or a folder of them).  ``count_time``: the
    nominal count time of rows without one."""
    return load_data([path], count_time=count_time, run_id=run_id, norm=norm, registry=registry)


def load_data(paths, count_time: float = 60.0, run_id: str = "imported", norm: str | None = None,
              registry=None) -> PointSet:
    """Read every file and folder of ``paths`` (see the module doc) into one :class:`PointSet`.

    ``norm``: ``CHANNEL[:VALUE]`` to choose the facility files' shared normalisation."""
    from tasai.data.readers import common_normalisation, scan_points
    if isinstance(paths, (str, Path)):
        paths = [paths]
    paths = list(paths)
    if not paths:
        raise UsageError("--data: no file given")
    scans, sets, refused = read_any(paths, count_time, registry)
    if scans and sets:
        raise UsageError(f"{scans[0].path} ({scans[0].format}) and {sets[0].source} ({sets[0].format}) cannot be "
                         "read together: facility files give counts per monitor preset, NXtas and tables their own "
                         "intensities; read them in separate calls")
    notes: list[str] = []
    shared = None
    points: list[dict] = []
    files: list[str] = []
    if scans:
        tas = [s for s in scans if s.is_tas]
        skipped = [s for s in scans if not s.is_tas]
        if skipped:
            notes.append(f"skipped {len(skipped)} alignment scan{'s' if len(skipped) > 1 else ''} ("
                         + ", ".join(f"{Path(s.path).name}: {s.reason}" for s in skipped[:3])
                         + (" ..." if len(skipped) > 3 else "") + ")")
        if not tas:
            raise UsageError(f"{scans[0].path}: {scans[0].reason}; no triple-axis scan with (h, k, l, E) points among "
                             f"the {len(scans)} file{'s' if len(scans) > 1 else ''} read")
        shared = common_normalisation(tas, norm)
        for s in tas:
            pts = scan_points(s, shared, nominal_time=count_time)
            inst = s.instrument.get("name") or s.format
            for q in pts:
                q["instrument"] = f"{inst} ({s.format})"
            points += pts
            files.append(s.path)
            if any(q["source"].get("count_time_nominal") for q in pts):
                notes.append(f"{s.path}: no count time recorded; the nominal {count_time:g} s stands in")
        notes.insert(0, f"intensity in {shared.unit} ({shared.origin})")
        if refused:
            notes.append(f"refused {len(refused)} file{'s' if len(refused) > 1 else ''} no reader claims: "
                         + ", ".join(Path(r.path).name for r in refused[:5]) + (" ..." if len(refused) > 5 else ""))
        formats = sorted({s.format for s in tas})
        fmt = formats[0] if len(formats) == 1 else "mixed"
        source = tas[0].path if len(tas) == 1 else f"{len(tas)} files ({', '.join(formats)})"
        ps = PointSet(points, source, fmt, notes, files, scans, refused, shared, shared.unit)
    else:
        if not sets:
            raise UsageError(f"--data: no data file among {', '.join(map(str, paths))}"
                             + (f" ({len(refused)} files no reader claims)" if refused else ""))
        for st in sets:
            points += st.points
            files.append(st.source)
            notes += st.notes if len(sets) == 1 else [f"{st.source}: {n}" for n in st.notes]
        formats = sorted({st.format for st in sets})
        fmt = formats[0] if len(formats) == 1 else "mixed"
        source = sets[0].source if len(sets) == 1 else f"{len(sets)} files ({', '.join(formats)})"
        units = {st.unit for st in sets}
        ps = PointSet(points, source, fmt, notes, files, [], refused, None, units.pop() if len(units) == 1 else None)
    if not ps.points:
        raise UsageError(f"{ps.source}: no data points")
    _fill_exposures(ps.points)
    for i, p in enumerate(ps.points):
        p.setdefault("request_id", f"{run_id}-import-{i:05d}")
        p.setdefault("run_id", run_id)
        p.setdefault("seq", i)
    return ps


# ---------------------------------------------------------------------------------------------- tables


def _norm_name(name: str) -> str:
    name = re.sub(r"[\(\[\{].*?[\)\]\}]", "", name).strip().lower()
    return re.sub(r"[\s\-]+", "_", name)


def _load_table(path: Path, nominal_time: float) -> PointSet:
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise UsageError(f"{path}: neither an HDF5 (NXtas) file nor a UTF-8 text table") from None
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise UsageError(f"{path}: empty table (a header row and at least one data row are needed)")
    hline, header = lines[0]
    delim = "\t" if "\t" in header else ","
    fmt = "tsv" if delim == "\t" else "csv"
    cols = [c.strip() for c in next(csv.reader([header], delimiter=delim))]
    names = [_norm_name(c) for c in cols]
    where: dict[str, int] = {}
    for key, aliases in ALIASES.items():
        hits = [i for i, n in enumerate(names) if n in aliases]
        if len(hits) > 1:
            raise UsageError(f"{path}: line {hline}: columns {[cols[i] for i in hits]} all mean {key}; keep one")
        if hits:
            where[key] = hits[0]
    try:
        float(cols[0])
        numeric_header = True
    except ValueError:
        numeric_header = False
    if numeric_header:
        raise UsageError(f"{path}: line {hline}: the first row must be a header naming the columns "
                         f"(h, k, l, E, counts or intensity, sigma, count_time or monitor)")
    for key in ("h", "k", "l", "E"):
        if key not in where:
            raise UsageError(f"{path}: line {hline}: no column for {key} (accepted names: "
                             f"{', '.join(ALIASES[key])}; columns are {cols})")
    if "counts" not in where and "intensity" not in where:
        raise UsageError(f"{path}: line {hline}: no counts or intensity column (accepted names: "
                         f"{', '.join(ALIASES['counts'] + ALIASES['intensity'])}; columns are {cols})")
    if "intensity" in where and "sigma" not in where:
        raise UsageError(f"{path}: line {hline}: an intensity column needs a sigma column (accepted names: "
                         f"{', '.join(ALIASES['sigma'])})")
    if "count_time" not in where and "monitor" not in where:
        raise UsageError(f"{path}: line {hline}: no count time or monitor column (accepted names: "
                         f"{', '.join(ALIASES['count_time'] + ALIASES['monitor'])}; columns are {cols})")
    unknown = [c for c, n in zip(cols, names) if not any(n in a for a in ALIASES.values())]
    notes = [f"ignored columns: {unknown}"] if unknown else []
    points = []
    reader = csv.reader(io.StringIO("\n".join(ln for _, ln in lines[1:])), delimiter=delim)
    for row_no, ((line_no, _), row) in enumerate(zip(lines[1:], reader), start=1):
        at = f"{path}: row {row_no} (line {line_no})"
        if len(row) != len(cols):
            raise UsageError(f"{at}: {len(row)} fields, the header has {len(cols)}")
        vals: dict[str, Any] = {}
        for key, i in where.items():
            cell = row[i].strip()
            if key == "phase":
                if cell and cell not in PHASES:
                    raise UsageError(f"{at}: field {cols[i]!r}: {cell!r} is not a phase (allowed: {', '.join(PHASES)})")
                vals[key] = cell or None
                continue
            if cell == "" and key in ("count_time", "monitor", "counts", "sigma") and _others(key, where):
                continue
            try:
                v = float(cell)
            except ValueError:
                raise UsageError(f"{at}: field {cols[i]!r}: {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise UsageError(f"{at}: field {cols[i]!r}: {cell!r} is not a finite number")
            vals[key] = v
        points.append(_point(vals, at, cols, where, nominal_time))
    return PointSet(points, str(path), fmt, notes)


def _others(key: str, where: dict[str, int]) -> bool:
    """May this cell be empty (another column supplies the quantity)?"""
    if key == "count_time":
        return "monitor" in where
    if key == "monitor":
        return "count_time" in where
    if key == "counts":
        return "intensity" in where
    if key == "sigma":
        return "intensity" not in where
    return False


def _point(vals: dict[str, Any], at: str, cols: list[str], where: dict[str, int], nominal_time: float) -> dict:
    def bad(key, what):
        raise UsageError(f"{at}: field {cols[where[key]]!r}: {vals[key]!r} {what}")
    t, mon, counts = vals.get("count_time"), vals.get("monitor"), vals.get("counts")
    if t is not None and not t > 0:
        bad("count_time", "must be > 0 s")
    if mon is not None and not mon > 0:
        bad("monitor", "must be > 0 monitor counts")
    if t is None and mon is None:
        raise UsageError(f"{at}: neither a count time nor a monitor")
    if counts is not None and counts < 0:
        bad("counts", "must be >= 0")
    norm = t if t is not None else mon
    if "intensity" in vals:
        inten = vals["intensity"]
        if "sigma" not in vals:
            raise UsageError(f"{at}: field {cols[where['sigma']]!r}: empty; the intensity needs its sigma")
        sigma = vals["sigma"]
        if not sigma > 0:
            bad("sigma", "must be > 0")
    elif counts is not None:
        inten = counts / norm
        if "sigma" in vals:
            if not vals["sigma"] > 0:
                bad("sigma", "must be > 0")
            sigma = vals["sigma"] / norm
        else:
            sigma = math.sqrt(max(counts, 1.0)) / norm
    else:
        raise UsageError(f"{at}: neither counts nor an intensity")
    # the exposure (counts per unit intensity) tells the likelihood how many counts the intensity was made
    # of: the normaliser when the intensity is counts / normaliser; inferred from counts / intensity when the
    # file gives both (key left out); None (the Gaussian path) when the file has no counts
    expo: dict[str, Any] = {}
    if counts is None:
        counts = max(inten, 0.0) * norm
        expo = {"exposure": None}
    elif "intensity" not in vals:
        expo = {"exposure": float(norm)}
    return {"h": vals["h"], "k": vals["k"], "l": vals["l"], "E": vals["E"], "counts": float(counts), **expo,
            "count_time": float(t if t is not None else nominal_time), "monitor": mon,
            "intensity": float(inten), "sigma": float(sigma), "angles": None,
            "provenance": {"phase": vals.get("phase") or "seed", "policy": "imported"}}


# ---------------------------------------------------------------------------------------------- NXtas


def _cls(obj) -> str:
    c = obj.attrs.get("NX_class", b"")
    return c.decode() if isinstance(c, bytes) else str(c)


def _child(group, cls: str, name: str | None = None):
    if name is not None and name in group and _cls(group[name]) == cls:
        return group[name]
    for k in group:
        try:
            obj = group[k]
        except KeyError:                    # a dangling link
            continue
        if hasattr(obj, "keys") and _cls(obj) == cls:
            return obj
    return None


def _text(ds) -> str:
    v = ds[()]
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray) and v.shape == (1,):
        v = v[0]
        return v.decode() if isinstance(v, bytes) else str(v)
    return str(v)


def _load_nxtas(path: Path) -> PointSet:
    import h5py
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise UsageError(f"{path}: cannot open as HDF5 ({exc})") from None
    with f:
        entry = _child(f, "NXentry", "entry")
        if entry is None:
            raise UsageError(f"{path}: no NXentry group (not a NeXus file)")
        ep = entry.name
        sample = _child(entry, "NXsample", "sample")
        inst = _child(entry, "NXinstrument", "instrument")
        det = _child(inst, "NXdetector", "detector") if inst is not None else None
        mon = _child(entry, "NXmonitor", "control")
        if sample is None:
            raise UsageError(f"{path}: {ep}: no NXsample group (NXtas keeps qh, qk, ql, en there)")
        if det is None:
            raise UsageError(f"{path}: {ep}: no NXinstrument/NXdetector group (NXtas keeps the counts there)")

        def arr(group, name, required=True):
            if name not in group:
                if required:
                    raise UsageError(f"{path}: {group.name}/{name}: missing (required by NXtas)")
                return None
            ds = group[name]
            try:
                a = np.asarray(ds[()], float).reshape(-1)
            except (TypeError, ValueError):
                raise UsageError(f"{path}: {ds.name}: not numeric (dtype {ds.dtype})") from None
            return a

        cols = {"h": arr(sample, "qh"), "k": arr(sample, "qk"), "l": arr(sample, "ql"), "E": arr(sample, "en"),
                "counts": arr(det, "data")}
        n = len(cols["counts"])
        for key, name in (("h", sample.name + "/qh"), ("k", sample.name + "/qk"), ("l", sample.name + "/ql"),
                          ("E", sample.name + "/en"), ("counts", det.name + "/data")):
            a = cols[key]
            if len(a) != n:
                raise UsageError(f"{path}: {name} has {len(a)} points but {det.name}/data has {n}")
            badi = np.flatnonzero(~np.isfinite(a))
            if len(badi):
                raise UsageError(f"{path}: {name}[{badi[0]}]: {a[badi[0]]} is not a finite number")
        if np.any(cols["counts"] < 0):
            i = int(np.flatnonzero(cols["counts"] < 0)[0])
            raise UsageError(f"{path}: {det.name}/data[{i}]: {cols['counts'][i]} counts; counts must be >= 0")
        mode = _text(mon["mode"]) if mon is not None and "mode" in mon else "timer"
        t = arr(mon, "count_time", required=False) if mon is not None else None
        monitor = arr(mon, "data", required=False) if mon is not None else None
        preset = arr(mon, "preset", required=False) if mon is not None else None
        if t is None and preset is not None and mode == "timer" and len(preset) == 1:
            t = np.full(n, preset[0])
        for name, a in (("count_time", t), ("data", monitor)):
            if a is not None and len(a) != n:
                raise UsageError(f"{path}: {mon.name}/{name} has {len(a)} points but {det.name}/data has {n}")
        data = _child(entry, "NXdata", "data")
        unit = None
        point_norm = None
        expo_arr = None       # tasai's own intensities: the exposure is inferred from counts / intensity
        if data is not None and "intensity" in data and "intensity_errors" in data:
            inten, sigma = arr(data, "intensity"), arr(data, "intensity_errors")
            src = f"{data.name}/intensity"
            u = data["intensity"].attrs.get("units")
            unit = u.decode() if isinstance(u, bytes) else (str(u) if u is not None else None)
            how = data["intensity"].attrs.get("normalisation", "")
            how = how.decode() if isinstance(how, bytes) else str(how)
            # a file tasai wrote from facility files: the normaliser of each point comes back (source.norm)
            if mon is not None and "preset" in mon and "normalised to" in how and unit and unit != "counts/s":
                ref = float(np.asarray(mon["preset"][()]).reshape(-1)[0])
                chan = mon["preset"].attrs.get("channel", "")
                chan = chan.decode() if isinstance(chan, bytes) else str(chan)
                value = monitor if mode == "monitor" else t
                if value is not None and ref > 0:
                    point_norm = ({"mode": "monitor" if mode == "monitor" else "time",
                                   "channel": chan or ("time" if mode != "monitor" else "monitor"), "reference": ref,
                                   "unit": unit}, value)
        else:
            if mode == "monitor":
                if monitor is None or not np.all(monitor > 0):
                    raise UsageError(f"{path}: {mon.name if mon is not None else ep}: monitor mode needs monitor "
                                     "counts > 0 in NXmonitor/data")
                norm = monitor
            else:
                if t is None or not np.all(t > 0):
                    raise UsageError(f"{path}: {mon.name if mon is not None else ep}: timer mode needs a count time "
                                     "> 0 (NXmonitor/count_time or a timer preset)")
                norm = t
            err = arr(det, "data_errors", required=False)
            if err is None and data is not None:
                err = arr(data, "errors", required=False)
            inten = cols["counts"] / norm
            expo_arr = np.broadcast_to(np.asarray(norm, float), (n,))
            sigma = (err / norm) if err is not None else np.sqrt(np.maximum(cols["counts"], 1.0)) / norm
            src = f"{det.name}/data / {'monitor' if mode == 'monitor' else 'count time'}"
        for name, a in (("intensity", inten), ("sigma", sigma)):
            if len(a) != n:
                raise UsageError(f"{path}: {name} has {len(a)} points but {det.name}/data has {n}")
        badi = np.flatnonzero(~(np.isfinite(sigma) & (sigma > 0)))
        if len(badi):
            raise UsageError(f"{path}: point {badi[0]}: sigma {sigma[badi[0]]} must be finite and > 0")
        from tasai.data.nexus import ANGLE_PLACES
        angles = {}
        for m, (where, fname) in ANGLE_PLACES.items():
            g = entry.get(where)
            if g is not None and fname in g and g[fname].shape == (n,):
                angles[m] = np.asarray(g[fname][()], float)
        proc = entry.get("tasai")
        prov = _provenance(proc, n) if proc is not None and _cls(proc) == "NXprocess" else None
        points = []
        for i in range(n):
            ang = {m: float(a[i]) for m, a in angles.items() if np.isfinite(a[i])} or None
            p = {"h": float(cols["h"][i]), "k": float(cols["k"][i]), "l": float(cols["l"][i]),
                 "E": float(cols["E"][i]), "counts": float(cols["counts"][i]),
                 "count_time": float(t[i]) if t is not None and np.isfinite(t[i]) and t[i] > 0 else None,
                 "monitor": float(monitor[i]) if monitor is not None and np.isfinite(monitor[i]) else None,
                 "intensity": float(inten[i]), "sigma": float(sigma[i]), "angles": ang,
                 "provenance": {"phase": "seed", "policy": "imported"}}
            if expo_arr is not None:
                p["exposure"] = float(expo_arr[i])
            if prov is not None:
                p.update(prov[i])
            if point_norm is not None:
                nd, value = point_norm
                p["source"] = {"file": str(path), "format": "nxtas",
                               "norm": {**nd, "value": float(value[i]), "exposure": float(value[i]) / nd["reference"]}}
                p["exposure"] = float(value[i]) / nd["reference"]
            points.append(p)
    notes = [f"intensity from {src}" + (f" ({unit})" if unit else "")]
    return PointSet(points, str(path), "nxtas", notes, unit=unit)


def _provenance(proc, n: int) -> list[dict] | None:
    """tasai's per-point provenance (NXprocess ``tasai``), when the file has it for every point."""
    def col(name):
        if name not in proc or proc[name].shape != (n,):
            return None
        v = proc[name][()]
        return [x.decode() if isinstance(x, bytes) else x for x in v.tolist()]
    phase, policy = col("phase"), col("policy")
    if phase is None or policy is None or any(p not in PHASES for p in phase):
        return None
    auditor, menu, batch, fals = col("auditor"), col("menu_id"), col("batch"), col("is_falsification_probe")
    extra = {k: col(k) for k in ("move_time", "started_at", "finished_at")}
    out = []
    for i in range(n):
        pv = {"phase": phase[i], "policy": policy[i] or "imported",
              "auditor": (auditor[i] or None) if auditor else None, "menu_id": (menu[i] or None) if menu else None,
              "batch": int(batch[i]) if batch and batch[i] >= 0 else None,
              "is_falsification_probe": bool(fals[i]) if fals else False}
        d = {"provenance": pv}
        for k, v in extra.items():
            if v is not None and np.isfinite(v[i]):
                d[k] = float(v[i])
        out.append(d)
    return out


def measurement_record(p: dict, i: int, source: str, **override) -> dict:
    """A point as a valid ``Measurement`` record (raises UsageError naming the point if it is not one)."""
    from pydantic import ValidationError

    from tasai.messages import Measurement
    rec = {"request_id": p["request_id"], "seq": p["seq"], "run_id": p["run_id"], "h": p["h"], "k": p["k"],
           "l": p["l"], "E": p["E"], "counts": p["counts"], "count_time": p["count_time"],
           "monitor": p.get("monitor"), "intensity": p["intensity"], "sigma": p["sigma"],
           "move_time": float(p.get("move_time") or 0.0), "started_at": float(p.get("started_at") or 0.0),
           "finished_at": float(p.get("finished_at") or 0.0), "angles": p.get("angles"),
           "instrument": p.get("instrument") or "imported", "provenance": p["provenance"], "source": p.get("source")}
    if "exposure" in p:
        rec["exposure"] = p["exposure"]
    else:            # a facility reader's point keeps it in source.norm (tasai.data.readers.scan_points)
        from tasai.inference.likelihood import record_counts
        e = record_counts(p)[1]
        if math.isfinite(e):
            rec["exposure"] = e
    rec.update(override)
    try:
        return Measurement.model_validate(rec).model_dump(mode="json")
    except ValidationError as exc:
        err = exc.errors()[0]
        raise UsageError(f"{source}: point {i}: {'.'.join(map(str, err['loc']))}: {err['msg']} "
                         f"(got {err.get('input')!r})") from None


def seed_records(ps: PointSet, run_id: str, cfg) -> list[dict]:
    """The measurement records a run imports as its first batch (``tasai run --seed-data FILE``): phase
    ``seed``, policy ``imported``, batch 0, request ids ``RUNID-00000``... (the run's own requests follow).
    Points must lie on the config's candidate set (:mod:`tasai.data.domain`: the same rule as ``tasai fit``),
    and the budget must leave room for new measurements."""
    from tasai.data.domain import experiment_domain, require_on_domain
    if len(ps) >= cfg.run.budget:
        raise UsageError(f"--seed-data: {len(ps)} imported points count toward run.budget ({cfg.run.budget}); "
                         f"set run.budget above {len(ps)} to measure new points")
    hkl = np.array([[p["h"], p["k"], p["l"]] for p in ps.points], float).reshape(-1, 3)
    require_on_domain(experiment_domain(cfg), hkl, [p["E"] for p in ps.points], ps.source)
    out = []
    for i, p in enumerate(ps.points):
        out.append(measurement_record(p, i, ps.source, request_id=f"{run_id}-{i:05d}", seq=i, run_id=run_id,
                                      move_time=0.0, started_at=0.0, finished_at=0.0,
                                      provenance={"phase": "seed", "policy": "imported", "batch": 0}))
    return out
