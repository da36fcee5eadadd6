"""The bluesky/EPICS world against a real Channel Access server: the caproto IOC of ``tests/epics_ioc.py``
started in its own process group on loopback, free ports (marker ``epics``; own CI step)."""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
import uuid
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.epics
for _mod in ("caproto", "ophyd", "bluesky", "bluesky_adaptive", "event_model"):
    pytest.importorskip(_mod, reason="the epics tests need the bluesky extra: pip install -e '.[bluesky]'")

from epics_ioc import loopback_env  # noqa: E402

from tasai.config import apply_overrides, validate_config  # noqa: E402
from tasai.data.runlog import read_records  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
IOC_SCRIPT = ROOT / "tests" / "epics_ioc.py"
PILOT = ROOT / "examples" / "pilot_bluesky.toml"
SMALL = ["run.budget=20", "discovery.grid_points=10", "discovery.max_points=15", "window.n_h=31", "window.n_e=30"]


def _free_port() -> int:
    """A port free for both UDP (CA search) and TCP on 127.0.0.1."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u:
            u.bind(("127.0.0.1", 0))
            port = u.getsockname()[1]
            try:
                with socket.socket() as t:
                    t.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free loopback port")


@pytest.fixture(scope="session")
def ca_env():
    """The loopback Channel Access environment of this test process (ophyd's client context is per process, so
    one pair of ports serves the session; each test gets its own IOC and PV prefix)."""
    env = loopback_env(_free_port(), _free_port())
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    yield env
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


class IOC:
    """The caproto TAS IOC in its own process group: start, kill -9, restart, stop."""

    def __init__(self, config: Path, prefix: str, log: Path, args=()):
        self.config, self.prefix, self.log, self.args = config, prefix, log, list(args)
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self, timeout: float = 30.0) -> None:
        from caproto.sync.client import read
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
        fh = open(self.log, "a")
        self.proc = subprocess.Popen([sys.executable, str(IOC_SCRIPT), "--config", str(self.config), "--prefix",
                                      self.prefix, "--start-angles", *self.args], env=env, stdin=subprocess.DEVNULL,
                                     stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
        fh.close()
        self.starts += 1
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                pytest.fail(f"IOC exited with {self.proc.returncode}: {self.log.read_text()[-2000:]}")
            try:
                read(f"{self.prefix}cnt:BUSY", timeout=0.5, repeater=False)
                read(f"{self.prefix}a6.DMOV", timeout=0.5, repeater=False)
                return
            except Exception:
                time.sleep(0.1)
        pytest.fail(f"IOC not up within {timeout:g} s: {self.log.read_text()[-2000:]}")

    def kill9(self) -> None:
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        try:
            os.killpg(self.proc.pid, signal.SIGTERM)
            self.proc.wait(5)
        except (subprocess.TimeoutExpired, ProcessLookupError):
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            self.proc.wait(5)


@pytest.fixture
def ioc(ca_env, tmp_path):
    """``ioc(*args)`` starts an IOC for the pilot's instrument (unique PV prefix) and stops it at teardown."""
    made: list[IOC] = []

    def start(*args, config: Path = PILOT) -> IOC:
        i = IOC(config, f"t{uuid.uuid4().hex[:6]}:", tmp_path / f"ioc{len(made)}.log", args)
        made.append(i)
        i.start()
        return i

    yield start
    for i in made:
        i.stop()


def _cfg(prefix: str, *overrides: str):
    raw = tomllib.loads(PILOT.read_text())
    raw = apply_overrides(raw, [f'instrument.options.prefix="{prefix}"', *overrides])
    return validate_config(raw)


