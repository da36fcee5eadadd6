"""tasai in the bluesky/EPICS world (optional extra ``bluesky``: ophyd, bluesky, caproto, bluesky-adaptive).

Two directions:

* **tasai drives EPICS hardware through bluesky**: :func:`make_devices` builds the six TAS angles A1-A6 as
  ``ophyd.EpicsMotor`` s and a :class:`TasCounter`; :func:`measure_plan` is one measurement as a bluesky plan (move
  the six angles, count, read counter and motors into one event of a run of its own).  The ``bluesky`` instrument
  driver (:mod:`tasai_plugins.instruments.bluesky`) executes it with a ``RunEngine``.
* **a facility's bluesky-adaptive loop drives tasai**: :class:`TasaiOptimizer` implements bluesky-adaptive 1.0's
  ``Optimizer`` protocol on top of tasai's :class:`tasai.run.controller.Controller` (discovery -> physics handoff,
  audit injections, the run log), and :class:`TasaiEvaluation` is the matching evaluation function; use them with
  ``bluesky_adaptive.plans.optimize(OptimizationProblem(...))``.

Channel Access configuration is the process environment (``EPICS_CA_*``); :func:`configure_epics` applies a
mapping of such variables before the first connection and selects ophyd's caproto control layer.

Counts -> intensity (:func:`intensity_from_counts`) is the Poisson rule of :mod:`tasai.physics.noise` with the configured
``counts_per_unit``, systematic fraction and floor: a real counter gives counts, never a true intensity.
"""
from __future__ import annotations

import os
import threading
import time
from collections.abc import Mapping, Sequence
from typing import Any, Callable

import numpy as np

from tasai.errors import ConfigError

os.environ.setdefault("OPHYD_CONTROL_LAYER", "caproto")

MOTORS = ("a1", "a2", "a3", "a4", "a5", "a6")
INSTALL_HINT = "install the optional extra: pip install 'tasai[bluesky]' (ophyd, bluesky, caproto, bluesky-adaptive)"


def configure_epics(env: Mapping[str, str] | None = None) -> None:
    """Set Channel Access environment variables (``EPICS_CA_*``/``EPICS_CAS_*``) before the first connection and
    select ophyd's caproto control layer.  Other names are refused."""
    for k, v in (env or {}).items():
        if not str(k).startswith("EPICS_"):
            raise ConfigError("instrument.options.epics_env", f"{k!r} is not an EPICS_* variable")
        os.environ[str(k)] = str(v)
    os.environ.setdefault("OPHYD_CONTROL_LAYER", "caproto")


def _import():
    try:
        import bluesky  # noqa: F401
        import ophyd
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ConfigError("instrument.driver", f"bluesky support needs {exc.name}: {INSTALL_HINT}") from None
    if ophyd.get_cl().name != "caproto":
        ophyd.set_cl("caproto")
    return ophyd


def intensity_from_counts(counts, count_time, noise) -> tuple[np.ndarray, np.ndarray]:
    """(intensity, sigma) from detector counts: the Poisson rule of :func:`tasai.physics.noise.intensity_from_counts`."""
    from tasai.physics.noise import intensity_from_counts as rule
    return rule(counts, count_time, noise)


# ---------------------------------------------------------------------------------------------- devices


def _counter_class():
    ophyd = _import()
    from ophyd import Component as Cpt, Device, EpicsSignal, EpicsSignalRO, Kind

    class TasCounter(Device):
        """A preset-time or preset-monitor counter: ``trigger()`` puts START=1 and completes when the put does
        (the IOC completes it when counting is done)."""
        preset_time = Cpt(EpicsSignal, "PRESET", kind=Kind.config)
        preset_monitor = Cpt(EpicsSignal, "PRESET_MON", kind=Kind.config)
        mode = Cpt(EpicsSignal, "MODE", kind=Kind.config, string=True)
        seq = Cpt(EpicsSignal, "SEQ", kind=Kind.config)
        start = Cpt(EpicsSignal, "START", kind=Kind.omitted, put_complete=True)
        counts = Cpt(EpicsSignalRO, "COUNTS", kind=Kind.hinted)
        monitor = Cpt(EpicsSignalRO, "MONITOR", kind=Kind.normal)
        elapsed = Cpt(EpicsSignalRO, "ELAPSED", kind=Kind.normal)

        def trigger(self):
            return self.start.set(1)

    return TasCounter


