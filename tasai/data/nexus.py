"""NeXus output: ``run.nxs``, an NXtas file of a run folder, kept current while the run measures.

Layout (``/entry``, NXentry, ``definition = "NXtas"``; nP = number of points, in log order)::

    entry/title, start_time, end_time (when complete), entry_identifier (the run id), program_name
    entry/instrument (NXinstrument)
        source (NXsource)              name, probe = "neutron"
        monochromator (NXcrystal)      ei [nP] meV, rotation_angle [nP] = A1, d_spacing, mosaic, usage
        analyser (NXcrystal)           ef [nP] meV, polar_angle [nP] = A4, rotation_angle [nP] = A5, ...
        detector (NXdetector)          data [nP] counts, data_errors [nP], polar_angle [nP] = A6
        collimator_1..4 (NXcollimator) divergence_x / divergence_y (horizontal / vertical, arc minutes):
                                       source-mono, mono-sample, sample-analyser, analyser-detector
        a1..a6 (NXpositioner)          value [nP]: the same datasets, by motor name
    entry/sample (NXsample)            name, qh, qk, ql [nP] r.l.u., en [nP] meV, polar_angle [nP] = A2,
                                       rotation_angle [nP] = A3, sgu, sgl [nP] (0: no tilts), unit_cell [6],
                                       orientation_matrix [3, 3] (UB, 1/Angstrom without 2 pi),
                                       plane_vector_1 / plane_vector_2 (orient1, orient2), mosaic
    entry/control (NXmonitor)          mode (timer | monitor), preset, data [nP] monitor counts (NaN where
                                       the instrument reported none), count_time [nP] s
    entry/data (NXdata)                ei, ef, en, qh, qk, ql, data: hard links (``target`` names the
                                       source); errors [nP]; intensity, intensity_errors [nP] (what tasai fits)
    entry/tasai (NXprocess)            program, version, status (running | complete), per point: request_id,
                                       seq, phase, policy, auditor, menu_id, batch, is_falsification_probe,
                                       move_time, started_at, finished_at, instrument; notes config and summary
                                       (NXnote, application/json)

The six spectrometer angles each sit once where NXtas puts a component's angles: a component's
``polar_angle`` is its position angle seen from the component before it (sample A2 from the monochromator,
analyser A4 from the sample, detector A6 from the analyser), ``rotation_angle`` the rotation of its crystal
(monochromator A1, sample A3, analyser A5).  Angles are the instrument's read-back (``Measurement.angles``),
NaN where it reported none (e.g. imported points).

The hidden truth of a simulated run (``[instrument.truth]``) is not written: the config note carries the
config without it (``truth_withheld`` says so); ``config.json`` in the run folder keeps it.

**Durability.**  An HDF5 file held open for writing is neither safe nor readable: a kill -9 between two
flushes can leave the on-disk state half-updated (we saw datasets one point longer than an attribute written
after them, after a kill), and HDF5's file locking stops other processes (a facility's live viewer, a
validator) from opening it at all while the writer holds it.  So the file is built in memory (HDF5 core
driver, :class:`NXtasImage`, grown point by point) and after every point its bytes are written to a
temporary name in the run folder and renamed over ``run.nxs``.  ``run.nxs`` is therefore always a complete,
closed NXtas file that any process can open; after a kill -9 it holds every point up to the last one written
(at most the point being written is missing; it is in ``log.jsonl``, from which ``tasai resume`` and
``tasai export DIR --nexus`` rebuild it).  The rename survives a killed process at once; against a power cut
the file and folder are fsynced at most once a second (every point on a real instrument, where a point takes
longer than that) and always at the end.  Cost: ~10 ms per point on a busy 2-core machine, independent of the
run's length (plus writing the file's bytes: ~230 kB up to 256 points, the per-point datasets growing in
chunks of 256).
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from tasai.data.runlog import atomic_write

NXS = "run.nxs"
SYNC_INTERVAL = 1.0       # s: the longest run.nxs goes without an fsync while a run measures
MOTORS = ("a1", "a2", "a3", "a4", "a5", "a6")
# where each spectrometer angle lives (group path under /entry, field)
ANGLE_PLACES = {"a1": ("instrument/monochromator", "rotation_angle"), "a2": ("sample", "polar_angle"),
                "a3": ("sample", "rotation_angle"), "a4": ("instrument/analyser", "polar_angle"),
                "a5": ("instrument/analyser", "rotation_angle"), "a6": ("instrument/detector", "polar_angle")}
PROVENANCE_FIELDS = ("phase", "policy", "auditor", "menu_id")


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def public_config(raw: Mapping[str, Any]) -> tuple[dict[str, Any], bool]:
    """The config without the hidden truth (and whether one was removed)."""
    cfg = json.loads(json.dumps(raw, default=str))
    withheld = False
    if isinstance(cfg.get("instrument"), dict) and cfg["instrument"].pop("truth", None) is not None:
        withheld = True
    if cfg.pop("truth", None) is not None:
        withheld = True
    return cfg, withheld


def _instrument(raw: Mapping[str, Any]):
    """The validated instrument config: lattice, orientation, energies, crystals, collimation (never the truth)."""
    from tasai.config import InstrumentConfig
    inst = dict(raw.get("instrument") or {})
    inst.pop("truth", None)
    return InstrumentConfig.model_validate(inst)


def _energies(inst, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if inst.fixed == "ef":
        return inst.efixed + E, np.full_like(E, inst.efixed)
    return np.full_like(E, inst.efixed), inst.efixed - E


def _ub(inst) -> np.ndarray:
    from tasai.physics.tas import b_matrix, sample_frame
    B = b_matrix(inst.lattice)
    return sample_frame(B, inst.orient1, inst.orient2) @ B


def _col(points: list[dict], key: str, default=np.nan) -> np.ndarray:
    return np.array([default if p.get(key) is None else float(p[key]) for p in points], float)


def _prov(points: list[dict], key: str) -> list[Any]:
    return [(p.get("provenance") or {}).get(key) for p in points]


def _str(values: Iterable[Any]) -> np.ndarray:
    return np.array(["" if v is None else str(v) for v in values], dtype=object)


def _counts_error(points: list[dict]) -> np.ndarray:
    """The counts' one-sigma error: the intensity's sigma (systematic floor included) times counts/intensity."""
    counts, inten, sigma, t = (_col(points, k) for k in ("counts", "intensity", "sigma", "count_time"))
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(np.abs(inten) > 0, counts / inten, t)
    return np.where(np.isfinite(scale) & (scale > 0), sigma * scale, np.sqrt(np.maximum(counts, 1.0)))


def _columns(inst) -> list[tuple[str, str, Any, str | None, Any]]:
    """Every per-point dataset: (group under /entry, name, dtype, units, points -> values)."""
    def energies(i):
        return lambda pts: _energies(inst, _col(pts, "E"))[i]

    def angle(m):
        return lambda pts: np.array([(p.get("angles") or {}).get(m, np.nan) for p in pts], float)
    cols: list[tuple[str, str, Any, str | None, Any]] = [
        ("instrument/monochromator", "ei", float, "meV", energies(0)),
        ("instrument/analyser", "ef", float, "meV", energies(1)),
        ("instrument/detector", "data", "counts", "counts", lambda pts: _col(pts, "counts")),
        ("instrument/detector", "data_errors", float, "counts", _counts_error),
        ("sample", "qh", float, "rlu", lambda pts: _col(pts, "h")),
        ("sample", "qk", float, "rlu", lambda pts: _col(pts, "k")),
        ("sample", "ql", float, "rlu", lambda pts: _col(pts, "l")),
        ("sample", "en", float, "meV", lambda pts: _col(pts, "E")),
        ("sample", "sgu", float, "degree", lambda pts: np.zeros(len(pts))),
        ("sample", "sgl", float, "degree", lambda pts: np.zeros(len(pts))),
        ("control", "data", float, "counts", lambda pts: _col(pts, "monitor")),
        ("control", "count_time", float, "s", lambda pts: _col(pts, "count_time")),
        ("data", "errors", float, "counts", _counts_error),
        ("data", "intensity", float, None, lambda pts: _col(pts, "intensity")),
        ("data", "intensity_errors", float, None, lambda pts: _col(pts, "sigma")),
        ("tasai", "request_id", str, None, lambda pts: _str(p.get("request_id") for p in pts)),
        ("tasai", "seq", np.int64, None, lambda pts: np.array([int(p.get("seq", -1)) for p in pts], np.int64)),
        *[("tasai", k, str, None, (lambda k: lambda pts: _str(_prov(pts, k)))(k)) for k in PROVENANCE_FIELDS],
        ("tasai", "batch", np.int64, None,
         lambda pts: np.array([-1 if b is None else int(b) for b in _prov(pts, "batch")], np.int64)),
        ("tasai", "is_falsification_probe", bool, None,
         lambda pts: np.array([bool(b) for b in _prov(pts, "is_falsification_probe")], bool)),
        ("tasai", "instrument", str, None, lambda pts: _str(p.get("instrument") for p in pts)),
        *[("tasai", k, float, "s", (lambda k: lambda pts: _col(pts, k))(k))
          for k in ("move_time", "started_at", "finished_at")],
    ]
    cols += [(ANGLE_PLACES[m][0], ANGLE_PLACES[m][1], float, "degree", angle(m)) for m in MOTORS]
    return cols


LINKS = {"ei": "instrument/monochromator/ei", "ef": "instrument/analyser/ef", "en": "sample/en",
         "qh": "sample/qh", "qk": "sample/qk", "ql": "sample/ql", "data": "instrument/detector/data"}
_serial = iter(range(1 << 62))


class NXtasImage:
    """An NXtas file kept in memory (HDF5 core driver) and grown point by point; :meth:`image` is the bytes
    of the complete file.  Per-point datasets are chunked and resized, so adding a point costs a few
    milliseconds whatever the run's length; everything else is written once."""

    def __init__(self, raw: Mapping[str, Any], start_time: float, integral: bool = True, ub=None):
        import h5py

        from tasai import __version__
        self.raw = raw
        self.inst = _instrument(raw)
        self.run = raw.get("run") or {}
        self.integral = integral       # detector counts stored as NX_INT while every count is a whole number
        self.n = 0
        self.monitor_all = True
        self.run_id: str | None = None
        self.norms: dict[tuple, int] = {}      # (unit, mode, reference, channel) of points' source.norm -> count
        self.f = h5py.File(f"tasai-nxtas-{os.getpid()}-{next(_serial)}.nxs", "w", driver="core",
                           backing_store=False)
        f, inst, run = self.f, self.inst, self.run
        f.attrs["default"] = "entry"
        f.attrs["creator"] = f"tasai {__version__}"
        f.attrs["HDF5_Version"] = h5py.version.hdf5_version
        f.attrs["h5py_version"] = h5py.__version__
        e = self.e = self._group(f, "entry", "NXentry")
        e.attrs["default"] = "data"
        self._set(e, "definition", "NXtas")
        self._set(e, "start_time", _iso(start_time))
        self._set(e, "program_name", "tasai", version=__version__)
        ins = self._group(e, "instrument", "NXinstrument")
        self._set(ins, "name", inst.name)
        self._set(ins, "fixed_energy", float(inst.efixed), "meV", fixed=inst.fixed)
        src = self._group(ins, "source", "NXsource")
        self._set(src, "name", inst.name)
        self._set(src, "probe", "neutron")
        for name, d, mosaic, vmosaic, sense in (
                ("monochromator", inst.mono_d, inst.mono_mosaic, inst.mono_vmosaic, inst.senses[0]),
                ("analyser", inst.ana_d, inst.ana_mosaic, inst.ana_vmosaic, inst.senses[2])):
            c = self._group(ins, name, "NXcrystal")
            self._set(c, "d_spacing", float(d), "Angstrom")
            self._set(c, "usage", "Bragg")
            self._set(c, "mosaic_horizontal", float(mosaic), "arcmin")
            self._set(c, "mosaic_vertical", float(vmosaic or mosaic), "arcmin")
            self._set(c, "scattering_sense", int(sense))
        self._group(ins, "detector", "NXdetector")
        legs = ("source-monochromator", "monochromator-sample", "sample-analyser", "analyser-detector")
        for i, leg in enumerate(legs):
            c = self._group(ins, f"collimator_{i + 1}", "NXcollimator")
            self._set(c, "divergence_x", float(inst.hcol[i]), "arcmin")
            self._set(c, "divergence_y", float(inst.vcol[i]), "arcmin")
            c.attrs["description"] = f"{leg} collimation (FWHM; divergence_x horizontal, divergence_y vertical)"
        smp = self._group(e, "sample", "NXsample")
        self._set(smp, "name", str(run.get("name", "sample")))
        self._set(smp, "unit_cell", np.asarray(inst.lattice, float), "Angstrom and degree",
                  description="a, b, c (Angstrom), alpha, beta, gamma (degree)")
        self._set(smp, "unit_cell_abc", np.asarray(inst.lattice[:3], float), "Angstrom")
        self._set(smp, "unit_cell_alphabetagamma", np.asarray(inst.lattice[3:], float), "degree")
        # 3 x 3 as the NXsample base class (and readers such as scippnexus) have it; NXtas lists the same nine
        # numbers as [9]
        if ub is not None:
            self._set(smp, "orientation_matrix", np.asarray(ub, float), "1/Angstrom",
                      description="UB from the data file (reciprocal lengths without 2 pi): hkl -> sample frame")
        else:
            self._set(smp, "orientation_matrix", _ub(inst), "1/Angstrom",
                      description="UB (Busing-Levy, reciprocal lengths without 2 pi): hkl -> sample frame "
                                  "(x along plane_vector_1, z normal to the scattering plane)")
        self._set(smp, "plane_vector_1", np.asarray(inst.orient1, float), "rlu")
        self._set(smp, "plane_vector_2", np.asarray(inst.orient2, float), "rlu")
        self._set(smp, "mosaic_horizontal", float(inst.sample_mosaic), "arcmin")
        self._set(smp, "mosaic_vertical", float(inst.sample_vmosaic or inst.sample_mosaic), "arcmin")
        self._set(smp, "scattering_sense", int(inst.senses[1]))
        self._group(e, "control", "NXmonitor")
        data = self._group(e, "data", "NXdata")
        proc = self._group(e, "tasai", "NXprocess")
        self._set(proc, "program", "tasai")
        self._set(proc, "version", __version__)
        note = self._group(proc, "config", "NXnote")
        cfg_public, withheld = public_config(raw)
        self._set(note, "type", "application/json")
        self._set(note, "data", json.dumps(cfg_public, indent=1))
        self._set(note, "truth_withheld", withheld)
        self._set(note, "description", "the run's resolved configuration (without the hidden truth)")
        # per-point datasets, empty and resizable
        self.cols = _columns(inst)
        timer_units = "counts/s"
        for where, name, dtype, units, _ in self.cols:
            if dtype == "counts":
                dtype = np.int64 if integral else float
            ds = e[where].create_dataset(name, shape=(0,), maxshape=(None,), chunks=(256,),
                                         dtype=h5py.string_dtype() if dtype is str else dtype)
            if units is not None:
                ds.attrs["units"] = units
            elif where == "data":
                ds.attrs["units"] = timer_units
        self._ds = [(e[where][name], get) for where, name, _d, _u, get in self.cols]
        for m in MOTORS:
            where, field = ANGLE_PLACES[m]
            ds = e[where][field]
            ds.attrs["motor"] = m.upper()
            pos = self._group(ins, m, "NXpositioner")
            self._set(pos, "name", m.upper())
            pos["value"] = ds
        for name, src_path in LINKS.items():
            e[src_path].attrs["target"] = f"/entry/{src_path}"
            data[name] = e[src_path]
        data.attrs["signal"] = "data"
        data.attrs["auxiliary_signals"] = ["intensity"]
        e["sample/en"].attrs["primary"] = 1
        self._derived(None, None)

    @staticmethod
    def _group(parent, name, cls):
        g = parent.create_group(name)
        g.attrs["NX_class"] = cls
        return g

    @staticmethod
    def _set(g, name, value, units=None, **attrs):
        if name in g:
            del g[name]
        d = g.create_dataset(name, data=value)
        if units is not None:
            d.attrs["units"] = units
        for k, v in attrs.items():
            d.attrs[k] = v
        return d

    def add(self, points: list[dict]) -> None:
        """Append points (measurement records, in log order)."""
        if not points:
            return
        counts = _col(points, "counts")
        if self.integral and not (np.all(np.isfinite(counts)) and np.all(counts == np.round(counts))):
            raise _NeedsFloat()
        n0, n1 = self.n, self.n + len(points)
        for ds, get in self._ds:
            ds.resize((n1,))
            ds[n0:n1] = get(points)
        self.n = n1
        monitor_all = self.monitor_all and all(p.get("monitor") is not None for p in points)
        run_id = self.run_id or next((p.get("run_id") for p in points if p.get("run_id")), None)
        norms = dict(self.norms)
        for p in points:
            nd = (p.get("source") or {}).get("norm")
            key = (nd["unit"], nd["mode"], float(nd["reference"]), nd.get("channel")) if isinstance(nd, dict) \
                and nd.get("unit") else ("", "", 0.0, None)
            norms[key] = norms.get(key, 0) + 1
        if n0 == 0 or monitor_all != self.monitor_all or run_id != self.run_id or set(norms) != set(self.norms):
            self.monitor_all, self.run_id, self.norms = monitor_all, run_id, norms
            self._derived(None, None)
        elif self.monitor_all and not any(k[0] for k in norms):
            self._set(self.e["control"], "preset", float(np.median(self.e["control/data"][...])), "counts")
        self.norms = norms

    def _derived(self, summary: dict | None, end_time: float | None) -> None:
        """The few scalars that depend on all points (rewritten at every add)."""
        e, run = self.e, self.run
        mode = "monitor" if self.n and self.monitor_all else "timer"
        files = (self.raw.get("data_files") or {}).get("files")
        self._set(e, "title", f"{run.get('name', 'data')}: {self.n} points read by tasai from {len(files)} file"
                              f"{'s' if len(files) != 1 else ''}" if files else
                  f"tasai run {run.get('name', 'run')} (seed {run.get('seed', 0)})")
        self._set(e, "entry_identifier", self.run_id or f"{run.get('name', 'run')}-s{run.get('seed', 0)}")
        mon = e["control"]
        unit, how = self._intensity_unit()
        facility = self.norms and all(k[0] for k in self.norms) and len(self.norms) == 1
        if facility:
            # points read from facility files: the normalisation they share (tasai.data.readers)
            (_u, nmode, ref, chan), = self.norms
            mode = "monitor" if nmode == "monitor" else "timer"
            self._set(mon, "mode", mode)
            if mode == "monitor":
                self._set(mon, "preset", ref, "counts", channel=str(chan or ""),
                          description=f"the monitor preset the intensities are normalised to ({chan}); data holds "
                                      "each point's monitor")
            else:
                self._set(mon, "preset", ref, "s", description="the count time the intensities are normalised to; "
                                                               "count_time holds each point's")
        else:
            self._set(mon, "mode", mode)
            if mode == "monitor":
                self._set(mon, "preset", float(np.median(mon["data"][...])), "counts")
            else:
                self._set(mon, "preset", float(run.get("count_time", 60.0)), "s",
                          description="the run's default count time; count_time holds each point's")
        for name in ("data/intensity", "data/intensity_errors"):
            e[name].attrs["units"] = unit
            e[name].attrs["normalisation"] = how
        proc = e["tasai"]
        self._set(proc, "status", "complete" if summary is not None else "running")
        if end_time is not None:
            self._set(proc, "date", _iso(end_time))
            self._set(e, "end_time", _iso(end_time))
        if summary is not None:
            if "summary" in proc:
                del proc["summary"]
            note = self._group(proc, "summary", "NXnote")
            self._set(note, "type", "application/json")
            self._set(note, "data", json.dumps(summary, indent=1, sort_keys=True, default=_json_default))
            self._set(note, "description", "the run's summary.json")

    def _intensity_unit(self) -> tuple[str, str]:
        """The intensities' unit and how they were normalised: a facility file's normalisation (its points
        carry ``source.norm``), else tasai's instruments' counts / (counts_per_unit * count time)."""
        cpu = float(((self.raw.get("instrument") or {}).get("noise") or {}).get("counts_per_unit", 1.0) or 1.0)
        own = "counts/s" if cpu == 1.0 else f"counts / {1.0 / cpu:.6g} s"
        units: dict[str, int] = {}
        for k, n in (self.norms or {("", "", 0.0, None): 1}).items():
            units[k[0] or own] = units.get(k[0] or own, 0) + n
        facility = [k for k in self.norms if k[0]]
        if len(units) > 1:
            top = max(units, key=units.get)
            return top, "mixed normalisations: " + ", ".join(f"{n} points in {u}" for u, n in units.items())
        (u,) = units
        if len(facility) == 1 and len(self.norms) == 1:
            _u, mode, ref, chan = facility[0]
            if mode == "monitor":
                return u, f"counts * {ref:g} / monitor ({chan}): normalised to the monitor preset"
            return u, f"counts * {ref:g} / count_time: normalised to {ref:g} s"
        return u, (f"counts / (count_time * {cpu:g}): the instrument's counts_per_unit" if cpu != 1.0
                   else "counts / count_time")

    def finish(self, summary: dict, end_time: float) -> None:
        self._derived(summary, end_time)

    def image(self) -> bytes:
        self.f.flush()
        return self.f.id.get_file_image()

    def close(self) -> None:
        try:
            self.f.close()
        except Exception:
            pass


