"""Data at facility scale for ``tasai fit`` (10^6 points and more): a columnar table reader and binning.

* :func:`read_table_columns` reads a plain CSV/TSV table (a header naming the columns as
  :mod:`tasai.data.datafile` accepts them, then numeric rows) straight into numpy columns - one ``loadtxt``
  call instead of a dict per row (10^6 rows: ~3 s and ~100 MB instead of ~1.5 GB of dicts).  It returns None
  for anything it does not cover (comment or blank lines, a phase column, empty cells, monitor-only rows): the
  per-row reader then reads the file and names any bad row.  A bad number here is found column-wise and named
  by row and line, as the per-row reader names it.
* :func:`bin_columns` combines the points of each (H, E) cell of a grid whose spacing is a fraction of the
  instrument's resolution (``tasai fit --bin FRACTION``, only when the user asks: it changes what is fitted).
  Counts and exposures add (a sum of Poisson counts is a Poisson count of the summed exposure: exact for the
  Poisson likelihood), the cell's position is the exposure-weighted mean of its points' (h, k, l, E); an
  intensity-only table combines by inverse variance.  The model is then evaluated at the cell's mean position,
  an approximation whose error is second order in the cell width (a quarter of the resolution width: the
  broadening within a cell is ~1/12 of the resolution variance).  The summary says what was done
  (``binning``: fraction, cell widths, points, cells).

Both are vectorised: no Python loop per point.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tasai.errors import UsageError

#: tables with more data rows than this take the columnar path of ``tasai fit`` (fewer: the per-row reader)
BIG = 5_000


@dataclass
class Columns:
    """Points as columns (all (N,) arrays); ``exposure`` NaN where the table has no counts (Gaussian path)."""
    h: np.ndarray
    k: np.ndarray
    l: np.ndarray
    E: np.ndarray
    counts: np.ndarray
    exposure: np.ndarray
    count_time: np.ndarray
    intensity: np.ndarray
    sigma: np.ndarray
    source: str
    format: str
    notes: list[str] = field(default_factory=list)
    binning: dict[str, Any] | None = None
    #: binned only: the weighted variance (meV^2) of the energies of each cell's points - an extra Gaussian
    #: smearing in E that the fit adds to the resolution's (averaging the model over the cell, to 2nd order)
    var_e: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.E)

    @property
    def hkl(self) -> np.ndarray:
        return np.column_stack([self.h, self.k, self.l])


def count_rows(path: Path) -> int:
    """Newlines in ``path`` (a cheap upper bound of its rows), read in 16 MB blocks."""
    n = 0
    with open(path, "rb") as f:
        while True:
            b = f.read(1 << 24)
            if not b:
                return n
            n += b.count(b"\n")


def read_table_columns(path: Path, nominal_time: float) -> Columns | None:
    """A plain numeric CSV/TSV table as :class:`Columns`, or None when it needs the per-row reader."""
    from tasai.data.datafile import ALIASES, _norm_name
    import csv
    with open(path, "r", encoding="utf-8", errors="strict") as f:
        header = f.readline()
        if not header.strip() or header.lstrip().startswith("#"):
            return None
        delim = "\t" if "\t" in header else ","
        cols = [c.strip() for c in next(csv.reader([header], delimiter=delim))]
        names = [_norm_name(c) for c in cols]
        where: dict[str, int] = {}
        for key, aliases in ALIASES.items():
            hits = [i for i, n in enumerate(names) if n in aliases]
            if len(hits) != 1:
                if len(hits) > 1:
                    return None
                continue
            where[key] = hits[0]
        if not all(k in where for k in ("h", "k", "l", "E")) or "phase" in where or "monitor" in where:
            return None
        if "count_time" not in where or ("counts" not in where and "intensity" not in where):
            return None
        if "intensity" in where and "sigma" not in where:
            return None
        keys = [k for k in ("h", "k", "l", "E", "counts", "intensity", "sigma", "count_time") if k in where]
        try:
            a = np.loadtxt(f, delimiter=delim, usecols=[where[k] for k in keys], ndmin=2, dtype=float,
                           comments=None)
        except (ValueError, IndexError):
            return None                     # a bad cell, a short row or a comment: the per-row reader names it
    if a.shape[0] == 0:
        return None
    col = {k: a[:, j] for j, k in enumerate(keys)}
    del a

    def refuse(mask: np.ndarray, key: str, what: str) -> None:
        bad = np.flatnonzero(mask)
        if len(bad):
            i = int(bad[0])
            cell = format(float(col[key][i]), "g")          # as the per-row reader quotes the cell
            raise UsageError(f"{path}: row {i + 1} (line {i + 2}): field {cols[where[key]]!r}: {cell!r} {what}")
    for k in keys:
        refuse(~np.isfinite(col[k]), k, "is not a finite number")
    t = col["count_time"]
    refuse(~(t > 0), "count_time", "must be > 0 s")
    if "intensity" in col:
        refuse(~(col["sigma"] > 0), "sigma", "must be > 0")
        inten, sigma = col["intensity"], col["sigma"]
        if "counts" in col:
            refuse(col["counts"] < 0, "counts", "must be >= 0")
            counts = col["counts"]
            with np.errstate(divide="ignore", invalid="ignore"):
                exposure = np.where(inten > 0, counts / np.where(inten > 0, inten, 1.0), t)
        else:
            counts = np.maximum(inten, 0.0) * t
            exposure = np.full(len(t), np.nan)
    else:
        counts = col["counts"]
        refuse(counts < 0, "counts", "must be >= 0")
        exposure = t.copy()
        inten = counts / t
        sigma = np.sqrt(np.maximum(counts, 1.0)) / t
        if "sigma" in col:
            refuse(~(col["sigma"] > 0), "sigma", "must be > 0")
            sigma = col["sigma"] / t
    unknown = [c for c, n in zip(cols, names) if not any(n in a_ for a_ in ALIASES.values())]
    return Columns(h=col["h"], k=col["k"], l=col["l"], E=col["E"], counts=counts, exposure=exposure, count_time=t,
                   intensity=inten, sigma=sigma, source=str(path), format="tsv" if delim == "\t" else "csv",
                   notes=[f"ignored columns: {unknown}"] if unknown else [])


def resolution_widths(cfg, cols: Columns, sample: int = 2000, seed: int = 0) -> tuple[float, float]:
    """(FWHM along the cut in r.l.u. of H, FWHM in meV): medians over up to ``sample`` reachable points of the
    Cooper-Nathans resolution (the energy width projected, the Q width the smaller of the longitudinal and
    transverse in-plane ones, converted to H with the cut's length in 1/Å)."""
    from tasai.physics.tas import b_matrix, model_from_config
    tas = model_from_config(cfg.instrument, cfg.window)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(cols), size=min(sample, len(cols)), replace=False)
    hkl, E = cols.hkl[idx], cols.E[idx]
    ok = tas.reachable_mask(hkl, E)
    if not ok.any():
        raise UsageError("--bin: none of the points is reachable by the configured instrument: no resolution to "
                         "bin to (check [instrument] and [window], or fit without --bin)")
    r = tas.resolution(hkl[ok], E[ok])
    cov = np.linalg.inv(r.matrix)                       # (n, 4, 4): Qx, Qy, E, Qz
    fwhm_q = 2.354820045 * np.sqrt(np.minimum(cov[:, 0, 0], cov[:, 1, 1]))
    fwhm_e = np.asarray(r.fwhm_e_projected, float)
    d = np.asarray(cfg.window.direction, float)
    qlen = 2 * math.pi * float(np.linalg.norm(b_matrix(cfg.instrument.lattice) @ d))   # 1/Å per unit H
    return float(np.median(fwhm_q)) / qlen, float(np.median(fwhm_e))


