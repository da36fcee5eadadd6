"""tasai behind NICOS's ``qaiscan``: a server of the ARIANE protocol (optional extra ``ariane``: pyzmq).

NICOS ships ``qaiscan``/``qaigrid`` (``nicos_mlz/panda/ariane_commands.py``) for the JCNS ARIANE planner: the
experiment device's ``ariane_host`` names a ZeroMQ REP server, and NICOS sends it requests of four frames
``[b"ARIANE", b"", ACTION, JSON]`` and expects ``[b"ARIANE", b"", ACTION, JSON]`` back, the JSON carrying
``success`` (and ``error`` when false; ``busy: true`` makes NICOS wait 1 s and send the same request again).

Actions, as NICOS sends them:

``ping``                  -> ``version``
``reset``                 the plane: ``offset`` (4: h, k, l, E), ``axes`` (2 x 4), ``limits`` (2 x [lo, hi]) and
                          NICOS's own ``level_backgr``, ``thresh_intens``, ``travel_cost_max`` (recorded, unused)
``result``                ``locs`` (plane coordinates of measured points), ``counts`` ([[detector, monitor]]),
                          ``travel_time``, ``counting_time`` (wall seconds), and NICOS's fixed ellipses
``next_loc``              -> ``loc`` (plane coordinates) and ``stop``
``problem_locs``          ``locs`` NICOS cannot measure (``instrument.isAllowed`` said no) with ellipses
``heuris_experi_param``   -> ``level_backgr``, ``thresh_intens`` (counts; None = not determined)
``stop``                  the scan ended

A plane location ``loc = (a, b)`` is the point ``offset + a * axes[0] + b * axes[1]`` in (h, k, l, E), and a
position goes back to its location by the least-squares inverse ``(W^T W)^-1 W^T (pos - offset)`` with
``W = axes^T`` - exactly NICOS's ``_loc2pos``/``_pos2loc`` (:class:`Plane`).  tasai plans in a Q-E plane: one
axis along a Q direction at constant E, the other along E at constant Q (the plane becomes the run's ``[window]``
cut; the config's ``n_h``/``n_e`` set the candidate grid).

What the server does with a scan (:class:`ArianeService`):

* ``reset`` starts a run (a run folder under ``--out``, like ``tasai run``'s: the log, checkpoints, NXtas, the
  summary).  The points NICOS measured before it first asks (its initial grid, ``initscans`` points) arrive as
  ``result`` s: each is written at once to the run folder's ``seed_data.json`` (by rename, fsynced: the file
  ``tasai run --seed-data`` writes, which the log verifier knows as points never requested) and becomes the
  run's phase-``seed`` batch (policy ``ariane-initial``) when planning starts.
* The first ``next_loc`` starts tasai's controller (discovery -> inference -> refinement, audits, stopping rule:
  any tasai config) in a worker thread.  Each request the controller makes is logged before NICOS is told
  about it, answered by the ``result`` whose location matches it (``match_tol`` of each axis' span), and refused
  (logged, with NICOS's reason) by ``problem_locs``; a refused location and its neighbourhood - NICOS's ellipse
  - leave the planner's candidates, so it is never proposed again.  While the planner is still planning, a
  ``next_loc`` is answered ``busy`` after ``busy_after`` seconds, and NICOS asks again.
* ``next_loc`` answers ``stop: true`` once the controller has finished (budget, decisive and precise, time
  limit...); NICOS's ``stop`` (its ``maxpoints``/``maxtime``, or a user's stop) ends the run with stop reason
  ``stopped by NICOS``.
* Killed (even with kill -9) and started again with the same ``--out``, the server resumes the unfinished run
  from its log (``tasai resume`` semantics: verified, replayed, nothing measured twice) and answers ``busy``
  until it is ready; the request NICOS was measuring is answered by NICOS's next ``result``.  Within NICOS's
  5 s reply window a restart is invisible to ``qaiscan``; a longer outage ends the scan with NICOS's
  ``No reply from ARIANE``, and ``qaiscan(..., initscans=[-1])`` starts again from the points counted.

Counts become intensities as the other drivers' counts do (:func:`tasai.physics.noise` rules): per second of
the request's count time (the ``t=`` preset given to ``qaiscan`` must be the config's ``run.count_time``; the
monitor NICOS reports is kept in the record), or per monitor when ``monitor_rate`` (monitor counts per second)
is given.

Security: ``qaiscan`` has no credentials to offer, so the server binds loopback by default; any other address
needs an allow list of client addresses (``allow``: a ZeroMQ ZAP handler refuses every other peer before a
frame reaches the server) or the explicit, warned ``insecure_open``.
"""
from __future__ import annotations

