"""Test doubles shared by the sequencer tests: an instrument model and a Laplace (log-det) batch gain."""
from __future__ import annotations

import numpy as np

from tasai.instrument import InstrumentModel, Reach, Resolution


class HEMotors(InstrumentModel):
    """Test instrument: t = max(|dH|/v_h, |dE|/v_e) + overhead on H = h; ``far`` points are unreachable."""

    def __init__(self, v_h=0.01, v_e=0.5, overhead=3.0, blocked=()):
        self.v_h, self.v_e, self.overhead = v_h, v_e, overhead
        self.blocked = [tuple(b) for b in blocked]
        self.calls = 0

    def reachable(self, hkl, E):
        return Reach(np.ones(len(E), bool), [None] * len(E))

    def angles(self, hkl, E):
        return {}

    def resolution(self, hkl, E):
        n = len(E)
        return Resolution(np.tile(np.eye(4), (n, 1, 1)), ("Qx", "Qy", "E", "Qz"), np.ones(n), np.ones(n))

    def move_time(self, start, hkl, E):
        self.calls += 1
        hkl = np.asarray(hkl, float).reshape(-1, 3)
        E = np.asarray(E, float).reshape(-1)
        t = np.maximum(np.abs(hkl[:, 0] - start.h) / self.v_h, np.abs(E - start.E) / self.v_e) + self.overhead
        for h, e in self.blocked:
            t = np.where((np.abs(hkl[:, 0] - h) < 1e-12) & (np.abs(E - e) < 1e-12), np.inf, t)
        return t


def laplace(U):
    """Per-point information ``0.5 log(1 + |u|^2)`` of the rows of ``U`` and the batch gain
    ``g(idx) = 0.5 log det(I + U_idx U_idx^T)`` (submodular: the sequencers' set-aware gain)."""
    U = np.asarray(U, float)

    def g(idx):
        idx = list(idx)
        if not idx:
            return 0.0
        A = U[idx]
        return 0.5 * float(np.linalg.slogdet(np.eye(len(idx)) + A @ A.T)[1])
    return 0.5 * np.log1p((U * U).sum(1)), g