def bin_columns(cfg, cols: Columns, fraction: float) -> Columns:
    """Combine the points of each (H, E) cell of ``fraction`` x the resolution widths (see the module doc)."""
    from tasai.physics.window import Cut
    if not 0 < fraction <= 1:
        raise UsageError(f"--bin: {fraction:g}: give a fraction of the resolution width in (0, 1], e.g. 0.25")
    cut = Cut.from_config(cfg.window)
    hkl = cols.hkl
    H = cut.H_of(hkl)
    off = np.linalg.norm(hkl - cut.hkl(H), axis=1)
    if np.any(off > 1e-3):
        i = int(np.flatnonzero(off > 1e-3)[0])
        raise UsageError(f"--bin: point {i} (Q = {tuple(float(f'{x:.4g}') for x in hkl[i])}) is {off[i]:.3g} r.l.u. off "
                         f"the [window] cut: binning along the cut needs every point on it (fit without --bin)")
    wh, we = resolution_widths(cfg, cols)
    dH, dE = fraction * wh, fraction * we
    iH = np.floor((H - H.min()) / dH).astype(np.int64)
    iE = np.floor((cols.E - cols.E.min()) / dE).astype(np.int64)
    key = iH * (int(iE.max()) + 1) + iE
    cells, inv = np.unique(key, return_inverse=True)
    K = len(cells)
    poisson = bool(np.all(np.isfinite(cols.exposure)))
    if poisson:
        w = cols.exposure
        expo = np.bincount(inv, weights=w, minlength=K)
        counts = np.bincount(inv, weights=cols.counts, minlength=K)
        inten = counts / expo
        sigma = np.sqrt(np.maximum(counts, 1.0)) / expo
    else:
        w = 1.0 / cols.sigma ** 2
        wsum = np.bincount(inv, weights=w, minlength=K)
        inten = np.bincount(inv, weights=w * cols.intensity, minlength=K) / wsum
        sigma = 1.0 / np.sqrt(wsum)
        t = np.bincount(inv, weights=cols.count_time, minlength=K)
        counts = np.maximum(inten, 0.0) * t
        expo = np.full(K, np.nan)
    wn = np.bincount(inv, weights=w, minlength=K)
    mean = [np.bincount(inv, weights=w * x, minlength=K) / wn for x in (cols.h, cols.k, cols.l, cols.E)]
    var_e = np.maximum(np.bincount(inv, weights=w * cols.E ** 2, minlength=K) / wn - mean[3] ** 2, 0.0)
    out = Columns(h=mean[0], k=mean[1], l=mean[2], E=mean[3], counts=counts, exposure=expo,
                  count_time=np.bincount(inv, weights=cols.count_time, minlength=K), intensity=inten, sigma=sigma,
                  source=cols.source, format=cols.format, notes=list(cols.notes), var_e=var_e)
    out.binning = {"fraction": float(fraction), "dH_rlu": float(dH), "dE_meV": float(dE),
                   "resolution_fwhm_H_rlu": float(wh), "resolution_fwhm_E_meV": float(we),
                   "points": int(len(cols)), "cells": int(K),
                   "likelihood": "counts and exposures summed per cell" if poisson else
                   "inverse-variance mean per cell",
                   "smearing": "each cell's energy variance added to the resolution variance",
                   "what": f"{len(cols)} points binned into {K} cells of {fraction:g} x the resolution "
                           f"(dH = {dH:.3g} r.l.u., dE = {dE:.3g} meV; resolution FWHM {wh:.3g} r.l.u., {we:.3g} meV)"}
    return out


