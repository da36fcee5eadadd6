"""A stand-in for NICOS's ``qaiscan`` side of the ARIANE protocol, for the fast tests (the real one is driven
through the NICOS daemon in tests/test_nicos_ariane.py).  It speaks the wire format NICOS's
``nicos_mlz/panda/ariane_commands.py`` speaks - four frames ``[b'ARIANE', b'', action, json]``, a 5 s reply
window, a 1 s pause and the same request again on ``busy`` - and counts from the config's hidden truth (the
test is the instrument here, so it may)."""
from __future__ import annotations

import json
import time

import numpy as np
import zmq

ID = b"ARIANE"


class Client:
    def __init__(self, endpoint: str, timeout: float = 5.0, source: str | None = None):
        self.ctx = zmq.Context()
        self.timeout = timeout
        self.endpoint = endpoint
        self.source = source
        self._open()

    def _open(self):
        self.sock = self.ctx.socket(zmq.REQ)
        self.sock.setsockopt(zmq.LINGER, 0)
        addr = f"tcp://{self.source}:0;{self.endpoint}" if self.source else f"tcp://{self.endpoint}"
        self.sock.connect(addr)

    def raw(self, frames: list[bytes], timeout: float | None = None) -> list[bytes] | None:
        self.sock.send_multipart(frames)
        if not self.sock.poll(int(1000 * (timeout or self.timeout))):
            self.sock.close(0)      # a REQ socket without its reply is stuck: start a fresh one
            self._open()
            return None
        return self.sock.recv_multipart()

    def request(self, action: str, **data) -> dict:
        while True:
            reply = self.raw([ID, b"", action.encode(), json.dumps(data).encode()])
            if reply is None:
                raise TimeoutError(f"no reply from ARIANE to {action}")
            assert len(reply) == 4 and reply[:3] == [ID, b"", action.encode()], reply
            d = json.loads(reply[3].decode())
            if d.get("busy"):
                time.sleep(1.0)
                continue
            if not d["success"]:
                raise RuntimeError(f"Error from ARIANE: {d['error']}")
            return d

    def close(self):
        self.sock.close(0)
        self.ctx.term()


def plane_of(q0, q1, q2):
    """offset, axes, limits of the plane through q0 (lower left), q1 (lower right), q2 (upper left) for the
    simple planes these tests use: axes along q1 - q0 and q2 - q0 scaled to their smallest non-zero component,
    the offset expressed in them when it can be."""
    q0, q1, q2 = (np.asarray(q, float) for q in (q0, q1, q2))
    d1, d2 = q1 - q0, q2 - q0
    s1, s2 = np.min(np.abs(d1[d1 != 0])), np.min(np.abs(d2[d2 != 0]))
    a1, a2 = d1 / s1, d2 / s2
    sol, *_ = np.linalg.lstsq(np.array([a1, a2]).T, q0, rcond=None)
    if np.allclose(np.array([a1, a2]).T @ sol, q0):
        offset = np.zeros(4)
        lim = [[sol[0], sol[0] + s1], [sol[1], sol[1] + s2]]
    else:
        offset = q0
        lim = [[0.0, s1], [0.0, s2]]
    return offset, np.array([a1, a2]), lim


class Counter:
    """Counts at a position from tasai's simulated TAS of the config (its hidden truth, noise and resolution): the
    instrument side of the test."""

    def __init__(self, cfg):
        from tasai.run.controller import build_instrument
        self.driver = build_instrument(cfg)
        self.n = 0

    def count(self, pos, t: float) -> tuple[float, float]:
        """(detector counts, monitor) at ``pos`` = (h, k, l, E) for ``t`` seconds."""
        from tasai.messages import MeasurementRequest, Provenance
        req = MeasurementRequest(id=f"nicos-{self.n:05d}", seq=self.n, run_id="nicos", h=float(pos[0]),
                                 k=float(pos[1]), l=float(pos[2]), E=float(pos[3]), count_time=float(t),
                                 provenance=Provenance(phase="seed", policy="nicos", batch=0))
        self.n += 1
        m = self.driver.measure(req)
        return float(m.counts), float(1000.0 * t)
