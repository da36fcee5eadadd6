"""Dispersion tables: measured mode energies E(Q) with errors, the form most spin-wave results are
published in (and what SpinW's ``fitspec`` and Sunny's band fits take).

A CSV or TSV file with a header line naming the columns (case-insensitive, any order)::

    # source: Szuszkiewicz et al., PRB 73, 104403 (2006), table I     <- '#' lines are kept as notes
    h, k, l, E, sigma_E, mode
    1.1, 0, 1.1, 12.3, 0.4, 1

* ``h``, ``k``, ``l`` (r.l.u.), ``E`` (meV; also ``en``, ``energy``, ``omega``), ``sigma_E`` (meV, > 0;
  also ``sigma``, ``dE``, ``err``, ``error``, ``sigma_e``);
* optional ``mode``: the 1-based index of the model mode the energy belongs to, counted upwards among the
  modes that carry weight at that Q; without it the energy is assigned to the nearest mode, one to one
  per Q (:mod:`tasai.inference.dispersion`);
* optional ``intensity``: kept with the point (drawn as the marker size), not fitted.

A bad file is one :class:`~tasai.errors.UsageError` line naming the file, the line and the field.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tasai.errors import UsageError

ALIASES = {"h": ("h", "qh"), "k": ("k", "qk"), "l": ("l", "ql"),
           "E": ("e", "en", "energy", "omega", "e_mev"),
           "sigma_E": ("sigma_e", "sigma", "de", "err", "error", "dE".lower(), "sigma_en", "e_err"),
           "mode": ("mode", "band", "branch"), "intensity": ("intensity", "i", "weight")}


@dataclass
class DispersionTable:
    """Measured mode energies: ``hkl`` (n, 3), ``E``, ``sigma`` (n,), ``mode`` (n,) int, 0 = unassigned,
    ``intensity`` (n,) (NaN without), ``notes`` (the file's '#' lines) and ``source`` (the path)."""
    hkl: np.ndarray
    E: np.ndarray
    sigma: np.ndarray
    mode: np.ndarray
    intensity: np.ndarray
    source: str = ""
    notes: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.E)

    def to_dict(self) -> dict:
        return {"source": self.source, "notes": list(self.notes),
                "points": [{"h": float(q[0]), "k": float(q[1]), "l": float(q[2]), "E": float(e),
                            "sigma_E": float(s), "mode": int(m) or None,
                            "intensity": None if not math.isfinite(i) else float(i)}
                           for q, e, s, m, i in zip(self.hkl, self.E, self.sigma, self.mode, self.intensity)]}


def looks_like_dispersion(path: str | Path) -> bool:
    """True for a CSV/TSV whose header has E and sigma_E but no counts / intensity-with-sigma columns of a
    measurement table (so ``--seed-data`` can tell the two kinds apart)."""
    try:
        cols = _header(Path(path))[0]
    except (UsageError, OSError, UnicodeDecodeError):
        return False
    low = {c.lower() for c in cols}
    if low & {"counts", "detector", "monitor", "time", "count_time"}:
        return False
    return _find(cols, "E") is not None and _find(cols, "sigma_E") is not None


def _find(cols: list[str], key: str) -> int | None:
    low = [c.strip().lower() for c in cols]
    for a in ALIASES[key]:
        if a in low:
            return low.index(a)
    return None


def _header(path: Path) -> tuple[list[str], str, int, list[str]]:
    notes = []
    with path.open(newline="") as fh:
        for n, line in enumerate(fh, 1):
            s = line.strip()
            if not s:
                continue
            if s.startswith("#"):
                notes.append(s.lstrip("#").strip())
                continue
            delim = "\t" if "\t" in s else ","
            return [c.strip() for c in next(csv.reader([s], delimiter=delim))], delim, n, notes
    raise UsageError(f"{path}: no header line (h, k, l, E, sigma_E)")