def dataset_from_columns(cols: Columns, cut):
    """A :class:`tasai.planning.policy.Dataset` of the columns (phase ``seed``, as the per-row reader labels a
    table), without a dict per point."""
    from tasai.planning.policy import Dataset
    d = Dataset.empty()
    d.hkl = cols.hkl
    d.H = cut.H_of(d.hkl)
    d.E = np.asarray(cols.E, float)
    d.I = np.asarray(cols.intensity, float)
    d.sigma = np.asarray(cols.sigma, float)
    d.count_time = np.asarray(cols.count_time, float)
    d.phase = ["seed"] * len(cols)
    d.falsification = np.zeros(len(cols), bool)
    d.counts = np.asarray(cols.counts, float)
    d.exposure = np.asarray(cols.exposure, float)
    return d


def records(cols: Columns, run_id: str, start: int = 0, stop: int | None = None):
    """Measurement records (plain dicts, the log's form) of rows ``start:stop``: a generator, so a log of 10^6
    points is written in chunks without holding 10^6 dicts."""
    stop = len(cols) if stop is None else stop
    poisson = np.isfinite(cols.exposure)
    for i in range(start, stop):
        rec = {"request_id": f"{run_id}-import-{i:07d}", "seq": i, "run_id": run_id, "h": float(cols.h[i]),
               "k": float(cols.k[i]), "l": float(cols.l[i]), "E": float(cols.E[i]), "counts": float(cols.counts[i]),
               "count_time": float(cols.count_time[i]), "monitor": None, "intensity": float(cols.intensity[i]),
               "sigma": float(cols.sigma[i]), "move_time": 0.0, "started_at": 0.0, "finished_at": 0.0,
               "angles": None, "instrument": "imported",
               "provenance": {"phase": "seed", "policy": "imported" if cols.binning is None else "imported+binned",
                              "auditor": None, "menu_id": None, "batch": None, "is_falsification_probe": False}}
        rec["exposure"] = float(cols.exposure[i]) if poisson[i] else None
        yield rec