import json
import math
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from tasai.errors import TasaiError, UsageError

ID = b"ARIANE"
ACTIONS = ("ping", "reset", "result", "next_loc", "problem_locs", "heuris_experi_param", "stop")
DEFAULT_PORT = 11657
INSTALL_HINT = "install the optional extra: pip install 'tasai[ariane]' (pyzmq)"
PLANE_FILE = "ariane.json"
PROBLEM_REASON = "NICOS cannot measure this point"
MAX_FRAME = 1 << 20          # bytes: NICOS's largest message (a 31 x 31 travel-cost grid) is ~50 kB


class ProtocolError(TasaiError):
    """A request the server cannot act on: answered ``success: false`` with this text; the server stays up."""


def _zmq():
    try:
        import zmq
    except ImportError:  # pragma: no cover - depends on the environment
        raise UsageError(f"tasai ariane needs pyzmq: {INSTALL_HINT}") from None
    return zmq


# ---------------------------------------------------------------------------------------------- the plane


class Plane:
    """NICOS's measurement plane: ``pos = offset + W @ loc`` with ``W = axes^T`` (4 x 2), inverted by least
    squares, locations clipped to the limits (as ``ariane_commands.QAIScan._pos2loc``)."""

    def __init__(self, offset: Sequence[float], axes: Sequence[Sequence[float]], limits: Sequence[Sequence[float]]):
        self.offset = np.asarray(offset, float).reshape(4)
        self.W = np.asarray(axes, float).reshape(2, 4).T
        self.limits = np.asarray(limits, float).reshape(2, 2)
        if not (np.all(np.isfinite(self.offset)) and np.all(np.isfinite(self.W)) and np.all(np.isfinite(self.limits))):
            raise ProtocolError("reset: offset, axes and limits must be finite numbers")
        if np.linalg.matrix_rank(self.W) < 2:
            raise ProtocolError(f"reset: the two axes {self.W.T.tolist()} do not span a plane")
        self.limits.sort(axis=1)
        self._inv = np.linalg.inv(self.W.T @ self.W) @ self.W.T

    @classmethod
    def from_reset(cls, data: Mapping[str, Any]) -> "Plane":
        if data.get("mode", "single") != "single":
            raise ProtocolError(f"reset: mode {data.get('mode')!r} is not supported (tasai serves mode 'single')")
        missing = [k for k in ("axes", "limits") if k not in data]
        if missing:
            raise ProtocolError(f"reset: missing {missing} (NICOS sends mode, axes, offset and limits)")
        try:
            return cls(data.get("offset", [0, 0, 0, 0]), data["axes"], data["limits"])
        except (TypeError, ValueError) as exc:
            raise ProtocolError(f"reset: axes must be 2 x 4, offset 4 and limits 2 x 2 numbers ({exc})") from None

    def pos(self, loc) -> np.ndarray:
        """(N, 4) positions (h, k, l, E) of (N, 2) locations."""
        loc = np.asarray(loc, float).reshape(-1, 2)
        return self.offset + loc @ self.W.T

    def loc(self, pos) -> np.ndarray:
        """(N, 2) locations of (N, 4) positions, clipped to the limits."""
        pos = np.asarray(pos, float).reshape(-1, 4)
        loc = (pos - self.offset) @ self._inv.T
        return np.clip(loc, self.limits[:, 0], self.limits[:, 1])

    def span(self) -> np.ndarray:
        return self.limits[:, 1] - self.limits[:, 0]

    def axes_roles(self) -> tuple[int, int]:
        """(index of the Q axis, index of the E axis); a plane that is not Q-E is refused."""
        q_only = [i for i in range(2) if self.W[3, i] == 0 and np.any(self.W[:3, i] != 0)]
        e_only = [i for i in range(2) if self.W[3, i] != 0 and np.all(self.W[:3, i] == 0)]
        if len(q_only) != 1 or len(e_only) != 1:
            raise ProtocolError(f"reset: tasai plans in a Q-E plane (one axis along Q at constant E, one along E at "
                                f"constant Q); these axes are {self.W.T.tolist()}")
        return q_only[0], e_only[0]

    def window(self, base: Mapping[str, Any]) -> dict[str, Any]:
        """The ``[window]`` table of this plane (the base's grid sizes kept)."""
        iq, ie = self.axes_roles()
        e0, de = float(self.offset[3]), float(self.W[3, ie])
        e_lo, e_hi = sorted((e0 + de * self.limits[ie, 0], e0 + de * self.limits[ie, 1]))
        return {**{k: base[k] for k in ("n_h", "n_e") if k in base},
                "origin": [float(x) for x in self.offset[:3]], "direction": [float(x) for x in self.W[:3, iq]],
                "h_min": float(self.limits[iq, 0]), "h_max": float(self.limits[iq, 1]),
                "e_min": float(e_lo), "e_max": float(e_hi)}

    def to_json(self) -> dict[str, Any]:
        return {"offset": self.offset.tolist(), "axes": self.W.T.tolist(), "limits": self.limits.tolist()}


