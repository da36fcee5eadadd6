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

**Hand-back** (``discovery.hand_back = true``, off by default): before every batch after the handoff, when no
candidate model fits - each model's deviance per dof well above the range counting noise allows
(:func:`no_candidate_fits`) - a ``no_candidate_fits`` warning says so and the batch goes back to the discovery
policy (phase ``discovery``, model-agnostic mapping) instead of physics or mapping; a candidate that fits again
takes the batches back (``candidate_fits_again``).  The summary's ``hand_back`` lists when it happened.

**Handoff rule** (``discovery.handoff = "auto"``): after each discovery batch, once the coarse grid is
done and at least ``min_active`` active points were measured, estimate the background b as the median
of the lower half of the discovery intensities; a point is *signal* if (I - b)/sigma > ``signal_snr``.
Hand off when at least ``min_signal_points`` signal points cover at least ``min_signal_h_bins`` of ten
equal H bins of the window (a fixed-Q window counts as covered), or when ``max_points`` discovery
points are spent.  The background is fitted like any other parameter at every update (issue 25.3: a flat
``background``, or linear in E with ``background_slope`` free, each with its prior); only a model that lists it
in ``frozen_after_discovery`` (an explicit opt-in, the paper's section 3.3 rule) has it frozen at b at the
handoff.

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
from tasai.errors import ConfigError, Interrupted, RequestRefused, TasaiError, TransportError, UsageError
from tasai.data.fit import phase_counts, state_summary
from tasai.instrument import InstrumentDriver, Position
from tasai.messages import (AuditDecision, EventType, Measurement, MeasurementRequest, Provenance, RecentPoint,
                            RunEvent)
from tasai.plugins import Registry, call_factory as _call_factory, default_registry
from tasai.planning.policy import Dataset, LoopContext, Proposal, auditor_problems
from tasai.run.progress import BatchStatus
from tasai.data.runlog import SEED_DATA, RunLog, read_records
from tasai.run.streams import RunStreams
from tasai.data.domain import describe, domain_candidates, experiment_domain, locate
from tasai.physics.window import PathDomain, point_candidates
from tasai.inference.likelihood import record_counts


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
        self._batch_refusals: list[str] = []     # the refusals' reasons of the batch being measured
        self._all_refused = False                # a whole batch was refused: nothing more is requested
        # an outside owner of the run (tasai.integrations.ariane: NICOS's qaiscan) may end it (request_stop) and
        # learn from refusals: on_refusal(request, reason) is called for every refusal, live or replayed
        self._external_stop: tuple[str, str] | None = None
        self._learnt_limits: dict[str, tuple[float, float]] = {}   # motor limits refusals showed (see _refused)
        self.on_refusal: Callable[[MeasurementRequest, str], None] | None = None

    def _attach_instrument(self, instrument: InstrumentDriver | None, full_cfg: ExperimentConfig) -> None:
        """The instrument, its position and the window's reachable candidates.  In zenoh mode the planner never
        builds the driver, so it never loads a simulated truth; in-process the driver alone is built from the
        full config; the planner's instrument model is a TASModel of the truth-free config either way."""
        cfg = self.cfg
        self._publisher = None
        self._id_nonce: str | None = None
        self._lease: dict[str, str] | None = None
        if instrument is None:
            if cfg.bus.mode == "zenoh":
                from tasai.run.bus import EventPublisher, connect_instrument, run_lease
                from tasai.physics.tas import model_from_config
                # the run's lease secret and id nonce (kept in the run folder, so a resume is the same owner)
                lease = run_lease(self.log.folder if self.log is not None else None)
                self._lease = lease
                self._id_nonce = lease["nonce"]
                instrument = connect_instrument(cfg.bus, self.run_id, model_from_config(cfg.instrument, cfg.window),
                                                on_event=self._event, lease=lease)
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
        self.cut = experiment_domain(cfg)
        self.candidates = domain_candidates(self.cut, cfg, self.model)
        # an instrument that can measure only given points (the replay driver: the recorded ones its rules offer)
        # offers them in its description - positions only; the candidates are those of the window or domain
        # that it offers (on a [window], exactly its offered points), each measured once when it says so
        self._measure_once = False
        try:
            desc = instrument.describe() or {}
        except Exception:
            desc = {}
        offered = desc.get("candidate_points")
        if offered:
            pts = np.asarray(offered, float).reshape(-1, 4)
            if isinstance(self.cut, PathDomain):
                c = self.candidates
                key = {tuple(r) for r in np.round(pts, 5)}
                have = np.round(np.column_stack([c.hkl, c.E]), 5)
                self.candidates = c.subset(np.flatnonzero([tuple(r) in key for r in have]))
            else:
                self.candidates = point_candidates(self.cut, pts[:, :3], pts[:, 3], self.model)
            self._measure_once = bool(desc.get("measure_once", False))
        if len(self.candidates) == 0:
            key = "window" if cfg.window is not None else "domain"
            raise UsageError(f"{key}: no candidate point in the {key} is reachable by the instrument "
                             f"(check [{key}] ranges and [instrument] limits with `tasai resolution`)")
        self._seed_points = self._configured_seeds()
        self._check_seeds()

    def _configured_seeds(self) -> list[tuple[float, tuple[float, float, float], float]]:
        """``seeds`` as (H, hkl, E): an (H, E) pair is a point of the cut (of a domain: its path coordinate); an
        (h, k, l, E) point must lie on the candidate set (never projected); either kind on no part is refused
        naming ``seeds[i]``."""
        out = []
        for i, sd in enumerate(self.cfg.seeds):
            if len(sd) == 2:
                h, e = float(sd[0]), float(sd[1])
                hkl = tuple(self.cut.hkl([h])[0])
                if isinstance(self.cut, PathDomain):
                    at = locate(self.cut, [hkl], [e], 1e-6)[0]
                    if not (np.isfinite(at) and abs(at - h) <= 1e-6):
                        raise ConfigError(f"seeds[{i}]", f"(H, E) = ({h:g}, {e:g}) is on no part of the domain (H is "
                                          f"the path coordinate, 0 to {self.cut.h_range[1]:.4g} 1/A): "
                                          f"{describe(self.cut)}", value=[h, e])
                out.append((h, hkl, e))
            else:
                hkl, e = tuple(float(x) for x in sd[:3]), float(sd[3])
                at = float(locate(self.cut, [hkl], [e], 1e-6)[0])
                if not np.isfinite(at):
                    raise ConfigError(f"seeds[{i}]", f"(h, k, l, E) = ({hkl[0]:g}, {hkl[1]:g}, {hkl[2]:g}, {e:g}) is on "
                                      f"no part of the candidate set: {describe(self.cut)}", value=list(sd))
                out.append((at, hkl, e))
        return out

    def _check_seeds(self) -> None:
        """Every configured seed point lies in the window and passes the instrument's limits: checked before
        the first move (and before any run folder exists), so a bad seed is one line, not a refusal mid-run.
        (On the candidate set: :meth:`_configured_seeds`.)"""
        cfg = self.cfg
        if not cfg.seeds:
            return
        w = cfg.window
        for i, sd in enumerate(cfg.seeds if w is not None else []):   # a [domain]: checked by _configured_seeds
            if len(sd) != 2:
                continue                                                # (h, k, l, E): on the cut, checked there
            h, e = sd
            if not (w.h_min - 1e-9 <= h <= w.h_max + 1e-9 and w.e_min - 1e-9 <= e <= w.e_max + 1e-9):
                raise ConfigError(f"seeds[{i}]", f"(H, E) = ({h:g}, {e:g}) is outside the window H in "
                                  f"[{w.h_min:g}, {w.h_max:g}], E in [{w.e_min:g}, {w.e_max:g}] meV", [h, e])
        hkl = np.array([p[1] for p in self._seed_points], float).reshape(-1, 3)
        E = np.array([p[2] for p in self._seed_points], float)
        reach = self.model.reachable(hkl, E)
        for i, ok in enumerate(np.asarray(reach.ok, bool)):
            if not ok:
                sd = list(cfg.seeds[i])
                what = "(H, E)" if len(sd) == 2 else "(h, k, l, E)"
                raise ConfigError(f"seeds[{i}]", f"{what} = ({', '.join(f'{x:g}' for x in sd)}) would be refused by "
                                  f"the instrument: {reach.reasons[i] or 'not reachable'}", sd)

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
                                          basin_dchi2=ic.basin_dchi2, systematic=cfg.instrument.noise.systematic)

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
        self._handing_back = False          # discovery.hand_back: no candidate fits, discovery has the batches
        self.hand_backs: list[dict[str, Any]] = []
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
            id=(f"{self.run_id}-{self._id_nonce}-{seq:05d}" if self._id_nonce else f"{self.run_id}-{seq:05d}"),
            seq=seq, run_id=self.run_id,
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
                ref = self.replay.refusals[req.id]
                self._batch_refusals.append(str(ref.get("reason", "")))
                self._refused(req, str(ref.get("reason", "")), ref.get("limits"))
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
            self._batch_refusals.append(str(exc.reason))
            if getattr(exc, "limits", None):
                ref["limits"] = {m: list(v) for m, v in exc.limits.items()}
            if self.log is not None:
                self.log.append("refusal", ref)
            self._event("refused", ref)
            self._refused(req, exc.reason, ref.get("limits"))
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
            H = self._H_of(m)
            c, e = record_counts(m)
            self.data.append(H, (m.h, m.k, m.l), m.E, m.intensity, m.sigma, m.count_time, "seed", False,
                             counts=c, exposure=e)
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

    def _H_of(self, m: Measurement, prop: Proposal | None = None) -> float:
        """The H coordinate of a measured point: along the cut (r.l.u.), or on a domain's path - the proposal's
        own path coordinate when there is one (a candidate's), else where the point lies on the domain."""
        if not isinstance(self.cut, PathDomain):
            return float(self.cut.H_of(np.array([[m.h, m.k, m.l]]))[0])
        if prop is not None and prop.H is not None and np.isfinite(prop.H):
            return float(prop.H)
        return float(locate(self.cut, [[m.h, m.k, m.l]], [m.E])[0])

    def _record(self, m: Measurement, prop: Proposal, replayed: bool = False) -> None:
        self.measurements.append(m)
        H = self._H_of(m, prop)
        c, e = record_counts(m)
        self.data.append(H, (m.h, m.k, m.l), m.E, m.intensity, m.sigma, m.count_time, m.provenance.phase,
                         m.provenance.is_falsification_probe, counts=c, exposure=e)
        self.position = Position(m.h, m.k, m.l, m.E)
        if self._measure_once and len(self.candidates):
            # a point measured once is no longer a candidate (the instrument would refuse it)
            d = np.max(np.abs(self.candidates.hkl - np.array([m.h, m.k, m.l])), axis=1) + np.abs(self.candidates.E - m.E)
            i = int(np.argmin(d))
            if d[i] < 1e-6:
                self.candidates = self.candidates.subset(np.delete(np.arange(len(self.candidates)), i))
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
        self._batch_refusals = []
        limits_before = dict(self._learnt_limits)
        for p, ph in zip(props, phases):
            if self._time_up() or self._external_stop is not None:
                break
            if self._learnt_limits and not self._within_learnt_limits(p):
                continue      # planned before a refusal showed the instrument cannot go there: not requested
            m = self._measure(p, ph)
            if m is not None:
                done.append((p, m))
        if props and not done and len(self._batch_refusals) == len(props) \
                and self._learnt_limits == limits_before:
            # every point refused: the instrument's limits and the plan disagree (e.g. a host configured with
            # other limits than the planner's copy); planning more of the same would only be refused again.
            # A batch whose refusals taught new motor limits goes on: the candidates beyond them are dropped
            self._all_refused = True
            self._stop("refused", refusal_detail(self.batch, self._batch_refusals))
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
                 "points": [{"H": self._H_of(m, p), "E": m.E,
                             "I": m.intensity, "sigma": m.sigma, "phase": m.provenance.phase,
                             "menu_id": m.provenance.menu_id,
                             "is_falsification_probe": m.provenance.is_falsification_probe} for p, m in done]}
        self.history.append(entry)
        if self.log is not None:
            data = {k: entry[k] for k in ("batch", "n_measurements", "phase", "mode", "injected", "posterior",
                                          "leader", "evidence_ratio")}
            if st is not None:
                data["fits"] = fits
                data["log10_odds"] = {n: _finite_or_none(v) for n, v in getattr(st, "log10_odds", {}).items()}
            data["leader_params"] = self._leader_params()
            if st is not None:
                # the uncapped log10 ratio and how far to believe the leader's fit (tasai watch shows both)
                data["log10_evidence_ratio"] = _finite_or_none(st.log_evidence_ratio / math.log(10.0))
                from tasai.data.fit import trust
                t = trust(st, self.cfg.stop.decisive_ratio)
                data["trust"] = {"leader": t["leader"], "quality": t["quality"], "warnings": t["warnings"]}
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
        if self.stop_reason is None and self._external_stop is not None:
            self._stop(*self._external_stop)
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
            props = [Proposal(H=h, E=e, hkl=hkl, phase="seed", policy="seed") for h, hkl, e in self._seed_points]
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
        """Fit the candidate models on the discovery data.  The background is a fitted parameter of every model
        (issue 25.3); only models that opt in with ``frozen_after_discovery = ["background"]`` (the paper's rule)
        get it frozen here, at the median of the lower half of the discovery intensities."""
        data: dict[str, Any] = {"phase": "handoff", "n_discovery": n_discovery}
        if any("background" in m.frozen_after_discovery for m in self.models):
            b = self._background_estimate()
            self.frozen = {"background": b}
            self.engine.freeze(self.frozen)
            data["background"] = b
        self._event("phase_changed", data)
        if self.frozen or self.state is None:   # else the fit of the last discovery batch stands (tasai fit agrees)
            self._update_inference()

    def _physics_phase(self) -> None:
        """Phase 4, physics batches (and phase 5, mapping, when configured and the model is ready for it) until
        the run is decisive and precise, the planner abstains or the budget or beam time is spent."""
        cfg = self.cfg
        while self._can_continue():
            n = min(cfg.run.batch_size, cfg.run.budget - len(self.measurements))
            if self._handed_back():
                self._set_phase("discovery")
                props = self._discovery_props(n, [])
                if not props or not self._run_batch(props, "loggp_active", []):
                    if self.stop_reason is None:
                        self._stop("nothing left to measure", f"the discovery policy {cfg.discovery.policy!r} "
                                                              "(handed back: no candidate fits) proposed no point")
                    break
                continue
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
                if self.stop_reason is None:
                    self._stop("nothing left to measure", "the last batch measured nothing")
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
        release = getattr(self.instrument, "release", None)
        if callable(release):       # a distributed run gives its lease on the instrument host back
            try:
                release()
            except Exception:
                pass
        return RunResult(summary, self.measurements, self.history, self.log.folder if self.log else None, self.events)

    def _time_up(self) -> bool:
        """``stop.max_beam_time`` is set and the instrument clock (counting + moves) has reached it."""
        t = self.cfg.stop.max_beam_time
        return t is not None and self.clock >= t

    def _can_continue(self) -> bool:
        return (self._external_stop is None and len(self.measurements) < self.cfg.run.budget
                and not self._time_up() and not self._all_refused)

    # ------------------------------------------------------------------ an outside owner of the run
    def request_stop(self, reason: str, detail: str) -> None:
        """End the run at the next point boundary with this ``stop_reason`` (thread-safe: one assignment); the
        point being measured finishes or is refused by its instrument."""
        self._external_stop = (str(reason), str(detail))

    def exclude_candidates(self, mask, reason: str) -> int:
        """Drop the candidates where the boolean ``mask`` (over :attr:`candidates`) is true - points the
        instrument has shown it cannot measure - so no policy proposes them again; a ``warning`` event says how
        many and why.  Returns the number dropped."""
        mask = np.asarray(mask, bool).reshape(-1)
        n = int(mask.sum())
        if n:
            self.candidates = self.candidates.subset(np.flatnonzero(~mask))
            self.warn("candidates_excluded", f"{n} candidate point(s) dropped ({len(self.candidates)} left): {reason}")
            if len(self.candidates) == 0:
                self.request_stop("nothing left to measure", f"every candidate was excluded ({reason})")
        return n

    def warn(self, event: str, detail: str) -> None:
        """A ``warning`` event in the run log (and to watchers), e.g. from an outside owner of the run."""
        self._event("warning", {"event": event, "detail": detail})

    def _within_learnt_limits(self, p: Proposal) -> bool:
        ang = self.model.angles(np.array([p.hkl], float), np.array([p.E], float))
        for m, (lo, hi) in self._learnt_limits.items():
            a = float(np.asarray(ang.get(m, [np.nan]))[0])
            if math.isfinite(a) and not lo - 1e-9 <= a <= hi + 1e-9:
                return False
        return True

    def _refused(self, req: MeasurementRequest, reason: str, limits: dict | None = None) -> None:
        """After a refusal (live or replayed, so a resumed run plans exactly as the original did): motor limits
        the instrument showed drop every candidate outside them; then the outside owner's hook."""
        if limits:
            for m, (lo, hi) in limits.items():
                old = self._learnt_limits.get(m, (-math.inf, math.inf))
                self._learnt_limits[m] = (max(old[0], float(lo)), min(old[1], float(hi)))
            ang = self.model.angles(self.candidates.hkl, self.candidates.E)
            out = np.zeros(len(self.candidates), bool)
            for m, (lo, hi) in limits.items():
                a = np.asarray(ang.get(m, np.full(len(self.candidates), np.nan)), float)
                out |= np.isfinite(a) & ((a < float(lo) - 1e-9) | (a > float(hi) + 1e-9))
            shown = ", ".join(f"{m} in [{float(lo):g}, {float(hi):g}]" for m, (lo, hi) in limits.items())
            self.exclude_candidates(out, f"the instrument allows {shown} (learnt from the refusal of {req.id})")
        if self.on_refusal is not None:
            self.on_refusal(req, reason)

    @staticmethod
    def replay_of(log: RunLog) -> "_Replay":
        """What a verified run log holds for a resumed controller (``Controller(..., replay=...)``)."""
        return _Replay(log.check.records)

    @staticmethod
    def run_id_of(log: RunLog) -> str | None:
        """The run id a log was written under (its ``run_started`` event, else its first request)."""
        recs = log.check.records
        for r in recs:
            d = r.get("data")
            if r["kind"] == "event" and d.get("type") == "run_started" and isinstance(d.get("data"), dict):
                if d["data"].get("run_id"):
                    return d["data"]["run_id"]
        return next((r["data"]["run_id"] for r in recs if r["kind"] == "request"), None)

    def _stop(self, reason: str, detail: str) -> None:
        """Why the run stops: summary ``stop_reason`` / ``stop_detail`` and, at the end of the run, a ``stopped``
        event."""
        self.stop_reason, self.stop_detail = reason, detail

    def _precise_detail(self) -> str:
        st, s = self.state, self.cfg.stop
        fit = st.fits[st.leader]
        ps = self._precise_params(fit)
        worst = max((abs(fit.stderr.get(p, math.inf)) / max(abs(fit.values.get(p, 0.0)), 1e-12), p) for p in ps) \
            if ps else (0.0, "-")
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

    #: the background terms are nuisances of the precision rule: fitted (issue 25.3), but the physics does not wait
    #: for them to be known to a relative precision (a slope near 0 never would be); before they were frozen
    PRECISION_EXEMPT = ("background", "background_slope")

    def _precise_params(self, fit) -> list[str]:
        return [p for p in fit.free if p not in self.PRECISION_EXEMPT]

    def _leader_precise(self, rel: float) -> bool:
        """Every free parameter of the leader's fit (the background terms excepted) has a finite stderr <= ``rel``
        x |value|."""
        fit = self.state.fits[self.state.leader]
        for p in self._precise_params(fit):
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
        if st is None or not self._map_decisive():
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

    def _map_decisive(self) -> bool:
        """The leader is decisive (``stop.decisive_ratio``) - or, with ``mapping.pool_agreeing``, decisive about
        the *map*: the rivals still in the running whose fitted maps agree with the leader's (truth-weighted
        error sum |I_rival - I_lead| I_lead / sum I_lead^2 on the map-error reference grid, at most
        ``mapping.map_error``) are pooled with it, and the pool's posterior is at least the ratio times every
        other model's.  Nested classes (a model that contains the leader at a boundary of its parameters) are
        never decisive against it by the evidence alone, but predict the same map."""
        st, ratio, mc = self.state, self.cfg.stop.decisive_ratio, self.cfg.mapping
        if st.decisive(ratio):
            return True
        if not mc.pool_agreeing or len(st.posterior) < 2:
            return False
        from tasai.planning.mapping import map_reference, reference_sigma_e
        post, lead = st.posterior, st.leader
        pool, against = float(post[lead]), 0.0
        H, E = map_reference(self.cut, mc.n_ref)
        hkl = self.cut.hkl(H)
        sig = reference_sigma_e(self.model, hkl, E)
        T = None
        for name, p in post.items():
            if name == lead:
                continue
            if p * ratio < pool:        # already out of the running: no need to compare its map
                against = max(against, float(p))
                continue
            if T is None:
                T = np.maximum(np.asarray(st.predict(lead, hkl, E, sig), float).reshape(-1), 0.0)
            R = np.maximum(np.asarray(st.predict(name, hkl, E, sig), float).reshape(-1), 0.0)
            d = float(np.sum(np.abs(R - T) * T) / (np.sum(T * T) + 1e-12))
            if math.isfinite(d) and d <= mc.map_error:
                pool += float(p)
            else:
                against = max(against, float(p))
        return pool >= ratio * against

    def _handed_back(self) -> bool:
        """The hand-back rule (``discovery.hand_back``): when no candidate fits (:func:`no_candidate_fits`), the
        batch goes back to the discovery policy; re-evaluated before every batch, so a candidate that fits again
        (a refit out of a local minimum) takes the batches back.  Each change is a ``warning`` event (and a
        progress line): ``no_candidate_fits`` with every model's deviance per dof and the range counting
        noise allows, or ``candidate_fits_again``."""
        d = self.cfg.discovery
        if not d.hand_back or not self.discovery_enabled or self.state is None:
            return False
        bad, detail = no_candidate_fits(self.state, d.misfit_ratio, d.misfit_min_dof)
        if bad != self._handing_back:
            self._handing_back = bad
            if bad:
                self.hand_backs.append({"n_measurements": len(self.measurements), "batch": self.batch,
                                        "detail": detail})
                msg = (f"no candidate model fits ({detail}): control goes back to the model-agnostic discovery "
                       f"policy {d.policy!r}")
                ev = "no_candidate_fits"
            else:
                msg = f"a candidate fits again ({detail}): back to physics"
                ev = "candidate_fits_again"
            self._event("warning", {"event": ev, "batch": self.batch, "n_measurements": len(self.measurements),
                                    "detail": msg})
            self.progress(f"warning: {msg}")
        return bad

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
                injected_props.append(Proposal(H=float(locate(self.cut, [[it.h, it.k, it.l]], [it.E], 1e-6)[0])
                                               if isinstance(self.cut, PathDomain) else
                                               float(self.cut.H_of(np.array([[it.h, it.k, it.l]]))[0]), E=it.E,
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
                               **state_summary(self.state, self.cfg.stop.decisive_ratio,
                                               [f"batch {m.provenance.batch}" if m.provenance.batch is not None
                                                else "seed data" for m in self.measurements]),
                               "time": {"science_s": self.science_s, "move_s": self.move_s,
                                        "total_s": self.clock},
                               "phases": self.phases, "frozen": self.frozen,
                               "stop_reason": self.stop_reason, "stop_detail": self.stop_detail,
                               "phase_counts": phase_counts(self.data.phase)}
        if self.cfg.discovery.hand_back:
            out["hand_back"] = {"active_at_end": self._handing_back, "events": list(self.hand_backs)}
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


def no_candidate_fits(state, ratio: float, min_dof: int) -> tuple[bool, str]:
    """(True when no candidate fits, what each model's fit says).  A model does not fit when its statistic per
    degree of freedom (the count-statistics deviance of :mod:`tasai.inference.likelihood`, chi^2 off the count
    path; :func:`tasai.inference.engine.fit_quality`) is above the 2-sd range it would have if the model were
    right *and* at least ``ratio`` times its expected value.  A model with fewer than ``min_dof`` degrees of
    freedom, or no quality record, counts as fitting (no verdict yet); so does an empty state."""
    fits = getattr(state, "fits", None) or {}
    if not fits:
        return False, "no fits"
    said, bad = [], []
    for name, f in fits.items():
        q = getattr(f, "quality", None) or {}
        per, exp, rng = q.get("per_dof"), q.get("expected_per_dof"), q.get("range") or [None, None]
        if q.get("dof") is None or q["dof"] < min_dof or exp is None or rng[1] is None:
            said.append(f"{name}: no verdict ({q.get('dof', 0)} dof)")
            bad.append(False)
            continue
        per = math.inf if per is None else float(per)
        miss = per > float(rng[1]) and per >= ratio * max(float(exp), 1e-12)
        bad.append(miss)
        said.append(f"{name}: {q.get('statistic', 'statistic')} per dof {per:.3g}, expected {float(exp):.3g} "
                    f"(2-sd range up to {float(rng[1]):.3g}) over {q['dof']} dof")
    return all(bad), "; ".join(said)


def refusal_detail(batch: int, reasons: list[str]) -> str:
    """``stop_detail`` of a batch the instrument refused entirely: each distinct reason with its count."""
    counts: dict[str, int] = {}
    for r in reasons:
        counts[r] = counts.get(r, 0) + 1
    top = sorted(counts.items(), key=lambda kv: -kv[1])
    said = "; ".join(f"{r} ({n} of {len(reasons)})" for r, n in top[:3])
    more = f"; and {len(top) - 3} other reasons" if len(top) > 3 else ""
    return f"the instrument refused every point of batch {batch}: {said}{more}"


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
            # config.toml: the resolved config (overrides applied, defaults filled in), never the hidden truth on
            # a planner host (zenoh mode: the instrument host alone holds it); ``config_text``, the file's own
            # text, is in it already
            from tasai.config import resolved_toml
            log = RunLog.create(out, raw if raw is not None else cfg.model_dump(mode="json"),
                                resolved_toml(cfg, truth=cfg.bus.mode != "zenoh"), files=files)
            _observe(log)
            if ctl._lease is not None:        # a distributed run: the lease secret goes with its folder
                from tasai.run.bus import save_run_lease
                save_run_lease(log.folder, ctl._lease)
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
    except OSError as exc:
        raise _unwritable(exc, log.folder if log is not None else None) from None
    finally:
        ctl.close()
        if log is not None:
            log.close()


def _resumable(exc: Exception, folder: Path | None) -> None:
    """A host lost mid-run: the log is consistent; say how to continue (in the error's one line)."""
    if folder is not None and exc.args:
        exc.args = (f"{exc.args[0]}; the run log is consistent - once the host is back, continue with: "
                    f"tasai resume {folder}", *exc.args[1:])


def _unwritable(exc: OSError, folder: Path | None) -> Exception:
    """A file of the run folder could not be written (a full disk, a folder made read-only mid-run): one line
    naming the file, and - the log being consistent up to its last whole line - how to continue."""
    if folder is None:
        return exc
    what = f"cannot write {exc.filename}" if exc.filename else "cannot write the run folder"
    return TasaiError(f"{what}: {exc.strerror or exc}; the run log is consistent - once the folder is writable "
                      f"again (e.g. space freed), continue with: tasai resume {folder}")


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
            begin = getattr(progress, "begin", None)    # the bar at once: the replay refits every logged batch
            if begin is not None:
                begin(cfg.run.budget, n_done, phase or "seed")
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
    except OSError as exc:
        raise _unwritable(exc, folder) from None
    finally:
        ctl.close()
        log.close()