def fit_columns(cfg, cols: Columns, *, registry=None, progress=None, on_batch=None,
                data_info: dict | None = None, updates: int = 1) -> dict[str, Any]:
    """Fit every candidate model to ``cols`` (the columnar :func:`tasai.data.fit.fit_points`): a table has no
    run history to replay, so the engine is updated ``updates`` times on growing halves of the data (the last on
    all of it) instead of once per ``run.batch_size`` rows (200 000 updates for 10^6 rows); the background is
    fitted (a table has no discovery part).  Returns the summary (with ``binning`` when the points were binned)."""
    from tasai.data.fit import summarise
    from tasai.inference import InferenceEngine, build_candidates
    from tasai.physics.tas import model_from_config
    from tasai.physics.window import Cut
    from tasai.plugins import default_registry
    import time as _time
    if not cfg.models:
        raise UsageError("models: tasai fit needs candidate [[models]] in the config")
    if len(cols) < 3:
        raise UsageError(f"--data: {len(cols)} points; a fit needs at least 3")
    progress = progress or (lambda msg: None)
    reg = registry or default_registry()
    progress(f"building the {len(cfg.models)} candidate models and the resolution of {len(cols)} points ...")
    cut = Cut.from_config(cfg.window)
    tas = model_from_config(cfg.instrument, cfg.window)
    t0 = _time.perf_counter()
    sig = np.asarray(tas.sigma_e(cols.hkl, cols.E), float)
    n_unreach = int(np.sum(~np.isfinite(sig)))
    if n_unreach:
        progress(f"note: {n_unreach} of {len(cols)} points are not reachable by the configured instrument: no "
                 "resolution broadening there")
    sig = np.nan_to_num(sig, nan=0.0)
    if cols.var_e is not None:      # a cell's spread of energies smears the model as a wider resolution would
        sig = np.sqrt(sig ** 2 + cols.var_e)
    progress(f"resolution widths of {len(cols)} points: {_time.perf_counter() - t0:.1f} s")
    engine = InferenceEngine(build_candidates(cfg, reg), cfg.inference, np.random.default_rng([cfg.run.seed, 1]),
                             explore=cfg.inference.explore, explore_polish=cfg.inference.explore_polish,
                             basin_dchi2=cfg.inference.basin_dchi2, systematic=cfg.instrument.noise.systematic)
    data = dataset_from_columns(cols, cut)
    sizes = sorted({max(3, len(cols) >> k) for k in range(max(1, updates) - 1, -1, -1)})
    state = None
    rng_order = np.random.default_rng([cfg.run.seed, 2]).permutation(len(cols)) if len(sizes) > 1 else None
    for bi, n in enumerate(sizes):
        t1 = _time.perf_counter()
        if n == len(cols):
            d, s = data, sig
        else:                          # a random subset (a table's row order may be a scan order)
            idx = np.sort(rng_order[:n])
            d, s = _subset(data, idx), sig[idx]
        progress(f"fit {bi + 1}/{len(sizes)}: {len(cfg.models)} models on {n} points ...")
        state = engine.update(d, s, batch_boundary=True)
        progress(f"fit {bi + 1}/{len(sizes)}: {n} points in {_time.perf_counter() - t1:.1f} s; leader {state.leader}")
        if on_batch is not None:
            on_batch({"batch": bi, "n_measurements": n, "posterior": dict(state.posterior), "leader": state.leader,
                      "evidence_ratio": float(state.evidence_ratio) if state.evidence_ratio is not None else None})
    progress("no discovery part in the data: the background is fitted")
    info = dict(data_info or {})
    extra: dict[str, Any] = {"run_id": info.pop("run_id", f"fit-{cfg.run.name}"),
                             "time": {"science_s": float(np.sum(cols.count_time)), "move_s": 0.0,
                                      "total_s": float(np.sum(cols.count_time))},
                             "data": info}
    if cols.binning is not None:
        extra["binning"] = cols.binning
    return summarise(state, cfg, data, {}, extra)


def _subset(d, idx: np.ndarray):
    from tasai.planning.policy import Dataset
    out = Dataset.empty()
    for name in ("H", "hkl", "E", "I", "sigma", "count_time", "falsification", "counts", "exposure"):
        v = getattr(d, name, None)
        if v is not None:
            setattr(out, name, np.asarray(v)[idx])
    out.phase = [d.phase[i] for i in idx]
    return out