def make_devices(motor_pvs: Mapping[str, str], counter_prefix: str, *, connect_timeout: float = 10.0):
    """The six angle motors (``EpicsMotor`` named ``a1``..``a6``) and the counter (named ``counter``), connected."""
    ophyd = _import()
    missing = [m for m in MOTORS if m not in motor_pvs]
    if missing:
        raise ConfigError("instrument.options.motors", f"no PV name for {missing}; give all of {list(MOTORS)}")
    motors = {m: ophyd.EpicsMotor(motor_pvs[m], name=m) for m in MOTORS}
    counter = _counter_class()(counter_prefix, name="counter")
    wait_connected([*motors.values(), counter], connect_timeout)
    return motors, counter


def wait_connected(devices, timeout: float) -> None:
    """Wait until every device is connected; raise TimeoutError naming the PVs that are not."""
    end = time.monotonic() + timeout
    lost = []
    for d in devices:
        try:
            d.wait_for_connection(timeout=max(0.1, end - time.monotonic()))
        except TimeoutError:
            lost.append(f"{d.name} ({d.prefix})")
    if lost:
        raise TimeoutError(f"not connected within {timeout:g} s: {', '.join(lost)}")


# ---------------------------------------------------------------------------------------------- plans


def measure_plan(motors: Mapping[str, Any], counter, targets: Mapping[str, float], *, count_time: float | None = None,
                 monitor: float | None = None, seq: int = 0, md: Mapping[str, Any] | None = None,
                 move_timeout: float = 60.0, count_timeout: float = 60.0, timing: dict | None = None):
    """One TAS measurement as a bluesky plan, in a run of its own (start, descriptor, one event, stop): move the
    six angles together (waiting at most ``move_timeout`` s), set the counter's preset (time or monitor) and the
    request's sequence number, count (at most ``count_timeout`` s) and read the counter and all six motors
    (their read-back) into the ``primary`` stream.  ``timing`` (a dict), if given, receives ``move`` (the seconds
    the move took).  Returns the run's uid."""
    import bluesky.plan_stubs as bps
    import bluesky.preprocessors as bpp

    run_md = {"plan_name": "tasai_measure", "targets": {k: float(v) for k, v in targets.items()},
              "count_time": count_time, "monitor": monitor, **dict(md or {})}

    devices = [*motors.values(), counter]

    @bpp.run_decorator(md=run_md)
    def inner():
        t0 = time.monotonic()
        for m, v in targets.items():
            yield from bps.abs_set(motors[m], float(v), group="tasai_move")
        yield from watched_wait("tasai_move", move_timeout, devices)
        if timing is not None:
            timing["move"] = time.monotonic() - t0
        if monitor is not None:
            yield from bps.mv(counter.mode, "monitor", counter.preset_monitor, float(monitor), counter.seq, int(seq))
        else:
            yield from bps.mv(counter.mode, "time", counter.preset_time, float(count_time), counter.seq, int(seq))
        yield from bps.trigger(counter, group="tasai_count")
        yield from watched_wait("tasai_count", count_timeout, devices)
        yield from bps.create("primary")
        yield from bps.read(counter)
        for m in MOTORS:
            yield from bps.read(motors[m])
        yield from bps.save()

    return (yield from inner())


def watched_wait(group, timeout: float, devices, poll: float = 0.25):
    """``bps.wait`` for ``group`` that fails at once (``ConnectionError``) when a device loses its connection
    (a dead IOC never completes a move or a count) and with ``TimeoutError`` after ``timeout`` s."""
    import bluesky.plan_stubs as bps
    end = time.monotonic() + timeout
    while True:
        done = yield from bps.wait(group=group, timeout=poll, error_on_timeout=False)
        if done:
            return
        lost = [d.name for d in devices if not d.connected]
        if lost:
            raise ConnectionError(f"lost the Channel Access connection of {lost} while waiting for {group}")
        if time.monotonic() > end:
            raise TimeoutError(f"{group} not done within {timeout:g} s")


def event_reading(event: Mapping[str, Any]) -> dict[str, float]:
    """The angles (read-back), counts, monitor and counted seconds of one primary event of :func:`measure_plan`
    (or of a list scan over the motors and the counter)."""
    d = event["data"]
    out = {m: float(d[m]) for m in MOTORS}
    out.update(counts=float(d["counter_counts"]), monitor=float(d["counter_monitor"]),
               count_time=float(d["counter_elapsed"]))
    return out


