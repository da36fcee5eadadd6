"""``nicos``: drive a triple-axis spectrometer through a NICOS daemon.

NICOS (MLZ, PSI, ESS; GPL-2) is installed separately and never bundled with tasai: this module imports
NICOS's client library (``nicos.clients.base.NicosClient``) only when a driver is built, from an
importable ``nicos`` package or from a NICOS checkout named by ``nicos_root`` / ``$NICOS_ROOT``.  The
client needs ``toml`` and ``rsa`` (``pip install 'tasai[nicos]'``).  NICOS's classic protocol
*pickles* data: connect only to a daemon you trust.

Config (``[instrument] driver = "nicos"``, options in ``[instrument.options]``)::

    host = "127.0.0.1"; port = 1301; user = "guest"
    password_env = "TASAI_NICOS_PASSWORD"   # the password is read from this environment variable
    tas = "tas"                              # the nicos.devices.tas.TAS device
    detector = "det"; preset = "t"           # count(det, t=count_time); "mon": mon=monitor or count_time*monitor_rate
    counts_value = "ctr"; time_value = "t"; monitor_value = "mon"   # names in the detector's valueInfo
    setups = ["tas"]                         # AddSetup() these when they are not loaded
    motors = {a1 = "mth", a2 = "mtt", a3 = "sth", a4 = "stt", a5 = "ath", a6 = "att"}
    timeout = 600.0                          # s for one measurement (move + count); then stop and error
    connect_timeout = 10.0; reconnect_timeout = 120.0

One measurement is one NICOS script: ``tas.isAllowed(target)`` (NICOS re-checks every limit itself),
``maw(tas, [h, k, l, E])``, the read-back of ``tas`` and the motors, then
``count(det, t=..., info='tasai <request id>')``.  The driver returns the positions and counts *read
back* from NICOS, the move and count times NICOS took, and NICOS's scan number and data file in
``Measurement.source``.  A point is refused (:class:`tasai.errors.RequestRefused`, with NICOS's own
words) when NICOS disallows it, logs an ERROR while handling it (NICOS may still report the request as
successful), or reads back a position other than the one asked for; nothing is counted then.

Exactly once.  With ``Exp.forcescandata`` on, every NICOS count writes a scan file whose header holds
the ``info`` (our request id) and whose data row exists only once the count finished.  When the daemon
is lost mid-request the driver waits for it (``reconnect_timeout``), then reads the scan files written
since the request (by eval in the daemon): a complete file for this request is the measurement
(recovered, not re-counted); no file, or one without a data row, proves nothing was counted and the
request is sent again.  Without ``forcescandata`` nothing proves it, so a lost request is an error,
never a second count.  A repeated request id returns the stored measurement.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from typing import Any, Literal, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tasai.api import (ConfigError, hookimpl, InstrumentConfig, InstrumentDriverSpec, intensity_from_counts, Measurement,
                       MeasurementRequest,
                       measurements_by_id, MissingDependencyError, Position, RequestRefused, StatefulDriver, TasaiError,
                       UsageError, validate_options)

ERROR = 40           # NICOS (python logging) level of an ERROR message
TAG = "tasai "       # count info = TAG + request id


class NicosError(TasaiError):
    """The NICOS daemon failed in a way that is not a refusal of the point (lost, timed out, broken)."""


class NicosOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    host: str = "127.0.0.1"
    port: int = Field(default=1301, ge=1, le=65535)
    user: str = "guest"
    password_env: str = Field(default="TASAI_NICOS_PASSWORD", min_length=1)
    tas: str = "tas"
    detector: str = "det"
    preset: Literal["t", "mon"] = "t"
    counts_value: str = "ctr"
    time_value: str = "t"
    monitor_value: str = "mon"
    monitor_rate: float | None = Field(default=None, gt=0, description="preset 'mon': monitor counts per second, "
                                       "to turn a request's count_time into a monitor preset")
    setups: list[str] = Field(default_factory=list)
    motors: dict[str, str] = Field(default_factory=lambda: {"a1": "mth", "a2": "mtt", "a3": "sth", "a4": "stt",
                                                            "a5": "ath", "a6": "att"})
    timeout: float = Field(default=600.0, gt=0, description="s for one measurement (move + count)")
    connect_timeout: float = Field(default=10.0, gt=0)
    reconnect_timeout: float = Field(default=120.0, ge=0)
    hkl_tolerance: float = Field(default=1e-3, gt=0, description="r.l.u.: read-back vs target")
    e_tolerance: float = Field(default=1e-2, gt=0, description="meV: read-back vs target")
    nicos_root: str | None = Field(default=None, description="a NICOS checkout to import the client from")


def _import_client(root: str | None):
    root = root or os.environ.get("NICOS_ROOT")
    if root and root not in sys.path:
        if not os.path.isdir(os.path.join(root, "nicos", "clients")):
            raise ConfigError("instrument.options.nicos_root", f"{root!r} is not a NICOS checkout (no "
                              "nicos/clients in it)", root)
        sys.path.insert(0, root)
    try:
        from nicos.clients.base import ConnectionData, NicosClient
    except ImportError as exc:
        raise MissingDependencyError(
            f"instrument driver 'nicos' needs NICOS's client library ({exc}): install its dependencies with "
            "pip install 'tasai[nicos]' and point instrument.options.nicos_root (or $NICOS_ROOT) at a NICOS "
            "checkout or unpacked sdist (NICOS is GPL-2 and not shipped with tasai)") from None
    return NicosClient, ConnectionData


class _Link:
    """One connection to the daemon: NICOS's client plus the events tasai waits for."""

    def __init__(self, client_cls, conndata_cls, opts: NicosOptions, password: str):
        self.cond = threading.Condition()
        self.done: dict[str, dict] = {}
        self.messages: dict[str, list] = {}
        self.failed: str | None = None
        self.alive = False
        link = self

        class Client(client_cls):
            def signal(self, name, *args):
                link._signal(name, *args)

        self.client = Client(lambda *a: None)
        self.conndata = conndata_cls(opts.host, opts.port, opts.user, password)

    def _signal(self, name, *args):
        with self.cond:
            if name == "connected":
                self.alive = True
            elif name in ("broken", "disconnected"):
                self.alive = False
            elif name in ("failed", "error"):
                self.failed = str(args[0]) if args else name
            elif name == "message":
                m = args[0]
                if len(m) >= 6 and m[5]:
                    self.messages.setdefault(m[5], []).append(m)
            elif name == "done":
                d = args[0]
                if isinstance(d, dict) and d.get("reqid"):
                    self.done[d["reqid"]] = d
            self.cond.notify_all()

    def connect(self) -> None:
        self.failed = None
        self.client.connect(self.conndata, eventmask=("livedata", "watch", "datapoint", "liveparams"))

    def wait_done(self, reqid: str, deadline: float) -> dict | None:
        with self.cond:
            while reqid not in self.done:
                if not self.alive:
                    return None
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                self.cond.wait(min(left, 0.5))
            return self.done[reqid]

    def close(self) -> None:
        try:
            if self.client.isconnected:
                self.client.disconnect()
        except Exception:
            pass