class _NeedsFloat(Exception):
    """A non-integral count arrived while counts were stored as integers: rebuild with float counts."""


def build_image(raw: Mapping[str, Any], points: list[dict], start_time: float, summary: dict | None = None,
                end_time: float | None = None, ub=None) -> NXtasImage:
    img = NXtasImage(raw, start_time, ub=ub)
    try:
        img.add(points)
    except _NeedsFloat:
        img.close()
        img = NXtasImage(raw, start_time, integral=False, ub=ub)
        img.add(points)
    if summary is not None:
        img.finish(summary, end_time if end_time is not None else time.time())
    return img


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o).__name__)


def write_nxtas(path: str | Path, raw: Mapping[str, Any], points: list[dict], summary: dict | None = None,
                start_time: float | None = None, end_time: float | None = None, ub=None) -> Path:
    """Write an NXtas file of ``points`` (measurement records) atomically and durably."""
    path = Path(path)
    img = build_image(raw, points, time.time() if start_time is None else start_time, summary, end_time, ub)
    try:
        atomic_write(path, img.image(), durable=True)   # the umask decides, as for every run file
    finally:
        img.close()
    return path


def _start_time(folder: Path) -> float:
    """A run's start: when its config.json was written (it never changes afterwards)."""
    try:
        return (folder / "config.json").stat().st_mtime
    except OSError:
        return time.time()


