"""The ``replay`` instrument on the real HB-3 experiment (../shared/data/mnte-hb3-exp813): the recorded points are
what it can measure, each once, with the recorded counts; the planner's candidates are those points; the same
run in process and with the instrument on another process (``tasai instrument serve``).  Marker ``realdata``."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shared_data import require
from tasai.config import load_config
from tasai.errors import RequestRefused
from tasai.messages import MeasurementRequest, Provenance

pytestmark = [pytest.mark.realdata, pytest.mark.timeout(600)]

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "examples" / "mnte" / "replay-mnte.toml"
PY = sys.executable


@pytest.fixture(scope="module")
def data_dir() -> Path:
    return require("mnte-hb3-exp813", "Datafiles")


def _overrides(data_dir: Path, *extra: str) -> list[str]:
    return [f'instrument.options.data="{data_dir}"', *extra]


@pytest.fixture(scope="module")
def driver(data_dir):
    from tasai.run.controller import build_instrument
    cfg, _ = load_config(CONFIG, _overrides(data_dir))
    return build_instrument(cfg)


def _req(i: int, h, k, l, E) -> MeasurementRequest:
    return MeasurementRequest(id=f"t-{i:04d}", seq=i, run_id="t", h=float(h), k=float(k), l=float(l), E=float(E),
                              count_time=1.0, provenance=Provenance(phase="physics", policy="test"))


def test_a_recorded_point_returns_its_recorded_counts(driver):
    import copy
    d = copy.deepcopy(driver)
    # HB3_exp0813_scan0040.dat, point 1 (file line 32), read by hand: h 1.1000 k 0 l 1.0999 e 25.0024,
    # time 40.104 s, detector 12, monitor 150721, mcu 60
    m = d.measure(_req(0, 1.1000, 0.0, 1.0999, 25.0024))
    assert m.counts == 12.0 and m.count_time == pytest.approx(40.104) and m.monitor == pytest.approx(60.0)
    assert m.intensity == pytest.approx(12.0)          # counts / (60 mcu / 60 mcu)
    assert m.sigma == pytest.approx(np.sqrt(12.0))
    assert m.move_time > 0 and m.finished_at == pytest.approx(m.move_time + 40.104)
    # the same point again: refused, naming the request that took it
    with pytest.raises(RequestRefused, match="already measured .*'t-0000'"):
        d.measure(_req(1, 1.1000, 0.0, 1.0999, 25.0024))
    # the same request id again: the stored measurement, not a new count (idempotent, like every driver)
    assert d.measure(_req(0, 1.1000, 0.0, 1.0999, 25.0024)) == m
    # a point nobody recorded
    with pytest.raises(RequestRefused, match="was not recorded.*nearest recorded point"):
        d.measure(_req(2, 1.1, 0.0, 1.1, 25.1))
    # a recorded point the written rules exclude: the elastic line (scan 37, E = 0.5 meV at (1, 0, 1))
    with pytest.raises(RequestRefused, match="recorded but is not offered: elastic line"):
        d.measure(_req(3, 1.0, 0.0, 1.0, 0.5))


def test_offer_follows_the_written_rules(driver):
    desc = driver.describe()
    assert desc["n_recorded"] > 2900 and 2000 < desc["n_offered"] < desc["n_recorded"]
    assert len(desc["candidate_points"]) == desc["n_offered"] and desc["measure_once"]
    # positions only: nothing in the description carries counts
    text = json.dumps(desc)
    assert '"counts"' not in text and '"intensity"' not in text and '"detector"' not in text
    pts = np.asarray(desc["candidate_points"])
    fw0 = np.nanmax(driver.elastic_fwhm)
    assert pts[:, 3].min() >= 2.0 * fw0 - 1e-9                       # the elastic cutoff
    assert not np.any(np.abs(pts[:, 3] - 3 * 14.7) < 0.5 * 5.0)      # the spurion Ei = 4 Ef
    assert np.allclose(pts[:, 0] - 1.0, pts[:, 2] - 1.0, atol=0.005) and np.allclose(pts[:, 1], 0.0, atol=1e-3)
    by_scan = {r["scan"]: r for r in desc["excluded"]}
    assert by_scan[64]["offered"] == 0 and "off the cut" in by_scan[64]["excluded"]        # (0, 0, 1)
    assert by_scan[37]["excluded"].get("elastic line", 0) > 0
    assert any("mcu = 0 never counted" in n for n in desc["notes"])                       # stopped scans


def test_config_must_match_the_files(data_dir):
    from tasai.errors import ConfigError
    from tasai.run.controller import build_instrument
    cfg, _ = load_config(CONFIG, _overrides(data_dir, "instrument.efixed=13.5"))
    with pytest.raises(ConfigError, match="instrument.efixed.*14.7"):
        build_instrument(cfg)


def _run(args, cwd, timeout=500):
    return subprocess.run([PY, "-m", "tasai", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


SHORT = ["run.budget=10", "run.batch_size=5", "discovery.grid_points=10", "discovery.max_points=15",
         "discovery.min_active=3", "inference.mcmc=false", "inference.n_starts=2"]


def _records(folder: Path, kind: str) -> list[dict]:
    from tasai.data.runlog import read_records
    return [r["data"] for r in read_records(folder) if r["kind"] == kind]


@pytest.mark.timeout(1500)
def test_a_run_measures_only_offered_points_once_and_the_served_instrument_gives_the_same_run(
        data_dir, driver, tmp_path, procs, tcp_endpoint):
    sets = [a for s in _overrides(data_dir, *SHORT) for a in ("--set", s)]
    emb = _run(["run", str(CONFIG), "--out", str(tmp_path / "emb"), "-q", *sets], cwd=ROOT)
    assert emb.returncode == 0, emb.stderr[-3000:]
    meas = _records(tmp_path / "emb", "measurement")
    assert len(meas) == 10 and not _records(tmp_path / "emb", "refusal")
    offered = np.asarray(driver.describe()["candidate_points"])
    for m in meas:                                   # every point a recorded, offered one, none twice
        d = np.abs(offered - np.array([m["h"], m["k"], m["l"], m["E"]])).max(axis=1)
        assert d.min() < 1e-9
    assert len({(m["h"], m["l"], m["E"]) for m in meas}) == 10
    # the instrument on its own process, the planner here: the same measurements
    inst = procs.start([PY, "-m", "tasai", "instrument", "serve", str(CONFIG), "--listen", tcp_endpoint, *sets],
                       cwd=ROOT)
    procs.read_ready(inst, timeout=120)
    dist = _run(["run", str(CONFIG), "--out", str(tmp_path / "dist"), "-q", "--connect", tcp_endpoint, *sets],
                cwd=ROOT)
    assert dist.returncode == 0, dist.stderr[-3000:]
    # a distributed run's request ids carry the run's unguessable nonce (issue 28); everything else is equal
    def strip_nonce(recs):
        import re
        return [{**r, "request_id": re.sub(r"-[0-9a-f]{16}-(\d+)$", r"-\1", r["request_id"])} for r in recs]
    assert strip_nonce(_records(tmp_path / "dist", "measurement")) == strip_nonce(meas)
