"""Instrument driver ``box_tas``: a simulated spectrometer with a box-shaped reach and a constant energy
resolution - the smallest complete implementation of the instrument contract.

* :class:`BoxModel` (an ``InstrumentModel``) is what the planner may compute locally: which (Q, E) points
  are reachable and why not, a (constant) resolution, and how long a move takes.
* :class:`BoxTAS` (an ``InstrumentDriver``, built on ``StatefulDriver``, which implements ``position``,
  ``clock`` and ``sync`` from its ``_pos``, ``_clock`` and ``_done``) counts.  It re-validates every
  request, refuses with ``RequestRefused`` naming the limit (nothing moves), is idempotent by request id,
  and keeps a virtual clock.  Being a *simulated* instrument, it is the one place that reads the config's hidden truth.

Options (``[instrument.options]``): ``fwhm_e`` (meV), ``q_max`` (r.l.u.), ``seed`` (overrides run.seed).
"""
from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (ConfigError, InstrumentConfig, InstrumentDriverSpec, InstrumentModel, Measurement,
                       MeasurementRequest, ObservationConfig, ObservationModel, Position, Reach, RequestRefused,
                       Resolution, StatefulDriver, default_registry, hookimpl, validate_options)

FWHM_TO_SIGMA = 1.0 / 2.354820045


class BoxOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    fwhm_e: float = Field(default=1.0, gt=0, description="energy resolution FWHM (meV), the same everywhere")
    q_max: float = Field(default=2.0, gt=0, description="largest |h|, |k|, |l| the sample table reaches (r.l.u.)")
    seed: int | None = Field(default=None, description="counting seed (default: run.seed)")


class BoxModel(InstrumentModel):
    def __init__(self, config: InstrumentConfig, fwhm_e: float, q_max: float):
        self.e_limits = tuple(config.e_limits)
        self.q_max = float(q_max)
        self.fwhm_e = float(fwhm_e)
        self.motors = config.motors

    def reachable(self, hkl, E) -> Reach:
        hkl = np.asarray(hkl, float).reshape(-1, 3)
        E = np.asarray(E, float).reshape(-1)
        q_ok = np.all(np.abs(hkl) <= self.q_max, axis=1)
        e_ok = (E >= self.e_limits[0]) & (E <= self.e_limits[1])
        reasons = [None if (q and e) else
                   (f"|Q| component beyond q_max={self.q_max:g} r.l.u." if not q else
                    f"E={x:g} meV outside e_limits [{self.e_limits[0]:g}, {self.e_limits[1]:g}]")
                   for q, e, x in zip(q_ok, e_ok, E)]
        return Reach(ok=q_ok & e_ok, reasons=reasons)

    def angles(self, hkl, E) -> dict[str, np.ndarray]:
        return {}                                    # this instrument reports no motor angles

    def resolution(self, hkl, E) -> Resolution:
        n = len(np.asarray(E, float).reshape(-1))
        sigma = self.fwhm_e * FWHM_TO_SIGMA
        M = np.zeros((n, 4, 4))
        M[:, 2, 2] = 1.0 / sigma ** 2                # energy only; Q is not resolved by this toy
        f = np.full(n, self.fwhm_e)
        return Resolution(matrix=M, axes=("Qx", "Qy", "E", "Qz"), fwhm_e_projected=f, fwhm_e_slice=f,
                          ok=self.reachable(hkl, E).ok)

    def move_time(self, start: Position, hkl, E) -> np.ndarray:
        hkl = np.asarray(hkl, float).reshape(-1, 3)
        E = np.asarray(E, float).reshape(-1)
        dq = np.linalg.norm(hkl - np.array([start.h, start.k, start.l]), axis=1)
        m = self.motors
        return m.overhead + np.maximum(dq / m.v_h, np.abs(E - start.E) / m.v_e)


class BoxTAS(StatefulDriver):
    name = "box_tas"

    def __init__(self, config: InstrumentConfig, observation: ObservationConfig | None = None, seed: int = 0,
                 registry=None):
        opts = validate_options(BoxOptions, config.options, where="instrument")
        self.config = config
        self.model = BoxModel(config, opts["fwhm_e"], opts["q_max"])
        self.seed = int(opts["seed"] if opts["seed"] is not None else seed)
        truth = config.truth
        if truth is None:
            raise ConfigError("instrument.truth", "the box_tas simulator needs a hidden truth: add a [truth] "
                                                  "table (backend, model, params)")
        registry = registry if registry is not None else default_registry()
        backend = registry.create("backend", truth.backend, truth.model, **truth.backend_options)
        obs = (observation or ObservationConfig()).model_dump()
        obs.update(truth.observation)
        self._truth = ObservationModel(backend, ObservationConfig.model_validate(obs))
        self._params = dict(truth.params)
        self._cps = float(config.noise.counts_per_unit)
        h, k, l, E = config.start
        self._pos = Position(h, k, l, E)
        self._clock = 0.0
        self._done: dict[str, Measurement] = {}

    def measure(self, request: MeasurementRequest) -> Measurement:
        req = request if isinstance(request, MeasurementRequest) else MeasurementRequest.model_validate(request)
        if req.id in self._done:                     # idempotent: a repeated id never counts again
            return self._done[req.id]
        if req.count_time is None:
            raise RequestRefused("box_tas counts by time only (monitor counting is not supported)", req.id)
        t = float(req.count_time)
        lo, hi = self.config.count_time_limits
        if not lo <= t <= hi:
            raise RequestRefused(f"count_time={t:g} s outside count_time_limits [{lo:g}, {hi:g}]", req.id)
        hkl, E = np.array([[req.h, req.k, req.l]]), np.array([req.E])
        reach = self.model.reachable(hkl, E)
        if not reach.ok[0]:
            raise RequestRefused(reach.reasons[0], req.id)
        move = float(self.model.move_time(self._pos, hkl, E)[0])
        sigma_e = self.model.sigma_e(hkl, E)
        rate = float(self._truth.intensity(self._params, hkl, E, sigma_e=sigma_e)[0])
        rng = np.random.default_rng([self.seed, req.seq])    # one stream per request: resumable
        counts = float(rng.poisson(max(rate, 0.0) * t * self._cps))
        start = self._clock
        self._clock = start + move + t
        self._pos = Position(req.h, req.k, req.l, req.E)
        m = Measurement(request_id=req.id, seq=req.seq, run_id=req.run_id, h=req.h, k=req.k, l=req.l, E=req.E,
                        counts=counts, count_time=t, intensity=counts / (t * self._cps),
                        sigma=float(np.sqrt(max(counts, 1.0))) / (t * self._cps), move_time=move,
                        started_at=start, finished_at=self._clock, instrument=self.config.name,
                        provenance=req.provenance)
        self._done[req.id] = m
        return m

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "instrument": self.config.name, "fwhm_e": self.model.fwhm_e}


def make(config: InstrumentConfig, observation: ObservationConfig | None = None, seed: int = 0,
         registry=None) -> BoxTAS:
    """The driver factory: tasai passes the validated [instrument] table and, if the factory accepts
    them, ``observation``, ``seed``, ``registry`` and ``window`` as keywords."""
    return BoxTAS(config, observation=observation, seed=seed, registry=registry)


@hookimpl
def tasai_instrument_drivers():
    yield InstrumentDriverSpec(name="box_tas", factory=make, options=BoxOptions,
                               summary="simulated spectrometer with a box reach and constant resolution (example)")