def _cli(out: Path, prefix: str, *overrides: str, timeout: float = 600):
    args = [sys.executable, "-m", "tasai", "run", str(PILOT), "--out", str(out), "-q",
            "--set", f'instrument.options.prefix="{prefix}"']
    for o in overrides:
        args += ["--set", o]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    return subprocess.Popen(args, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def _kind(folder: Path, kind: str):
    return [r["data"] for r in read_records(folder) if r["kind"] == kind]


def _req(i, h, E, t=60.0):
    from tasai.messages import MeasurementRequest, Provenance
    return MeasurementRequest(id=f"r{i}", seq=i, run_id="t", h=h, k=h, l=0.0, E=E, count_time=t,
                              provenance=Provenance(phase="physics", policy="test"))


# ---------------------------------------------------------------------------------------------- the driver


def test_driver_moves_counts_reads_back_and_refuses_limits(ioc):
    from tasai.run.controller import build_instrument
    from tasai.errors import RequestRefused
    from tasai_plugins.instruments.simulated_tas import make as make_sim

    peer = ioc("--limit", "a4=-70,0")
    cfg = _cfg(peer.prefix)
    d = build_instrument(cfg)
    docs = []
    d.RE.subscribe(lambda name, doc: docs.append((name, doc)))
    try:
        # the limits the motor record enforces are what ophyd sees, and the planner's model plans inside them
        assert d.epics_limits["a4"] == (-70.0, 0.0)
        assert d.model.limits["a4"] == (-70.0, 0.0)
        m = d.measure(_req(0, 1.0, 10.0))
        want = {k: float(v[0]) for k, v in d.model.angles(np.array([[1.0, 1.0, 0.0]]), np.array([10.0])).items()}
        assert set(m.angles) == set(want)
        for k in want:          # the read-back, after the motor record says it is done
            assert abs(m.angles[k] - want[k]) < 1e-3
            assert abs(m.angles[k] - d.motors[k].position) < 1e-9
        assert np.allclose([m.h, m.k, m.l, m.E], [1.0, 1.0, 0.0, 10.0], atol=1e-4)
        assert m.count_time == 60.0 and m.monitor == 60000.0 and m.counts >= 0
        assert m.intensity == pytest.approx(m.counts / 60.0)
        names = [n for n, _ in docs]
        assert names == ["start", "descriptor", "event", "stop"]
        assert docs[0][1]["tasai_request"] == "r0" and docs[3][1]["exit_status"] == "success"
        assert docs[2][1]["data"]["counter_counts"] == m.counts

        # out of the EPICS limit: ophyd's LimitError, refused with its reason, nothing moved, no run
        before = {k: d.motors[k].position for k in want}
        with pytest.raises(RequestRefused) as exc:
            d.measure(_req(1, 1.7, 1.0))
        assert "LimitError" in exc.value.reason and "A4" in exc.value.reason and "[-70.0, 0.0]" in exc.value.reason
        assert {k: d.motors[k].position for k in want} == before
        # kinematically unreachable (the scattering triangle does not close): refused the same way
        with pytest.raises(RequestRefused) as exc:
            d.measure(_req(2, 0.02, 25.0))
        assert "triangle" in exc.value.reason
        assert {k: d.motors[k].position for k in want} == before
        assert len(docs) == 4
        # idempotent by request id: no new count, no new run
        assert d.measure(_req(0, 1.0, 10.0)) == m and len(docs) == 4

        # the counter counts the physics at the angles actually reached (not the ones asked): park the
        # spectrometer at another point by hand, count with a known sequence number, compare with the simulation
        import bluesky.plan_stubs as bps
        other = {k: float(v[0]) for k, v in d.model.angles(np.array([[1.3, 1.3, 0.0]]), np.array([6.0])).items()}
        d.RE(bps.mv(*[x for k in other for x in (d.motors[k], other[k])]))
        d.RE(bps.mv(d.counter.mode, "time", d.counter.preset_time, 60.0, d.counter.seq, 7))
        d.counter.trigger().wait(30)
        got = d.counter.counts.get()
        assert d.counter.seq.get() == -1        # consumed: a count without one draws a fresh noise stream
        inst = cfg.instrument.model_copy(update={"driver": "simulated_tas", "options": {}})
        sim = make_sim(inst, observation=cfg.observation, seed=cfg.run.seed)
        hkl, E = sim.model.hkle_from_angles({k: d.motors[k].position for k in other})
        at_reached = sim.measure(_req(7, float(hkl[0, 0]), float(E[0]))).counts
        assert got == at_reached
        assert d.measure(_req(8, 1.3, 6.0)).counts > 0
    finally:
        d.close()


def test_run_documents_read_back_and_limit_refusals_logged(ioc, tmp_path):
    """One ``tasai run`` through the driver: every measurement is one bluesky run (start, descriptor, event, stop);
    the documents written by the driver are read back, validated against the event-model schemas and matched
    with the run log.  The IOC's A4 limit is tighter than the config's and the planner is not told
    (limits_from_epics = false): those points are refused with ophyd's LimitError, logged, and the run goes on."""
    import event_model

    peer = ioc("--limit", "a4=-60,0")
    out, docs_path = tmp_path / "run", tmp_path / "documents.jsonl"
    p = _cli(out, peer.prefix, *SMALL, "instrument.options.limits_from_epics=false",
             f'instrument.options.documents="{docs_path}"')
    _, err = p.communicate(timeout=600)
    assert p.returncode == 0, err[-3000:]
    meas, refusals, requests = _kind(out, "measurement"), _kind(out, "refusal"), _kind(out, "request")
    assert refusals, "no point beyond A4 = -60° was requested: the test did not exercise the limit"
    assert all("LimitError" in r["reason"] and "A4" in r["reason"] for r in refusals)
    assert len(meas) == 20 and len(meas) + len(refusals) == len(requests)
    assert all(m["angles"]["a4"] >= -60.0 - 1e-6 for m in meas)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_measurements"] == 20

    docs = [json.loads(line) for line in docs_path.read_text().splitlines()]
    counts = {k: sum(1 for n, _ in docs if n == k) for k in ("start", "descriptor", "event", "stop")}
    print(f"\nevent-model documents of the run: {counts} for {len(meas)} measurements, "
          f"{len(refusals)} refusals (no documents)")
    assert counts == {"start": 20, "descriptor": 20, "event": 20, "stop": 20}
    for name, doc in docs:
        event_model.schema_validators[getattr(event_model.DocumentNames, name)].validate(doc)
    starts = [d for n, d in docs if n == "start"]
    events = [d for n, d in docs if n == "event"]
    stops = [d for n, d in docs if n == "stop"]
    assert [s["tasai_request"] for s in starts] == [m["request_id"] for m in meas]
    assert all(s["exit_status"] == "success" and s["num_events"] == {"primary": 1} for s in stops)
    for m, ev in zip(meas, events):
        assert ev["data"]["counter_counts"] == m["counts"]
        assert ev["data"]["counter_elapsed"] == m["count_time"]
        assert {k: ev["data"][k] for k in m["angles"]} == m["angles"]


def test_ioc_kill9_mid_run_and_restart_every_measurement_once(ioc, tmp_path):
    peer = ioc()
    out = tmp_path / "run"
    p = _cli(out, peer.prefix, *SMALL)
    try:
        end = time.monotonic() + 300
        while not ((out / "log.jsonl").exists() and len(_kind(out, "measurement")) >= 6):
            assert p.poll() is None, p.stderr.read()[-3000:]
            assert time.monotonic() < end, "6 measurements not reached"
            time.sleep(0.05)
        peer.kill9()
        n_at_kill = len(_kind(out, "measurement"))
        time.sleep(2.0)                  # the run waits for the IOC (the request in flight is not recorded)
        assert p.poll() is None
        assert len(_kind(out, "measurement")) == n_at_kill
        peer.start()
        _, err = p.communicate(timeout=600)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err[-3000:]
    meas, requests = _kind(out, "measurement"), _kind(out, "request")
    assert n_at_kill < 20 and peer.starts == 2
    ids = [m["request_id"] for m in meas]
    assert len(ids) == 20 and len(set(ids)) == 20                      # every measurement exactly once
    assert ids == [r["id"] for r in requests]                          # every request answered, none twice
    assert [m["seq"] for m in meas] == list(range(20))
    assert not _kind(out, "refusal")
    print(f"\nkill -9 of the IOC after {n_at_kill} measurements, restarted 2 s later: {len(meas)} measurements, "
          f"{len(set(ids))} distinct request ids, {len(requests)} requests, 0 refusals")


# ---------------------------------------------------------------------------------------------- the pilot


def _pilot_report(folder_or_summary, wall: float, label: str):
    s = folder_or_summary if isinstance(folder_or_summary, dict) else \
        json.loads((Path(folder_or_summary) / "summary.json").read_text())
    truth = tomllib.loads(PILOT.read_text())["instrument"]["truth"]["params"]
    lead = s["models"][s["leader"]]
    rows = []
    for p in ("J1", "J2", "D"):
        v, e = lead["params"][p]["value"], lead["params"][p]["stderr"]
        rows.append((p, v, e, truth[p], abs(v - truth[p]) / e))
    post = {k: round(v["posterior"], 4) for k, v in s["models"].items()}
    print(f"\n{label}: wall {wall:.1f} s, {s['n_measurements']} points, leader {s['leader']} decisive "
          f"{s['decisive']} ratio {s['evidence_ratio']:.3g}, posterior {post}; " +
          "; ".join(f"{p}={v:.4f}±{e:.2g} (truth {t}, {z:.2f}σ)" for p, v, e, t, z in rows))
    return s, rows


def test_pilot_through_the_driver_recovers_m4(ioc, tmp_path):
    peer = ioc()
    out = tmp_path / "pilot"
    t0 = time.monotonic()
    p = _cli(out, peer.prefix)
    _, err = p.communicate(timeout=900)
    wall = time.monotonic() - t0
    assert p.returncode == 0, err[-3000:]
    s, rows = _pilot_report(out, wall, "pilot via tasai run + bluesky driver")
    assert s["leader"] == "M4" and s["decisive"] and s["n_measurements"] == 90
    assert all(z <= 3.0 for *_, z in rows)


# ---------------------------------------------------------------------------------------------- bluesky-adaptive


def _optimize(cfg, peer, out: Path, iterations, n_points: int):
    from bluesky import RunEngine
    from bluesky_adaptive.plans import optimize
    from bluesky_adaptive.protocols import OptimizationProblem, Optimizer

    from tasai.integrations import bluesky as tb
    motors, counter = tb.make_devices({m: f"{peer.prefix}{m}" for m in tb.MOTORS}, f"{peer.prefix}cnt:")
    RE = RunEngine({}, context_managers=[], call_returns_result=True)
    docs = tb.DocumentCollector()
    RE.subscribe(docs)
    opt = tb.TasaiOptimizer(cfg, out=out, limits=tb.motor_limits(motors))
    assert isinstance(opt, Optimizer)
    problem = OptimizationProblem(optimizer=opt, actuators=[*motors.values(), counter.preset_time],
                                  sensors=[counter], evaluation_function=tb.TasaiEvaluation(docs))
    try:
        RE(optimize(problem, iterations=iterations, n_points=n_points))
    finally:
        opt.close()
        for d in [*motors.values(), counter]:
            d.destroy()
    return opt, docs


def test_optimize_plan_drives_the_controller_in_acquisition_order(ioc, tmp_path):
    """bluesky-adaptive's ``optimize`` with ``TasaiOptimizer`` on the IOC, six iterations of five points: the
    controller's grid -> discovery -> handoff -> physics with the max-disagreement auditor's injections, the run
    log in the order bluesky acquired the points (its router reorders them), and the posterior moving as in the
    native simulated run of the same experiment."""
    from tasai.run.controller import run_experiment

    peer = ioc()
    small = ["run.budget=30", "discovery.grid_points=10", "discovery.max_points=15", "window.n_h=31", "window.n_e=30",
             'audit.auditor="max_disagreement"', "audit.max_inject=2"]
    cfg = _cfg(peer.prefix, *small)
    out = tmp_path / "opt"
    opt, docs = _optimize(cfg, peer, out, iterations=6, n_points=5)
    assert opt.error is None
    stop, why = opt.should_stop()
    assert stop, why                                           # 6 x 5 = the budget of 30
    meas = _kind(out, "measurement")
    assert len(meas) == 30 and [m["seq"] for m in meas] == list(range(30))
    # the acquisition runs (default_acquire) and their order: the log follows blop_acquisition_order
    acq = [r for r in docs.runs.values() if r["start"].get("run_key") == "default_acquire"]
    assert len(acq) == 6
    order = [sid for r in acq for sid in r["start"]["blop_acquisition_order"]]
    asked = {s["_id"]: s for r in acq for s in r["start"]["blop_suggestions"]}
    events = [e for r in acq for e in docs.primary_events(r["start"]["uid"])]
    assert [e["data"]["counter_counts"] for e in events] == [m["counts"] for m in meas]
    for sid, m in zip(order, meas):      # the k-th logged measurement is the k-th point bluesky acquired
        assert all(abs(m["angles"][a] - asked[sid][a]) < 1e-3 for a in m["angles"])
        assert asked[sid]["counter_preset_time"] == m["count_time"]
    assert all(m["move_time"] >= 0 for m in meas) and sum(m["move_time"] for m in meas) > 0
    reordered = 0
    for r in acq:
        ids = r["start"]["blop_acquisition_order"]
        reordered += ids != sorted(ids, key=lambda s: int(s.rsplit("-", 1)[1]))
    print(f"\noptimize: {reordered} of 6 batches acquired in an order other than planned")
    phases = [m["provenance"]["phase"] for m in meas]
    assert phases[:10] == ["grid"] * 10 and "physics" in phases
    injected = [m for m in meas if m["provenance"]["phase"] == "audit"]
    assert injected and all(m["provenance"]["menu_id"] for m in injected)      # the auditor's vetted probes
    assert len(_kind(out, "audit")) >= 1
    hist = [e["data"] for e in (r["data"] for r in read_records(out) if r["kind"] == "event")
            if e["type"] == "batch_planned"]
    post = [h["posterior"].get("M4", 0.0) for h in hist if h["posterior"]]
    native = run_experiment(validate_config(apply_overrides(tomllib.loads(
        (ROOT / "examples" / "pilot.toml").read_text()), small)))
    npost = [h["posterior"].get("M4", 0.0) for h in native.history if h["posterior"]]
    print(f"optimize M4 posterior per batch {np.round(post, 3).tolist()}; native {np.round(npost, 3).tolist()}")
    assert len(post) >= 3 and len(set(np.round(post, 6))) > 1       # it moves
    assert opt.get_best_points()[0][0] == native.summary["leader"] == "M4"
    assert post[-1] > 0.9 and npost[-1] > 0.9


def test_pilot_through_optimize_recovers_m4(ioc, tmp_path):
    peer = ioc()
    cfg = _cfg(peer.prefix)
    out = tmp_path / "opt-pilot"
    t0 = time.monotonic()
    opt, _ = _optimize(cfg, peer, out, iterations=None, n_points=5)
    wall = time.monotonic() - t0
    assert opt.error is None and opt.should_stop()[0]
    s, rows = _pilot_report(out, wall, "pilot via bluesky-adaptive optimize + TasaiOptimizer")
    assert s["leader"] == "M4" and s["decisive"] and s["n_measurements"] == 90
    assert all(z <= 3.0 for *_, z in rows)
    best = opt.get_best_points()
    assert best[0][0] == "M4" and best[0][2]["posterior"] > 0.99