def export_run(folder: str | Path, out: str | Path | None = None) -> tuple[Path, int, bool]:
    """Write the NXtas file of an existing run folder from its log (and summary, if the run finished).
    Returns (path, number of points, complete)."""
    from tasai.errors import UsageError
    from tasai.data.runlog import CONFIG, SUMMARY, read_records
    folder = Path(folder)
    if not (folder / CONFIG).is_file():
        raise UsageError(f"{folder}: not a tasai run folder (no {CONFIG})")
    raw = json.loads((folder / CONFIG).read_text())
    points = [r["data"] for r in read_records(folder) if r["kind"] == "measurement"]
    summary = json.loads((folder / SUMMARY).read_text()) if (folder / SUMMARY).is_file() else None
    end = (folder / SUMMARY).stat().st_mtime if summary is not None else None
    path = write_nxtas(Path(out) if out else folder / NXS, raw, points, summary, _start_time(folder), end)
    return path, len(points), summary is not None


def instrument_from_scan(scan) -> tuple[dict[str, Any], list[str]]:
    """An ``[instrument]`` table (InstrumentConfig fields) from what a facility file says, and notes for what
    it does not say (tasai's defaults stand in)."""
    i, notes = scan.instrument, []
    inst: dict[str, Any] = {"name": i.get("name") or scan.format,
                            "lattice": [scan.lattice[k] for k in ("a", "b", "c", "alpha", "beta", "gamma")]}
    if i.get("fixed_energy"):
        inst["efixed"] = float(i["fixed_energy"])
        inst["fixed"] = "ei" if i.get("fixed") == "Ei" else "ef"
        if not i.get("fixed"):
            notes.append("the fixed side (Ei or Ef) is not in the file: written as Ef")
    else:
        notes.append("no fixed energy in the file: NXtas's ei/ef use tasai's default 14.7 meV Ef")
    for k in ("mono_d", "ana_d"):
        if i.get(k):
            inst[k] = float(i[k])
    if isinstance(i.get("senses"), list) and len(i["senses"]) == 3:
        inst["senses"] = [int(x) for x in i["senses"]]
    col = i.get("collimation")
    if isinstance(col, list) and len(col) == 4 and all(isinstance(c, (int, float)) and c > 0 for c in col):
        inst["hcol"] = [float(c) for c in col]
    vcol = i.get("collimation_vertical")
    if isinstance(vcol, list) and len(vcol) == 4 and all(isinstance(c, (int, float)) and c > 0 for c in vcol):
        inst["vcol"] = [float(c) for c in vcol]
    for k, f in (("mono", "mono_mosaic"), ("sample", "sample_mosaic"), ("ana", "ana_mosaic")):
        v = (i.get("mosaic") or {}).get(k)
        if v:
            inst[f] = float(v)
    o = scan.orientation or {}
    if o.get("a_vector") and o.get("b_vector"):
        inst["orient1"], inst["orient2"] = list(o["a_vector"])[:3], list(o["b_vector"])[:3]
    elif scan.ub is not None:
        inv = np.linalg.inv(np.asarray(scan.ub, float))
        v1, v2 = inv @ [1.0, 0.0, 0.0], inv @ [0.0, 1.0, 0.0]
        inst["orient1"] = (v1 / np.max(np.abs(v1))).round(6).tolist()
        inst["orient2"] = (v2 / np.max(np.abs(v2))).round(6).tolist()
    return inst, notes


