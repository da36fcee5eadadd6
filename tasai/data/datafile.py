"""Data measured elsewhere: read an NXtas file or a plain table into tasai's points.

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
    format: str                      # "nxtas" | "csv" | "tsv"
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.points)


def load_points(path: str | Path, count_time: float = 60.0, run_id: str = "imported") -> PointSet:
    """Read ``path`` (NXtas or CSV/TSV).  ``count_time``: the nominal count time of rows without one."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--data: {path}: no such file")
    with open(path, "rb") as f:
        head = f.read(8)
    if head == HDF5_SIGNATURE:
        ps = _load_nxtas(path)
    else:
        ps = _load_table(path, count_time)
    if not ps.points:
        raise UsageError(f"{path}: no data points")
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
    if counts is None:
        counts = max(inten, 0.0) * norm
    return {"h": vals["h"], "k": vals["k"], "l": vals["l"], "E": vals["E"], "counts": float(counts),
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
        if data is not None and "intensity" in data and "intensity_errors" in data:
            inten, sigma = arr(data, "intensity"), arr(data, "intensity_errors")
            src = f"{data.name}/intensity"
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
            if prov is not None:
                p.update(prov[i])
            points.append(p)
    notes = [f"intensity from {src}"]
    return PointSet(points, str(path), "nxtas", notes)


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
           "instrument": "imported", "provenance": p["provenance"]}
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
    Points must lie on the configured cut, and the budget must leave room for new measurements."""
    from tasai.physics.window import Cut
    if len(ps) >= cfg.run.budget:
        raise UsageError(f"--seed-data: {len(ps)} imported points count toward run.budget ({cfg.run.budget}); "
                         f"set run.budget above {len(ps)} to measure new points")
    cut = Cut.from_config(cfg.window)
    hkl = np.array([[p["h"], p["k"], p["l"]] for p in ps.points], float)
    H = cut.H_of(hkl)
    off = np.linalg.norm(hkl - cut.hkl(H), axis=1)
    for i in np.flatnonzero(off > 1e-3)[:1]:
        p = ps.points[i]
        raise UsageError(f"{ps.source}: point {i}: Q = ({p['h']:g}, {p['k']:g}, {p['l']:g}) is {off[i]:.3g} r.l.u. "
                         f"off the cut {tuple(cfg.window.origin)} + H*{tuple(cfg.window.direction)} ([window]); "
                         "seed points must lie on it")
    out = []
    for i, p in enumerate(ps.points):
        out.append(measurement_record(p, i, ps.source, request_id=f"{run_id}-{i:05d}", seq=i, run_id=run_id,
                                      move_time=0.0, started_at=0.0, finished_at=0.0,
                                      provenance={"phase": "seed", "policy": "imported", "batch": 0}))
    return out