class NicosTAS(StatefulDriver):
    name = "nicos"

    def __init__(self, config: InstrumentConfig, window=None):
        from tasai.api import TASModel
        self.config = config
        self.opts = NicosOptions.model_validate(validate_options(NicosOptions, config.options, where="instrument"))
        pw = os.environ.get(self.opts.password_env)
        if pw is None:
            raise ConfigError("instrument.options.password_env", f"the NICOS password is read from the environment "
                              f"variable {self.opts.password_env}, which is not set", self.opts.password_env)
        self._client_cls, self._conn_cls = _import_client(self.opts.nicos_root)
        self._password = pw
        self.model = TASModel(config, cut_direction=None if window is None else getattr(window, "direction", None))
        self._done: dict[str, Measurement] = {}
        self._clock = 0.0
        self._link: _Link | None = None
        self.reconnects = 0
        self.recovered = 0
        self.resent = 0
        t_end = time.monotonic() + self.opts.connect_timeout
        while True:
            try:
                self._connect(first=True)
                break
            except (NicosError, ConnectionError) as exc:
                if time.monotonic() >= t_end:
                    raise NicosError(f"cannot connect to {self._where()} within connect_timeout="
                                     f"{self.opts.connect_timeout:g} s: {exc}") from None
                time.sleep(0.5)
        self._pos = self._read_position()

    # ------------------------------------------------------------------------------------ connection

    def _where(self) -> str:
        return f"NICOS daemon {self.opts.user}@{self.opts.host}:{self.opts.port}"

    def _connect(self, first: bool = False) -> None:
        link = _Link(self._client_cls, self._conn_cls, self.opts, self._password)
        link.connect()
        if not link.client.isconnected:
            why = (link.failed or "no answer").strip().rstrip(".")
            if any(w in why.lower() for w in ("credential", "login", "password", "authenticat")):
                raise UsageError(f"instrument.options: {self._where()} refused the login ({why}); check user "
                                 f"and the password in ${self.opts.password_env}")
            raise NicosError(f"cannot connect to {self._where()}: {why}")
        self._link = link
        try:
            self._ensure_setup()
            if first:
                self._forcescan = bool(self._eval("Exp.forcescandata", False))
        except BaseException:
            link.close()
            self._link = None
            raise

    def _eval(self, expr: str, default: Any = Ellipsis) -> Any:
        link = self._link
        if link is None or not link.alive:
            raise ConnectionError("not connected")
        try:
            return link.client.eval(expr, default)
        except Exception as exc:
            if not link.alive or not link.client.isconnected:
                raise ConnectionError(str(exc)) from None
            raise NicosError(f"{self._where()}: evaluating {expr!r} failed: {exc}") from None

    def _run_wait(self, code: str, timeout: float) -> tuple[dict, list]:
        link = self._link
        if link is None or not link.alive:
            raise ConnectionError("not connected")
        try:
            reqid = link.client.run(code)
        except Exception as exc:
            if not link.alive or not link.client.isconnected:
                raise ConnectionError(str(exc)) from None
            raise NicosError(f"{self._where()} did not accept the script: {exc}") from None
        if reqid is None:
            if not link.alive or not link.client.isconnected:
                raise ConnectionError("lost while sending")
            raise NicosError(f"{self._where()} did not accept the script")
        d = link.wait_done(reqid, time.monotonic() + timeout)      # TimeoutError: the caller decides
        if d is None:
            raise ConnectionError(reqid)
        return d, link.messages.pop(reqid, [])

    def _ensure_setup(self) -> None:
        o = self.opts
        # scripts queue behind the daemon's own start-up (it loads its setups first): wait for an empty one
        self._run_wait("pass", max(120.0, o.connect_timeout))
        loaded = set(self._eval("list(session.loaded_setups)", []) or [])
        missing = [s for s in o.setups if s not in loaded]
        if missing:
            d, msgs = self._run_wait(f"AddSetup(*{missing!r})", max(60.0, self.opts.connect_timeout))
        for dev in (o.tas, o.detector):
            if not self._eval(f"{dev!r} in session.devices", False):
                raise ConfigError("instrument.options", f"{self._where()} has no device {dev!r} (loaded setups: "
                                  f"{sorted(self._eval('list(session.loaded_setups)', []) or [])}); name it in "
                                  "tas/detector or list its setup in setups")

    def _reconnect(self, why: str) -> None:
        """Wait for the daemon to come back (reconnect_timeout); raise NicosError if it does not."""
        if self._link is not None:
            self._link.close()
        self._link = None
        t_end = time.monotonic() + self.opts.reconnect_timeout
        last = why
        while True:
            try:
                self._connect()
                self.reconnects += 1
                return
            except (NicosError, ConnectionError) as exc:
                last = str(exc)
            if time.monotonic() >= t_end:
                raise NicosError(f"lost the {self._where()} ({why}) and it did not come back within "
                                 f"reconnect_timeout={self.opts.reconnect_timeout:g} s: {last}")
            time.sleep(0.5)

    # ------------------------------------------------------------------------------------ reading

    def _read_position(self) -> Position:
        v = self._eval(f"list({self.opts.tas}.read(0))", None)
        if v is None or len(v) < 4:
            raise NicosError(f"{self._where()}: cannot read {self.opts.tas}")
        ang = self._eval("{%s}" % ", ".join(f"{a!r}: {m}.read(0)" for a, m in self.opts.motors.items()), None)
        return Position(*(float(x) for x in v[:4]), {k: float(x) for k, x in ang.items()} if ang else None)

    def _script(self, req: MeasurementRequest) -> str:
        o = self.opts
        target = [float(req.h), float(req.k), float(req.l), float(req.E)]
        if o.preset == "t":
            preset = f"t={float(req.count_time if req.count_time is not None else 0.0)!r}"
        else:
            mon = req.monitor if req.monitor is not None else float(req.count_time) * float(o.monitor_rate)
            preset = f"mon={int(round(mon))!r}"
        motors = "{%s}" % ", ".join(f"{a!r}: {m}.read(0)" for a, m in o.motors.items())
        return f"""\
_tasai = {{'id': {req.id!r}, 'target': {target!r}}}
_tasai['allowed'] = list({o.tas}.isAllowed({target!r}))
if _tasai['allowed'][0]:
    _tasai['t0'] = __import__('time').time()
    maw({o.tas}, {target!r})
    _tasai['t1'] = __import__('time').time()
    _tasai['pos'] = list({o.tas}.read(0))
    _tasai['motors'] = {motors}
    if max(abs(a - b) for a, b in zip(_tasai['pos'][:3], {target[:3]!r})) <= {o.hkl_tolerance!r} and abs(_tasai['pos'][3] - {target[3]!r}) <= {o.e_tolerance!r}:
        count({o.detector}, {preset}, info={TAG + req.id!r})
        _tasai['t2'] = __import__('time').time()
        _tasai['names'] = [v.name for v in {o.detector}.valueInfo()]
        _tasai['values'] = list({o.detector}.read(0))
        _tasai['scan'] = Exp.lastscan
"""

    # ------------------------------------------------------------------------------------ measuring

    def measure(self, request: MeasurementRequest | Mapping) -> Measurement:
        req = request if isinstance(request, MeasurementRequest) else MeasurementRequest.model_validate(dict(request))
        old = self._done.get(req.id)
        if old is not None:
            if not np.allclose([old.h, old.k, old.l, old.E], [req.h, req.k, req.l, req.E], atol=1e-3):
                raise RequestRefused(f"request id {req.id!r} was already measured at another point; ids must be "
                                     "unique", req.id)
            return old
        t = float(req.count_time) if req.count_time is not None else None
        if self.opts.preset == "t" and t is None:
            raise RequestRefused("this NICOS driver counts by time (instrument.options.preset = 't'); the request "
                                 "gives a monitor preset only", req.id)
        if self.opts.preset == "mon" and req.monitor is None and self.opts.monitor_rate is None:
            raise RequestRefused("instrument.options.preset = 'mon' needs the request's monitor or "
                                 "instrument.options.monitor_rate to turn count_time into a monitor preset", req.id)
        lo, hi = self.config.count_time_limits
        if t is not None and not lo <= t <= hi:
            raise RequestRefused(f"count_time={t:g} s outside count_time_limits [{lo:g}, {hi:g}]", req.id)
        start = self._pos
        predicted = float(self.model.move_time(start, np.array([[req.h, req.k, req.l]]), np.array([req.E]))[0])
        while True:
            try:
                scan0 = int(self._eval("Exp.lastscan", 0) or 0)
                break
            except ConnectionError:       # lost between requests: nothing of this one was sent yet
                self._reconnect(f"connection lost before request {req.id}")
        while True:
            try:
                res, msgs = self._attempt(req)
                break
            except ConnectionError:
                found = self._after_loss(req, scan0)
            if found is not None:
                res, msgs = found, []
                self.recovered += 1
                break
            self.resent += 1              # NICOS's scan files prove it was not counted: send it again
        return self._finish(req, res, msgs, start, predicted)

    def _after_loss(self, req: MeasurementRequest, scan0: int) -> dict | None:
        """Reconnect (waiting up to reconnect_timeout), then ask NICOS's scan files what became of ``req``."""
        while True:
            self._reconnect(f"connection lost during request {req.id}")
            try:
                return self._recover(req, scan0)
            except ConnectionError:
                continue                  # lost again before the files could be read: wait, then look again

    def _attempt(self, req: MeasurementRequest) -> tuple[dict, list]:
        try:
            done, msgs = self._run_wait(self._script(req), self.opts.timeout)
        except TimeoutError:
            self._abort(req)
            raise NicosError(f"request {req.id}: {self._where()} did not finish the move and count within "
                             f"timeout={self.opts.timeout:g} s; the script was stopped") from None
        res = self._eval("_tasai", None)
        if not isinstance(res, dict) or res.get("id") != req.id:
            errs = [m[3].strip() for m in msgs if m[2] >= ERROR]
            raise RequestRefused("NICOS: " + ("; ".join(errs) if errs else
                                              f"the script ended (success={done.get('success')}) without a result"),
                                 req.id)
        return res, msgs

    def _limits_named(self, why: str) -> dict[str, tuple[float, float]] | None:
        """NICOS's TAS says ``... outside limits for DEV: ...``: the user limits of that motor, as the tasai angle
        it drives (``options.motors``), so the planner learns them; None when the reason names no known motor."""
        import re
        m = re.search(r"outside limits for (\w+)", why)
        angle = {dev: a for a, dev in self.opts.motors.items()}.get(m.group(1)) if m else None
        if angle is None:
            return None
        num = r"([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)"
        said = re.search(r"limits are \[" + num + r",\s*" + num + r"\]", why)   # NICOS's own words
        try:
            lo, hi = (float(x) for x in (said.groups() if said else self._eval(f"{m.group(1)}.userlimits", None)))
        except Exception:
            return None
        return {angle: (lo, hi)} if np.isfinite(lo) and np.isfinite(hi) and lo <= hi else None

    def _abort(self, req: MeasurementRequest) -> None:
        try:
            self._link.client.tell("emergency")
            reqid = getattr(self._link.client, "last_reqid", None)
            if reqid:
                self._link.wait_done(reqid, time.monotonic() + 10.0)
        except Exception:
            pass

    def _recover(self, req: MeasurementRequest, scan0: int) -> dict | None:
        """After a lost connection: the result of ``req`` from NICOS's scan files, or None when they prove it
        was not counted."""
        last = int(self._eval("Exp.lastscan", 0) or 0)
        if last == scan0:
            return None
        if not self._forcescan:
            raise NicosError(f"request {req.id}: the {self._where()} was lost while counting and NICOS scan "
                             "files are off (Exp.forcescandata), so nothing proves whether it was counted; not "
                             "sent again")
        code = ("[(n, f, open(f).read()) for n in range(%d, %d) for f in "
                "__import__('glob').glob(__import__('os').path.join(Exp.datapath, '*%%08d*' %% n))]"
                % (scan0 + 1, last + 1))
        files = self._eval(code, []) or []
        for number, path, text in files:
            p = _parse_scanfile(text, self.opts.tas, self.opts.motors)
            if p["info"] != TAG + req.id:
                continue
            if not p["rows"] or p["pos"] is None:
                continue                  # begun, never finished: no counts exist
            return {"id": req.id, "pos": p["pos"], "names": p["names"], "values": p["rows"][0], "scan": number,
                    "file": path, "motors": p["motors"], "recovered": True}
        return None

    def _finish(self, req: MeasurementRequest, res: dict, msgs: list, start: Position, predicted: float) -> Measurement:
        o = self.opts
        errs = [m[3].strip() for m in msgs if m[2] >= ERROR]
        if not res.get("allowed", [True])[0]:
            why = str(res["allowed"][1])
            raise RequestRefused(f"NICOS refused {o.tas} -> {res.get('target')}: {why}", req.id,
                                 limits=self._limits_named(why))
        if "values" not in res:
            pos = res.get("pos")
            why = "; ".join(errs) if errs else (f"{o.tas} read back {pos} instead of {res.get('target')}")
            self._pos = self._read_position()
            raise RequestRefused(f"NICOS: {why}", req.id)
        # counted although NICOS logged errors: the read-back agreed (checked in the script), so the point
        # stands and the messages go into its record
        names = list(res["names"])
        vals = dict(zip(names, res["values"]))
        for key in (o.counts_value, o.time_value):
            if key not in vals:
                raise NicosError(f"detector {o.detector} reports {names}; instrument.options "
                                 f"counts_value/time_value name {key!r}, which is not among them")
        counts = float(vals[o.counts_value])
        t_count = float(vals[o.time_value])
        mon = float(vals[o.monitor_value]) if o.monitor_value in vals else None
        h, k, l, E = (float(x) for x in res["pos"][:4])
        recovered = bool(res.get("recovered"))
        # a recovered count's move time was not seen by anyone alive: record 0 and say so in the source
        move = 0.0 if recovered else max(0.0, float(res["t1"]) - float(res["t0"]))
        rt = self.config.noise.counts_per_unit * t_count
        inten, sig = (float(x) for x in intensity_from_counts(counts, t_count, self.config.noise))
        t_start = self._clock
        wall = move + t_count if recovered else float(res["t2"]) - float(res["t0"])
        self._clock = t_start + max(wall, move + t_count)
        motors = res.get("motors") or {}
        angles = {a: float(v) for a, v in motors.items()} if motors else None
        self._pos = Position(h, k, l, E, angles)
        source = {"system": "nicos", "daemon": f"{o.host}:{o.port}", "scan": res.get("scan"),
                  "point": 1, "file": res.get("file"), "detector": o.detector, "values": vals,
                  "requested": [req.h, req.k, req.l, req.E], "predicted_move_time": predicted,
                  "recovered": recovered, "move_time_measured": not recovered,
                  "errors": errs or None}
        m = Measurement(request_id=req.id, seq=req.seq, run_id=req.run_id, h=h, k=k, l=l, E=E, counts=counts,
                        count_time=t_count, monitor=mon if o.preset == "mon" else req.monitor, intensity=inten,
                        exposure=rt,
                        sigma=sig, move_time=move, started_at=t_start, finished_at=self._clock, angles=angles,
                        instrument=self.config.name, provenance=req.provenance, source=source)
        self._done[req.id] = m
        return m

    # ------------------------------------------------------------------------------------ interface

    def sync(self, position: Position, clock: float, done: dict[str, Measurement] | None = None) -> None:
        # the real spectrometer stands where it stands: keep NICOS's read-back, adopt the run's clock
        self._clock = max(self._clock, float(clock))
        if done is not None:
            self._done.update(measurements_by_id(done))

    def describe(self) -> dict[str, Any]:
        o = self.opts
        return {"name": self.name, "instrument": self.config.name, "daemon": f"{o.host}:{o.port}", "tas": o.tas,
                "detector": o.detector, "preset": o.preset, "model": self.model.describe(),
                "scan_files": self._forcescan, "reconnects": self.reconnects, "recovered": self.recovered,
                "resent": self.resent}

    def close(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None


def _parse_scanfile(text: str, tas: str, motors: Mapping[str, str]) -> dict:
    """The parts of a NICOS ASCII scan file the recovery needs: info, read-back of ``tas`` and the motors
    (``<dev>_value`` header lines), the detector column names and the data rows (none if the count never
    finished)."""
    info, pos = None, None
    mot: dict[str, float] = {}
    names: list[str] | None = None
    rows: list[list[float]] = []
    by_dev = {m: a for a, m in motors.items()}
    for line in text.splitlines():
        if line.startswith("###"):
            continue
        if line.startswith("#"):
            body = line[1:].strip()
            if names is None and body.split()[:1] == [";"]:
                names = body.split()[1:]
                continue
            key, sep, val = body.partition(":")
            key, val = key.strip(), val.strip()
            if not sep:
                continue
            if key == "info":
                info = val
            elif key == f"{tas}_value":
                try:
                    pos = [float(x) for x in val.split("]")[0].strip("[").replace(",", " ").split()[:4]]
                except ValueError:
                    pos = None
            elif key.endswith("_value") and key[:-6] in by_dev:
                try:
                    mot[by_dev[key[:-6]]] = float(val.split()[0])
                except (ValueError, IndexError):
                    pass
            continue
        cols = line.split()
        if cols[:1] == [";"] and names is not None:
            try:
                rows.append([float(x) for x in cols[1:1 + len(names)]])
            except ValueError:
                pass
    return {"info": info, "pos": pos, "motors": mot, "names": names or [], "rows": rows}


def make(config: InstrumentConfig, window=None) -> NicosTAS:
    return NicosTAS(config, window=window)


@hookimpl
def tasai_instrument_drivers():
    yield InstrumentDriverSpec(
        name="nicos", factory=make,
        summary="A triple-axis spectrometer run by a NICOS daemon (NICOS's own client; installed separately)")