def export_data(paths, out: str | Path, norm: str | None = None, registry=None) -> tuple[Path, Any, list[str]]:
    """Write facility scan files (or a folder of them) as one NXtas file: (h, k, l, E) as recorded, the raw
    counts, the per-point monitor and count time, the intensity in the files' shared normalisation with its
    unit, the instrument, lattice and UB of the first file.  Returns (path, the PointSet, notes)."""
    from tasai.errors import UsageError
    from tasai.data.datafile import load_data
    ps = load_data(paths, norm=norm, registry=registry, run_id="export")
    if not ps.scans:
        raise UsageError(f"export --data: {ps.source} is {ps.format}, not a facility scan file (NXtas and tables "
                         "are already in tasai's formats)")
    tas = [s for s in ps.scans if s.is_tas]
    first = next((s for s in tas if s.instrument.get("fixed")), tas[0])     # the one that says most
    inst, notes = instrument_from_scan(first)
    for s in tas[1:]:
        if s.lattice != first.lattice:
            raise UsageError(f"{s.path}: lattice {s.lattice} differs from {first.path}'s {first.lattice}; export "
                             "files of one sample together")
    name = Path(first.path).stem if len(tas) == 1 else f"{Path(first.path).parent.name or 'data'}-{len(tas)}-scans"
    raw = {"run": {"name": name}, "instrument": inst,
           "data_files": {"files": ps.files, "normalisation": ps.norm.as_dict() if ps.norm else None,
                          "provenance": [s.provenance for s in tas], "notes": ps.notes + notes}}
    path = write_nxtas(Path(out), raw, ps.points, ub=first.ub)
    return path, ps, notes


