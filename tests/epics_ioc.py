"""A Channel Access test peer for the ``bluesky`` instrument driver: a caproto IOC of a triple-axis spectrometer.

Run: ``python tests/epics_ioc.py --config EXPERIMENT.toml --prefix tasai: [--velocity 40] [--time-scale 0.01]
[--limit a4=-60,0] [--start-angles] [--seed N]``, with the loopback environment of :func:`loopback_env` (the CA ports
come from ``EPICS_CAS_SERVER_PORT``).  This is the *instrument side*: it reads the experiment's hidden truth.

PVs (``P`` = the prefix)

* ``Pa1`` .. ``Pa6``: motor records (caproto's ``MotorFields`` driven by caproto's fake motor-record simulator:
  VELO sets the speed, RBV/DMOV/MOVN follow the move, STOP stops it).  The limits (the experiment's
  ``[instrument] limits``, or ``--limit``) are written as the control limits of ``.VAL`` (what ophyd reads and
  enforces with ``LimitError``; caproto also rejects a put outside them) and as ``.LLM``/``.HLM``.
* ``Pcnt:`` the counter: ``PRESET`` (s), ``PRESET_MON``, ``MODE`` (time / monitor), ``SEQ`` (the request's
  sequence number: it seeds the counting noise, so a repeated request counts the same; reset to -1 by each count,
  and a count without one draws a fresh stream), ``START`` (put 1: counts;
  the put completes when counting is done), read-only ``COUNTS``, ``MONITOR``, ``ELAPSED`` (counted seconds),
  ``BUSY``, ``STATUS``.  Counts come from tasai's simulated physics (:mod:`tasai_plugins.instruments.simulated_tas`:
  the truth, the Cooper-Nathans width, the noise model) at the (h, k, l, E) computed from the motors' *read-back*
  angles, not from what was asked.  Counting takes ``time_scale`` x the counted seconds of real time.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import sys
import tomllib
from pathlib import Path

MOTORS = ("a1", "a2", "a3", "a4", "a5", "a6")


def loopback_env(port: int, repeater_port: int) -> dict[str, str]:
    """Channel Access on 127.0.0.1 only, on the given ports (for the IOC and its clients alike)."""
    return {"EPICS_CA_ADDR_LIST": "127.0.0.1", "EPICS_CA_AUTO_ADDR_LIST": "NO",
            "EPICS_CAS_INTF_ADDR_LIST": "127.0.0.1", "EPICS_CAS_BEACON_ADDR_LIST": "127.0.0.1",
            "EPICS_CAS_AUTO_BEACON_ADDR_LIST": "NO", "EPICS_CA_SERVER_PORT": str(port),
            "EPICS_CAS_SERVER_PORT": str(port), "EPICS_CA_REPEATER_PORT": str(repeater_port),
            "EPICS_CAS_BEACON_PORT": str(repeater_port),
            "OPHYD_CONTROL_LAYER": "caproto"}


def build_ioc(cfg_path: str, prefix: str, velocity: float, time_scale: float, limits: dict, start_angles: bool,
              tick_rate_hz: float = 20.0, seed: int | None = None):
    from caproto import ChannelType
    from caproto.ioc_examples.fake_motor_record import motor_record_simulator
    from caproto.server import PVGroup, SubGroup, pvproperty

    from tasai.config import validate_config
    from tasai.errors import RequestRefused
    from tasai.messages import MeasurementRequest, Provenance
    from tasai_plugins.instruments.simulated_tas import make

    with open(cfg_path, "rb") as f:
        cfg = validate_config(tomllib.load(f))
    # the instrument side simulates the physics with the simulated TAS (its own options, not the driver's)
    inst = cfg.instrument.model_copy(update={"driver": "simulated_tas", "options": {}})
    sim = make(inst, observation=cfg.observation, seed=cfg.run.seed if seed is None else seed)
    model = sim.model
    lim = {m: tuple(limits.get(m, model.limits[m])) for m in MOTORS}
    start = {m: 0.0 for m in MOTORS}
    if start_angles:
        import numpy as np
        h, k, l, E = cfg.instrument.start
        a = model.angles(np.array([[h, k, l]], float), np.array([E], float))
        start = {m: float(np.nan_to_num(a[m][0])) for m in MOTORS}
    for m in MOTORS:   # the motor must start inside its limits
        start[m] = min(max(start[m], lim[m][0]), lim[m][1])

    class Motor(PVGroup):
        motor = pvproperty(value=0.0, name="", record="motor", precision=4)

        def __init__(self, *args, axis: str, **kwargs):
            super().__init__(*args, **kwargs)
            self.axis = axis

        @motor.startup
        async def motor(self, instance, async_lib):
            lo, hi = lim[self.axis]
            await instance.write_metadata(lower_ctrl_limit=lo, upper_ctrl_limit=hi)
            await instance.write(start[self.axis])
            await instance.field_inst.user_readback_value.write(start[self.axis])
            await motor_record_simulator(instance, async_lib, dict(velocity=velocity, precision=4, acceleration=0.1,
                                                                   resolution=1e-5, user_limits=(lo, hi)),
                                         tick_rate_hz=tick_rate_hz)

    def readback() -> dict[str, float]:
        return {m: float(getattr(ioc, m).motor.field_inst.user_readback_value.value) for m in MOTORS}

    class Counter(PVGroup):
        preset = pvproperty(name="PRESET", value=1.0, precision=3)
        preset_mon = pvproperty(name="PRESET_MON", value=1000.0, precision=1)
        mode = pvproperty(name="MODE", value="time", dtype=ChannelType.ENUM, enum_strings=["time", "monitor"])
        seq = pvproperty(name="SEQ", value=-1)
        start = pvproperty(name="START", value=0)
        counts = pvproperty(name="COUNTS", value=0.0, read_only=True)
        monitor = pvproperty(name="MONITOR", value=0.0, read_only=True)
        elapsed = pvproperty(name="ELAPSED", value=0.0, read_only=True, precision=3)
        busy = pvproperty(name="BUSY", value=0, read_only=True)
        status = pvproperty(name="STATUS", value="idle", dtype=ChannelType.STRING, read_only=True)
        n = 0

        @start.putter
        async def start(self, instance, value):
            if int(value) != 1:
                return 0
            monitor_rate = sim.monitor_rate
            t = float(self.preset.value) if self.mode.value == "time" else float(self.preset_mon.value) / monitor_rate
            await self.busy.write(1)
            await self.status.write("counting")
            await asyncio.sleep(max(t, 0.0) * time_scale)
            ang = readback()
            hkl, E = model.hkle_from_angles(ang)
            Counter.n += 1
            # the noise stream: the request's sequence number when the client wrote one for this count (a repeated
            # request counts the same), else a fresh one per count (e.g. a plain list scan)
            seq = int(self.seq.value)
            await self.seq.write(-1)
            if seq < 0:
                seq = 1_000_000 + Counter.n
            req = MeasurementRequest(id=f"ioc-{Counter.n}", seq=seq, run_id="ioc",
                                     h=float(hkl[0, 0]), k=float(hkl[0, 1]), l=float(hkl[0, 2]), E=float(E[0]),
                                     count_time=t, provenance=Provenance(phase="physics", policy="ioc-counter"))
            try:
                m = sim.measure(req)
            except RequestRefused as exc:
                await self.status.write("refused")
                await self.busy.write(0)
                raise ValueError(f"counter: the read-back point cannot be counted: {exc.reason}") from None
            except Exception:
                await self.status.write("error")
                await self.busy.write(0)
                raise
            await self.counts.write(float(m.counts))
            await self.monitor.write(t * monitor_rate)
            await self.elapsed.write(t)
            await self.status.write("done")
            await self.busy.write(0)
            return 0

    class TasIOC(PVGroup):
        a1 = SubGroup(Motor, axis="a1", prefix="a1")
        a2 = SubGroup(Motor, axis="a2", prefix="a2")
        a3 = SubGroup(Motor, axis="a3", prefix="a3")
        a4 = SubGroup(Motor, axis="a4", prefix="a4")
        a5 = SubGroup(Motor, axis="a5", prefix="a5")
        a6 = SubGroup(Motor, axis="a6", prefix="a6")
        cnt = SubGroup(Counter, prefix="cnt:")

    ioc = TasIOC(prefix=prefix)
    return ioc


def _limit(text: str) -> tuple[str, tuple[float, float]]:
    try:
        name, rng = text.split("=", 1)
        lo, hi = (float(x) for x in rng.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--limit {text!r}: use MOTOR=LOW,HIGH, e.g. a4=-60,0") from None
    if name not in MOTORS or not lo <= hi:
        raise argparse.ArgumentTypeError(f"--limit {text!r}: motor must be one of {MOTORS} and LOW <= HIGH")
    return name, (lo, hi)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="caproto TAS IOC (test peer of the tasai bluesky driver)")
    ap.add_argument("--config", required=True, help="experiment TOML (its [instrument] and hidden truth)")
    ap.add_argument("--prefix", default="tasai:")
    ap.add_argument("--velocity", type=float, default=40.0, help="VELO of every motor, deg/s")
    ap.add_argument("--time-scale", type=float, default=0.01, help="real seconds per counted second")
    ap.add_argument("--limit", type=_limit, action="append", default=[], help="MOTOR=LOW,HIGH (degrees)")
    ap.add_argument("--start-angles", action="store_true", help="motors start at the config's start point")
    ap.add_argument("--seed", type=int, default=None, help="counting-noise seed (default: the config's run.seed)")
    a = ap.parse_args(argv)
    if os.environ.get("EPICS_CAS_INTF_ADDR_LIST") != "127.0.0.1":
        print("epics_ioc: refusing to start without EPICS_CAS_INTF_ADDR_LIST=127.0.0.1 (loopback only)",
              file=sys.stderr)
        return 2
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from caproto.server import run
    ioc = build_ioc(a.config, a.prefix, a.velocity, a.time_scale, dict(a.limit), a.start_angles, seed=a.seed)
    print(f"epics_ioc: serving {len(ioc.pvdb)} PVs under {a.prefix} on port "
          f"{os.environ.get('EPICS_CAS_SERVER_PORT')}", flush=True)
    run(ioc.pvdb, interfaces=["127.0.0.1"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