# ---------------------------------------------------------------------------------------------- NICOS as the instrument


class _Pending:
    __slots__ = ("req", "loc", "served", "outcome")

    def __init__(self, req, loc):
        self.req, self.loc, self.served, self.outcome = req, loc, False, None


class _QaiscanInstrument:
    """The controller's instrument: each request waits for NICOS to ask for it (``next_loc``) and to report it
    (``result``), or to refuse it (``problem_locs``)."""

    name = "nicos-qaiscan"

    def __init__(self, model, cfg, plane: Plane, cv: threading.Condition, monitor_rate: float | None):
        from tasai.instrument import Position
        self.model, self.cfg, self.plane, self.cv = model, cfg, plane, cv
        self.monitor_rate = monitor_rate
        h, k, l, E = cfg.instrument.start
        self._pos = Position(float(h), float(k), float(l), float(E))
        self._clock = 0.0
        self.pending: _Pending | None = None
        self.closing: str | None = None

    # -- the controller side (worker thread)
    def measure(self, req):
        from tasai.errors import RequestRefused
        loc = self.plane.loc([[req.h, req.k, req.l, req.E]])[0]
        with self.cv:
            if self.closing:
                raise RequestRefused(self.closing, req.id)
            p = self.pending = _Pending(req, loc)
            self.cv.notify_all()
            while p.outcome is None and not self.closing:
                self.cv.wait()
            self.pending = None
            self.cv.notify_all()
            out = p.outcome
        if out is None:
            raise RequestRefused(self.closing, req.id)
        if isinstance(out, str):
            raise RequestRefused(out, req.id)
        return self.measurement(req, out)

    def measurement(self, req, out: Mapping[str, Any]):
        """The Measurement of a ``result`` entry for request ``req`` (or an initial point when ``req`` is None:
        the caller passes the record fields)."""
        from tasai.instrument import Position
        from tasai.messages import Measurement
        h, k, l, E = (float(x) for x in self.plane.pos([out["loc"]])[0])
        inten, sig, t = counts_to_intensity(out["counts"], out.get("monitor"), float(req.count_time),
                                            self.cfg.instrument.noise, self.monitor_rate)
        move = max(0.0, float(out.get("travel_time") or 0.0))
        start = self._clock
        self._clock = start + move + t
        m = Measurement(request_id=req.id, seq=req.seq, run_id=req.run_id, h=h, k=k, l=l, E=E,
                        counts=float(out["counts"]), count_time=t, monitor=out.get("monitor"), intensity=inten,
                        sigma=sig, move_time=move, started_at=start, finished_at=self._clock, instrument=self.name,
                        provenance=req.provenance, source=_source(out))
        self._pos = Position(h, k, l, E)
        return m

    def position(self):
        return self._pos

    def clock(self) -> float:
        return self._clock

    def sync(self, position, clock, done=None) -> None:
        # the spectrometer stands where NICOS left it; adopt the run's clock
        self._clock = max(self._clock, float(clock))

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "plane": self.plane.to_json()}

    def close(self) -> None:
        pass