def load_dispersion(path: str | Path) -> DispersionTable:
    """Read a dispersion table (see the module doc); one UsageError line per problem."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--dispersion: {path}: no such file")
    cols, delim, hline, notes = _header(path)
    idx = {k: _find(cols, k) for k in ALIASES}
    for k in ("h", "k", "l", "E", "sigma_E"):
        if idx[k] is None:
            raise UsageError(f"{path}: line {hline}: the header {cols} has no {k} column (need h, k, l, E, sigma_E; "
                             f"optional mode, intensity)")
    rows = []
    with path.open(newline="") as fh:
        for n, line in enumerate(fh, 1):
            s = line.strip()
            if n <= hline or not s or s.startswith("#"):
                continue
            f = [x.strip() for x in next(csv.reader([s], delimiter=delim))]
            if len(f) < len(cols):
                raise UsageError(f"{path}: line {n}: {len(f)} fields, the header has {len(cols)}")
            vals = {}
            for key in ("h", "k", "l", "E", "sigma_E"):
                try:
                    v = float(f[idx[key]])
                except ValueError:
                    raise UsageError(f"{path}: line {n}: {cols[idx[key]]} = {f[idx[key]]!r} is not a number") from None
                if not math.isfinite(v):
                    raise UsageError(f"{path}: line {n}: {cols[idx[key]]} = {f[idx[key]]!r} must be finite")
                vals[key] = v
            if vals["sigma_E"] <= 0:
                raise UsageError(f"{path}: line {n}: {cols[idx['sigma_E']]} = {f[idx['sigma_E']]} must be > 0 (meV)")
            m = 0
            if idx["mode"] is not None and f[idx["mode"]] not in ("", "-", "nan"):
                try:
                    m = int(f[idx["mode"]])
                except ValueError:
                    raise UsageError(f"{path}: line {n}: mode = {f[idx['mode']]!r} must be a whole number >= 1 "
                                     f"(1 = the lowest mode with weight at that Q) or empty") from None
                if m < 1:
                    raise UsageError(f"{path}: line {n}: mode = {m} must be >= 1 (or empty: nearest mode)")
            inten = math.nan
            if idx["intensity"] is not None and f[idx["intensity"]] not in ("", "-"):
                try:
                    inten = float(f[idx["intensity"]])
                except ValueError:
                    raise UsageError(f"{path}: line {n}: intensity = {f[idx['intensity']]!r} is not a number") from None
            rows.append((vals["h"], vals["k"], vals["l"], vals["E"], vals["sigma_E"], m, inten))
    if not rows:
        raise UsageError(f"{path}: no data rows after the header")
    a = np.array(rows, float)
    return DispersionTable(hkl=a[:, :3], E=a[:, 3], sigma=a[:, 4], mode=a[:, 5].astype(int), intensity=a[:, 6],
                           source=str(path), notes=notes)


def fit_dispersion(cfg, table: DispersionTable, *, registry=None, progress=None, min_weight: float = 1e-3):
    """Fit every candidate model of ``cfg`` to ``table`` (:class:`tasai.inference.dispersion.DispersionFit`
    with the config's inference options and a generator from the run's seed); returns (summary, state,
    fitter).  The summary has the keys of a run's (``leader``, ``decisive``, ``evidence_ratio``,
    ``models.{name}.posterior|aic|chi2|params``) plus each model's covariance and the data's provenance."""
    from tasai.data.fit import state_summary
    from tasai.inference import build_candidates
    from tasai.inference.dispersion import DispersionFit
    from tasai.plugins import default_registry
    if not cfg.models:
        raise UsageError("models: tasai fit --dispersion needs candidate [[models]] in the config")
    models = build_candidates(cfg, registry or default_registry())
    fitter = DispersionFit(models, table.hkl, table.E, table.sigma, table.mode,
                           rng=np.random.default_rng(np.random.SeedSequence([cfg.run.seed, 30]).spawn(1)[0]),
                           n_starts=cfg.inference.n_starts, max_nfev=cfg.inference.max_nfev,
                           bound_tol=cfg.inference.bound_tol, min_weight=min_weight,
                           bound_penalty=cfg.inference.bound_penalty)
    state = fitter.fit(progress)
    out = state_summary(state, cfg.stop.decisive_ratio)
    for name, f in state.fits.items():
        out["models"][name].update({"free": list(f.free), "cov": np.asarray(f.cov).tolist(), "n": f.n,
                                    "at_bounds": list(f.at_bounds), "success": f.success})
    out.update({"kind": "dispersion", "statistic": "chi2 of mode energies (nearest mode, one to one per Q)",
                "n_energies": len(table), "n_q": int(len(fitter.uq)), "min_weight": min_weight,
                "data": {"file": table.source or None, "notes": table.notes}})
    return out, state, fitter


#: a candidate the dispersion table all but rules out keeps at least this prior weight in the run
PRIOR_FLOOR = 1e-6


def prior_overrides(cfg, summary: dict) -> list[str]:
    """``--set`` overrides that carry a dispersion fit into an autonomous run as prior knowledge: for each
    candidate, every fitted free parameter gets ``prior_mean`` = its fitted value (clipped into the bounds),
    ``prior_sigma`` = its stderr (at least 1e-3 of the range) and the fitted value as start (a parameter the
    table left at a bound only the start: a one-sided curvature is no Gaussian width); the model's
    prior is multiplied by its posterior weight from the table (floored at :data:`PRIOR_FLOOR`).  The run's
    config (``config.json``) then records exactly what the table contributed."""
    out = []
    for m in cfg.models:
        sm = summary["models"].get(m.name)
        if sm is None or not sm.get("success", True):
            continue
        for p, v in sm["params"].items():
            pc = m.params.get(p)
            if pc is None or pc.fixed or not v.get("free"):
                continue
            span = pc.max - pc.min
            mean = min(max(v["value"], pc.min), pc.max)
            if p in sm.get("at_bounds", []):
                out.append(f"models.{m.name}.params.{p}.value={mean!r}")
                continue
            se = v["stderr"]
            sig = max(se if se == se and se > 0 else span, 1e-3 * span)
            out += [f"models.{m.name}.params.{p}.prior_mean={mean!r}", f"models.{m.name}.params.{p}.prior_sigma={sig!r}",
                    f"models.{m.name}.params.{p}.value={mean!r}"]
        out.append(f"models.{m.name}.prior={max(m.prior * sm['posterior'], PRIOR_FLOOR * m.prior)!r}")
    return out
