"""Bus latency rows for ``tasai bench latency``: planner <-> instrument over zenoh.

``rows()`` starts ``tasai instrument serve`` (the built-in pilot's simulated TAS) as a *separate process*
listening on a free loopback TCP port, connects a client-mode planner session and measures

* the state-query round trip (the bus itself: query, schema-checked JSON reply);
* the measurement round trip (request validated on both sides, the simulated instrument counts);
* the same measurements through :func:`tasai.run.bus.embedded_pair` (one process, no port), in ``SESSIONS``
  fresh pairs, and the embedded overhead = median of (embedded - direct driver call) on the same requests,
  pooled over the sessions; ``session_ms`` keeps each session's median and ``min_ms`` the lowest.

Most of a round trip is not the network: each measurement is JSON-Schema validated four times (request
and reply, on both sides; jsonschema, roughly 0.3-1 ms each) and the simulated TAS computes the
Cooper-Nathans width of the point.  Times are wall-clock (``time.perf_counter``) medians and 99th percentiles in ms.  The paper gives no bus
latency (``paper_ms`` is None); the goal is that a bus hop is negligible next to a count (tens of seconds).
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

N_STATE = 400
N_MEAS = 200
SESSIONS = 3      # fresh embedded pairs for the embedded rows (medians pooled; per-session medians kept)


def _pilot():
    from importlib import resources
    return Path(str(resources.files("tasai").joinpath("configs", "pilot.toml")))


def _requests(model, run_id: str, n: int):
    from tasai.messages import MeasurementRequest, Provenance
    H = np.linspace(0.55, 1.65, 4 * n)
    E = 2.0 + (np.arange(4 * n) * 7.3) % 26.0
    hkl = np.stack([H, H, np.zeros_like(H)], axis=1)
    idx = np.flatnonzero(np.asarray(model.reachable(hkl, E).ok))[:n]
    return [MeasurementRequest(id=f"{run_id}-{i:05d}", seq=i, run_id=run_id, h=float(H[j]), k=float(H[j]), l=0.0,
                               E=float(E[j]), count_time=60.0, provenance=Provenance(phase="grid", policy="bench"))
            for i, j in enumerate(idx)]


def _stats(ts) -> tuple[float, float]:
    a = np.asarray(ts) * 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def _driver():
    from tasai.config import load_config
    from tasai.run.controller import build_instrument
    cfg, _ = load_config(_pilot())
    return build_instrument(cfg)


def _serve(run_id: str):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    p = subprocess.Popen([sys.executable, "-m", "tasai", "instrument", "serve", str(_pilot()), "--listen",
                          "tcp/127.0.0.1:0", "--run-id", run_id], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env)
    box: list[str] = []
    done = threading.Event()

    def reader():
        for line in p.stdout:
            if line.startswith("READY"):
                box.append(line)
                break
        done.set()

    threading.Thread(target=reader, daemon=True).start()
    done.wait(60)
    if not box:
        p.kill()
        raise RuntimeError(f"instrument host did not start: {p.stderr.read()[-1000:]}")
    ep = box[0].split("listen=")[1].split()[0]
    return p, ep


def rows() -> list[dict]:
    from tasai.run.bus import Bus, RemoteInstrument, embedded_pair
    from tasai.config import BusConfig

    out: list[dict] = []
    run_id = "latency"
    local = _driver()
    reqs = _requests(local.model, run_id, N_MEAS)
    p, ep = _serve(run_id)
    try:
        with Bus(BusConfig(timeout=10.0), run_id, connect=[ep]) as bus:
            ri = RemoteInstrument(bus, local.model)
            for _ in range(20):   # warm-up (first queries set up routes)
                bus.query(bus.keys.state, None, 5.0)
            ts = []
            for _ in range(N_STATE):
                t0 = time.perf_counter()
                bus.query(bus.keys.state, None, 5.0)
                ts.append(time.perf_counter() - t0)
            med, p99 = _stats(ts)
            out.append({"component": "bus state query round trip (loopback, separate process)", "ms": med,
                        "p99": p99, "goal_ms": 5.0, "paper_ms": None})
            ts = []
            for r in reqs:
                t0 = time.perf_counter()
                ri.measure(r)
                ts.append(time.perf_counter() - t0)
            med, p99 = _stats(ts)
            out.append({"component": "bus measurement round trip, simulated TAS (loopback, separate process)",
                        "ms": med, "p99": p99, "goal_ms": 10.0, "paper_ms": None})
    finally:
        try:
            p.stdin.close()
            p.wait(10)
        except Exception:
            p.kill()
            p.wait(5)
        for f in (p.stdout, p.stderr):
            try:
                f.close()
            except Exception:
                pass
    # direct driver calls and embedded-bus calls interleaved on the same requests, so machine load
    # drifts cancel in the overhead; in SESSIONS fresh embedded pairs, because on a loaded machine a whole
    # session is either fast or slow (~1 ms or ~5 ms overhead: where the scheduler put its threads), which one
    # session's median hides
    t_direct, t_emb, per = [], [], []
    for _ in range(SESSIONS):
        direct = _driver()
        emb, close = embedded_pair(_driver(), run_id=run_id)
        d, e = [], []
        try:
            for r in reqs:
                t0 = time.perf_counter()
                direct.measure(r)
                t1 = time.perf_counter()
                emb.measure(r)
                t2 = time.perf_counter()
                d.append(t1 - t0)
                e.append(t2 - t1)
        finally:
            close()
        t_direct += d
        t_emb += e
        per.append(float(np.median(np.asarray(e) - np.asarray(d)) * 1e3))
    med_e, p99_e = _stats(t_emb)
    out.append({"component": "embedded bus measurement (one process, no port)", "ms": med_e, "p99": p99_e,
                "goal_ms": 10.0, "paper_ms": None, "sessions": SESSIONS})
    diff = np.asarray(t_emb) - np.asarray(t_direct)
    out.append({"component": "embedded bus overhead per measurement (vs direct driver call)",
                "ms": float(np.median(diff) * 1e3), "p99": float(np.percentile(diff, 99) * 1e3),
                "min_ms": float(min(per)), "session_ms": per, "sessions": SESSIONS,
                "goal_ms": 2.0, "paper_ms": None})
    return out


if __name__ == "__main__":
    for r in rows():
        print(r)
