"""The live view in a browser: ``tasai watch --web`` and ``tasai run --web``.

One page, updated live over server-sent events, from the run's events: the zenoh bus for a distributed
run (:class:`BusSource`, subscribe-only) or the run folder's ``log.jsonl`` (:class:`FolderSource`, tailed
from the start, so a finished run is replayed).  The page shows the measured points over the leader's
predicted map (before the first fit: the preview map of the first candidate with its configured values),
coloured by their measured intensity on the map's own colour scale (a point that agrees with the prediction
blends in) with the phase as marker shape, the queued batch and the audit probes marked; the posterior per
model over measurement count; the leader's parameters with units and error bars (one panel per unit); the
current batch point by point (measured or waiting); the phase, budget used, beam time; and the last decision
(mode, injected menu ids, the auditor's choice and reason, an LLM committee's calls).

Stack: starlette (routes, static files, streaming) on uvicorn; Plotly.js served from the ``plotly``
package's own copy (no CDN: the page works offline).  ``pip install 'tasai[web]'``.

Safety: the server is read-only - its only routes are GET/HEAD (the page, its static files, the event
stream and a JSON snapshot), it holds no instrument client and no publisher, and on the bus it only
subscribes.  It binds 127.0.0.1 unless told otherwise and then accepts only loopback ``Host`` headers (no
DNS rebinding); bound to any other address (``--host 0.0.0.0``) it requires a token, printed at start, on
every request (``?token=`` once, then a same-site cookie, or ``Authorization: Bearer``).

The hidden truth never reaches the page: the map is computed from the candidate models only.
"""
from __future__ import annotations

import asyncio
import ipaddress
import json
import math
import secrets
import threading
import time
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import numpy as np

STATIC = Path(__file__).with_name("web_static")
COOKIE = "tasai_token"
#: marker shape per phase on the map (the colour is the measured intensity)
PHASE_SYMBOLS = {"seed": "square", "grid": "diamond", "discovery": "triangle-up", "physics": "circle",
                 "audit": "star", "refinement": "hexagon", "mapping": "cross", "handoff": "x"}
PHASE_COLOURS = {"seed": "#000000", "grid": "#1f77b4", "discovery": "#17becf", "physics": "#d62728",
                 "audit": "#9467bd", "refinement": "#ff7f0e", "mapping": "#2ca02c", "handoff": "#7f7f7f"}


def _need_web():
    try:
        import starlette  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError:
        from tasai.errors import MissingDependencyError
        raise MissingDependencyError("--web needs starlette and uvicorn: pip install 'tasai[web]'") from None
    plotly_js()


def plotly_js() -> Path:
    """The plotly.min.js that the ``plotly`` package ships (found without importing plotly)."""
    import importlib.util
    spec = importlib.util.find_spec("plotly")
    for loc in (spec.submodule_search_locations or []) if spec else []:
        p = Path(loc) / "package_data" / "plotly.min.js"
        if p.is_file():
            return p
    from tasai.errors import MissingDependencyError
    raise MissingDependencyError("--web needs the plotly package for its local plotly.min.js: pip install 'tasai[web]'")


