"""The hybrid controller: detection -> inference -> refinement in one run, with explicit handoff.

Phases (each measurement's phase is in the run log):

1. ``seed``       the configured seed points (``seeds = [[H, E], ...]``), if any;
2. ``grid``       the discovery policy's coarse initial grid;
3. ``discovery``  active model-agnostic discovery (e.g. enhanced Log-GP) until the handoff rule fires;
4. ``physics``    batches chosen by the refinement policy and the sequencer, with an optional auditor
                  choosing the mode (``physics`` or ``loggp_active``) and injecting vetted menu probes
                  (phase ``audit``) at every batch boundary;
5. ``mapping``    optional (``[mapping] policy = "map_idw"``): once the leader is decisive, fits and predicts
                  its map precisely (:meth:`Controller._map_ready`), the rest of the budget goes to the map-aware
                  policy (:mod:`tasai.planning.mapping`); back to physics whenever the rule stops holding.

**Handoff rule** (``discovery.handoff = "auto"``): after each discovery batch, once the coarse grid is
done and at least ``min_active`` active points were measured, estimate the background b as the median
of the lower half of the discovery intensities; a point is *signal* if (I - b)/sigma > ``signal_snr``.
Hand off when at least ``min_signal_points`` signal points cover at least ``min_signal_h_bins`` of ten
equal H bins of the window (a fixed-Q window counts as covered), or when ``max_points`` discovery
points are spent.  At the handoff the background of every candidate model that lists it in
``frozen_after_discovery`` is frozen at b (paper section 3.3).

**Stopping** (``stop_reason`` in the summary, a ``stopped`` event): ``budget``; ``decisive and precise`` -
when ``stop.max_rel_stderr`` is set - decisive evidence (leader / runner-up >= ``stop.decisive_ratio``) with
every free parameter of the leader at least that precise, checked before each physics batch; ``time limit`` -
when ``stop.max_beam_time`` is set - no measurement starts once the instrument clock has reached it;
``nothing left to measure``; ``no_information`` - a physics batch with nothing to measure (no audit
injection, and zero information at every candidate for the refinement policy, e.g. fixed hypotheses without a
contrast term): the planner abstains (a ``no_information`` warning) instead of letting a sequencer's
tie-break pick points.  An interrupt (Ctrl-C, SIGTERM) is not a stop: it raises
:class:`tasai.errors.Interrupted` (the log stays consistent, see :mod:`tasai.interrupt`) and resume continues.

**Resume** is replay (see :mod:`tasai.data.runlog`): the whole log is verified first; the run restarts from its
config and seed; requests already answered in the log take the logged measurement, logged audit decisions
are reused, and the instrument is synchronised to the last logged position and clock before the first live
request.  A finished run is reported, not replayed.
"""
from __future__ import annotations

import inspect
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, get_args

import numpy as np

from tasai import interrupt
from tasai.config import ExperimentConfig
from tasai.errors import Interrupted, RequestRefused, TasaiError, TransportError, UsageError
from tasai.data.fit import phase_counts, state_summary
from tasai.instrument import InstrumentDriver, Position
from tasai.messages import (AuditDecision, EventType, Measurement, MeasurementRequest, Provenance, RecentPoint,
                            RunEvent)
from tasai.plugins import Registry, call_factory as _call_factory, default_registry
from tasai.planning.policy import Dataset, LoopContext, Proposal, auditor_problems
from tasai.run.progress import BatchStatus
from tasai.data.runlog import SEED_DATA, RunLog, read_records
from tasai.run.streams import RunStreams
from tasai.physics.window import Cut, grid_candidates


EVENT_TYPES = frozenset(get_args(EventType))


@dataclass
class RunResult:
    summary: dict[str, Any]
    measurements: list[Measurement]
    history: list[dict[str, Any]]
    folder: Path | None = None
    events: list[dict[str, Any]] = field(default_factory=list)


class _Replay:
    """Logged measurements and audit decisions of an interrupted run, consumed in order."""

    def __init__(self, records: list[dict[str, Any]]):
        self.requests = {r["data"]["id"]: r["data"] for r in records if r["kind"] == "request"}
        self.measurements = {r["data"]["request_id"]: r["data"] for r in records if r["kind"] == "measurement"}
        self.refusals = {r["data"]["request_id"]: r["data"] for r in records if r["kind"] == "refusal"}
        self.audits = {r["data"]["batch"]: r["data"] for r in records if r["kind"] == "audit"}
        self.used = 0

    def __bool__(self) -> bool:
        return bool(self.requests)


def _finite_or_none(x) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _entropy(post: dict[str, float]) -> float:
    p = np.maximum(np.array(list(post.values()), float), 1e-12)
    p = p / p.sum()
    return float(-(p * np.log(p)).sum())


