"""``simulated_tas``: the triple-axis digital twin.

``factory(config, observation=None, seed=0, registry=None, window=None)``

* ``config``       the validated :class:`tasai.config.InstrumentConfig`; its ``truth`` table is the hidden truth
  (any backend + model + parameters; ``truth.params`` may also set ``amplitude`` and ``background``).
* ``observation``  the experiment's ``[observation]`` (:class:`tasai.config.ObservationConfig` or a mapping);
  ``truth.observation`` overrides it.  ``None`` means the ObservationConfig defaults.
* ``seed``         the run seed; ``[instrument.options] seed`` overrides it.
* ``registry``     the plugin registry that builds the truth backend (default: ``default_registry()``).
* ``window``       optional :class:`tasai.config.WindowConfig`: requests off the cut or outside its ranges are
  refused, and the simple motor model measures ΔH along its direction.

Behaviour

* The instrument model is :class:`tasai.physics.tas.TASModel`.  The truth intensity is the observation model
  convolved as ``truth.resolution`` says: ``"sampled"`` (the default: the instrument sees the full 4-D
  Cooper-Nathans resolution ellipsoid, whatever the planner's model assumes) / ``"linearised"``, ``"projected"`` = the projected energy width only, or ``"observation"`` = the
  truth's ``[observation]`` setting, where ``resolution = "none"`` means no broadening.  A
  ``truth.observation.resolution`` wins; with ``kinematics = "none"`` there is no resolution matrix and the
  observation's own setting applies (see ``tasai.api.truth_observation_config``).
* A virtual clock: each measurement advances it by move time + count time; nothing sleeps.
* ``exposure`` (counts per unit intensity) is ``counts_per_unit x count time`` for Poisson (and noise-free)
  counting, so the fit uses the count likelihood; Gaussian noise has no raw counts (its ``counts`` are the
  equivalent counts, for the record) and reports ``exposure = None``.
* Counting noise comes from :mod:`tasai.physics.noise` with a fresh generator per request: the ``seq``-th child of
  the ``noise`` child of the run's SeedSequence (:class:`tasai.run.streams.RunStreams`), never the bare seed and
  never a planner, inference or scenario stream; a resumed run that repeats a sequence number reproduces
  the same counts.
* Idempotent by request id: a repeated id returns the stored measurement (no new count, no move); a
  repeated id with a different point or count time is refused.
* Requests outside the window, the count-time limits, e_limits, the scattering triangle or the motor limits
  raise :class:`tasai.errors.RequestRefused` naming the check; nothing moves and no counts are made.
  ``kinematics = "none"`` skips the spectrometer checks (fixed-Q toys) but keeps the others.
* Monitor requests count ``monitor / monitor_rate`` seconds (``[instrument.options] monitor_rate``).
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (ConfigError, hookimpl, InstrumentConfig, InstrumentDriverSpec, Measurement, MeasurementRequest,
                       noise as _noise, ObservationConfig, Position, RequestRefused, RunStreams, StatefulDriver,
                       validate_options, WindowConfig)


class SimulatedTASOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    seed: int | None = Field(default=None, ge=0, description="overrides the run seed for the counting noise")
    monitor_rate: float = Field(default=1000.0, gt=0, description="monitor counts per second (monitor requests)")


class SimulatedTAS(StatefulDriver):
    name = "simulated_tas"

    def __init__(self, config: InstrumentConfig, observation: ObservationConfig | Mapping | None = None,
                 seed: int = 0, registry=None, window: WindowConfig | Mapping | None = None):
        from tasai.api import NUISANCE, ObservationModel, TASModel, truth_observation_config

        truth = config.truth                # the hidden truth: kept in this driver only (self._obs, self._params)
        self.config = config.without_truth()
        opts = validate_options(SimulatedTASOptions, config.options, where="instrument")
        self.seed = int(opts["seed"] if opts["seed"] is not None else seed)
        self._streams = RunStreams(self.seed)
        self.monitor_rate = float(opts["monitor_rate"])
        if window is not None and not isinstance(window, WindowConfig):
            window = WindowConfig.model_validate(dict(window))
        self.window = window
        self.model = TASModel(self.config, cut_direction=None if window is None else window.direction)
        if truth is None:
            raise ConfigError("instrument.truth", "the simulated TAS needs a hidden truth: add a [truth] table "
                                                  "(backend, model, params)")
        if registry is None:
            from tasai.api import default_registry
            registry = default_registry()
        fm = registry.create("backend", truth.backend, truth.model, **truth.backend_options)
        phys = {k: v for k, v in truth.params.items() if k not in NUISANCE}
        fm.check_params(phys, where="truth.params")
        obs = truth_observation_config(config, observation)
        self._obs = ObservationModel(fm, obs, instrument=self.model)
        getattr(self._obs.model, "hide_values", lambda: None)()   # a backend error never quotes the truth
        self._params = dict(truth.params)
        self._noise = config.noise
        self._clock = 0.0
        h, k, l, E = config.start
        self._pos = Position(float(h), float(k), float(l), float(E))
        self._done: dict[str, Measurement] = {}

    # ------------------------------------------------------------------------------------ truth

    def _truth(self, hkl: np.ndarray, E: np.ndarray) -> np.ndarray:
        sig = self.model.sigma_e(hkl, E) if self._obs.form == "projected" else None
        return self._obs.intensity(self._params, hkl, E, sigma_e=sig)

    # ------------------------------------------------------------------------------------ checks

    def _check(self, req: MeasurementRequest, t: float) -> None:
        lo, hi = self.config.count_time_limits
        if not lo <= t <= hi:
            what = "count_time" if req.count_time is not None else f"monitor={req.monitor:g} -> count_time"
            raise RequestRefused(f"{what}={t:g} s outside count_time_limits [{lo:g}, {hi:g}]", req.id)
        hkl = np.array([[req.h, req.k, req.l]], float)
        if self.window is not None:
            w = self.window
            d = np.asarray(w.direction, float)
            o = np.asarray(w.origin, float)
            rel = hkl[0] - o
            H = float(rel @ d / (d @ d)) if d @ d > 0 else 0.0
            off = float(np.linalg.norm(rel - H * d))
            if off > 1e-6:
                raise RequestRefused(f"Q=({req.h:g}, {req.k:g}, {req.l:g}) is off the cut origin {tuple(w.origin)} + "
                                     f"H*{tuple(w.direction)} by {off:.3g} r.l.u.", req.id)
            if not w.h_min - 1e-9 <= H <= w.h_max + 1e-9:
                raise RequestRefused(f"H={H:.4g} outside the window [{w.h_min:g}, {w.h_max:g}]", req.id)
            if not w.e_min - 1e-9 <= req.E <= w.e_max + 1e-9:
                raise RequestRefused(f"E={req.E:.4g} meV outside the window [{w.e_min:g}, {w.e_max:g}]", req.id)
        r = self.model.reachable(hkl, np.array([req.E]))
        if not r.ok[0]:
            raise RequestRefused(r.reasons[0] or "point not reachable", req.id)

    # ------------------------------------------------------------------------------------ interface

    def measure(self, request: MeasurementRequest | Mapping) -> Measurement:
        req = request if isinstance(request, MeasurementRequest) else MeasurementRequest.model_validate(dict(request))
        t = float(req.count_time) if req.count_time is not None else float(req.monitor) / self.monitor_rate
        old = self._done.get(req.id)
        if old is not None:
            same = (np.allclose([old.h, old.k, old.l, old.E], [req.h, req.k, req.l, req.E], atol=1e-9)
                    and abs(old.count_time - t) <= 1e-9 * max(1.0, t))
            if not same:
                raise RequestRefused(f"request id {req.id!r} was already measured at a different point or count "
                                     "time; ids must be unique", req.id)
            return old
        self._check(req, t)
        hkl = np.array([[req.h, req.k, req.l]], float)
        E = np.array([float(req.E)])
        move = float(self.model.move_time(self._pos, hkl, E)[0])
        if not np.isfinite(move):
            raise RequestRefused("move time is not finite (the target cannot be set)", req.id)
        I = self._truth(hkl, E)
        rng = self._streams.noise_rng(req.seq)
        counts, inten, sig = _noise.sample(I, t, self._noise, rng)
        ang = None
        if self.model.kinematics_kind == "tas":
            ang = {m: float(v[0]) for m, v in self.model.angles(hkl, E).items()}
        start = self._clock
        self._clock = start + move + t
        self._pos = Position(req.h, req.k, req.l, float(req.E), ang)
        m = Measurement(request_id=req.id, seq=req.seq, run_id=req.run_id, h=req.h, k=req.k, l=req.l, E=req.E,
                        counts=float(counts[0]), count_time=t, monitor=req.monitor, intensity=float(inten[0]),
                        exposure=(self._noise.counts_per_unit * t if self._noise.kind != "gaussian" else None),
                        sigma=float(sig[0]), move_time=move, started_at=start, finished_at=self._clock,
                        angles=ang, instrument=self.config.name, provenance=req.provenance)
        self._done[req.id] = m
        return m

    def describe(self) -> dict[str, Any]:
        """What the instrument is (never the truth)."""
        return {"name": self.name, "instrument": self.config.name, "noise": _noise.describe(self._noise),
                "model": self.model.describe(), "resolution": self._obs.obs.resolution}


def make(config: InstrumentConfig, observation=None, seed: int = 0, registry=None, window=None) -> SimulatedTAS:
    return SimulatedTAS(config, observation=observation, seed=seed, registry=registry, window=window)


@hookimpl
def tasai_instrument_drivers():
    yield InstrumentDriverSpec(
        name="simulated_tas", factory=make,
        summary="Simulated triple-axis spectrometer: Cooper-Nathans broadening, Poisson/Gaussian counting, "
                "virtual clock")