def is_loopback(host: str) -> bool:
    h = host.strip("[]")
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def _finite(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


# ---------------------------------------------------------------------------------------------- the map

class MapMaker:
    """Expected intensity over the configured window for a candidate model with given parameters (the
    preview's computation: observation model, Cooper-Nathans energy width, kinematic mask; never the
    truth).  The grid, mask and widths are computed once."""

    def __init__(self, cfg, registry=None):
        from tasai.physics.observation import ObservationModel
        from tasai.physics.tas import TASModel
        from tasai.data.domain import experiment_domain
        if registry is None:
            from tasai.plugins import default_registry
            registry = default_registry()
        w = cfg.window
        self.cut = experiment_domain(cfg)
        if w is not None:
            self.H = np.linspace(w.h_min, w.h_max, w.n_h) if w.n_h > 1 else np.array([w.h_min])
            self.E = np.linspace(w.e_min, w.e_max, w.n_e) if w.n_e > 1 else np.array([w.e_min])
        else:                       # a domain: its path coordinate (1/A) and its energy span
            self.H = np.linspace(*self.cut.h_range, 61)
            self.E = np.linspace(*self.cut.e_range, 60)
        HH, EE = np.meshgrid(self.H, self.E, indexing="ij")
        self._hkl, self._e = self.cut.hkl(HH.ravel()), EE.ravel()
        tas = TASModel(cfg.instrument, cut_direction=w.direction if w is not None else None)
        self._ok = tas.reachable_mask(self._hkl, self._e)
        self._sig = np.nan_to_num(tas.sigma_e(self._hkl[self._ok], self._e[self._ok]), nan=0.0) \
            if self._ok.any() else np.zeros(0)
        self._models = {}
        for mc in cfg.models:
            fwd = registry.create("backend", mc.backend, mc.model, **mc.backend_options)
            ocfg = cfg.observation_for(mc.observation)
            self._models[mc.name] = (mc, ObservationModel(fwd, ocfg, instrument=tas), ocfg.resolution != "none")
        self.first = cfg.models[0].name if cfg.models else None

    def compute(self, name: str, values: dict[str, float] | None) -> dict[str, Any] | None:
        """``{"H", "E", "z": log10 I [i_E][i_H] (None where unreachable), "label"}``."""
        if name not in self._models:
            return None
        mc, obs, res = self._models[name]
        params, _ = mc.start_values()
        params.update({k: float(v) for k, v in (values or {}).items() if k in params or k in ("amplitude", "background")})
        inten = np.full(len(self._e), np.nan)
        if self._ok.any():
            inten[self._ok] = obs.intensity(obs.full_params(params), self._hkl[self._ok], self._e[self._ok],
                                            sigma_e=self._sig if res else None)
        z = np.log10(np.maximum(inten, 1e-3)).reshape(len(self.H), len(self.E)).T
        return {"H": np.round(self.H, 5).tolist(), "E": np.round(self.E, 4).tolist(),
                "z": [[None if not math.isfinite(v) else round(float(v), 3) for v in row] for row in z]}


# ---------------------------------------------------------------------------------------------- state

def _with_units(params: dict) -> dict:
    """The leader's parameters, each with its ``unit`` (tasai's conventions, :mod:`tasai.physics.units`)."""
    from tasai.physics.units import param_unit
    return {p: ({**v, "unit": param_unit(p)} if isinstance(v, dict) else v) for p, v in params.items()}


class WebState:
    """What the page shows, built item by item from the run's records/events; every change is also an
    append-only message (``msgs``) that the event stream forwards.  A new page gets :meth:`snapshot`
    and then the messages after its cursor."""

    def __init__(self, run_id: str | None, source: str, cfg=None):
        self.run_id = run_id
        self.source = source
        self.cfg = cfg
        self.cut = None
        self.window = None
        self.budget = cfg.run.budget if cfg is not None else None
        if cfg is not None:
            from tasai.data.domain import experiment_domain
            self.cut = experiment_domain(cfg)
            self.window = {"H": list(self.cut.h_range), "E": list(self.cut.e_range)}
        self.points: list[dict] = []
        self.queue: list[dict] = []              # the current batch's points not measured yet (the map marks them)
        # the current batch as planned, each point "measured" (with its I) or not: the page lists it, so it
        # is not empty while the planner fits between batches (a simulated instrument measures a batch in ms)
        self.batch: dict[str, Any] = {"batch": None, "mode": None, "points": []}
        self.posterior: list[dict] = []          # [{"n", "posterior": {model: p}}]
        self.params: dict[str, Any] = {}         # {"model", "n", "params": {p: {value, stderr, free}}}
        self.decision: dict[str, Any] = {}
        self.llm_calls: list[dict] = []
        self.status: dict[str, Any] = {"phase": None, "batch": None, "n": 0, "budget": self.budget,
                                       "clock_s": 0.0, "count_s": 0.0, "move_s": 0.0, "leader": None,
                                       "evidence_ratio": None, "finished": False, "alive": {}, "invalid": 0,
                                       "refused": 0, "source": source, "run_id": run_id}
        self.map: dict[str, Any] | None = None
        self.final: dict[str, Any] | None = None
        self.msgs: list[dict] = []
        self.changed = asyncio.Event()
        self._seen_seq: set[int] = set()

    # ------------------------------------------------------------------ output
    def _emit(self, msg: dict) -> None:
        self.msgs.append(msg)
        self.changed.set()

    def snapshot(self) -> dict[str, Any]:
        return {"type": "snapshot", "cursor": len(self.msgs), "run_id": self.run_id, "window": self.window,
                "phase_colours": PHASE_COLOURS, "phase_symbols": PHASE_SYMBOLS, "points": self.points,
                "queue": self.queue, "batch": self.batch,
                "posterior": self.posterior, "params": self.params, "decision": self.decision,
                "status": self.status, "map": self.map, "final": self.final}

    def _H(self, h: float, k: float, l: float) -> float:
        if self.cut is None:
            return float(h)
        H = float(self.cut.H_of(np.array([[h, k, l]]))[0])
        return H if np.isfinite(H) else float("nan")

    def _status(self, **upd) -> None:
        self.status.update(upd)
        self._emit({"type": "status", "status": dict(self.status)})

    # ------------------------------------------------------------------ input
    def measurement(self, m: dict) -> None:
        seq = int(m["seq"])
        if seq in self._seen_seq:
            return
        self._seen_seq.add(seq)
        prov = m.get("provenance") or {}
        pt = {"seq": seq, "H": round(self._H(m["h"], m["k"], m["l"]), 6), "E": float(m["E"]),
              "h": m["h"], "k": m["k"], "l": m["l"], "I": _finite(m.get("intensity")),
              "sigma": _finite(m.get("sigma")), "phase": prov.get("phase"), "batch": prov.get("batch"),
              "menu_id": prov.get("menu_id"),
              "probe": bool(prov.get("menu_id")) or bool(prov.get("is_falsification_probe"))}
        self.points.append(pt)
        for i, q in enumerate(self.queue):      # a queued point, once measured, leaves the queue
            if all(abs(float(q[k]) - float(m[k])) < 1e-6 for k in ("h", "k", "l", "E")):
                del self.queue[i]
                break
        for q in self.batch["points"]:          # ... and is marked measured in the batch's list
            if not q["measured"] and all(abs(float(q[k]) - float(m[k])) < 1e-6 for k in ("h", "k", "l", "E")):
                q.update(measured=True, I=pt["I"], sigma=pt["sigma"], seq=seq)
                break
        st = self.status
        st["n"] = max(st["n"], seq + 1)
        st["count_s"] += float(m.get("count_time") or 0.0)
        st["move_s"] += float(m.get("move_time") or 0.0)
        st["clock_s"] = max(st["clock_s"], float(m.get("finished_at") or 0.0))
        self._emit({"type": "point", "point": pt, "queue": self.queue, "batch": self.batch, "status": dict(st),
                    "seen": time.time()})

    def event(self, ev: dict) -> bool:
        """Apply one run event; return True when the map should be recomputed."""
        t, d = ev.get("type"), ev.get("data") or {}
        st = self.status
        st["clock_s"] = max(st["clock_s"], float(ev.get("t") or 0.0))
        remap = False
        if t in ("run_started", "run_resumed"):
            if isinstance(d.get("budget"), int):
                st["budget"] = d["budget"]
            if d.get("run_id"):
                st["run_id"] = self.run_id = str(d["run_id"])
            self._status(finished=False)
        elif t == "phase_changed" and d.get("phase"):
            self._status(phase=str(d["phase"]))
        elif t == "batch_queued":
            self.queue = [{"h": float(q["h"]), "k": float(q["k"]), "l": float(q["l"]), "E": float(q["E"]),
                           "H": round(self._H(q["h"], q["k"], q["l"]), 6), "phase": q.get("phase"),
                           "menu_id": q.get("menu_id")}
                          for q in d.get("planned", []) if isinstance(q, dict)]
            st["batch"] = d.get("batch", st["batch"])
            self.batch = {"batch": d.get("batch"), "mode": d.get("mode"),
                          "points": [{**q, "measured": False} for q in self.queue]}
            self.decision = {**{k: v for k, v in self.decision.items() if k != "injected"},
                             "batch": d.get("batch"), "mode": d.get("mode"),
                             "queued_menu_ids": [q["menu_id"] for q in self.queue if q.get("menu_id")]}
            if self.decision.get("audit", {}).get("batch") != d.get("batch"):
                self.decision.pop("audit", None)
                self.decision["llm_calls"] = []
            self._emit({"type": "queue", "queue": self.queue, "batch": self.batch, "decision": self.decision,
                        "status": dict(st)})
        elif t == "audit":
            self.decision = {**self.decision, "audit": {k: d.get(k) for k in (
                "batch", "mode", "inject_ids", "auditor", "reason", "provider", "model", "fallback",
                "fallback_reason")}}
            self._emit({"type": "decision", "decision": self.decision})
        elif t == "llm_call":
            calls = list(self.decision.get("llm_calls", []))
            if calls and calls[-1].get("batch") != d.get("batch"):      # a new audited batch's calls
                calls = []
            calls.append({k: d.get(k) for k in ("batch", "role", "member", "provider", "model", "valid",
                                                "latency_s", "problem", "rule_choice", "agrees_with_rule")
                          if k in d})
            self.decision = {**self.decision, "llm_calls": calls[-12:]}
            self._emit({"type": "decision", "decision": self.decision})
        elif t in ("batch_planned", "run_finished"):
            post = {str(k): float(v) for k, v in (d.get("posterior") or {}).items() if _finite(v) is not None}
            n = int(d.get("n_measurements", ev.get("seq", 0)))
            if post and t == "batch_planned":
                self.posterior.append({"n": n, "posterior": post})
            if d.get("leader"):
                st["leader"] = str(d["leader"])
            if d.get("evidence_ratio") is not None:
                st["evidence_ratio"] = _finite(d.get("evidence_ratio"))
            if isinstance(d.get("leader_params"), dict) and d.get("leader"):
                new = {"model": str(d["leader"]), "n": n, "params": _with_units(d["leader_params"])}
                remap = new["model"] != self.params.get("model") or new["params"] != self.params.get("params")
                self.params = new
            if t == "batch_planned":
                self.decision = {**self.decision, "batch": d.get("batch"), "mode": d.get("mode"),
                                 "injected": list(d.get("injected") or [])}
                self._emit({"type": "posterior", "posterior": self.posterior[-1:] if post else [],
                            "params": self.params, "decision": self.decision, "status": dict(st)})
            else:
                self.final = {"n": n, "posterior": post, "leader": d.get("leader"), "source": "run_finished event"}
                st["finished"] = True
                self._emit({"type": "final", "final": self.final, "params": self.params, "status": dict(st)})
        elif t == "refused":
            self._status(refused=st["refused"] + 1)
        elif t in ("instrument_lost", "instrument_back"):
            self._status(instrument=t.split("_")[1])
        return remap

    def summary(self, summary: dict) -> None:
        """The run's summary.json (authoritative at the end of a folder-sourced run)."""
        post = {n: float(m["posterior"]) for n, m in summary.get("models", {}).items()}
        lead = summary.get("leader")
        self.final = {"n": summary.get("n_measurements"), "posterior": post, "leader": lead,
                      "evidence_ratio": _finite(summary.get("evidence_ratio")), "source": "summary.json"}
        if lead and lead in summary.get("models", {}):
            self.params = {"model": lead, "n": summary.get("n_measurements"),
                           "params": _with_units({p: {"value": v["value"], "free": v.get("free", True),
                                                      "stderr": _finite(v.get("stderr")) if v.get("free", True)
                                                      else None}
                                                  for p, v in summary["models"][lead]["params"].items()})}
        self._status(finished=True, leader=lead, evidence_ratio=_finite(summary.get("evidence_ratio")))
        self._emit({"type": "final", "final": self.final, "params": self.params, "status": dict(self.status)})

    def set_map(self, m: dict[str, Any] | None, label: str) -> None:
        if m is None:
            return
        self.map = {**m, "label": label}
        self._emit({"type": "map", "map": self.map})

    def alive(self, comp: str, up: bool) -> None:
        self.status["alive"] = {**self.status["alive"], comp: up}
        self._status()

    def invalid(self, why: str) -> None:
        self._status(invalid=self.status["invalid"] + 1)


# ---------------------------------------------------------------------------------------------- sources

class _Source:
    def __init__(self, state: WebState, mapper: MapMaker | None):
        self.state = state
        self.mapper = mapper
        self._map_task: asyncio.Task | None = None
        self._map_want: tuple | None = None

    async def start_map(self) -> None:
        if self.mapper is not None and self.mapper.first is not None:
            m = await asyncio.to_thread(self.mapper.compute, self.mapper.first, None)
            if self.state.map is None:
                self.state.set_map(m, f"preview: {self.mapper.first} with its configured values")

    def want_map(self) -> None:
        """Recompute the leader's map in a worker thread (the latest request wins)."""
        p = self.state.params
        if self.mapper is None or not p.get("model"):
            return
        self._map_want = (p["model"], {k: v["value"] for k, v in p["params"].items() if isinstance(v, dict)},
                          p.get("n"))
        if self._map_task is None or self._map_task.done():
            self._map_task = asyncio.create_task(self._map_loop())

    async def _map_loop(self) -> None:
        while self._map_want is not None:
            name, vals, n = self._map_want
            self._map_want = None
            try:
                m = await asyncio.to_thread(self.mapper.compute, name, vals)
            except Exception as exc:   # a backend failure must not stop the view
                self.state.invalid(f"map: {exc}")
                continue
            self.state.set_map(m, f"leader {name}, fitted to {n} points")

    def close(self) -> None:
        pass


class FolderSource(_Source):
    """Tails ``DIR/log.jsonl`` from its first line (waiting for the folder to appear), then, once the run
    has finished, takes ``summary.json``."""

    def __init__(self, folder: Path, state: WebState, mapper: MapMaker | None, poll: float = 0.02):
        super().__init__(state, mapper)
        self.folder = Path(folder)
        self.poll = poll
        self._off = 0
        self._buf = b""
        self._audits: dict[int, dict] = {}

    def _lines(self) -> list[dict]:
        path = self.folder / "log.jsonl"
        try:
            with open(path, "rb") as f:
                f.seek(self._off)
                data = f.read()
        except FileNotFoundError:
            return []
        self._off += len(data)
        data = self._buf + data
        *complete, self._buf = data.split(b"\n")
        out = []
        for raw in complete:
            if raw.strip():
                try:
                    out.append(json.loads(raw))
                except json.JSONDecodeError:
                    self.state.invalid("torn line")
        return out

    def apply(self, rec: dict) -> bool:
        kind, d = rec.get("kind"), rec.get("data") or {}
        if kind == "measurement":
            self.state.measurement(d)
        elif kind == "audit":
            self._audits[int(d.get("batch", -1))] = d
        elif kind == "event":
            if d.get("type") == "audit" and "reason" not in (d.get("data") or {}):
                full = self._audits.get(int((d.get("data") or {}).get("batch", -1)))   # an older log
                if full:
                    d = {**d, "data": {**d["data"], **full["decision"]}}
            return self.state.event(d)
        return False

    async def run(self) -> None:
        await self.start_map()
        summary_mtime = None
        while True:
            remap = False
            for rec in self._lines():
                remap = self.apply(rec) or remap
            if remap:
                self.want_map()
            if self.state.status["finished"]:
                p = self.folder / "summary.json"
                try:
                    mt = p.stat().st_mtime_ns
                    if mt != summary_mtime:
                        s = json.loads(p.read_text())
                        if s.get("n_measurements") == len(self.state.points):
                            summary_mtime = mt
                            self.state.summary(s)
                            self.want_map()
                except (FileNotFoundError, json.JSONDecodeError):
                    pass
            await asyncio.sleep(self.poll)


class BusSource(_Source):
    """Subscribes to a distributed run's events, measurements and liveliness tokens (never publishes)."""

    def __init__(self, bus_cfg, run_id: str, state: WebState, mapper: MapMaker | None):
        super().__init__(state, mapper)
        from tasai.run.bus import Bus, Watcher
        self.bus = Bus(bus_cfg, run_id, listen=[], role="watcher")
        self.watcher = Watcher(self.bus)

    async def run(self) -> None:
        import queue as _q
        await self.start_map()
        while True:
            remap = False
            for _ in range(1000):
                try:
                    kind, obj = self.watcher.queue.get_nowait()
                except _q.Empty:
                    break
                if kind == "measurement":
                    self.state.measurement(obj.model_dump(mode="json"))
                elif kind == "event":
                    remap = self.state.event(obj.model_dump(mode="json")) or remap
                elif kind == "alive":
                    self.state.alive(*obj)
                else:
                    self.state.invalid(str(obj))
            if remap:
                self.want_map()
            await asyncio.sleep(0.01)

    def close(self) -> None:
        self.bus.close()


# ---------------------------------------------------------------------------------------------- the app

class _Guard:
    """ASGI middleware: the token (when required), the loopback Host check, and security headers."""

    def __init__(self, app, token: str | None, loopback_hosts: set[str] | None):
        self.app = app
        self.token = token
        self.hosts = loopback_hosts

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        if self.hosts is not None and headers.get("host", "") not in self.hosts:
            return await _plain(send, 400, "tasai web: unexpected Host header (the server answers loopback names only)")
        set_cookie = False
        if self.token is not None:
            given = parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token", [None])[0]
            from_query = given is not None
            if given is None and headers.get("authorization", "").startswith("Bearer "):
                given = headers["authorization"][7:]
            if given is None and "cookie" in headers:
                c = SimpleCookie()
                try:
                    c.load(headers["cookie"])
                except Exception:
                    pass
                given = c[COOKIE].value if COOKIE in c else None
            if given is None or not secrets.compare_digest(given.encode(), self.token.encode()):
                return await _plain(send, 401, "tasai web: a valid token is required "
                                               "(open the URL with ?token=... printed at start)")
            set_cookie = from_query

        async def send2(msg):
            if msg["type"] == "http.response.start":
                h = list(msg.get("headers", []))
                h += [(b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"no-referrer"),
                      (b"x-frame-options", b"DENY"),
                      (b"content-security-policy", b"default-src 'self'; script-src 'self'; "
                       b"style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; connect-src 'self'; "
                       b"frame-ancestors 'none'")]
                if set_cookie:
                    h.append((b"set-cookie", f"{COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict".encode()))
                msg = {**msg, "headers": h}
            await send(msg)
        return await self.app(scope, receive, send2)


async def _plain(send, status: int, text: str) -> None:
    body = (text + "\n").encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"text/plain; charset=utf-8"),
                            (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


def build_app(make_source, *, token: str | None = None, loopback_hosts: set[str] | None = None):
    """The ASGI app.  ``make_source()`` -> a source (called at startup, inside the server's event loop)."""
    from contextlib import asynccontextmanager

    from starlette.applications import Starlette
    from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles

    holder: dict[str, Any] = {}

    @asynccontextmanager
    async def lifespan(app):
        src = make_source()
        holder["state"] = src.state
        task = asyncio.create_task(src.run())
        try:
            yield
        finally:
            task.cancel()
            src.close()

    async def index(request):
        return FileResponse(STATIC / "index.html", headers={"cache-control": "no-store"})

    async def plotly(request):
        return FileResponse(plotly_js(), media_type="text/javascript", headers={"cache-control": "max-age=86400"})

    async def snapshot(request):
        return JSONResponse(holder["state"].snapshot())

    async def events(request):
        state: WebState = holder["state"]

        async def stream():
            snap = state.snapshot()
            cursor = snap["cursor"]
            yield f"data: {json.dumps(snap)}\n\n"
            last = time.monotonic()
            while True:
                if cursor < len(state.msgs):
                    chunk = state.msgs[cursor:]
                    cursor += len(chunk)
                    yield "".join(f"data: {json.dumps({**m, 'sent': time.time()})}\n\n" for m in chunk)
                    last = time.monotonic()
                    continue
                state.changed.clear()
                try:
                    await asyncio.wait_for(state.changed.wait(), 10.0)
                except asyncio.TimeoutError:
                    pass
                if time.monotonic() - last > 10.0:
                    yield ": keep-alive\n\n"
                    last = time.monotonic()
        return StreamingResponse(stream(), media_type="text/event-stream",
                                 headers={"cache-control": "no-store", "x-accel-buffering": "no"})

    async def favicon(request):
        return Response(status_code=204)

    routes = [Route("/", index, methods=["GET"]),
              Route("/favicon.ico", favicon, methods=["GET"]),
              Route("/events", events, methods=["GET"]),
              Route("/state.json", snapshot, methods=["GET"]),
              Route("/static/plotly.min.js", plotly, methods=["GET"]),
              Mount("/static", app=StaticFiles(directory=str(STATIC)), name="static")]
    app = Starlette(routes=routes, lifespan=lifespan)
    return _Guard(app, token, loopback_hosts)


class WebServer:
    """uvicorn serving :func:`build_app` in a daemon thread; :meth:`start` returns once it listens."""

    def __init__(self, make_source, host: str = "127.0.0.1", port: int = 8765, token: str | None = None):
        import uvicorn
        self.host, self.port, self.token = host, port, token
        self._make = make_source
        self._loopback = is_loopback(host)
        self.app = None
        self._cfg_args = dict(host=host, log_level="warning", lifespan="on", timeout_graceful_shutdown=1,
                              access_log=False)
        self.server: "uvicorn.Server | None" = None
        self.thread: threading.Thread | None = None
        self._uvicorn = uvicorn

    def start(self, timeout: float = 30.0) -> str:
        import socket
        from tasai.errors import UsageError
        fam = socket.AF_INET6 if ":" in self.host.strip("[]") else socket.AF_INET
        sock = socket.socket(fam, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((self.host.strip("[]"), self.port))
        except OSError as exc:
            sock.close()
            raise UsageError(f"--port: cannot listen on {self.host}:{self.port} ({exc.strerror}); "
                             f"choose another port (0 picks a free one)") from None
        self.port = sock.getsockname()[1]
        hostname = f"[{self.host.strip('[]')}]" if fam == socket.AF_INET6 else self.host
        if self._loopback:
            names = {hostname, "localhost", "127.0.0.1", "[::1]"}
            hosts = {f"{n}:{self.port}" for n in names}
        else:
            hosts = None
        self.app = build_app(self._make, token=self.token, loopback_hosts=hosts)
        self.server = self._uvicorn.Server(self._uvicorn.Config(self.app, **self._cfg_args))
        self.server.install_signal_handlers = lambda: None       # the main thread handles signals
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]}, daemon=True,
                                       name="tasai-web")
        self.thread.start()
        end = time.monotonic() + timeout
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > end:
                raise UsageError(f"--web: the web server did not start on {self.host}:{self.port}")
            time.sleep(0.01)
        return self.url

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else ("[::1]" if self.host.strip("[]") == "::"
                                                                  else self.host)
        u = f"http://{host}:{self.port}/"
        return u + (f"?token={self.token}" if self.token else "")

    def stop(self) -> None:
        if self.server is not None:
            self.server.should_exit = True
        if self.thread is not None:
            self.thread.join(5)


