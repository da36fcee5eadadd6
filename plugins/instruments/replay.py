"""``replay``: a folder of recorded scans becomes an instrument.

``factory(config, observation=None, seed=0, registry=None, window=None)`` with ``[instrument] driver = "replay"``
and ``[instrument.options]``:

* ``data``            the recorded experiment: a folder (every scan file in it, any format the readers handle) or
                      a list of files and folders;
* ``temperature``     optional ``[lo, hi]`` K: only points recorded in this range are offered;
* ``elastic_cutoff``  points with E below this many elastic FWHM (the projected Cooper-Nathans width at E = 0
                      at the point's Q) are not offered: the elastic line, Bragg tails (default 2.0; 0 = off);
* ``spurions``        known spurious energies not offered within ``spurion_width`` x the projected FWHM at
                      the point: ``"Ei=4Ef"`` (E = 3 Ef: incoherent elastic scattering of Ei = 4 Ef passed by
                      the analyser's second order) and ``"4Ei=9Ef"`` (E = 5/4 Ef: mono second order, analyser
                      third); default ``["Ei=4Ef"]``;
* ``tolerance_q`` / ``tolerance_e``  how close (r.l.u. / meV) a request must be to a recorded point
                      (defaults 1e-4, 1e-3: requests are for recorded positions, not near them).

What it offers and what it refuses

* The points it can measure are the recorded ones: every TAS point of the files that counted (normaliser > 0),
  inside the window's cut and ranges when a window is given, in the temperature range, and not excluded by
  the elastic and spurion rules.  ``describe()["candidate_points"]`` lists their (h, k, l, E) - positions only,
  never counts - so the planner's candidates are exactly these (in process and over the bus alike), and
  ``describe()["excluded"]`` says how many points of each scan were left out and why.
* A request for an offered point returns its recorded counts, monitor, count time, intensity (counts per the
  files' common preset, e.g. counts / 60 mcu) and sigma; each point once.  A second request for the same point
  (when it was recorded only once) is refused, naming the request that took it; a point recorded twice can be
  asked for twice.  A request that matches no recorded point, or an excluded one, is refused with the reason.
  The request's own count time or monitor is not used: the recording counted what it counted, and the
  measurement says so (``count_time``, ``monitor``).
* Move time comes from the instrument model (:class:`tasai.api.TASModel` of the config: the lattice, the
  scattering plane, the senses and the ``[instrument.motors]`` model) between the recorded positions; the
  recorded spectrometer angles of the file (A1-A6 where it has them) are returned with each measurement.
* The config must describe the instrument the files were recorded on: fixed ``efixed``, the lattice and the
  scattering senses are compared with every file at start-up and a mismatch is one error naming the key, the
  file and both values.
* A virtual clock: each measurement advances it by move time + the recorded count time; nothing sleeps.
  Idempotent by request id, like every driver.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (ConfigError, hookimpl, InstrumentConfig, InstrumentDriverSpec, Measurement,
                       MeasurementRequest, Position, RequestRefused, StatefulDriver, TASModel, validate_options,
                       WindowConfig)

#: the known incoherent-elastic spurions of a fixed-Ef PG spectrometer: name -> E / Ef
SPURIONS = {"Ei=4Ef": 3.0, "4Ei=9Ef": 1.25}
FWHM = 2.0 * np.sqrt(2.0 * np.log(2.0))


class ReplayOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    data: str | list[str] = Field(description="folder of recorded scans, or a list of files and folders")
    temperature: tuple[float, float] | None = Field(default=None, description="K: offer points recorded in this range")
    elastic_cutoff: float = Field(default=2.0, ge=0, description="E below this many elastic FWHM is not offered")
    spurions: list[str] = Field(default_factory=lambda: ["Ei=4Ef"], description=f"of {sorted(SPURIONS)}")
    spurion_width: float = Field(default=0.5, ge=0, description="half-width, in projected FWHM at the point, of "
                                 "the excluded band around a spurion")
    tolerance_q: float = Field(default=1e-4, gt=0, description="r.l.u.: a request matches a recorded point this close")
    tolerance_e: float = Field(default=1e-3, gt=0, description="meV")
    norm: str | None = Field(default=None, description="normalise by CHANNEL[:VALUE] instead of the files' common preset")


def load_recording(paths, norm: str | None = None):
    """Every TAS point of the recorded files: (points (list of measurement-field dicts), scans, refused, notes)."""
    from tasai.api import common_normalisation, read_paths, scan_points
    scans, refused = read_paths(paths)
    tas = [s for s in scans if s.is_tas]
    if not tas:
        raise ConfigError("instrument.options.data", f"no triple-axis scan in {paths!r} ({len(scans)} files read, "
                                                     f"{len(refused)} refused)")
    nm = common_normalisation(tas, norm)
    pts: list[dict] = []
    notes: list[str] = []
    for s in tas:
        s = _counted_rows(s, nm, notes)
        if s is None:
            continue
        try:
            pts.extend(scan_points(s, nm))
        except Exception as exc:        # a scan that cannot be normalised is named, not fatal
            notes.append(f"{s.path}: not offered: {exc}")
    return pts, tas, refused, nm, notes


def _counted_rows(scan, norm, notes: list[str]):
    """The scan without the rows that never counted (normaliser 0: a scan stopped before the point's count, the
    last row SPICE writes for an aborted scan); None when no row counted.  Each dropped row is noted."""
    import dataclasses
    col = scan.roles.get("monitor") if norm.mode == "monitor" else scan.roles.get("time")
    if col is None or col not in scan.data:
        return scan
    v = np.asarray(scan.data[col], float)
    keep = np.isfinite(v) & (v > 0)
    if keep.all():
        return scan
    lines = [int(x) for x in np.asarray(scan.lines)[~keep]]
    notes.append(f"{Path(scan.path).name}: {int((~keep).sum())} row(s) with {col} = 0 never counted (the scan was "
                 f"stopped), not offered (file line(s) {', '.join(map(str, lines))})")
    if not keep.any():
        return None
    return dataclasses.replace(scan, data={k: np.asarray(a)[keep] for k, a in scan.data.items()},
                               lines=np.asarray(scan.lines)[keep])


class Replay(StatefulDriver):
    name = "replay"

    def __init__(self, config: InstrumentConfig, observation=None, seed: int = 0, registry=None,
                 window: WindowConfig | Mapping | None = None):
        self.config = config.without_truth()
        opts = validate_options(ReplayOptions, config.options, where="instrument.options")
        self.options = opts
        if window is not None and not isinstance(window, WindowConfig):
            window = WindowConfig.model_validate(dict(window))
        self.window = window
        self.model = TASModel(self.config, cut_direction=None if window is None else window.direction)
        for s in opts["spurions"]:
            if s not in SPURIONS:
                raise ConfigError("instrument.options.spurions", f"unknown spurion {s!r}; known: {sorted(SPURIONS)}",
                                  value=s)
        paths = opts["data"] if isinstance(opts["data"], list) else [opts["data"]]
        for p in paths:
            if not Path(p).expanduser().exists():
                raise ConfigError("instrument.options.data", f"{p!r} does not exist", value=p)
        pts, scans, refused, nm, notes = load_recording([str(Path(p).expanduser()) for p in paths], opts["norm"])
        self._check_files(scans)
        self.norm = nm
        self.notes = notes
        self._points = pts
        self._offer()
        self._clock = 0.0
        h, k, l, E = config.start
        self._pos = Position(float(h), float(k), float(l), float(E))
        self._done: dict[str, Measurement] = {}
        self._taken: dict[int, str] = {}       # recorded point index -> the request id that took it

    # ------------------------------------------------------------------------------------ set-up

    def _check_files(self, scans) -> None:
        """The config must describe the spectrometer the files were recorded on."""
        c = self.config
        for s in scans:
            ins = s.instrument or {}
            fe = ins.get("fixed_energy")
            fixed = (ins.get("fixed") or "").lower()
            if fixed and fixed != c.fixed:
                raise ConfigError("instrument.fixed", f"{s.path} was recorded with fixed {fixed.upper()}, the "
                                                      f"config says {c.fixed!r}", value=c.fixed)
            if fe is not None and abs(float(fe) - c.efixed) > 0.05:
                raise ConfigError("instrument.efixed", f"{s.path} was recorded at {fixed or 'E'}fixed = {fe:g} meV, "
                                                       f"the config says {c.efixed:g}", value=c.efixed)
            lat = s.lattice
            if lat:
                file_lat = [lat[k] for k in ("a", "b", "c", "alpha", "beta", "gamma")]
                if not np.allclose(file_lat[:3], c.lattice[:3], rtol=2e-3) or \
                        not np.allclose(file_lat[3:], c.lattice[3:], atol=0.2):
                    raise ConfigError("instrument.lattice", f"{s.path} gives the lattice "
                                                            f"{[round(x, 4) for x in file_lat]}, the config says "
                                                            f"{list(c.lattice)}", value=list(c.lattice))
            sen = ins.get("senses")
            if sen and tuple(int(x) for x in sen) != tuple(c.senses):
                raise ConfigError("instrument.senses", f"{s.path} was recorded with senses {list(sen)}, the config "
                                                       f"says {list(c.senses)}", value=list(c.senses))

    def _offer(self) -> None:
        """Which recorded points are offered, and why each other one is not."""
        o = self.options
        pts = self._points
        n = len(pts)
        hkl = np.array([[p["h"], p["k"], p["l"]] for p in pts], float).reshape(n, 3)
        E = np.array([p["E"] for p in pts], float)
        self.hkl, self.E = hkl, E
        why: list[str | None] = [None] * n

        def drop(mask, reason):
            for i in np.flatnonzero(mask):
                if why[i] is None:
                    why[i] = reason(i) if callable(reason) else reason

        if o["temperature"] is not None:
            lo, hi = o["temperature"]
            T = np.array([p["source"].get("temperature", np.nan) for p in pts], float)
            drop(~((T >= lo) & (T <= hi)), lambda i: f"temperature: {T[i]:.4g} K outside [{lo:g}, {hi:g}]")
        w = self.window
        if w is not None:
            d = np.asarray(w.direction, float)
            rel = hkl - np.asarray(w.origin, float)
            H = rel @ d / float(d @ d)
            off = np.linalg.norm(rel - H[:, None] * d, axis=1)
            drop(off > 0.005, lambda i: f"off the cut: Q = ({hkl[i, 0]:g}, {hkl[i, 1]:g}, {hkl[i, 2]:g}) is "
                                        f"{off[i]:.3g} r.l.u. from the window's line")
            drop((H < w.h_min - 1e-3) | (H > w.h_max + 1e-3),
                 lambda i: f"outside the window: H = {H[i]:.4g} not in [{w.h_min:g}, {w.h_max:g}]")
            drop((E < w.e_min - 1e-9) | (E > w.e_max + 1e-9),
                 lambda i: f"outside the window: E = {E[i]:.4g} meV not in [{w.e_min:g}, {w.e_max:g}]")
        r = self.model.reachable(hkl, E)
        beam = np.array(["direct beam" in (x or "") for x in r.reasons])
        drop(~r.ok & beam, lambda i: f"direct beam: {r.reasons[i]}")
        drop(~r.ok, lambda i: f"not reachable in the config's instrument: {r.reasons[i]}")
        self._reach_reasons = r.reasons
        ok = np.array([x is None for x in why])
        fw0 = np.full(n, np.nan)
        fwE = np.full(n, np.nan)
        if ok.any():
            idx = np.flatnonzero(ok)
            zero = np.zeros(len(idx))
            r0 = self.model.reachable(hkl[idx], zero).ok
            res0 = self.model.resolution(hkl[idx], zero)
            fw0[idx] = np.where(r0, res0.fwhm_e_projected, np.nan)
            fwE[idx] = self.model.resolution(hkl[idx], E[idx]).fwhm_e_projected
        cut = o["elastic_cutoff"]
        if cut > 0:
            with np.errstate(invalid="ignore"):
                drop(ok & (E < cut * np.nan_to_num(fw0, nan=np.inf)),
                     lambda i: f"elastic line: E = {E[i]:.3g} meV < {cut:g} x elastic FWHM {fw0[i]:.3g} meV")
        ef = self.config.efixed
        for s in o["spurions"]:
            es = SPURIONS[s] * ef
            with np.errstate(invalid="ignore"):
                drop(ok & (np.abs(E - es) <= o["spurion_width"] * fwE),
                     lambda i, s=s, es=es: f"spurion {s}: E = {E[i]:.4g} meV within {o['spurion_width']:g} x FWHM "
                                           f"({fwE[i]:.3g} meV) of {es:.4g} meV")
        self.excluded_reason = why
        self.offered = np.array([x is None for x in why])
        self.elastic_fwhm = fw0

    # ------------------------------------------------------------------------------------ matching

    def _match(self, req: MeasurementRequest) -> int:
        o = self.options
        dq = np.max(np.abs(self.hkl - np.array([req.h, req.k, req.l])), axis=1)
        de = np.abs(self.E - req.E)
        near = np.flatnonzero((dq <= o["tolerance_q"]) & (de <= o["tolerance_e"]))
        where = f"(h, k, l, E) = ({req.h:g}, {req.k:g}, {req.l:g}, {req.E:g})"
        if len(near) == 0:
            i = int(np.argmin(dq / o["tolerance_q"] + de / o["tolerance_e"])) if len(dq) else None
            hint = "" if i is None else (f"; the nearest recorded point is ({self.hkl[i, 0]:g}, {self.hkl[i, 1]:g}, "
                                         f"{self.hkl[i, 2]:g}, {self.E[i]:g})")
            raise RequestRefused(f"{where} was not recorded: the replay instrument can measure only the recorded "
                                 f"points{hint}", req.id)
        offered = [i for i in near if self.offered[i]]
        if not offered:
            raise RequestRefused(f"{where} was recorded but is not offered: {self.excluded_reason[near[0]]}", req.id)
        free = [i for i in offered if i not in self._taken]
        if not free:
            raise RequestRefused(f"{where} was recorded {len(offered)} time(s) and already measured (request "
                                 f"{self._taken[offered[-1]]!r}): each recorded point can be measured once", req.id)
        return int(free[0])

    # ------------------------------------------------------------------------------------ interface

    def measure(self, request: MeasurementRequest | Mapping) -> Measurement:
        req = request if isinstance(request, MeasurementRequest) else MeasurementRequest.model_validate(dict(request))
        old = self._done.get(req.id)
        if old is not None:
            if not np.allclose([old.h, old.k, old.l, old.E], [req.h, req.k, req.l, req.E], atol=1e-9):
                raise RequestRefused(f"request id {req.id!r} was already measured at a different point; ids must be "
                                     "unique", req.id)
            return old
        i = self._match(req)
        p = self._points[i]
        hkl = self.hkl[i:i + 1]
        E = self.E[i:i + 1]
        move = float(self.model.move_time(self._pos, hkl, E)[0])
        if not np.isfinite(move):
            raise RequestRefused("move time is not finite (the target cannot be set)", req.id)
        t = float(p["count_time"])
        start = self._clock
        self._clock = start + move + t
        ang = p.get("angles")
        if not ang and self.model.kinematics_kind == "tas":
            ang = {m: float(v[0]) for m, v in self.model.angles(hkl, E).items()}
        self._pos = Position(float(hkl[0, 0]), float(hkl[0, 1]), float(hkl[0, 2]), float(E[0]), ang)
        src = p["source"]
        fields: dict[str, Any] = dict(
            request_id=req.id, seq=req.seq, run_id=req.run_id, h=req.h, k=req.k, l=req.l, E=req.E,
            counts=float(p["counts"]), count_time=t, monitor=p.get("monitor"), intensity=float(p["intensity"]),
            sigma=float(p["sigma"]), move_time=move, started_at=start, finished_at=self._clock, angles=ang,
            instrument=self.config.name, provenance=req.provenance)
        if "exposure" in Measurement.model_fields:
            fields["exposure"] = float(src["norm"]["exposure"])
        if "source" in Measurement.model_fields:
            fields["source"] = src
        m = Measurement(**fields)
        self._done[req.id] = m
        self._taken[i] = req.id
        return m

    def sync(self, position: Position, clock: float, done: dict[str, Measurement] | None = None) -> None:
        """A resumed run: position and clock as logged, and every logged measurement takes its point again."""
        super().sync(position, clock, done)
        self._taken = {}
        for rid, m in (self._done or {}).items():
            dq = np.max(np.abs(self.hkl - np.array([m.h, m.k, m.l])), axis=1)
            de = np.abs(self.E - m.E)
            for j in np.flatnonzero((dq <= self.options["tolerance_q"]) & (de <= self.options["tolerance_e"])):
                if self.offered[j] and j not in self._taken:
                    self._taken[int(j)] = rid
                    break

    def candidate_points(self) -> np.ndarray:
        """(N, 4) h, k, l, E of the offered recorded points (positions only)."""
        idx = np.flatnonzero(self.offered)
        return np.column_stack([self.hkl[idx], self.E[idx]])

    def exclusions(self) -> list[dict[str, Any]]:
        """Per scan file: points recorded, offered, and the points left out with their reasons (counted)."""
        out: dict[str, dict[str, Any]] = {}
        for p, why in zip(self._points, self.excluded_reason):
            src = p["source"]
            key = str(src.get("scan") if src.get("scan") is not None else src.get("file"))
            row = out.setdefault(key, {"scan": src.get("scan"), "file": Path(src["file"]).name, "recorded": 0,
                                       "offered": 0, "excluded": {}})
            row["recorded"] += 1
            if why is None:
                row["offered"] += 1
            else:
                kind = why.split(":")[0]
                row["excluded"][kind] = row["excluded"].get(kind, 0) + 1
        return list(out.values())

    def describe(self) -> dict[str, Any]:
        """What the instrument is and what it can measure (positions, never counts)."""
        return {"name": self.name, "instrument": self.config.name, "model": self.model.describe(),
                "data": self.options["data"], "normalisation": self.norm.as_dict(),
                "n_recorded": len(self._points), "n_offered": int(self.offered.sum()),
                "rules": {k: self.options[k] for k in ("temperature", "elastic_cutoff", "spurions", "spurion_width")},
                "candidate_points": self.candidate_points().tolist(), "measure_once": True,
                "excluded": self.exclusions(), "notes": list(self.notes)}


def make(config: InstrumentConfig, observation=None, seed: int = 0, registry=None, window=None) -> Replay:
    return Replay(config, observation=observation, seed=seed, registry=registry, window=window)


@hookimpl
def tasai_instrument_drivers():
    yield InstrumentDriverSpec(
        name="replay", factory=make, options=ReplayOptions,
        summary="a recorded experiment as an instrument: the recorded points, each once, with their recorded "
                "counts; moves from the motor model")