class DocumentCollector:
    """A RunEngine subscriber that keeps the event-model documents of every run, by run uid (and optionally
    appends each ``[name, doc]`` as one JSON line to ``path``)."""

    def __init__(self, path: str | os.PathLike | None = None):
        self.runs: dict[str, dict[str, Any]] = {}
        self._descriptors: dict[str, str] = {}
        self._fh = open(path, "a", encoding="utf-8") if path is not None else None
        self._lock = threading.Lock()

    def __call__(self, name: str, doc: Mapping[str, Any]) -> None:
        with self._lock:
            if name == "start":
                self.runs[doc["uid"]] = {"start": doc, "descriptors": [], "events": [], "stop": None}
            elif name == "descriptor":
                self._descriptors[doc["uid"]] = doc["run_start"]
                self.runs[doc["run_start"]]["descriptors"].append(doc)
            elif name == "event":
                run = self._descriptors.get(doc["descriptor"])
                if run is not None:
                    self.runs[run]["events"].append(doc)
            elif name == "stop":
                if doc["run_start"] in self.runs:
                    self.runs[doc["run_start"]]["stop"] = doc
            if self._fh is not None:
                import json
                self._fh.write(json.dumps([name, doc], default=_json_default) + "\n")
                self._fh.flush()

    def primary_events(self, uid: str) -> list[dict[str, Any]]:
        run = self.runs[uid]
        prim = {d["uid"] for d in run["descriptors"] if d.get("name") == "primary"}
        return sorted((e for e in run["events"] if e["descriptor"] in prim), key=lambda e: e["seq_num"])

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return repr(o)


# ---------------------------------------------------------------------------------------------- bluesky-adaptive


class TasaiEvaluation:
    """bluesky-adaptive evaluation function for the TAS devices: reads the acquisition run's documents (collected
    by ``collector``), takes the acquisition order the acquisition plan recorded (``blop_acquisition_order`` in the
    start document; the default acquisition may reorder points) and returns one outcome per suggestion *in that
    order*: the read-back angles ``a1``..``a6``, ``counts``, ``monitor``, ``count_time`` and ``move_time`` (from the
    previous reading to the last read-back update of a motor, from the documents' timestamps)."""

    __name__ = "tasai_evaluation"

    def __init__(self, collector: DocumentCollector):
        self.collector = collector

    def __call__(self, uid, suggestions: Sequence[Mapping]) -> list[dict[str, Any]]:
        run = self.collector.runs.get(uid)
        if run is None:
            raise ValueError(f"tasai_evaluation: no documents for run {uid!r} (is the collector subscribed?)")
        order = run["start"].get("blop_acquisition_order")
        if order is None:
            order = [s["_id"] for s in suggestions]
        events = self.collector.primary_events(uid)
        if len(events) != len(order):
            raise ValueError(f"tasai_evaluation: run {uid} has {len(events)} events for {len(order)} suggestions")
        out, prev = [], float(run["start"]["time"])
        for sid, ev in zip(order, events):
            # the move: from the previous point's reading to the last read-back update of any motor
            arrived = max(float(ev["timestamps"][m]) for m in MOTORS)
            out.append({"_id": sid, **event_reading(ev), "move_time": max(0.0, arrived - prev)})
            prev = float(ev["time"])
        return out