def announce(srv: WebServer) -> None:
    print(f"WEB {srv.url}", flush=True)
    if srv.token:
        print(f"web: listening on {srv.host}:{srv.port}; every request needs the token {srv.token} "
              f"(open the URL above once; the page is read-only)", flush=True)


def make_token(host: str, require: bool = False) -> str | None:
    """A token when the server is reachable from other hosts (or when asked)."""
    return secrets.token_urlsafe(24) if require or not is_loopback(host) else None


def folder_server(folder: Path, *, host: str, port: int, require_token: bool = False, cfg=None) -> WebServer:
    """A web view of a run folder (which may not exist yet: ``tasai run --web`` starts it first)."""
    _need_web()

    def make():
        c = cfg
        if c is None and (Path(folder) / "config.json").is_file():
            from tasai.config import validate_config
            c = validate_config(json.loads((Path(folder) / "config.json").read_text()))
        state = WebState(None, f"folder {folder}", c)
        return FolderSource(Path(folder), state, _mapper(c))
    return WebServer(make, host=host, port=port, token=make_token(host, require_token))


def bus_server(bus_cfg, run_id: str, *, host: str, port: int, require_token: bool = False, cfg=None) -> WebServer:
    _need_web()

    def make():
        state = WebState(run_id, f"bus {','.join(bus_cfg.connect)}", cfg)
        return BusSource(bus_cfg, run_id, state, _mapper(cfg))
    return WebServer(make, host=host, port=port, token=make_token(host, require_token))


def _mapper(cfg) -> MapMaker | None:
    if cfg is None or not cfg.models:
        return None
    try:
        return MapMaker(cfg)
    except Exception:     # no map (e.g. a backend not installed here): the points are still shown
        return None


def serve_forever(srv: WebServer) -> None:
    """Block until Ctrl-C / SIGTERM, then stop the server."""
    import signal
    prev = signal.getsignal(signal.SIGTERM)

    def term(*_):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, term)
    try:
        while srv.thread is not None and srv.thread.is_alive():
            srv.thread.join(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, prev)
        srv.stop()
