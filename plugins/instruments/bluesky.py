"""``bluesky``: a TAS on EPICS, driven through a bluesky ``RunEngine`` (optional extra ``bluesky``).

``factory(config, observation=None, seed=0, registry=None, window=None)``; ``[instrument.options]``:

* ``prefix`` (``"tasai:"``), ``motors`` (``{a1 = "PV", ...}``; default ``PREFIX + "a1"`` ...), ``counter`` (the
  counter's PV prefix; default ``PREFIX + "cnt:"``): the six angles A1-A6 are ``ophyd.EpicsMotor`` s, the counter
  a :class:`tasai.integrations.bluesky.TasCounter` (preset time or monitor, counts, monitor counts, counted seconds).
* ``epics_env``: ``EPICS_CA_*`` variables set before the first connection (else the process environment rules).
* ``limits_from_epics`` (true): the planner's instrument model plans inside the limits the motors enforce (read
  once at connect, intersected with ``[instrument] limits``).  Either way every request is checked against the
  motors' limits before anything moves (ophyd's ``LimitError``): refused with ophyd's reason, the planner goes on.
* ``connect_timeout`` (10 s), ``reconnect_timeout`` (120 s: how long a lost IOC may stay away before the run stops
  with an error), ``move_timeout`` (60 s), ``count_slack`` (30 s beyond the count time), ``monitor_rate``
  (1000 monitor counts per second, to check monitor requests against ``count_time_limits``).
* ``documents``: a path; every event-model document of every run is appended there as a JSON line
  ``[name, doc]``.  In-process subscribers use ``driver.RE.subscribe(callback)``.

Behaviour

* A measurement is :func:`tasai.integrations.bluesky.measure_plan` executed by the driver's ``RunEngine``: its own run with
  start, descriptor, one ``primary`` event (counter and the six read-back angles) and stop.  The start document
  carries the request (``tasai_request``, ``seq``, ``run_id``, the asked ``h, k, l, E``).
* The measurement reports the **read-back** angles and the (h, k, l, E) computed back from them
  (:meth:`tasai.physics.tas.TASModel.hkle_from_angles`), the counts, the monitor counts and the counted seconds; the
  intensity and sigma follow from the counts with the configured noise model (:func:`tasai.integrations.bluesky.intensity_from_counts`).
* The clock is the instrument's time: each measurement adds its move's wall time (timed by the plan) and
  the counted seconds the counter reports.
* Idempotent by request id.  A lost IOC (disconnect, timeout) is waited for (``reconnect_timeout``) and the
  *same* request is executed again from the start: a measurement is recorded once, when it completed.
"""
from __future__ import annotations

import time
from typing import Any, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (ConfigError, hookimpl, InstrumentConfig, InstrumentDriverSpec, Measurement, MeasurementRequest,
                       Position, RequestRefused, StatefulDriver, TasaiError, validate_options, WindowConfig)

MOTORS = ("a1", "a2", "a3", "a4", "a5", "a6")


class BlueskyOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    prefix: str = Field(default="tasai:", description="PV prefix of the motors (PREFIX a1..a6) and counter (PREFIX cnt:)")
    motors: dict[str, str] = Field(default_factory=dict, description="motor -> PV name (a1..a6)")
    counter: str | None = Field(default=None, description="the counter's PV prefix")
    epics_env: dict[str, str] = Field(default_factory=dict)
    limits_from_epics: bool = True
    connect_timeout: float = Field(default=10.0, gt=0)
    reconnect_timeout: float = Field(default=120.0, gt=0)
    move_timeout: float = Field(default=60.0, gt=0)
    count_slack: float = Field(default=30.0, gt=0)
    monitor_rate: float = Field(default=1000.0, gt=0)
    documents: str | None = None