class _BridgeInstrument:
    """The controller's instrument inside :class:`TasaiOptimizer`: bluesky has already acquired the batch; each
    request is answered with the outcome acquired for it, or refused with the reason it was not acquired."""

    name = "bluesky-adaptive"

    def __init__(self, model, cfg):
        self.model = model
        self.cfg = cfg
        h, k, l, E = cfg.instrument.start
        from tasai.instrument import Position
        self._pos = Position(float(h), float(k), float(l), float(E))
        self._clock = 0.0
        self.answers: list[tuple[Any, dict | str]] = []   # (proposal, outcome or refusal reason), acquisition order

    def measure(self, req):
        from tasai.errors import RequestRefused
        from tasai.instrument import Position
        from tasai.messages import Measurement
        if not self.answers:
            raise RequestRefused("no acquisition was reported for this point", req.id)
        prop, out = self.answers.pop(0)
        if abs(float(prop.E) - req.E) > 1e-9 or np.max(np.abs(np.asarray(prop.hkl, float) - [req.h, req.k, req.l])) > 1e-9:
            raise RequestRefused("internal: the acquired point does not match the request", req.id)
        if isinstance(out, str):
            raise RequestRefused(out, req.id)
        ang = {m: float(out[m]) for m in MOTORS}
        hkl, E = self.model.hkle_from_angles(ang)
        t = float(out["count_time"])
        inten, sig = intensity_from_counts(out["counts"], t, self.cfg.instrument.noise)
        move = float(out.get("move_time", 0.0))
        start = self._clock
        self._clock = start + move + t
        m = Measurement(request_id=req.id, seq=req.seq, run_id=req.run_id, h=float(hkl[0, 0]), k=float(hkl[0, 1]),
                        l=float(hkl[0, 2]), E=float(E[0]), counts=float(out["counts"]), count_time=t,
                        monitor=float(out["monitor"]), intensity=float(inten), sigma=float(sig), move_time=move,
                        exposure=float(self.cfg.instrument.noise.counts_per_unit * t),
                        started_at=start, finished_at=self._clock, angles=ang, instrument=self.name,
                        provenance=req.provenance)
        self._pos = Position(m.h, m.k, m.l, m.E, ang)
        return m

    def position(self):
        return self._pos

    def clock(self) -> float:
        return self._clock

    def sync(self, position, clock, done=None) -> None:
        self._pos, self._clock = position, float(clock)

    def describe(self) -> dict[str, Any]:
        return {"name": self.name}

    def close(self) -> None:
        pass