def _source(out: Mapping[str, Any]) -> dict[str, Any]:
    return {"system": "nicos-qaiscan", "loc": [float(x) for x in out["loc"]], "counts": float(out["counts"]),
            "monitor": out.get("monitor"), "travel_time": out.get("travel_time"),
            "counting_time": out.get("counting_time")}


def counts_to_intensity(counts: float, monitor: float | None, count_time: float, noise,
                        monitor_rate: float | None = None) -> tuple[float, float, float]:
    """(intensity, sigma, count time) of a detector count: per second of ``count_time``, or - with
    ``monitor_rate`` and a monitor count - per second of ``monitor / monitor_rate``.  Sigma is the Poisson rule
    of :mod:`tasai.physics.noise` with the configured systematic fraction and floor."""
    t = float(count_time)
    if monitor_rate and monitor:
        t = float(monitor) / float(monitor_rate)
    from tasai.physics.noise import intensity_from_counts
    inten, sig = intensity_from_counts(float(counts), t, noise)
    return float(inten), float(sig), t


# ---------------------------------------------------------------------------------------------- the service


class ArianeService:
    """The planner behind the protocol: one run per ``reset`` (see the module docstring).

    ``cfg`` is the experiment config (candidates, observation, instrument model, stopping...); its ``[window]``
    is replaced by each scan's plane.  ``out`` is the folder the runs are written under (``scan-001`` ...);
    an unfinished run found there is resumed at start-up."""

    def __init__(self, cfg, out: str | os.PathLike, *, registry=None, monitor_rate: float | None = None,
                 busy_after: float = 0.5, match_tol: float = 0.01, progress: Callable[[str], None] | None = None,
                 resume: bool = True):
        self.cfg = cfg.without_truth()
        self.out = Path(out)
        self.reg = registry
        self.monitor_rate = monitor_rate
        self.busy_after = float(busy_after)
        self.match_tol = float(match_tol)
        self.progress = progress or (lambda msg: None)
        self.cv = threading.Condition()
        self.run: _Run | None = None
        if resume:
            folder = self._unfinished()
            if folder is not None:
                self.run = _Run.resume(self, folder)

    # ---------------------------------------------------------------- runs
    def _folders(self) -> list[Path]:
        if not self.out.is_dir():
            return []
        return sorted(p for p in self.out.iterdir() if p.is_dir() and (p / PLANE_FILE).is_file())

    def _unfinished(self) -> Path | None:
        folders = self._folders()
        if folders and not (folders[-1] / "summary.json").is_file():
            return folders[-1]
        return None

    def _next_folder(self) -> Path:
        n = 1 + max([int(p.name.rsplit("-", 1)[-1]) for p in self._folders() if p.name.rsplit("-", 1)[-1].isdigit()],
                    default=0)
        return self.out / f"scan-{n:03d}"

    # ---------------------------------------------------------------- actions
    def handle(self, action: str, data: Mapping[str, Any]) -> dict[str, Any]:
        if action == "ping":
            from tasai import __version__
            return {"success": True, "version": f"tasai {__version__} (ARIANE protocol)"}
        if action == "reset":
            return self.reset(data)
        if action == "heuris_experi_param":
            return self.heuristics()
        run = self.run
        if run is None:
            if action == "stop":
                return {"success": True}
            raise ProtocolError(f"{action}: no scan in progress (NICOS sends reset first)")
        if action == "result":
            return run.result(data)
        if action == "next_loc":
            return run.next_loc()
        if action == "problem_locs":
            return run.problem_locs(data)
        if action == "stop":
            # answered at once (NICOS waits 5 s for a reply); the run finishes - fits, summary - in the background
            run.stop("stopped by NICOS", "NICOS ended the qaiscan (its maxpoints/maxtime, or a stop)", timeout=0)
            return {"success": True}
        raise ProtocolError(f"unknown action {action!r}; the ARIANE actions are {list(ACTIONS)}")

    def reset(self, data: Mapping[str, Any]) -> dict[str, Any]:
        plane = Plane.from_reset(data)
        plane.axes_roles()
        if self.run is not None and not self.run.finished:
            self.run.stop("stopped by NICOS", "NICOS started a new scan (reset)", timeout=3.0)
        self.run = _Run.start(self, plane, dict(data))
        return {"success": True}

    def heuristics(self) -> dict[str, Any]:
        """Background level and an upper threshold in counts, from the points of the current scan: the level is
        the median of the lower half of the counts (None below 4 points); tasai never clips strong counts, so the
        threshold is None (not determined)."""
        run = self.run
        counts = run.counts() if run is not None else []
        level = None
        if len(counts) >= 4:
            c = np.sort(np.asarray(counts, float))
            level = float(np.median(c[: max(2, len(c) // 2)]))
        return {"success": True, "level_backgr": level, "thresh_intens": None}

    def wait(self, timeout: float = 60.0) -> bool:
        """Wait until the current scan's run has finished (its summary written); False on timeout."""
        run, end = self.run, time.monotonic() + timeout
        if run is None:
            return True
        with self.cv:
            while not run.finished and time.monotonic() < end:
                self.cv.wait(max(0.0, end - time.monotonic()))
            return run.finished

    def close(self, timeout: float = 30.0) -> None:
        """Finish the scan in progress (the point being waited for is not measured) and wait for its summary."""
        run = self.run
        if run is not None and not run.finished:
            if run._stop_request is None:
                run.stop("stopped", "the ARIANE server was shut down", timeout=timeout)
            else:
                self.wait(timeout)


class _Run:
    """One qaiscan: the plane, its run folder, the initial points and the controller thread."""

    def __init__(self, svc: ArianeService, plane: Plane, folder: Path, cfg, log, reset: Mapping[str, Any]):
        from tasai.physics.tas import model_from_config
        self.svc, self.plane, self.folder, self.cfg, self.log = svc, plane, folder, cfg, log
        self.cv = svc.cv
        self.reset_data = dict(reset)
        self.model = model_from_config(cfg.instrument, cfg.window)
        self.inst = _QaiscanInstrument(self.model, cfg, plane, self.cv, svc.monitor_rate)
        self.initial: list[dict[str, Any]] = []        # measurement records of NICOS's own initial points
        self.unsolicited = 0
        self.ctl = None
        self.thread: threading.Thread | None = None
        self._stop_request: tuple[str, str] | None = None
        self.finished = False
        self.error: BaseException | None = None
        self.result_obj = None

    # -- creation
    @classmethod
    def start(cls, svc: ArianeService, plane: Plane, reset: Mapping[str, Any]) -> "_Run":
        from tasai.config import validate_config
        from tasai.data.runlog import RunLog
        raw = svc.cfg.model_dump(mode="json")
        raw["window"] = plane.window(raw.get("window") or {})
        cfg = validate_config(raw)
        folder = svc._next_folder()
        side = {PLANE_FILE: json.dumps({"plane": plane.to_json(), "reset": _jsonable(reset)}, indent=1)}
        log = RunLog.create(folder, cfg.model_dump(mode="json"), None, files=side)
        run = cls(svc, plane, folder, cfg, log, reset)
        svc.progress(f"ARIANE scan started: {folder} (window {raw['window']})")
        return run

    @classmethod
    def resume(cls, svc: ArianeService, folder: Path) -> "_Run":
        from tasai.config import validate_config
        from tasai.data.runlog import RunLog
        side = json.loads((folder / PLANE_FILE).read_text())
        plane = Plane(side["plane"]["offset"], side["plane"]["axes"], side["plane"]["limits"])
        log = RunLog.open(folder)
        cfg = validate_config(log.config())
        run = cls(svc, plane, folder, cfg, log, side.get("reset") or {})
        run.initial = _read_initial(folder)
        if any(r["kind"] in ("request", "measurement", "refusal") for r in log.check.records):
            run._start_controller()      # it replays the log; the request NICOS was measuring waits for its result
        svc.progress(f"ARIANE scan resumed: {folder} ({len(run.initial)} initial points, "
                     f"{sum(r['kind'] == 'measurement' for r in log.check.records)} measurements in the log)")
        return run

    # -- the controller
    def _start_controller(self) -> None:
        """Build and run the controller in a worker thread (building it can take seconds: NICOS hears ``busy``)."""
        self.thread = threading.Thread(target=self._run_controller, name="tasai-ariane-controller", daemon=True)
        self.thread.start()

    def _build_controller(self):
        from tasai.run.controller import Controller
        from tasai.data.nexus import NexusObserver
        resumed = self.log.check is not None and bool(self.log.check.records)
        replay = Controller.replay_of(self.log) if resumed else None
        run_id = (Controller.run_id_of(self.log) if resumed else None) or f"{self.cfg.run.name}-s{self.cfg.run.seed}"
        ctl = Controller(self.cfg, registry=self.svc.reg, log=self.log, replay=replay, instrument=self.inst,
                         run_id=run_id)
        ctl.seed_data = list(self.initial)
        ctl.on_refusal = self._learn_refusal
        if self._stop_request is not None:
            ctl.request_stop(*self._stop_request)
        self.log.observe(NexusObserver(self.log))
        return ctl

    def _run_controller(self) -> None:
        try:
            ctl = self._build_controller()
            with self.cv:
                self.ctl = ctl
                self.cv.notify_all()
            self.result_obj = ctl.run()
        except BaseException as exc:   # reported to NICOS by the next request
            self.error = exc
        finally:
            try:
                if self.ctl is not None:
                    self.ctl.close()
            finally:
                self.log.close()
                with self.cv:
                    self.finished = True
                    self.cv.notify_all()

    def _learn_refusal(self, req, reason: str) -> None:
        """A location NICOS refused: drop it and its neighbourhood from the candidates - NICOS's own problem
        ellipse, 1/20 of each axis' span (fixed here, so a replayed refusal drops exactly what the live one did)."""
        if not reason.startswith(PROBLEM_REASON):
            return
        r = self.plane.span() / 20.0
        loc = self.plane.loc([[req.h, req.k, req.l, req.E]])[0]
        cand = self.ctl.candidates
        pos = np.column_stack([cand.hkl, cand.E])
        d = (self.plane.loc(pos) - loc) / r
        self.ctl.exclude_candidates(np.sum(d * d, axis=1) <= 1.0, f"NICOS refused ({reason})")

    # -- NICOS's requests
    def counts(self) -> list[float]:
        got = [float(r["counts"]) for r in self.initial]
        if self.ctl is not None:
            got += [float(m.counts) for m in self.ctl.measurements if m.provenance.policy != "ariane-initial"]
        return got

    def _check_failed(self) -> None:
        if self.error is not None:
            raise ProtocolError(f"tasai's planner failed: {type(self.error).__name__}: {self.error}")

    def result(self, data: Mapping[str, Any]) -> dict[str, Any]:
        locs, counts = data.get("locs"), data.get("counts")
        if not isinstance(locs, list) or not isinstance(counts, list) or len(locs) != len(counts):
            raise ProtocolError("result: 'locs' and 'counts' must be lists of the same length")
        entries = []
        for loc, c in zip(locs, counts):
            try:
                loc = [float(loc[0]), float(loc[1])]
                det = float(c[0])
                mon = float(c[1]) if len(c) > 1 and c[1] else None
            except (TypeError, ValueError, IndexError):
                raise ProtocolError(f"result: a location is [a, b] and a count [detector, monitor]; got {loc!r}, "
                                    f"{c!r}") from None
            if not (all(math.isfinite(x) for x in loc) and math.isfinite(det) and det >= 0
                    and (mon is None or (math.isfinite(mon) and mon >= 0))):
                raise ProtocolError(f"result: counts must be finite and non-negative, locations finite; got {loc}, {c}")
            entries.append({"loc": loc, "counts": det, "monitor": mon,
                            "travel_time": _num(data.get("travel_time")),
                            "counting_time": _num(data.get("counting_time"))})
        with self.cv:
            self._check_failed()
            for e in entries:
                p = self.inst.pending
                if self.thread is None:
                    self._add_initial(e)
                elif p is not None and self._matches(p.loc, e["loc"]):
                    p.outcome = e
                    self.cv.notify_all()
                elif self.thread is not None and p is None and not self.finished:
                    return {"success": True, "busy": True}   # resumed, still replaying to the point NICOS measured
                else:
                    self.unsolicited += 1
                    if self.ctl is not None:
                        self.ctl.warn("ariane_unsolicited_result", f"NICOS reported a point tasai did not ask "
                                                                   f"for: loc {e['loc']}, counts {e['counts']}; "
                                                                   "not used")
        return {"success": True}

    @property
    def run_id(self) -> str:
        return f"{self.cfg.run.name}-s{self.cfg.run.seed}"

    def _add_initial(self, e: dict[str, Any]) -> None:
        from tasai.data.runlog import SEED_DATA, atomic_write
        from tasai.messages import MeasurementRequest, Provenance
        seq = len(self.initial)
        req = MeasurementRequest(id=f"{self.run_id}-{seq:05d}", seq=seq, run_id=self.run_id, h=0.0, k=0.0, l=0.0,
                                 E=0.0, count_time=float(self.cfg.run.count_time),
                                 provenance=Provenance(phase="seed", policy="ariane-initial", batch=0))
        clock = self.inst._clock
        rec = self.inst.measurement(req, e).model_dump(mode="json")
        self.inst._clock = clock        # NICOS's own points: in the budget, not in tasai's beam time
        rec.update(started_at=0.0, finished_at=0.0, move_time=0.0)
        initial = self.initial + [rec]
        # durable before NICOS hears success; the file `tasai run --seed-data` writes, known to the log verifier
        atomic_write(self.folder / SEED_DATA, json.dumps({"source": "NICOS qaiscan: points measured before tasai "
                                                          "was asked", "format": "ariane", "measurements": initial},
                                                         indent=1))
        self.initial = initial

    def _matches(self, a, b) -> bool:
        return bool(np.all(np.abs(np.asarray(a, float) - np.asarray(b, float)) <= self.svc.match_tol * self.plane.span()))

    def next_loc(self) -> dict[str, Any]:
        with self.cv:
            self._check_failed()
            if self.thread is None:
                self._start_controller()
            deadline = time.monotonic() + self.svc.busy_after
            while True:
                self._check_failed()
                p = self.inst.pending
                if p is not None and p.outcome is None:
                    p.served = True
                    return {"success": True, "loc": [float(x) for x in p.loc], "stop": False}
                if self.finished:
                    return {"success": True, "loc": [float(x) for x in self.plane.limits[:, 0]], "stop": True}
                left = deadline - time.monotonic()
                if left <= 0:
                    return {"success": True, "busy": True}
                self.cv.wait(left)

    def problem_locs(self, data: Mapping[str, Any]) -> dict[str, Any]:
        locs = data.get("locs")
        if not isinstance(locs, list):
            raise ProtocolError("problem_locs: 'locs' must be a list of [a, b]")
        with self.cv:
            self._check_failed()
            for loc in locs:
                p = self.inst.pending
                if p is not None and p.served and self._matches(p.loc, loc):
                    p.outcome = PROBLEM_REASON + " (qaiscan reported it as a problem location: NICOS's isAllowed refused it)"
                    self.cv.notify_all()
        return {"success": True}

    def stop(self, reason: str, detail: str, timeout: float = 60.0) -> None:
        """End the scan: the point being waited for is refused, the controller finishes its run (fits, summary).
        A scan NICOS ends before ever asking (``qaigrid``) still becomes a run of its initial points."""
        with self.cv:
            self._stop_request = (reason, detail)
            if self.ctl is not None:
                self.ctl.request_stop(reason, detail)
            self.inst.closing = f"{detail}: this point was not measured"
            self.cv.notify_all()
            if self.thread is None:
                self._start_controller()
            end = time.monotonic() + timeout
            while not self.finished and time.monotonic() < end:
                if self.ctl is not None:
                    self.ctl.request_stop(reason, detail)
                self.cv.wait(max(0.0, end - time.monotonic()))


def _read_initial(folder: Path) -> list[dict[str, Any]]:
    from tasai.data.runlog import SEED_DATA
    path = folder / SEED_DATA
    return json.loads(path.read_text())["measurements"] if path.is_file() else []


def _num(x) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _jsonable(d: Mapping[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(d, default=str))


# ---------------------------------------------------------------------------------------------- the server


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``tcp://HOST:PORT``) -> (host, port)."""
    t = text[len("tcp://"):] if text.startswith("tcp://") else text
    host, sep, port = t.rpartition(":")
    if not sep or not host:
        raise UsageError(f"--listen: {text!r} is not HOST:PORT (e.g. 127.0.0.1:{DEFAULT_PORT})")
    try:
        p = int(port)
    except ValueError:
        raise UsageError(f"--listen: port {port!r} is not a number") from None
    if not 0 <= p <= 65535:
        raise UsageError(f"--listen: port {p} is outside 0-65535")
    return host.strip("[]"), p


def is_loopback(host: str) -> bool:
    import ipaddress
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class ArianeServer:
    """The ZeroMQ REP socket in front of an :class:`ArianeService` (one request at a time, as NICOS sends them).
    Every request gets a reply - a malformed one ``success: false`` with the reason - and the server stays up."""

    def __init__(self, service: ArianeService, listen: str = f"127.0.0.1:{DEFAULT_PORT}", *,
                 allow: Sequence[str] = (), insecure_open: bool = False, warn: Callable[[str], None] | None = None):
        zmq = _zmq()
        self.service = service
        host, port = parse_listen(listen)
        warn = warn or (lambda msg: None)
        self.ctx = zmq.Context()
        self.auth = None
        if not is_loopback(host) or allow:
            if not allow and not insecure_open:
                raise UsageError(f"--listen {listen}: ARIANE clients (NICOS's qaiscan) cannot authenticate, so a "
                                 "non-loopback bind needs --allow ADDRESS (the NICOS host) or the explicit "
                                 "--insecure-open")
            if allow:
                from zmq.auth.thread import ThreadAuthenticator
                self.auth = ThreadAuthenticator(self.ctx)
                self.auth.start()
                self.auth.allow(*allow)
            else:
                warn(f"WARNING: the ARIANE server on {listen} accepts requests from ANY host that reaches it "
                     "(--insecure-open): whoever can connect steers the scan's points and feeds it counts")
        self.sock = self.ctx.socket(zmq.REP)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.MAXMSGSIZE, MAX_FRAME)
        if self.auth is not None:
            self.sock.zap_domain = b"tasai-ariane"
        try:
            if port == 0:
                port = self.sock.bind_to_random_port(f"tcp://{host}")
            else:
                self.sock.bind(f"tcp://{host}:{port}")
        except zmq.ZMQError as exc:
            self.close()
            raise UsageError(f"--listen {listen}: cannot bind ({exc})") from None
        self.host, self.port = host, port
        self.requests = 0

    @property
    def endpoint(self) -> str:
        return f"{self.host}:{self.port}"

    def handle(self, frames: list[bytes]) -> list[bytes]:
        """One request's reply frames."""
        action = frames[2] if len(frames) == 4 else b""
        try:
            if len(frames) != 4 or frames[0] != ID or frames[1] != b"":
                raise ProtocolError(f"a request is 4 frames [b'ARIANE', b'', action, json]; got {len(frames)} "
                                    f"frame(s) starting {frames[0][:16]!r}" if frames else "an empty request")
            try:
                name = action.decode("ascii")
                data = json.loads(frames[3].decode("utf-8")) if frames[3] else {}
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise ProtocolError(f"{action!r}: the payload is not JSON ({exc})") from None
            if not isinstance(data, dict):
                raise ProtocolError(f"{name}: the payload must be a JSON object")
            reply = self.service.handle(name, data)
        except (ProtocolError, TasaiError) as exc:
            reply = {"success": False, "error": str(exc)}
        except Exception as exc:   # never let one request take the server down
            reply = {"success": False, "error": f"internal error: {type(exc).__name__}: {exc}"}
        return [ID, b"", action, json.dumps(reply).encode()]

    def serve(self, stop: threading.Event | None = None, poll_ms: int = 200) -> None:
        zmq = _zmq()
        stop = stop or threading.Event()
        while not stop.is_set():
            try:
                if not self.sock.poll(poll_ms, zmq.POLLIN):
                    continue
                frames = self.sock.recv_multipart()
            except zmq.ZMQError:
                if self.sock.closed:
                    return
                continue
            self.requests += 1
            self.sock.send_multipart(self.handle(frames))

    def close(self) -> None:
        try:
            self.sock.close(0)
        except Exception:
            pass
        if self.auth is not None:
            self.auth.stop()
        self.ctx.term()