class BlueskyTAS(StatefulDriver):
    name = "bluesky"

    def __init__(self, config: InstrumentConfig, observation=None, seed: int = 0, registry=None,
                 window: WindowConfig | Mapping | None = None):
        opts = BlueskyOptions(**validate_options(BlueskyOptions, config.options, where="instrument"))
        if config.kinematics != "tas":
            raise ConfigError("instrument.kinematics", "the bluesky driver moves spectrometer angles: kinematics "
                                                       "must be 'tas'")
        unknown = sorted(set(opts.motors) - set(MOTORS))
        if unknown:
            raise ConfigError(f"instrument.options.motors.{unknown[0]}", f"unknown motor; motors are {list(MOTORS)}")
        from tasai.api import bluesky_tools as tb
        tb.configure_epics(opts.epics_env)
        tb._import()
        from bluesky import RunEngine
        from tasai.api import TASModel

        if window is not None and not isinstance(window, WindowConfig):
            window = WindowConfig.model_validate(dict(window))
        self.config = config
        self.opts = opts
        self._tb = tb
        self.pvs = {m: opts.motors.get(m, f"{opts.prefix}{m}") for m in MOTORS}
        self.counter_pv = opts.counter if opts.counter is not None else f"{opts.prefix}cnt:"
        try:
            self.motors, self.counter = tb.make_devices(self.pvs, self.counter_pv, connect_timeout=opts.connect_timeout)
        except TimeoutError as exc:
            raise ConfigError("instrument.options", f"cannot reach the EPICS IOC: {exc} (is it running? check "
                                                    "prefix/motors/counter and EPICS_CA_ADDR_LIST, "
                                                    "EPICS_CA_SERVER_PORT)") from None
        self.epics_limits = tb.motor_limits(self.motors)
        cfg_model = config
        if opts.limits_from_epics:
            cfg_model = config.model_copy(update={"limits": tb.merge_limits(config.limits, self.epics_limits)})
        self.model = TASModel(cfg_model, cut_direction=None if window is None else window.direction)
        self._check_model = TASModel(config, cut_direction=None if window is None else window.direction)
        self.RE = RunEngine({}, context_managers=[], call_returns_result=True)
        self.collector = tb.DocumentCollector(opts.documents)
        self.RE.subscribe(self.collector)
        self.outages = 0
        self.retries = 0
        self._done: dict[str, Measurement] = {}
        self._clock = 0.0
        h, k, l, E = config.start
        rb = self._readback()
        self._pos = Position(float(h), float(k), float(l), float(E), rb)

    # ------------------------------------------------------------------------------------ helpers

    def _readback(self) -> dict[str, float] | None:
        try:
            return {m: float(self.motors[m].position) for m in MOTORS}
        except Exception:
            return None

    def _check(self, req: MeasurementRequest, t: float) -> dict[str, float]:
        lo, hi = self.config.count_time_limits
        if not lo <= t <= hi:
            what = "count_time" if req.count_time is not None else f"monitor={req.monitor:g} -> count_time"
            raise RequestRefused(f"{what}={t:g} s outside count_time_limits [{lo:g}, {hi:g}]", req.id)
        hkl = np.array([[req.h, req.k, req.l]], float)
        E = np.array([float(req.E)])
        r = self._check_model.reachable(hkl, E)
        if not r.ok[0]:
            raise RequestRefused(r.reasons[0] or "point not reachable", req.id)
        ang = {m: float(v[0]) for m, v in self._check_model.angles(hkl, E).items()}
        from ophyd.utils import LimitError
        for m in MOTORS:   # ophyd's own check, before anything moves
            try:
                self.motors[m].check_value(ang[m])
            except LimitError as exc:
                # ophyd says the motor's range ("outside of range: [lo, hi]"): the planner learns it
                import re
                rng = re.search(r"range: \[\s*([-+0-9.eE]+),\s*([-+0-9.eE]+)\s*\]", str(exc))
                limits = {m: (float(rng.group(1)), float(rng.group(2)))} if rng else None
                raise RequestRefused(f"{m.upper()}={ang[m]:.4g}° refused by the EPICS motor {self.pvs[m]} "
                                     f"(LimitError: {exc})", req.id, limits=limits) from None
        return ang

    def _reconnect(self, deadline: float, req_id: str) -> None:
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TasaiError(f"bluesky: the EPICS IOC ({self.pvs['a1']}..{self.counter_pv}) did not come back "
                                 f"within {self.opts.reconnect_timeout:g} s (request {req_id} not measured; "
                                 f"`tasai resume` continues the run)")
            try:
                self._tb.wait_connected([*self.motors.values(), self.counter], min(left, 5.0))
                return
            except Exception:
                continue

    # ------------------------------------------------------------------------------------ interface

    def measure(self, request: MeasurementRequest | Mapping) -> Measurement:
        from ophyd.utils import LimitError
        req = request if isinstance(request, MeasurementRequest) else MeasurementRequest.model_validate(dict(request))
        t = float(req.count_time) if req.count_time is not None else float(req.monitor) / self.opts.monitor_rate
        old = self._done.get(req.id)
        if old is not None:
            return old
        ang = self._check(req, t)
        md = {"tasai_request": req.id, "seq": req.seq, "run_id": req.run_id,
              "request": {"h": req.h, "k": req.k, "l": req.l, "E": req.E}}
        deadline = None
        failed_connected = 0
        while True:
            before = set(self.collector.runs)
            timing: dict[str, float] = {}
            try:
                self.RE(self._tb.measure_plan(self.motors, self.counter, ang,
                                              count_time=t if req.monitor is None else None,
                                              monitor=req.monitor, seq=req.seq, md=md,
                                              move_timeout=self.opts.move_timeout,
                                              count_timeout=t + self.opts.count_slack, timing=timing))
                new = [u for u in self.collector.runs if u not in before]
                run = self.collector.runs[new[-1]]
                if run["stop"] is None or run["stop"].get("exit_status") != "success":
                    raise RuntimeError(f"run {new[-1]} ended {run['stop'] and run['stop'].get('exit_status')}")
                ev = self.collector.primary_events(new[-1])[-1]
                break
            except LimitError as exc:   # the IOC's limits changed since connect: nothing was counted
                raise RequestRefused(f"refused by an EPICS motor (LimitError: {exc})", req.id) from None
            except Exception as exc:
                msg = str(exc)
                if "counter: the read-back point cannot be counted" in msg:
                    raise RequestRefused(msg, req.id) from None
                self.retries += 1
                if all(d.connected for d in [*self.motors.values(), self.counter]):
                    # not an outage: a plan that fails on a live IOC is retried a few times, then reported
                    failed_connected += 1
                    if failed_connected >= 3:
                        raise TasaiError(f"bluesky: the measurement plan of request {req.id} failed 3 times with "
                                         f"the IOC connected: {type(exc).__name__}: {exc}") from None
                    continue
                if deadline is None:
                    self.outages += 1
                    deadline = time.monotonic() + self.opts.reconnect_timeout
                self._reconnect(deadline, req.id)
        rd = self._tb.event_reading(ev)
        rb = {m: rd[m] for m in MOTORS}
        hkl, E = self.model.hkle_from_angles(rb)
        counted = rd["count_time"] if rd["count_time"] > 0 else t
        inten, sig = self._tb.intensity_from_counts(rd["counts"], counted, self.config.noise)
        move = float(timing.get("move", 0.0))
        start = self._clock
        self._clock = start + move + counted
        m = Measurement(request_id=req.id, seq=req.seq, run_id=req.run_id, h=float(hkl[0, 0]), k=float(hkl[0, 1]),
                        l=float(hkl[0, 2]), E=float(E[0]), counts=rd["counts"], count_time=counted,
                        monitor=rd["monitor"], intensity=float(inten), sigma=float(sig), move_time=move,
                        exposure=float(self.config.noise.counts_per_unit * counted),
                        started_at=start, finished_at=self._clock, angles=rb, instrument=self.config.name,
                        provenance=req.provenance)
        self._done[req.id] = m
        self._pos = Position(m.h, m.k, m.l, m.E, rb)
        return m

    def describe(self) -> dict[str, Any]:
        return {"name": self.name, "instrument": self.config.name, "motors": dict(self.pvs),
                "counter": self.counter_pv, "epics_limits": {m: list(v) for m, v in self.epics_limits.items()},
                "limits_from_epics": self.opts.limits_from_epics, "model": self.model.describe(),
                "outages": self.outages}

    def close(self) -> None:
        self.collector.close()
        for d in [*getattr(self, "motors", {}).values(), getattr(self, "counter", None)]:
            if d is not None:
                try:
                    d.destroy()
                except Exception:
                    pass


def make(config: InstrumentConfig, observation=None, seed: int = 0, registry=None, window=None) -> BlueskyTAS:
    return BlueskyTAS(config, observation=observation, seed=seed, registry=registry, window=window)


@hookimpl
def tasai_instrument_drivers():
    yield InstrumentDriverSpec(
        name="bluesky", factory=make, options=BlueskyOptions,
        summary="EPICS TAS through a bluesky RunEngine: A1-A6 as ophyd EpicsMotors, a counter, one run per point "
                "(needs the 'bluesky' extra)")