class TasaiOptimizer:
    """tasai's hybrid planner as a bluesky-adaptive 1.0 ``Optimizer`` (also ``SupportsStoppingCriteria``,
    ``Checkpointable`` and ``TrialFaultAware``).

    The :class:`tasai.run.controller.Controller` of the experiment ``cfg`` runs in a worker thread exactly as in
    ``tasai run`` - grid, discovery, handoff, physics batches, audit injections, stopping, the run log in ``out`` -
    except that each planned batch is handed to bluesky instead of an instrument driver:

    * ``suggest(n)`` returns up to ``n`` points of the current batch, each ``{"_id", "a1".."a6" (degrees, tasai's
      kinematics), count_time_key: seconds}`` - actuator names only (bluesky-adaptive routes over every float
      key and reads each from the actuators).  Points outside the motor limits (``limits``:
      motor -> (low, high), e.g. read from the EPICS motors with :func:`motor_limits`) are not suggested; the
      controller logs them as refusals naming the limit.  With ``plan_within_limits`` (default) the planner's
      instrument model already knows these limits (intersected with ``[instrument] limits``), so it plans inside
      them and such refusals are rare.
    * ``ingest(points)`` takes outcomes (read-back angles, ``counts``, ``monitor``, ``count_time``; see
      :class:`TasaiEvaluation`) **in the order bluesky acquired them**; once the batch is complete the controller
      records it in that order (sequence numbers, position, clock) and plans the next batch before ``ingest``
      returns, so ``get_best_points`` and ``should_stop`` see the updated posterior.
    * ``register_failures(points)``: those points are refused (logged) with the reason.
    * ``should_stop()``: the controller finished (budget spent, or decisive and precise), or failed.
    * ``get_best_points()``: ``[(model name, its fitted parameters, {"posterior", "evidence_ratio", stderrs})]`` -
      tasai's "best point" is the leading hypothesis, not a motor position.
    * ``checkpoint()``: writes a checkpoint record to the run log (the log itself is durable after every point).
    """

    def __init__(self, cfg, *, out=None, limits: Mapping[str, tuple[float, float]] | None = None,
                 plan_within_limits: bool = True, count_time_key: str | None = "counter_preset_time",
                 registry=None, progress=None, config_text: str | None = None):
        from tasai.run.controller import Controller
        from tasai.data.runlog import RunLog
        from tasai.physics.tas import model_from_config
        self.cfg = cfg
        self.limits = {m: (float(lo), float(hi)) for m, (lo, hi) in (limits or {}).items()}
        inst = cfg.instrument
        if plan_within_limits and self.limits:
            inst = inst.model_copy(update={"limits": merge_limits(inst.limits, self.limits)})
        self.model = model_from_config(inst, cfg.window)
        self.count_time_key = count_time_key
        self.bridge = _BridgeInstrument(self.model, cfg)
        self.ctl = Controller(cfg, registry=registry, instrument=self.bridge, progress=progress)
        self.log = None
        if out is not None:
            self.log = RunLog.create(out, cfg.model_dump(mode="json"), config_text)
            self.ctl.log = self.log
        self.ctl.batch_executor = self._execute
        self._cv = threading.Condition()
        self._batch: list[dict[str, Any]] | None = None       # the batch being acquired: one entry per proposal
        self._order: list[tuple[Any, dict | str]] | None = None
        self._state = "planning"                               # planning | ready | finished | failed
        self._n_batch = 0
        self._closing = False
        self.result = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="tasai-controller", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ the controller thread
    def _run(self) -> None:
        try:
            self.result = self.ctl.run()
            with self._cv:
                self._state = "finished"
                self._cv.notify_all()
        except BaseException as exc:  # reported by suggest/should_stop
            with self._cv:
                self.error = exc
                self._state = "failed"
                self._cv.notify_all()
        finally:
            self.ctl.close()
            if self.log is not None:
                self.log.close()

    def _refusal(self, ang: dict[str, float]) -> str | None:
        for m in MOTORS:
            if m in self.limits and np.isfinite(ang[m]):
                lo, hi = self.limits[m]
                if lo != hi and not lo - 1e-9 <= ang[m] <= hi + 1e-9:
                    return f"{m.upper()}={ang[m]:.4g}° outside the motor limits [{lo:g}, {hi:g}]"
        return None

    def _execute(self, props, mode):
        """Controller side (worker thread): publish the batch, wait for bluesky to acquire it, return it in the
        acquisition order (then the points not acquired)."""
        if self._closing:
            from tasai.errors import TasaiError
            raise TasaiError("the bluesky-adaptive loop ended before the tasai run did (close() was called)")
        hkl = np.array([p.hkl for p in props], float)
        E = np.array([p.E for p in props], float)
        ang = self.model.angles(hkl, E)
        batch = []
        for i, p in enumerate(props):
            a = {m: float(ang[m][i]) for m in MOTORS}
            t = float(p.count_time or self.cfg.run.count_time)
            sid = f"{self.ctl.run_id}-b{self.ctl.batch:03d}-{i}"
            batch.append({"_id": sid, "prop": p, "angles": a, "count_time": t, "refusal": self._refusal(a),
                          "suggested": False, "outcome": None})
        with self._cv:
            self._batch = batch
            self._order = []
            for b in batch:
                if b["refusal"] is not None:
                    b["outcome"] = b["refusal"]
            self._state = "ready"
            self._n_batch += 1
            self._cv.notify_all()
            while not self._complete():
                self._cv.wait()
            acquired = [(b["prop"], b["outcome"]) for b in self._order]
            rest = [(b["prop"], b["outcome"]) for b in batch if b not in self._order]
            self._batch = None
            self._state = "planning"
            self._cv.notify_all()
        self.bridge.answers = acquired + rest
        return [p for p, _ in self.bridge.answers]

    def _complete(self) -> bool:
        return self._batch is not None and all(b["outcome"] is not None for b in self._batch)

    def _wait_settled(self) -> None:
        """Wait until the controller has a batch with points to acquire, or has finished (a complete batch that
        is still published means its thread has not yet taken it)."""
        with self._cv:
            while self._state == "planning" or (self._state == "ready" and self._complete()):
                self._cv.wait()
        if self._state == "failed":
            raise RuntimeError(f"tasai controller failed: {type(self.error).__name__}: {self.error}") from self.error

    # ------------------------------------------------------------------ the Optimizer protocol
    def suggest(self, num_points: int | None = None) -> list[dict[str, Any]]:
        n = 1 if num_points is None else int(num_points)
        self._wait_settled()
        with self._cv:
            if self._state != "ready":
                return []
            out = []
            for b in self._batch:
                if len(out) >= n:
                    break
                if b["suggested"] or b["outcome"] is not None:
                    continue
                b["suggested"] = True
                s = {"_id": b["_id"], **b["angles"]}
                if self.count_time_key:
                    s[self.count_time_key] = b["count_time"]
                out.append(s)
            return out

    def ingest(self, points: Sequence[Mapping]) -> None:
        with self._cv:
            if self._batch is None:
                raise ValueError("ingest: no batch is being acquired (points not suggested by this optimizer)")
            by_id = {b["_id"]: b for b in self._batch}
            for pt in points:
                b = by_id.get(pt.get("_id"))
                if b is None:
                    raise ValueError(f"ingest: unknown _id {pt.get('_id')!r}; this optimizer ingests only the "
                                     "points it suggested")
                if b["outcome"] is not None:
                    raise ValueError(f"ingest: _id {b['_id']!r} was already ingested")
                missing = [k for k in (*MOTORS, "counts", "monitor", "count_time") if k not in pt]
                if missing:
                    raise ValueError(f"ingest: outcome {b['_id']!r} lacks {missing}")
                b["outcome"] = dict(pt)
                self._order.append(b)
            done = self._complete()
            self._cv.notify_all()
        if done:
            self._wait_settled()

    def register_failures(self, suggestions: Sequence[Mapping]) -> None:
        with self._cv:
            if self._batch is None:
                return
            by_id = {b["_id"]: b for b in self._batch}
            for s in suggestions:
                b = by_id.get(s.get("_id"))
                if b is not None and b["outcome"] is None:
                    b["outcome"] = "bluesky acquisition failed for this point"
            done = self._complete()
            self._cv.notify_all()
        if done:
            self._wait_settled()

    def should_stop(self) -> tuple[bool, str | None]:
        with self._cv:
            st = self._state
        if st == "failed":
            return True, f"tasai controller failed: {self.error}"
        if st == "finished":
            s = self.result.summary
            return True, (f"tasai run finished: {s['n_measurements']} measurements, leader {s['leader']}, "
                          f"decisive {s['decisive']}")
        return False, None

    def get_best_points(self) -> list[tuple[Any, dict, dict]]:
        st = self.ctl.state
        if st is None:
            return []
        fit = st.fits[st.leader]
        params = {p: float(v) for p, v in fit.values.items()}
        outcome = {"posterior": float(st.posterior.get(st.leader, 0.0)),
                   "evidence_ratio": float(st.evidence_ratio) if st.evidence_ratio is not None else None,
                   **{f"{p}_stderr": float(fit.stderr.get(p, float("nan"))) for p in fit.free}}
        return [(st.leader, params, outcome)]

    def checkpoint(self) -> None:
        if self.log is not None:
            self.log.checkpoint(self.ctl.phase, {"phase": self.ctl.phase, "n_measurements": len(self.ctl.measurements),
                                                  "batch": self.ctl.batch, "written_at": time.time(),
                                                  "posterior": dict(self.ctl.state.posterior)
                                                  if self.ctl.state is not None else {}})

    def close(self, timeout: float = 30.0) -> None:
        """Stop waiting for bluesky: the batch in progress is refused and the controller finishes its run."""
        with self._cv:
            self._closing = True
            if self._batch is not None:
                for b in self._batch:
                    if b["outcome"] is None:
                        b["outcome"] = "the bluesky-adaptive loop ended before this point was acquired"
            self._cv.notify_all()
        self._thread.join(timeout)


def motor_limits(motors: Mapping[str, Any]) -> dict[str, tuple[float, float]]:
    """The limits ophyd enforces on each motor (the control limits of its setpoint; (0, 0) = none)."""
    return {m: tuple(float(x) for x in mot.limits) for m, mot in motors.items()}


def merge_limits(config_limits: Mapping[str, tuple[float, float]],
                 epics_limits: Mapping[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
    """``[instrument] limits`` intersected with the limits a motor enforces ((0, 0) = no limits, ignored)."""
    out = {m: (float(lo), float(hi)) for m, (lo, hi) in config_limits.items()}
    for m, (lo, hi) in epics_limits.items():
        if lo == hi:
            continue
        clo, chi = out.get(m, (-np.inf, np.inf))
        nlo, nhi = max(clo, float(lo)), min(chi, float(hi))
        if nlo > nhi:
            raise ConfigError(f"instrument.limits.{m}", f"the motor limits [{lo:g}, {hi:g}] do not overlap the "
                                                        f"configured [{clo:g}, {chi:g}]")
        out[m] = (nlo, nhi)
    return out
