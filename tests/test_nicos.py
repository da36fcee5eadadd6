"""The ``nicos`` instrument driver against a real NICOS daemon (the test peer of :mod:`nicospeer`).

Marked ``nicos`` (excluded from the default run; ``.ci/run`` runs them as their own step).  The session
fixture builds the peer environment once (cached under ``~/.cache/tasai-test-peers``) and starts a NICOS
cache and daemon on free loopback ports; every test skips with the reason when that is impossible.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import nicospeer

pytestmark = [pytest.mark.nicos, pytest.mark.timeout(900)]

ROOT = Path(__file__).resolve().parents[1]
PILOT = ROOT / "examples" / "pilot_nicos.toml"
PASSWORD = "peer-secret"
# the peer's sample two-theta stops short of tasai's a4 limits (+-130): points at |a4| in (110, 130] are
# reachable for the planner's model and refused by NICOS - the instrument has the last word
PEER_LIMITS = {"stt": (-110.0, 110.0)}


def _cfg(*overrides):
    from tasai.config import load_config
    cfg, _ = load_config(str(PILOT), list(overrides))
    return cfg


@pytest.fixture(scope="session")
def peer(tmp_path_factory):
    try:
        py, root = nicospeer.build_env(log=lambda s: print(s, file=sys.stderr))
    except nicospeer.PeerUnavailable as exc:
        pytest.skip(f"NICOS test peer cannot be built: {exc}")
    p = nicospeer.NicosPeer(py, root, tmp_path_factory.mktemp("nicos-peer"), _cfg(), password=PASSWORD, limits=PEER_LIMITS)
    try:
        p.start()
    except nicospeer.PeerUnavailable as exc:
        p.stop()
        pytest.skip(f"NICOS test peer cannot be started: {exc}")
    saved = {k: os.environ.get(k) for k in ("NICOS_ROOT", "TASAI_NICOS_PASSWORD")}
    os.environ["NICOS_ROOT"] = str(root)
    os.environ["TASAI_NICOS_PASSWORD"] = PASSWORD
    try:
        yield p
    finally:
        p.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _overrides(peer, *more):
    return [f"instrument.options.port={peer.daemon_port}", *more]


def _driver(peer, *more):
    from tasai_plugins.instruments.nicos import NicosTAS
    cfg = _cfg(*_overrides(peer, *more))
    return NicosTAS(cfg.instrument, window=cfg.window)


def _req(i, h, k, l, E, t=0.5, run="t"):
    from tasai.models import MeasurementRequest, Provenance
    return MeasurementRequest(id=f"{run}-{i:05d}", seq=i, run_id=run, h=h, k=k, l=l, E=E, count_time=t,
                              provenance=Provenance(phase="grid", policy="test"))


def _scans_for(peer, rid):
    return [s for s in peer.scans() if s["info"] == f"tasai {rid}"]


def test_measure_reads_back_from_nicos(peer):
    d = _driver(peer)
    try:
        n0 = len(peer.oracle.calls)
        m = d.measure(_req(1, 0.8, 0.8, 0.0, 6.0, run="rb"))
        # positions are NICOS's read-back, counts are what NICOS's detector counted (one oracle call)
        assert abs(m.h - 0.8) < 1e-3 and abs(m.k - 0.8) < 1e-3 and abs(m.E - 6.0) < 1e-2
        assert len(peer.oracle.calls) == n0 + 1
        assert m.counts == peer.oracle.calls[-1]["counts"]
        assert m.count_time == pytest.approx(0.5)
        assert m.move_time > 0.1                     # real motors moved (from the start point)
        assert m.source["system"] == "nicos" and m.source["scan"] >= 1
        scans = _scans_for(peer, "rb-00001")
        assert len(scans) == 1 and scans[0]["number"] == m.source["scan"] and len(scans[0]["rows"]) == 1
        # the NICOS motor read-back is tasai's a1..a6 (the peer's psi zero matches tasai's a3)
        ang = d.model.angles(np.array([[m.h, m.k, m.l]]), np.array([m.E]))
        for a in ("a1", "a2", "a3", "a4", "a5", "a6"):
            assert m.angles[a] == pytest.approx(float(ang[a][0]), abs=0.01), a
        # a repeated id is the stored measurement, not a new count
        assert d.measure(_req(1, 0.8, 0.8, 0.0, 6.0, run="rb")) == m
        assert len(peer.oracle.calls) == n0 + 1
    finally:
        d.close()


def test_point_outside_nicos_limits_is_refused_with_nicos_reason(peer):
    from tasai.errors import RequestRefused
    d = _driver(peer)
    try:
        before = d.position()
        n0 = len(peer.oracle.calls)
        # Q=(2.2,2.2,0), E=5 needs a4 = -116 deg: inside tasai's limits, outside NICOS's stt limits
        assert d.model.reachable(np.array([[2.2, 2.2, 0.0]]), np.array([5.0])).ok[0]
        with pytest.raises(RequestRefused) as ei:
            d.measure(_req(1, 2.2, 2.2, 0.0, 5.0, run="lim"))
        reason = ei.value.reason
        print("refusal:", reason)
        assert reason.startswith("NICOS") and "outside limits for stt" in reason
        assert len(peer.oracle.calls) == n0 and not _scans_for(peer, "lim-00001")   # nothing counted
        after = d.position()
        assert np.allclose(before.as_tuple(), after.as_tuple(), atol=1e-3)        # nothing moved
        # the driver goes on
        m = d.measure(_req(2, 0.9, 0.9, 0.0, 8.0, run="lim"))
        assert abs(m.h - 0.9) < 1e-3
    finally:
        d.close()