class NexusObserver:
    """Keeps ``run.nxs`` of a run folder current: an observer of its :class:`tasai.data.runlog.RunLog`.  After
    every logged measurement the point is added to the in-memory NXtas image and the file is replaced by
    rename (fsynced at most every ``SYNC_INTERVAL`` s: a killed process loses nothing that was renamed, and
    ``log.jsonl`` is the fsynced record); the summary completes it, durably.  A failure to write never stops the run (the log is the record): it
    is reported once on stderr and as a warning in the log."""

    def __init__(self, log, path: str | Path | None = None):
        self.log = log
        self.folder = Path(log.folder)
        self.path = Path(path) if path else self.folder / NXS
        self.raw = log.config()
        self.start = _start_time(self.folder)
        self.points = [r["data"] for r in log.records() if r["kind"] == "measurement"]
        self.failed = False
        self.img: NXtasImage | None = None
        self._synced = -math.inf       # time.monotonic() of the last fsync
        for stale in self.folder.glob(f".{self.path.name}.*.tmp"):   # left by a kill mid-write
            try:
                stale.unlink()
            except OSError:
                pass
        self._guard(self._rebuild)

    def _rebuild(self, summary=None, end=None) -> None:
        if self.img is not None:
            self.img.close()
        self.img = build_image(self.raw, self.points, self.start, summary, end)
        self._put(durable=summary is not None)

    def record(self, kind: str, data: dict[str, Any]) -> None:
        if kind != "measurement":
            return
        self.points.append(data)

        def add():
            if self.img is None:
                return self._rebuild()
            try:
                self.img.add([data])
            except _NeedsFloat:
                return self._rebuild()
            self._put(durable=False)
        self._guard(add)

    def _put(self, durable: bool) -> None:
        """Replace run.nxs by the image; fsync when asked or when the last fsync is a second old."""
        now = time.monotonic()
        durable = durable or now - self._synced >= SYNC_INTERVAL
        atomic_write(self.path, self.img.image(), durable=durable)
        if durable:
            self._synced = now

    def on_summary(self, summary: dict[str, Any]) -> None:
        def finish():
            if self.img is None:
                return self._rebuild(summary, time.time())
            self.img.finish(summary, time.time())
            self._put(durable=True)
        self._guard(finish)

    def close(self) -> None:
        if self.img is not None:
            self.img.close()
            self.img = None

    def _guard(self, fn) -> None:
        try:
            fn()
        except Exception as exc:
            self.img = None        # rebuilt from all points at the next write
            if self.failed:
                return
            self.failed = True
            msg = f"{self.path}: NeXus file not written ({type(exc).__name__}: {exc}); " \
                  f"log.jsonl has every point: rebuild it with `tasai export {self.folder} --nexus`"
            print(f"tasai: warning: {msg}", file=sys.stderr)
            t = float(self.points[-1].get("finished_at", 0.0)) if self.points else 0.0
            try:
                self.log.append("event", {"type": "warning", "seq": len(self.points), "t": t,
                                          "data": {"event": "nexus_write_failed", "detail": msg}})
            except Exception:
                pass
