"""The map-aware planning of the ``mapping`` phase (tasai.planning.mapping, the ``map_idw`` policy, the controller rule)."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from killing import kill_when
from scipy import integrate, stats

from tasai.config import load_config
from tasai.run.controller import Controller, run_experiment
from tasai.errors import UsageError
from tasai.planning.mapping import IDWMapState, expected_abs, expected_model_map_error, map_reference
from tasai.data.runlog import read_records
from tasai.planning.scoring import reconstruction_error

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "blind_hybrid.toml"
# the blind hybrid example, shortened: coarse grid (25) -> discovery -> physics -> mapping, budget 60
SHORT = ["run.budget=60", "window.n_h=51", "window.n_e=51"]


def _without_mapping(cfg):
    from tasai.config import MappingConfig
    return cfg.model_copy(update={"mapping": MappingConfig()})


def _grid(n=12):
    Hs, Es = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 20, n), indexing="ij")
    return Hs.ravel(), Es.ravel()


def test_expected_abs_matches_quadrature():
    for m, v in [(0.0, 1.0), (0.7, 0.25), (-2.0, 0.5), (3.0, 1e-6), (1.5, 0.0)]:
        if v == 0:
            want = abs(m)
        else:
            s = math.sqrt(v)
            want = integrate.quad(lambda x: abs(x) * stats.norm.pdf(x, m, s), m - 12 * s, m + 12 * s,
                                  points=[0.0] if abs(m) < 12 * s else None)[0]
        assert expected_abs(np.array([m]), np.array([v]))[0] == pytest.approx(want, rel=1e-7, abs=1e-12)
    # m = 0: s sqrt(2/pi)
    assert expected_abs(np.zeros(1), np.full(1, 4.0))[0] == pytest.approx(2 * math.sqrt(2 / math.pi))


def test_state_error_equals_the_blind_scorer_without_noise():
    rng = np.random.default_rng(3)
    Hr, Er = _grid(15)
    T = rng.random(len(Hr))
    for n in (3, 8, 40):     # fewer than k, exactly k, more than k points
        H, E, y = rng.random(n), 20 * rng.random(n), rng.random(n)
        st = IDWMapState.build(Hr, Er, T, H, E, y, np.zeros(n), k=8, power=2.0, e_scale=100.0)
        # the independent scorer (tasai.planning.scoring: argpartition, no state)
        assert st.error() == pytest.approx(reconstruction_error(H, E, y, T, Hr, Er, k=8, power=2.0, e_scale=100.0),
                                           rel=1e-10)


def test_gains_equal_brute_force_recomputation():
    rng = np.random.default_rng(4)
    Hr, Er = _grid(10)
    T = 2 * rng.random(len(Hr))
    for n in (0, 5, 30):
        H, E, y = rng.random(n), 20 * rng.random(n), rng.random(n)
        v = np.where(rng.random(n) < 0.5, 0.0, 0.01 * rng.random(n))   # measured and planned points
        st = IDWMapState.build(Hr, Er, T, H, E, y, v, k=4, power=2.0, e_scale=100.0)
        cH, cE, cy = rng.random(60), 20 * rng.random(60), rng.random(60)
        cv = 0.02 * rng.random(60)
        g = st.gains(cH, cE, cy, cv, chunk=7)     # several chunks
        brute = np.array([st.error() - st.extended(cH[i:i + 1], cE[i:i + 1], cy[i:i + 1], cv[i:i + 1]).error()
                          for i in range(60)])
        np.testing.assert_allclose(g, brute, rtol=1e-9, atol=1e-14)
        # a point whose predicted value is the truth at a node it sits on removes that node's error
        j = 17
        st2 = IDWMapState.build(Hr, Er, T, H, E, y, v, k=4)
        after = st2.extended(Hr[j:j + 1], Er[j:j + 1], T[j:j + 1], np.zeros(1))
        assert after.node_error()[j] == pytest.approx(0.0, abs=1e-9)


def test_node_restricted_gains_update_a_state_exactly():
    """The policy's marginal gains after a set S joins: the base gains corrected only at the nodes S changed
    equal the full recomputation on the extended state (and the brute-force error differences)."""
    rng = np.random.default_rng(6)
    Hr, Er = _grid(12)
    T = 2 * rng.random(len(Hr))
    H, E, y = rng.random(40), 20 * rng.random(40), rng.random(40)
    st = IDWMapState.build(Hr, Er, T, H, E, y, np.zeros(40), k=5)
    cH, cE, cy, cv = rng.random(80), 20 * rng.random(80), rng.random(80), 0.02 * rng.random(80)
    D = st.distances(cH, cE)
    base = st.gains(cH, cE, cy, cv, d2=D)
    np.testing.assert_allclose(st.gains(cH, cE, cy, cv, d2=D, nodes=np.arange(len(Hr))), base, rtol=1e-12)
    assert np.all(st.gains(cH, cE, cy, cv, d2=D, nodes=np.zeros(0, int)) == 0)
    for S in ([3], [3, 41, 7]):
        new = st.extended(cH[S], cE[S], cy[S], cv[S])
        nodes = new.changed_nodes(st)
        assert 0 < len(nodes) < len(Hr)                  # a few points change only their neighbourhood
        inc = base - st.gains(cH, cE, cy, cv, d2=D, nodes=nodes) + new.gains(cH, cE, cy, cv, d2=D, nodes=nodes)
        np.testing.assert_allclose(inc, new.gains(cH, cE, cy, cv, d2=D), rtol=1e-9, atol=1e-14)
        brute = np.array([new.error() - new.extended(cH[i:i + 1], cE[i:i + 1], cy[i:i + 1], cv[i:i + 1]).error()
                          for i in range(80)])
        np.testing.assert_allclose(inc, brute, rtol=1e-9, atol=1e-13)
    assert new.changed_nodes(new).size == 0


def test_other_power_and_metric_match_the_scorer():
    rng = np.random.default_rng(5)
    Hr, Er = _grid(9)
    T = rng.random(len(Hr))
    H, E, y = rng.random(20), 20 * rng.random(20), rng.random(20)
    st = IDWMapState.build(Hr, Er, T, H, E, y, np.zeros(20), k=5, power=3.0, e_scale=25.0)
    assert st.error() == pytest.approx(reconstruction_error(H, E, y, T, Hr, Er, k=5, power=3.0, e_scale=25.0))


# ------------------------------------------------------------------------------------------ controller
@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    cfg, _ = load_config(str(EXAMPLE), ["mapping.policy=map_idw", *SHORT])
    out = tmp_path_factory.mktemp("map") / "run"
    res = run_experiment(cfg, out=out)
    return cfg, res, out


def test_mapping_phase_follows_physics_and_is_logged(short_run):
    cfg, res, out = short_run
    phases = [p["phase"] for p in res.summary["phases"]]
    assert "mapping" in phases, res.summary["phases"]
    assert phases.index("mapping") > phases.index("physics") > phases.index("grid")
    ms = [r["data"] for r in read_records(out) if r["kind"] == "measurement"]
    mapped = [m for m in ms if m["provenance"]["phase"] == "mapping"]
    assert mapped and all(m["provenance"]["policy"] == "map_idw+greedy" for m in mapped)
    assert len(ms) == cfg.run.budget
    # every mapping batch recorded the fitted map's expected error that let it start
    for h in res.history:
        if h["phase"] == "mapping":
            assert h["map_error"] is not None and h["map_error"] <= cfg.mapping.map_error
    assert (out / "checkpoints").is_dir() and any(p.name.endswith("-mapping.json")
                                                  for p in (out / "checkpoints").iterdir())


def test_mapping_lowers_the_true_reconstruction_error(short_run):
    """Scored against the hidden truth by the blind scorer (which the planner never sees), the same run with
    the mapping phase reconstructs the map better than the run that keeps refining to the budget."""
    from tasai.bench.blind import Protocol, make_world
    from tasai.planning.scoring import BlindScorer
    cfg, res, out = short_run
    world = make_world("single_branch", Protocol())
    assert cfg.instrument.truth.model == "blind_single_branch"
    assert cfg.instrument.truth.params == pytest.approx(dict(J=5.0, D=0.1, gamma=0.5, amplitude=1.0, background=0.01))
    scorer = BlindScorer(world.truth, world.scenario.h_range, world.scenario.e_range, n=30)
    cfg0 = _without_mapping(load_config(str(EXAMPLE), SHORT)[0])
    res0 = run_experiment(cfg0)
    assert "mapping" not in [p["phase"] for p in res0.summary["phases"]]

    def err(r):
        a = np.array([(m.h, m.E, m.intensity) for m in r.measurements])
        return scorer(a[:, 0], a[:, 1], a[:, 2])
    e_map, e_phys = err(res), err(res0)
    assert e_map < 0.75 * e_phys, (e_map, e_phys)


def test_expected_model_map_error_matches_sampling(short_run):
    """The Laplace-propagated map error agrees with sampling the parameters from the same covariance."""
    cfg, res, out = short_run
    ctl = Controller(cfg)
    try:
        for m in res.measurements:
            ctl.data.append(m.h, (m.h, m.k, m.l), m.E, m.intensity, m.sigma, m.count_time, m.provenance.phase)
        ctl._update_inference()
        st = ctl.state
        lead = st.leader
        est = expected_model_map_error(st, lead, ctl.cut, ctl.model, 20)
        fit = st.fits[lead]
        H, E = map_reference(ctl.cut, 20)
        hkl = ctl.cut.hkl(H)
        cand = st.model(lead)
        base = st.params(lead)
        T = np.maximum(cand.obs.intensity(base, hkl, E, None), 0.0)
        rng = np.random.default_rng(0)
        draws = rng.multivariate_normal([fit.values[p] for p in fit.free], fit.planning_cov(), size=400)
        errs = []
        for d in draws:
            p = dict(base)
            p.update(dict(zip(fit.free, d)))
            I = cand.obs.intensity(p, hkl, E, None)
            errs.append(np.sum(np.abs(I - T) * T) / np.sum(T * T))
        errs = np.asarray(errs)
        se = float(np.std(errs) / np.sqrt(len(errs)))
        # within the sampling error (4 standard errors) plus 1 % for the linearisation
        assert abs(est - errs.mean()) < 4 * se + 0.01 * est, (est, errs.mean(), se)
        assert est > 0
    finally:
        ctl.close()


def test_mapping_needs_models_and_a_known_policy():
    with pytest.raises(UsageError, match="mapping.policy"):
        Controller(load_config(str(EXAMPLE), ["mapping.policy=map_idw", "models=[]", *SHORT])[0])
    with pytest.raises(Exception, match="no_such_mapper"):
        Controller(load_config(str(EXAMPLE), ["mapping.policy=no_such_mapper", *SHORT])[0])


def test_cli_rejects_bad_mapping_values(tmp_path):
    r = subprocess.run([sys.executable, "-m", "tasai", "run", str(EXAMPLE), "--out", str(tmp_path / "x"), "-q",
                        "--set", "mapping.policy=map_idw", "--set", "mapping.options.k=0"],
                       capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and "k" in r.stderr
    assert not (tmp_path / "x").exists()


@pytest.mark.slow  # ~60 s: reference, killed and resumed runs into the mapping phase
def test_kill_in_mapping_phase_and_resume_equals_uninterrupted(short_run, tmp_path):
    cfg, res, ref = short_run
    start = next(p["start"] for p in res.summary["phases"] if p["phase"] == "mapping")
    out = tmp_path / "run"
    args = [sys.executable, "-m", "tasai", "run", str(EXAMPLE), "--out", str(out), "-q"]
    for s in ["mapping.policy=map_idw", *SHORT]:
        args += ["--set", s]
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    kill_when(args, env, lambda: (out / "log.jsonl").exists() and
              sum(1 for r in read_records(out) if r["kind"] == "measurement") >= start + 3,   # a few points in
              "the mapping phase", timeout=180)
    killed_at = sum(1 for r in read_records(out) if r["kind"] == "measurement")
    assert start < killed_at < cfg.run.budget
    r = subprocess.run([sys.executable, "-m", "tasai", "resume", str(out), "-q"], env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]

    def meas(folder):
        return [(m["h"], m["E"], m["counts"], m["provenance"]["phase"]) for m in
                (r["data"] for r in read_records(folder) if r["kind"] == "measurement")]
    assert meas(out) == meas(ref)
    assert json.loads((out / "summary.json").read_text())["phases"] == \
        json.loads((ref / "summary.json").read_text())["phases"]


@pytest.mark.slow  # ~30 s: a long run to the precision stop
def test_mapping_waits_for_the_requested_parameter_precision(tmp_path):
    """With stop.max_rel_stderr set, the parameters are refined to that precision before the mapping phase
    starts, and the run maps to the budget instead of stopping there."""
    def run(extra, out):
        cfg, _ = load_config(str(EXAMPLE), ["mapping.policy=map_idw", *SHORT, "run.budget=80", *extra])
        res = run_experiment(cfg, out=out)
        return res, {p["phase"]: p["start"] for p in res.summary["phases"]}
    res0, starts0 = run([], tmp_path / "a")
    res, starts = run(["stop.max_rel_stderr=0.05"], tmp_path / "b")
    assert "mapping" in starts0 and "mapping" in starts and starts["mapping"] > starts0["mapping"]
    assert len(res.measurements) == 80
    # the mapping checkpoint holds the fit the rule saw: every free parameter within 5 %
    ck = next((tmp_path / "b" / "checkpoints").glob("*-mapping.json"))
    inf = json.loads(ck.read_text())["inference"]
    fit = inf["fits"][inf["leader"]]
    assert fit["free"] and all(fit["stderr"][p] <= 0.05 * abs(fit["values"][p]) for p in fit["free"])
    # ... which the run without the requirement did not wait for
    ck0 = next((tmp_path / "a" / "checkpoints").glob("*-mapping.json"))
    inf0 = json.loads(ck0.read_text())["inference"]
    fit0 = inf0["fits"][inf0["leader"]]
    assert any(fit0["stderr"][p] > 0.05 * abs(fit0["values"][p]) for p in fit0["free"])