class Controller:
    #: measurement records imported from a file (``tasai run --seed-data``), measured first as phase seed
    seed_data: list[dict[str, Any]] = []

    def __init__(self, cfg: ExperimentConfig, *, registry: Registry | None = None, log: RunLog | None = None,
                 replay: _Replay | None = None, progress: Callable[[str], None] | None = None,
                 instrument: InstrumentDriver | None = None, auditor=None, run_id: str | None = None):
        # The planner's config never holds the simulated instrument's hidden truth: only the in-process
        # driver is built from the full config (and keeps the truth to itself); in zenoh mode the planner's
        # config may have no [truth] at all (the instrument host holds the full config).
        full_cfg, cfg = cfg, cfg.without_truth()
        self.cfg = cfg
        self.reg = registry or default_registry()
        self.log = log
        self.replay = replay or _Replay([])
        self.progress = progress or (lambda msg: None)
        self.run_id = run_id or f"{cfg.run.name}-s{cfg.run.seed}"
        # independent streams from one SeedSequence (tasai.run.streams): the planner's generator is never the
        # noise's, nor the inference engine's; the controller keeps only its own two generators
        streams = RunStreams(cfg.run.seed)
        self.rng = streams.planner_rng()
        inference_rng = streams.inference_rng()
        del streams
        self._init_run_state()
        self._attach_instrument(instrument, full_cfg)
        del full_cfg
        self._build_inference(inference_rng)
        self._build_planners()
        self._attach_auditor(auditor)

    def _init_run_state(self) -> None:
        """What the run has measured and decided so far: empty at the start (a resume replays into it)."""
        self.events: list[dict[str, Any]] = []
        self.history: list[dict[str, Any]] = []
        self.measurements: list[Measurement] = []
        self.data = Dataset.empty()
        self.seq = 0
        self.batch = 0
        self.phase = "seed"
        self.phases: list[dict[str, Any]] = []
        self.science_s = 0.0
        self.move_s = 0.0
        self.clock = 0.0
        self.state = None
        self.last_mode: str | None = None
        self.last_reason: str | None = None
        self.points_since_loggp = 0
        self.frozen: dict[str, float] = {}
        self._closers: list[Callable[[], None]] = []
        self._live = False
        self._replaying = bool(self.replay)  # events of the replayed part are already in the log
        self._menu_pref: str | None = None
        # an outside executor of whole batches (tasai.integrations.bluesky.TasaiOptimizer: bluesky-adaptive acquires the points):
        # called with the planned proposals and the mode, returns them in the order they were acquired (points
        # it did not acquire last; the instrument refuses those).  None: the controller measures in plan order.
        self.batch_executor: Callable[[list[Proposal], str], list[Proposal]] | None = None
        self.stop_reason: str | None = None
        self.stop_detail: str | None = None

    def _attach_instrument(self, instrument: InstrumentDriver | None, full_cfg: ExperimentConfig) -> None:
        """The instrument, its position and the window's reachable candidates.  In zenoh mode the planner never
        builds the driver, so it never loads a simulated truth; in-process the driver alone is built from the
        full config; the planner's instrument model is a TASModel of the truth-free config either way."""
        cfg = self.cfg
        self._publisher = None
        if instrument is None:
            if cfg.bus.mode == "zenoh":
                from tasai.run.bus import EventPublisher, connect_instrument
                from tasai.physics.tas import model_from_config
                instrument = connect_instrument(cfg.bus, self.run_id, model_from_config(cfg.instrument, cfg.window),
                                                on_event=self._event)
                self._closers.append(instrument.close)
                try:
                    self._publisher = EventPublisher(instrument.bus)
                except Exception:  # watchers are optional; the run log is the record
                    self._publisher = None
            else:
                instrument = self._wrap_bus(build_instrument(full_cfg, self.reg))
        self.instrument = instrument
        self.model = instrument.model
        p = instrument.position()
        self.position = Position(p.h, p.k, p.l, p.E)
        self.cut = Cut.from_config(cfg.window)
        self.candidates = grid_candidates(self.cut, cfg.window.n_h, cfg.window.n_e, self.model)
        if len(self.candidates) == 0:
            raise UsageError("window: no candidate point in the window is reachable by the instrument "
                             "(check [window] ranges and [instrument] limits with `tasai resolution`)")

    def _build_inference(self, inference_rng) -> None:
        """The inference engine over the candidate models (None without [[models]])."""
        cfg = self.cfg
        self.engine = None
        if cfg.models:
            from tasai.inference import InferenceEngine, build_candidates
            self.models = build_candidates(cfg, self.reg)
            ic = cfg.inference
            self.engine = InferenceEngine(self.models, ic, inference_rng,
                                          log=self._event, explore=ic.explore, explore_polish=ic.explore_polish,
                                          basin_dchi2=ic.basin_dchi2)

    def _build_planners(self) -> None:
        """The discovery and refinement policies, the sequencer and the mapping policy."""
        cfg = self.cfg
        d = cfg.discovery
        self.discovery_enabled = (d.grid_points > 0 or d.max_points > 0)
        self.discovery = self.reg.create("discovery", d.policy, **d.options)
        self.refinement = None
        if self.engine is not None:
            self.refinement = self.reg.create("refinement", cfg.refinement.policy,
                                              **{"gamma": cfg.refinement.gamma, **cfg.refinement.options}) \
                if self._accepts(cfg.refinement.policy, "gamma") else \
                self.reg.create("refinement", cfg.refinement.policy, **cfg.refinement.options)
        self.sequencer = self.reg.create("sequencer", cfg.sequencer.name, **cfg.sequencer.options)
        self.mapper = None
        self._warned_no_info = False
        self.map_error: float | None = None
        if cfg.mapping.policy is not None:
            if self.engine is None:
                raise UsageError("mapping.policy: the mapping phase maps with a fitted model - add candidate "
                                 "[[models]] or remove mapping.policy")
            self.mapper = self.reg.create("refinement", cfg.mapping.policy, **cfg.mapping.options)

    def _attach_auditor(self, auditor) -> None:
        """The auditor given, or the configured one; in zenoh mode behind a bus link with a local fallback."""
        cfg = self.cfg
        self.auditor = auditor
        if self.auditor is None and cfg.audit.auditor != "none":
            self.auditor = self._build_auditor(cfg.audit.auditor)
            self._menu_pref = getattr(self.auditor, "menu_competitors", None)
            if cfg.bus.mode == "zenoh":
                # the auditor may live on its own host; the planner falls back to a deterministic rule
                from tasai.run.bus import connect_auditor
                fallback = self.auditor if cfg.audit.auditor != "llm_committee" else \
                    self._build_auditor(cfg.audit.committee.fallback_rule)
                self.auditor = connect_auditor(cfg.bus, self.run_id, fallback, bus=self.instrument.bus,
                                               log=self._llm_log)

    # ------------------------------------------------------------------ helpers
    @property
    def menu_competitors(self) -> str | None:
        """The configured auditor's menu preference (kept when the auditor is remote)."""
        return self._menu_pref

    def _build_auditor(self, name: str):
        spec = self.reg.get("auditor", name)
        opts = dict(self.cfg.audit.options) if name == self.cfg.audit.auditor else {}
        if spec.options is not None:
            from tasai.config import validate_options
            opts = validate_options(spec.options, opts, where=f"audit.{name}")
        return _call_factory(spec.factory, log=self._llm_log, committee=self.cfg.audit.committee,
                             registry=self.reg, **opts)

    def _accepts(self, name: str, key: str) -> bool:
        spec = self.reg.get("refinement", name)
        if spec.options is not None:
            return key in spec.options.model_fields
        try:
            return key in inspect.signature(spec.factory).parameters
        except (TypeError, ValueError):
            return False

    def _wrap_bus(self, driver):
        """The embedded default: the in-process driver behind the same bus code, no network port."""
        from tasai.run.bus import embedded_pair
        remote, closer = embedded_pair(driver, run_id=self.run_id, cfg=self.cfg.bus, on_event=self._event)
        self._closers.append(closer)
        return remote

    def _event(self, type_: str, data: dict[str, Any]) -> None:
        if type_ not in EVENT_TYPES:  # a plugin's own event kind is kept, as a warning naming it
            type_, data = "warning", {"event": type_, **data}
        ev = RunEvent(type=type_, seq=len(self.measurements), t=self.clock, data=data)
        rec = ev.model_dump(mode="json")
        self.events.append(rec)
        if self.log is not None and (not self._replaying or type_ == "run_resumed"):
            self.log.append("event", rec)
        if self._publisher is not None:
            try:
                self._publisher.publish(ev)
            except Exception:
                pass

    def _llm_log(self, data: dict[str, Any]) -> None:
        self._event("llm_call", data)

    def _ctx(self, planned: list[Proposal] | None = None) -> LoopContext:
        return LoopContext(cut=self.cut, data=self.data, instrument=self.model, position=self.position,
                           rng=self.rng, candidates=self.candidates, count_time=self.cfg.run.count_time,
                           batch=self.batch, budget_left=self.cfg.run.budget - len(self.measurements),
                           inference=self.state, planned=list(planned or []),
                           options={"noise": self.cfg.instrument.noise})

    def _set_phase(self, phase: str) -> None:
        if self.phases and self.phases[-1]["phase"] == phase:
            return
        if self.phases:
            self.phases[-1]["end"] = len(self.measurements)
        self.phases.append({"phase": phase, "start": len(self.measurements), "end": None})
        if phase != self.phase or len(self.phases) == 1:
            self._event("phase_changed", {"phase": phase})
        self.phase = phase
        if self.log is not None and not self._replaying:
            self.log.checkpoint(phase, self._checkpoint_payload())

    def _checkpoint_payload(self) -> dict[str, Any]:
        return {"phase": self.phase, "n_measurements": len(self.measurements), "batch": self.batch,
                "clock": self.clock, "frozen": self.frozen,
                "inference": self.state.to_dict() if self.state is not None else None,
                "discovery_state": self.discovery.state_dict() if hasattr(self.discovery, "state_dict") else {},
                "written_at": time.time()}

    # ------------------------------------------------------------------ measuring
    def _measure(self, prop: Proposal, phase: str) -> Measurement | None:
        seq = self.seq
        self.seq += 1
        req = MeasurementRequest(
            id=f"{self.run_id}-{seq:05d}", seq=seq, run_id=self.run_id,
            h=float(prop.hkl[0]), k=float(prop.hkl[1]), l=float(prop.hkl[2]), E=float(prop.E),
            count_time=float(prop.count_time or self.cfg.run.count_time),
            provenance=Provenance(phase=phase, policy=prop.policy or "unknown", auditor=prop.auditor,
                                  menu_id=prop.menu_id, batch=self.batch,
                                  is_falsification_probe=bool(prop.is_falsification_probe)))
        rec = req.model_dump(mode="json")
        logged = self.replay.requests.get(req.id)
        if logged is not None:
            if any(abs(float(logged[k]) - float(rec[k])) > 1e-9 for k in ("h", "k", "l", "E")):
                raise TasaiError(f"resume: the replayed run diverged from its log at request {req.id} "
                                 f"(logged h,k,l,E = {[logged[k] for k in 'hklE']}, now {[rec[k] for k in 'hklE']})")
            if req.id in self.replay.measurements:
                m = Measurement.model_validate(self.replay.measurements[req.id])
                self._record(m, prop, replayed=True)
                return m
            if req.id in self.replay.refusals:
                return None
        elif self.log is not None:
            self.log.append("request", rec)
        if not self._live:
            self._go_live()
        try:
            with interrupt.activity(f"waiting for the instrument (request {req.id})"):
                m = self.instrument.measure(req)
        except RequestRefused as exc:
            interrupt.check()   # a reply cut off by an interrupt is not a refusal: log nothing, stop
            ref = {"request_id": req.id, "reason": exc.reason}
            if self.log is not None:
                self.log.append("refusal", ref)
            self._event("refused", ref)
            return None
        except Exception:
            interrupt.check()
            raise
        with interrupt.deferred():  # logged and counted together: an interrupt message counts it
            if self.log is not None:
                self.log.append("measurement", m.model_dump(mode="json"))
            self._record(m, prop)
        interrupt.check()       # a measurement that arrived despite an interrupt is kept, then we stop
        return m

    def _import_seed_data(self) -> None:
        """Points measured elsewhere (``tasai run --seed-data FILE``, :mod:`tasai.data.datafile`): one batch of phase
        ``seed`` with provenance policy ``imported``, never requested from the instrument.  Each is logged as a
        measurement (taken from the log when the run is resumed); they count toward the budget, not the beam
        time, and do not move the instrument."""
        self._set_phase("seed")
        done = []
        for rec in self.seed_data:
            m = Measurement.model_validate(rec)
            self.seq = max(self.seq, m.seq + 1)
            if m.request_id not in self.replay.measurements and self.log is not None:
                self.log.append("measurement", m.model_dump(mode="json"))
            self.measurements.append(m)
            H = float(self.cut.H_of(np.array([[m.h, m.k, m.l]]))[0])
            self.data.append(H, (m.h, m.k, m.l), m.E, m.intensity, m.sigma, m.count_time, "seed", False)
            done.append((Proposal(H=H, E=m.E, hkl=(m.h, m.k, m.l), phase="seed", policy="imported"), m))
        self._after_batch(done, "seed", [])
        self.batch += 1

    def _go_live(self) -> None:
        self._live = True
        self._replaying = False
        if self.measurements:
            done = {m.request_id: m for m in self.measurements}
            try:
                self.instrument.sync(self.position, self.clock, done)
            except TypeError:
                self.instrument.sync(self.position, self.clock)

    def _record(self, m: Measurement, prop: Proposal, replayed: bool = False) -> None:
        self.measurements.append(m)
        H = float(self.cut.H_of(np.array([[m.h, m.k, m.l]]))[0])
        self.data.append(H, (m.h, m.k, m.l), m.E, m.intensity, m.sigma, m.count_time, m.provenance.phase,
                         m.provenance.is_falsification_probe)
        self.position = Position(m.h, m.k, m.l, m.E)
        self.science_s += m.count_time
        self.move_s += m.move_time
        self.clock = m.finished_at

    # ------------------------------------------------------------------ batches
    def _run_batch(self, props: list[Proposal], mode: str, injected: list[str]) -> list[Measurement]:
        done = []
        # never past the budget: each proposal adds at most one measurement
        props = props[: max(0, self.cfg.run.budget - len(self.measurements))]
        if self.batch_executor is not None and props:
            props = list(self.batch_executor(props, mode))
        phases = ["audit" if p.menu_id else p.phase for p in props]
        # the queue a watcher shows: the batch as planned, before the first of its points is requested
        self._event("batch_queued", {"batch": self.batch, "mode": mode, "planned": [
            {"h": float(p.hkl[0]), "k": float(p.hkl[1]), "l": float(p.hkl[2]), "E": float(p.E),
             "phase": ph, **({"menu_id": p.menu_id} if p.menu_id else {})} for p, ph in zip(props, phases)]})
        for p, ph in zip(props, phases):
            if self._time_up():
                break
            m = self._measure(p, ph)
            if m is not None:
                done.append((p, m))
        self._after_batch(done, mode, injected)
        self.batch += 1
        return [m for _, m in done]

    def _sigma_e_data(self) -> np.ndarray:
        if len(self.data) == 0:
            return np.zeros(0)
        s = self.model.sigma_e(self.data.hkl, self.data.E)
        return np.nan_to_num(np.asarray(s, float), nan=0.0)

    def _update_inference(self) -> None:
        if self.engine is None or len(self.data) < 3:
            return
        with interrupt.activity("fitting"):
            self.state = self.engine.update(self.data, self._sigma_e_data(), batch_boundary=True)

    def _after_batch(self, done, mode: str, injected: list[str]) -> None:
        self._update_inference()
        if mode == "loggp_active":
            self.points_since_loggp = 0
        else:
            self.points_since_loggp += len(done)
        st = self.state
        # each model's free parameters as fitted at this boundary (the run log and tasai report carry them)
        fits = {name: {"chi2": _finite_or_none(fit.chi2),
                       "params": {p: [_finite_or_none(fit.values.get(p)), _finite_or_none(fit.stderr.get(p))]
                                  for p in fit.free}}
                for name, fit in st.fits.items()} if st is not None else {}
        entry = {"batch": self.batch, "n_measurements": len(self.measurements), "batch_size": len(done),
                 "phase": self.phase, "mode": mode, "injected": list(injected),
                 "falsification_probe": any(p.is_falsification_probe for p, _ in done),
                 "posterior": dict(st.posterior) if st is not None else {},
                 "leader": st.leader if st is not None else None,
                 "runner_up": st.runner_up if st is not None else None,
                 "evidence_ratio": float(st.evidence_ratio) if st is not None else None,
                 "map_error": self.map_error, "fits": fits,
                 "points": [{"H": float(self.cut.H_of(np.array([[m.h, m.k, m.l]]))[0]), "E": m.E,
                             "I": m.intensity, "sigma": m.sigma, "phase": m.provenance.phase,
                             "menu_id": m.provenance.menu_id,
                             "is_falsification_probe": m.provenance.is_falsification_probe} for _, m in done]}
        self.history.append(entry)
        if self.log is not None:
            data = {k: entry[k] for k in ("batch", "n_measurements", "phase", "mode", "injected", "posterior",
                                          "leader", "evidence_ratio")}
            if st is not None:
                data["fits"] = fits
                data["log10_odds"] = {n: _finite_or_none(v) for n, v in getattr(st, "log10_odds", {}).items()}
            data["leader_params"] = self._leader_params()
            self._event("batch_planned", data)
        status = BatchStatus(n=len(self.measurements), budget=self.cfg.run.budget, phase=self.phase, mode=mode,
                             leader=st.leader if st is not None else None,
                             posterior=dict(st.posterior) if st is not None else {},
                             evidence_ratio=float(st.evidence_ratio) if st is not None and
                             st.evidence_ratio is not None else None,
                             beam_s=self.science_s + self.move_s, science_s=self.science_s,
                             replayed=not self._live)
        show = getattr(self.progress, "status", None)   # a tasai.run.progress sink draws it its own way
        if show is not None:
            show(status)
        else:
            self.progress(status.line())

    def _discovery_props(self, n: int, planned: list[Proposal]) -> list[Proposal]:
        props = self.discovery.suggest(self._ctx(planned), n)
        for p in props:
            if not p.policy:
                p.policy = self.cfg.discovery.policy
        return props[:n]

    def _handoff_ready(self, n_grid: int, n_active: int) -> bool:
        d = self.cfg.discovery
        n_disc = n_grid + n_active
        if n_disc >= d.max_points:
            return True
        if d.handoff == "fixed":
            return False
        if n_grid < min(d.grid_points, d.max_points) or n_active < d.min_active:
            return False
        mask = np.array([ph in ("grid", "discovery", "seed") for ph in self.data.phase])
        I, s, H = self.data.I[mask], self.data.sigma[mask], self.data.H[mask]
        if len(I) < 4:
            return False
        b = float(np.median(np.sort(I)[: max(1, len(I) // 2)]))
        sig = (I - b) / np.maximum(s, 1e-12) > d.signal_snr
        if sig.sum() < d.min_signal_points:
            return False
        h0, h1 = self.cut.h_range
        if h1 - h0 <= 1e-12:
            return True
        bins = np.unique(np.clip(((H[sig] - h0) / (h1 - h0) * 10).astype(int), 0, 9))
        return len(bins) >= d.min_signal_h_bins

    def _background_estimate(self) -> float:
        I = np.sort(self.data.I)
        return float(np.median(I[: max(1, len(I) // 2)]))

    # ------------------------------------------------------------------ the loop
    def run(self) -> RunResult:
        self._announce_start()
        try:
            self._seed_phase()
            if self.discovery_enabled and self._can_continue():
                self._discovery_phase()
            if self.engine is not None:
                self._physics_phase()
            elif not self.discovery_enabled:
                raise UsageError("models: no candidate models and discovery disabled: nothing to do")
            else:
                self._discovery_only_phase()
        finally:
            if self.phases:
                self.phases[-1]["end"] = len(self.measurements)
        # anything from here on is new, even when the replay never had to go live (killed after its last point)
        self._replaying = False
        if self.stop_reason is None:
            self._stop_at_limit()
        return self._finish_run()

    def _announce_start(self) -> None:
        cfg = self.cfg
        self._event("run_resumed" if self.replay else "run_started",
                    {"run_id": self.run_id, "seed": cfg.run.seed, "budget": cfg.run.budget})
        for problem in auditor_problems(self.auditor):
            msg = f"auditor {cfg.audit.auditor}: {problem}"
            self._event("warning", {"event": "auditor_unavailable", "detail": msg})
            self.progress(f"warning: {msg}")

    def _seed_phase(self) -> None:
        """Phase 1: the points imported from a file, then the configured seeds."""
        if self.seed_data:
            self._import_seed_data()
        if self.cfg.seeds:
            self._set_phase("seed")
            props = [Proposal(H=h, E=e, hkl=tuple(self.cut.hkl([h])[0]), phase="seed", policy="seed")
                     for h, e in self.cfg.seeds]
            self._run_batch(props, "seed", [])

    def _discovery_phase(self) -> None:
        """Phases 2-3: grid and active discovery until the hand-off test passes, then the hand-off to physics."""
        n_grid, n_active = self._discovery_batches()
        if self.engine is not None and len(self.data):
            self._hand_off(n_grid + n_active)

    def _discovery_batches(self) -> tuple[int, int]:
        """Discovery batches until the hand-off is ready, the budget is spent or the policy has nothing left;
        returns how many grid and how many active points were measured."""
        cfg = self.cfg
        bs = cfg.run.batch_size
        n_grid = n_active = 0
        grid_target = min(cfg.discovery.grid_points, cfg.discovery.max_points)
        while self._can_continue():
            if self._handoff_ready(n_grid, n_active):
                break
            n = min(bs, cfg.run.budget - len(self.measurements), cfg.discovery.max_points - n_grid - n_active)
            if n <= 0:
                break
            props = self._discovery_props(n, [])
            if not props:
                break
            self._set_phase("grid" if props[0].phase == "grid" else "discovery")
            got = self._run_batch(props, "loggp_active", [])
            for m in got:
                if m.provenance.phase == "grid":
                    n_grid += 1
                else:
                    n_active += 1
            if len(got) == 0:
                break
            if n_grid < grid_target and all(p.phase != "grid" for p in props):
                n_grid = grid_target  # the policy has no (more) grid points
        return n_grid, n_active

    def _hand_off(self, n_discovery: int) -> None:
        """Freeze the background at its estimate from the discovery data and fit the candidate models."""
        b = self._background_estimate()
        self.frozen = {"background": b}
        self.engine.freeze(self.frozen)
        self._event("phase_changed", {"phase": "handoff", "background": b, "n_discovery": n_discovery})
        self._update_inference()

    def _physics_phase(self) -> None:
        """Phase 4, physics batches (and phase 5, mapping, when configured and the model is ready for it) until
        the run is decisive and precise, the planner abstains or the budget or beam time is spent."""
        cfg = self.cfg
        while self._can_continue():
            n = min(cfg.run.batch_size, cfg.run.budget - len(self.measurements))
            if self.mapper is not None and self._map_ready():
                self._set_phase("mapping")
                self._mapping_batch(n)
                continue
            if self._should_stop():
                self._stop("decisive and precise", self._precise_detail())
                break
            self._set_phase("physics")
            if not self._physics_batch(n):
                self._stop("no_information", "the refinement policy sees zero information at every "
                                             "candidate and nothing was injected: the planner abstains")
                break

    def _discovery_only_phase(self) -> None:
        """A run without candidate models: keep discovering to the budget."""
        cfg = self.cfg
        while self._can_continue():
            props = self._discovery_props(min(cfg.run.batch_size, cfg.run.budget - len(self.measurements)), [])
            if not props:
                self._stop("nothing left to measure", f"the discovery policy {cfg.discovery.policy!r} "
                                                      f"proposed no further point")
                break
            self._set_phase("discovery")
            if not self._run_batch(props, "loggp_active", []):
                self._stop("nothing left to measure", "every point of the last batch was refused")
                break

    def _stop_at_limit(self) -> None:
        """The stop reason of a run whose phases ended without one: beam time, budget or nothing left."""
        cfg = self.cfg
        if self._time_up():
            self._stop("time limit", f"the instrument clock reached {self.clock:.0f} s of the "
                                     f"{cfg.stop.max_beam_time:g} s of stop.max_beam_time")
        elif len(self.measurements) >= cfg.run.budget:
            self._stop("budget", f"all {cfg.run.budget} measurements of run.budget are done")
        else:
            self._stop("nothing left to measure", f"{len(self.measurements)} of {cfg.run.budget} measurements")

    def _finish_run(self) -> RunResult:
        """The ``stopped`` and ``run_finished`` events, summary.json, and the run's result."""
        self._event("stopped", {"reason": self.stop_reason, "detail": self.stop_detail,
                                "n_measurements": len(self.measurements)})
        summary = self.summary()
        # the final figures travel with the event, so a watcher on the bus sees what summary.json holds
        self._event("run_finished", {"n_measurements": len(self.measurements), "leader": summary["leader"],
                                     "evidence_ratio": summary["evidence_ratio"],
                                     "posterior": {n: m["posterior"] for n, m in summary["models"].items()},
                                     "leader_params": self._leader_params(),
                                     "stop_reason": self.stop_reason})
        if self.log is not None:
            self.log.write_summary(summary)
        return RunResult(summary, self.measurements, self.history, self.log.folder if self.log else None, self.events)

    def _time_up(self) -> bool:
        """``stop.max_beam_time`` is set and the instrument clock (counting + moves) has reached it."""
        t = self.cfg.stop.max_beam_time
        return t is not None and self.clock >= t

    def _can_continue(self) -> bool:
        return len(self.measurements) < self.cfg.run.budget and not self._time_up()

    def _stop(self, reason: str, detail: str) -> None:
        """Why the run stops: summary ``stop_reason`` / ``stop_detail`` and, at the end of the run, a ``stopped``
        event."""
        self.stop_reason, self.stop_detail = reason, detail

    def _precise_detail(self) -> str:
        st, s = self.state, self.cfg.stop
        fit = st.fits[st.leader]
        worst = max((abs(fit.stderr.get(p, math.inf)) / max(abs(fit.values.get(p, 0.0)), 1e-12), p) for p in fit.free) \
            if fit.free else (0.0, "-")
        return (f"leader {st.leader} at evidence ratio {st.evidence_ratio:.3g} >= {s.decisive_ratio:g} and every free "
                f"parameter within {s.max_rel_stderr:g} relative stderr (worst: {worst[1]} at {worst[0]:.2g}), "
                f"after {len(self.measurements)} of {self.cfg.run.budget} measurements")

    def _should_stop(self) -> bool:
        st, s = self.state, self.cfg.stop
        if st is None or s.max_rel_stderr is None or len(self.measurements) < s.min_measurements:
            return False
        if not st.decisive(s.decisive_ratio):
            return False
        return self._leader_precise(s.max_rel_stderr)

    def _leader_precise(self, rel: float) -> bool:
        """Every free parameter of the leader's fit has a finite stderr <= ``rel`` x |value|."""
        fit = self.state.fits[self.state.leader]
        for p in fit.free:
            v, e = fit.values.get(p, 0.0), fit.stderr.get(p, math.inf)
            if not (math.isfinite(e) and abs(e) <= rel * max(abs(v), 1e-12)):
                return False
        return True

    def _map_ready(self) -> bool:
        """The mapping rule: the leader is decisive (``stop.decisive_ratio``), fits (reduced chi^2 <=
        ``mapping.max_redchi``), has the precision ``stop.max_rel_stderr`` asks for (when set) and predicts its
        map precisely (expected map error <= ``mapping.map_error``), after at least ``mapping.min_physics``
        physics points.  Evaluated before every batch of the physics
        loop, so a model that stops qualifying (a new leader, a worse fit) hands the batch back to physics."""
        st, mc = self.state, self.cfg.mapping
        self.map_error = None       # recorded with the batch: None = not evaluated (an earlier condition failed)
        if st is None or not st.decisive(self.cfg.stop.decisive_ratio):
            return False
        if sum(ph in ("physics", "audit") for ph in self.data.phase) < mc.min_physics:
            return False
        fit = st.fits[st.leader]
        if not (math.isfinite(fit.redchi) and fit.redchi <= mc.max_redchi):
            return False
        if self.cfg.stop.max_rel_stderr is not None and not self._leader_precise(self.cfg.stop.max_rel_stderr):
            return False        # the user asked for precise parameters: refine them first, then map
        from tasai.planning.mapping import expected_model_map_error
        self.map_error = expected_model_map_error(st, st.leader, self.cut, self.model, mc.n_ref)
        return self.map_error <= mc.map_error

    def _mapping_batch(self, n: int) -> None:
        ctx = self._ctx()
        pool = self.mapper.score(ctx, self.candidates)
        idx = self.sequencer.plan(ctx, pool, n)
        c = pool.candidates
        props = [Proposal(H=float(c.H[i]), E=float(c.E[i]), hkl=tuple(c.hkl[i]), score=float(pool.info[i]),
                          phase="mapping", policy=f"{self.cfg.mapping.policy}+{self.cfg.sequencer.name}",
                          count_time=float(pool.count_time[i]) if pool.count_time is not None else None)
                 for i in idx]
        if not props:
            raise TasaiError(f"mapping.policy {self.cfg.mapping.policy!r} proposed no point with budget left")
        self._run_batch(props, "mapping", [])

    # ------------------------------------------------------------------ physics + audit
    def _physics_batch(self, n: int) -> bool:
        """Plan and measure one physics batch (audit injections + refinement fill); False when there was
        nothing to measure (no injection, and the refinement policy sees no information anywhere: the planner
        abstains and the run stops, event ``stopped`` with reason ``no_information``)."""
        mode, injected_props, injected_ids = "physics", [], []
        if self.auditor is not None and self.state is not None:
            decision, menu = self._audit()
            mode = decision.mode
            by_id = {it.id: it for it in menu.items} if menu is not None else {}
            for mid in decision.inject_ids[: self.cfg.audit.max_inject]:
                it = by_id.get(mid)
                if it is None:
                    continue  # never an unvetted point
                injected_ids.append(mid)
                injected_props.append(Proposal(H=float(self.cut.H_of(np.array([[it.h, it.k, it.l]]))[0]), E=it.E,
                                               hkl=(it.h, it.k, it.l), score=it.score, phase="audit",
                                               policy=self.cfg.audit.auditor, menu_id=mid,
                                               auditor=decision.auditor,
                                               is_falsification_probe=it.is_falsification_probe))
            self.last_mode, self.last_reason = mode, decision.reason
        rest = max(0, n - len(injected_props))
        props = list(injected_props)
        if rest:
            if mode == "loggp_active":
                props += self._discovery_props(rest, props)
            else:
                ctx = self._ctx(props)
                pool = self.refinement.score(ctx, self.candidates)
                no_info = not np.any(np.asarray(pool.info, float) > 0)
                if no_info and not self._warned_no_info:
                    # nothing to refine and nothing to discriminate: abstain rather than let the sequencer's
                    # tie-break (the first candidate: a grid corner) pass for a choice
                    self._warned_no_info = True
                    msg = (f"the refinement policy {self.cfg.refinement.policy!r} sees zero information at every "
                           f"candidate (no free parameter to refine and no contrast term): the planner abstains "
                           f"from refinement points (a tie-break would pick them by accident)")
                    self._event("warning", {"event": "no_information", "batch": self.batch, "detail": msg})
                    self.progress(f"warning: {msg}")
                idx = [] if no_info else self.sequencer.plan(ctx, pool, rest)
                c = pool.candidates
                for i in idx:
                    props.append(Proposal(H=float(c.H[i]), E=float(c.E[i]), hkl=tuple(c.hkl[i]),
                                          score=float(pool.info[i]), phase="physics",
                                          policy=f"{self.cfg.refinement.policy}+{self.cfg.sequencer.name}",
                                          count_time=float(pool.count_time[i]) if pool.count_time is not None else None,
                                          is_falsification_probe=bool(pool.extra.get("falsification", np.zeros(len(c), bool))[i])
                                          if isinstance(pool.extra.get("falsification"), np.ndarray) else False))
        if not props:      # nothing injected and no information anywhere: measuring would be a tie-break
            return False
        self._run_batch(props, mode, injected_ids)
        return True

    def _audit(self):
        from tasai.planning.menu import build_menu
        st = self.state
        cfg = self.cfg
        from tasai.planning.menu import menu_competitors
        competitors = menu_competitors(cfg.audit.menu, self)
        refit = None
        if self.engine is not None and cfg.audit.menu.refit_rows > 0 and len(self.data) > 0:
            sig_e = self._sigma_e_data()

            def refit(name, hkl, E, y, sigma, sigma_e_new):
                if not st.model(name).free:   # a fixed hypothesis cannot adapt: the linear G is exact
                    return None
                return self.engine.added_point_chi2(name, self.data, sig_e, hkl, E, y, sigma, sigma_e_new)
        menu = _call_factory(build_menu, st, self.candidates, self.data, self.position, self.model, cfg.audit.menu,
                             cfg.instrument.noise, cfg.run.count_time, self.batch, self.run_id,
                             competitors=competitors, refit=refit)
        logged = self.replay.audits.get(self.batch)
        if logged is not None:
            decision = AuditDecision.model_validate(logged["decision"])
            return decision, menu
        req = self._audit_request(menu)
        try:
            with interrupt.activity("waiting for the auditor"):
                decision = self.auditor.decide(req)
        except Exception as exc:  # an auditor must never stop the run: fall back to physics, recorded
            decision = AuditDecision(mode="physics", auditor=cfg.audit.auditor, fallback=True,
                                     fallback_reason=f"auditor raised {type(exc).__name__}: {exc}")
        interrupt.check()         # never log a fallback (or a decision) an interrupt cut short
        valid = {it.id for it in menu.items}
        bad = [i for i in decision.inject_ids if i not in valid]
        if bad:
            decision = decision.model_copy(update={"inject_ids": [i for i in decision.inject_ids if i in valid],
                                                   "fallback": True,
                                                   "fallback_reason": f"dropped off-menu ids {bad}"})
        if self.log is not None:
            self.log.append("audit", {"batch": self.batch, "menu": menu.model_dump(mode="json"),
                                      "decision": decision.model_dump(mode="json")})
        self._event("audit", {"batch": self.batch, "mode": decision.mode, "inject_ids": decision.inject_ids,
                              "auditor": decision.auditor, "fallback": decision.fallback,
                              "fallback_reason": decision.fallback_reason, "reason": decision.reason[:2000],
                              "provider": decision.provider, "model": decision.model})
        return decision, menu

    def _audit_request(self, menu):
        from tasai.messages import AuditRequest
        st, cfg = self.state, self.cfg
        post = dict(st.posterior)
        ranked = sorted(post.values(), reverse=True)
        margin = ranked[0] - (ranked[1] if len(ranked) > 1 else 0.0)
        fam = [f for f in cfg.audit.menu.families if f.falsification]
        if fam and len(self.data):
            inside = np.zeros(len(self.data), bool)
            for f in fam:
                inside |= ((self.data.H >= f.h_min) & (self.data.H <= f.h_max)
                           & (self.data.E >= f.e_min) & (self.data.E <= f.e_max))
            coverage = float(inside.mean())
        else:
            coverage = float(self.data.falsification.mean()) if len(self.data) else 0.0
        recent = [RecentPoint(h=float(self.data.hkl[i, 0]), k=float(self.data.hkl[i, 1]), l=float(self.data.hkl[i, 2]),
                              E=float(self.data.E[i]), intensity=float(self.data.I[i]), sigma=float(self.data.sigma[i]),
                              phase=self.data.phase[i]) for i in range(max(0, len(self.data) - 20), len(self.data))]
        runner = st.runner_up or "none"
        amb = (f"leader {st.leader} (p={post.get(st.leader, 0):.3f}) vs {runner} "
               f"(p={post.get(runner, 0):.3f}); evidence ratio {st.evidence_ratio:.3g}; "
               f"{coverage:.0%} of points in falsification regions; entropy {_entropy(post):.3f} nats")
        return AuditRequest(
            run_id=self.run_id, batch=self.batch, batch_size=cfg.run.batch_size, n_measurements=len(self.measurements),
            budget=cfg.run.budget, max_inject=min(cfg.audit.max_inject, cfg.run.batch_size),
            allowed_modes=["loggp_active", "physics"], last_mode=self.last_mode if self.last_mode in ("loggp_active", "physics") else None,
            last_reason=self.last_reason, points_since_loggp=self.points_since_loggp, posterior=post,
            entropy=_entropy(post), margin=float(margin), coverage=coverage, ambiguity=amb,
            scenario=cfg.audit.scenario, window={"H": list(self.cut.h_range), "E": list(self.cut.e_range)},
            recent=recent, menu=menu)

    def _leader_params(self) -> dict[str, dict[str, Any]]:
        """The leader's fitted parameters ``{name: {value, stderr (None if fixed or not finite), free}}``."""
        st = self.state
        if st is None or st.leader not in st.fits:
            return {}
        fit = st.fits[st.leader]
        out = {}
        for p, v in fit.values.items():
            e = fit.stderr.get(p) if p in fit.free else None
            out[p] = {"value": float(v), "free": p in fit.free,
                      "stderr": float(e) if e is not None and math.isfinite(float(e)) else None}
        return out

    # ------------------------------------------------------------------ summary
    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {"run_id": self.run_id, "seed": self.cfg.run.seed, "n_measurements": len(self.measurements),
                               **state_summary(self.state, self.cfg.stop.decisive_ratio),
                               "time": {"science_s": self.science_s, "move_s": self.move_s,
                                        "total_s": self.clock},
                               "phases": self.phases, "frozen": self.frozen,
                               "stop_reason": self.stop_reason, "stop_detail": self.stop_detail,
                               "phase_counts": phase_counts(self.data.phase)}
        return out

    def close(self) -> None:
        for c in reversed(self._closers):
            try:
                c()
            except Exception:
                pass
        if self.auditor is not None and hasattr(self.auditor, "close"):
            try:
                self.auditor.close()
            except Exception:
                pass
        try:
            self.instrument.close()
        except Exception:
            pass


def build_instrument(cfg: ExperimentConfig, registry: Registry | None = None) -> InstrumentDriver:
    """Build the configured instrument driver exactly as a run does (the instrument host uses this too)."""
    reg = registry or default_registry()
    spec = reg.get("instrument", cfg.instrument.driver)
    return _call_factory(spec.factory, cfg.instrument, observation=cfg.observation, seed=cfg.run.seed,
                         registry=reg, window=cfg.window)


def _observe(log: RunLog) -> None:
    """Files derived from the run log as it grows: ``run.nxs`` (NeXus NXtas, :mod:`tasai.data.nexus`)."""
    from tasai.data.nexus import NexusObserver
    log.observe(NexusObserver(log))


def run_experiment(cfg: ExperimentConfig, *, out: str | Path | None = None, registry: Registry | None = None,
                   progress: Callable[[str], None] | None = None, raw: dict[str, Any] | None = None,
                   config_text: str | None = None, instrument: InstrumentDriver | None = None, auditor=None,
                   run_id: str | None = None, seed_data=None) -> RunResult:
    """Run one experiment.  With ``out`` the run folder and its durable log are written.  ``seed_data``: a
    :class:`tasai.data.datafile.PointSet` of points measured elsewhere, imported as the first batch.  An interrupt
    (Ctrl-C, SIGTERM) raises :class:`tasai.errors.Interrupted` saying where the run stopped."""
    # Build everything first: a bad plugin name or option fails before any run folder exists.
    ctl = Controller(cfg, registry=registry, log=None, progress=progress, instrument=instrument, auditor=auditor,
                     run_id=run_id)
    files = None
    if seed_data is not None:
        from tasai.data.datafile import seed_records
        try:
            ctl.seed_data = seed_records(seed_data, ctl.run_id, cfg)
        except BaseException:
            ctl.close()
            raise
        files = {SEED_DATA: json.dumps({"source": seed_data.source, "format": seed_data.format,
                                        "measurements": ctl.seed_data}, indent=1)}
    log = None
    if out is not None:
        try:
            log = RunLog.create(out, raw if raw is not None else cfg.model_dump(mode="json"), config_text,
                                files=files)
            _observe(log)
        except BaseException:
            ctl.close()
            raise
        ctl.log = log
    try:
        return ctl.run()
    except KeyboardInterrupt:
        raise _interrupted(ctl, log.folder if log is not None else None) from None
    except TransportError as exc:
        _resumable(exc, log.folder if log is not None else None)
        raise
    finally:
        ctl.close()
        if log is not None:
            log.close()


def _resumable(exc: Exception, folder: Path | None) -> None:
    """A host lost mid-run: the log is consistent; say how to continue (in the error's one line)."""
    if folder is not None and exc.args:
        exc.args = (f"{exc.args[0]}; the run log is consistent - once the host is back, continue with: "
                    f"tasai resume {folder}", *exc.args[1:])


def _interrupted(ctl: Controller, folder: Path | None) -> Interrupted:
    """Record an interrupt in the run log (a ``stopped`` event) and build the one line the CLI prints."""
    what = interrupt.current_activity()
    sig = interrupt.signal_name()
    n, budget = len(ctl.measurements), ctl.cfg.run.budget
    try:
        ctl._event("stopped", {"reason": "interrupted", "signal": sig, "activity": what, "n_measurements": n})
    except Exception:
        pass
    msg = (f"interrupted ({sig}) " + (f"while {what} " if what else "") +
           f"at {n}/{budget} measurements, phase {ctl.phase}")
    if folder is not None:
        msg += f"; the run log is consistent - continue with: tasai resume {folder}"
    return Interrupted(msg, interrupt.exit_status())


def resume_experiment(folder: str | Path, *, registry: Registry | None = None,
                      progress: Callable[[str], None] | None = None,
                      notify: Callable[[str], None] | None = None) -> RunResult:
    """Continue an interrupted run from its folder (replay; see module docstring).

    The whole log is verified first (:meth:`RunLog.open`): a corrupt line, a request answered twice, or
    fewer measurements than a checkpoint or the summary recorded (a truncated or emptied log) is refused
    with its line number (exit status 2); a torn last line is repaired.  An empty log with no such trace
    starts the run from its beginning, saying so.  A finished run is reported, not replayed (no instrument is
    contacted).  ``notify`` (default: stderr) receives these one-line statements."""
    from tasai.config import validate_config
    folder = Path(folder)
    if notify is None:
        def notify(msg: str) -> None:
            print(f"tasai: {msg}", file=sys.stderr, flush=True)
    log = RunLog.open(folder)
    try:
        for note in log.notes:
            notify(note)
        raw = log.config()
        cfg = validate_config(raw)
        recs = log.check.records
        replay = _Replay(recs)
        n_done = len(replay.measurements)
        events = [r["data"] for r in recs if r["kind"] == "event"]
        finished = next((e for e in reversed(events) if e.get("type") == "run_finished"), None)
        summary_path = folder / "summary.json"
        if finished is not None and summary_path.is_file():
            summary = json.loads(summary_path.read_text())
            stops = [e["data"].get("reason") for e in events if e.get("type") == "stopped"
                     and e.get("data", {}).get("reason") != "interrupted"]
            reason = summary.get("stop_reason") or (stops[-1] if stops else None) or \
                ("budget" if n_done >= cfg.run.budget else "unknown")
            notify(f"{folder} is a finished run ({n_done}/{cfg.run.budget} measurements, stopped: {reason}); "
                   f"nothing to resume")
            ms = [Measurement.model_validate(r["data"]) for r in recs if r["kind"] == "measurement"]
            return RunResult(summary, ms, [], folder, events)
        if not recs:
            notify(f"{folder / 'log.jsonl'} is empty: the run recorded nothing before it stopped; "
                   f"starting it from the beginning")
        run_id = next((e["data"].get("run_id") for e in events if e.get("type") == "run_started"
                       and isinstance(e.get("data"), dict) and e["data"].get("run_id")), None)
        if run_id is None and replay.requests:
            run_id = next(iter(replay.requests.values()))["run_id"]
        if recs:
            phase = next((e["data"]["phase"] for e in reversed(events) if e.get("type") == "phase_changed"
                          and e.get("data", {}).get("phase") not in (None, "handoff")), None)
            pending = [rid for rid in replay.requests if rid not in replay.measurements and rid not in replay.refusals]
            notify(f"resuming {run_id or cfg.run.name} at {n_done}/{cfg.run.budget} measurements, phase "
                   f"{phase or 'none yet'}" + (f" ({len(pending)} request sent but not answered: sent again with the "
                                              f"same id)" if pending else ""))
        ctl = Controller(cfg, registry=registry, log=log, replay=replay, progress=progress, run_id=run_id)
        if (log.folder / SEED_DATA).is_file():
            ctl.seed_data = json.loads((log.folder / SEED_DATA).read_text())["measurements"]
        _observe(log)
    except BaseException:
        log.close()
        raise
    try:
        return ctl.run()
    except KeyboardInterrupt:
        raise _interrupted(ctl, folder) from None
    except TransportError as exc:
        _resumable(exc, folder)
        raise
    finally:
        ctl.close()
        log.close()
