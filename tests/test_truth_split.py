"""The hidden truth stays with the simulated instrument driver: nothing planner-side holds it.

In-process the controller builds the driver from the full config and keeps only the truth-free view
(:meth:`tasai.config.ExperimentConfig.without_truth`); every :class:`tasai.planning.policy.LoopContext`, the
controller itself (its config, instrument model, engine, policies, sequencer, auditor) and every audit
request are searched object by object for the truth (a :class:`tasai.config.TruthConfig`, or the truth's
distinctive parameter values).  Only the driver behind the bus may hold it.
"""
from __future__ import annotations

import gc
import types

import numpy as np
import pytest

from tasai.config import ExperimentConfig, InstrumentConfig, TruthConfig, load_config

#: distinctive truth values (the pilot's J1/J2 nudged) that appear nowhere else in the pilot config
J1, J2 = 1.2468013579, 0.2013579246
SHORT = ["run.budget=20", "discovery.grid_points=8", "discovery.max_points=10", "discovery.min_active=1",
         f"truth.params.J1={J1}", f"truth.params.J2={J2}", "audit.auditor=\"max_disagreement\""]


def _holds_truth(root, exclude=()) -> list[str]:
    """Paths from ``root`` to a TruthConfig or a float equal to a truth value, walking instance attributes,
    containers, closures and numpy arrays (never modules, classes or a function's globals)."""
    skip = {id(x) for x in exclude}
    seen: set[int] = set()
    found: list[str] = []
    stack = [(root, "root")]
    while stack and len(seen) < 2_000_000:
        obj, path = stack.pop()
        if id(obj) in seen or id(obj) in skip:
            continue
        seen.add(id(obj))
        if isinstance(obj, TruthConfig):
            found.append(path)
            continue
        if isinstance(obj, float) and obj in (J1, J2):
            found.append(path)
            continue
        if isinstance(obj, np.ndarray):
            if obj.dtype.kind == "f" and obj.size and np.isin(obj, [J1, J2]).any():
                found.append(path)
            continue
        if isinstance(obj, (str, bytes, int, bool, type(None), types.ModuleType, type)):
            continue
        if isinstance(obj, (types.FunctionType, types.MethodType)):
            f = obj.__func__ if isinstance(obj, types.MethodType) else obj
            if isinstance(obj, types.MethodType):
                stack.append((obj.__self__, path + ".__self__"))
            for i, c in enumerate(f.__closure__ or ()):
                try:
                    stack.append((c.cell_contents, f"{path}<closure {i}>"))
                except ValueError:
                    pass
            continue
        if isinstance(obj, dict):
            if "__builtins__" in obj:      # a module's globals
                continue
            for k, v in obj.items():
                stack.append((k, path + "{key}"))
                stack.append((v, f"{path}[{k!r}]"))
            continue
        if isinstance(obj, (list, tuple, set, frozenset)):
            for i, v in enumerate(obj):
                stack.append((v, f"{path}[{i}]"))
            continue
        for r in gc.get_referents(obj):
            if isinstance(r, dict) and "__builtins__" not in r:
                for k, v in r.items():
                    stack.append((v, f"{path}.{k}"))
            elif not isinstance(r, (type, types.ModuleType)):
                stack.append((r, f"{path}.<{type(r).__name__}>"))
    return found


def test_without_truth_views():
    cfg, _ = load_config(None, SHORT)
    assert isinstance(cfg.instrument.truth, TruthConfig)
    view = cfg.without_truth()
    assert view.instrument.truth is None and cfg.instrument.truth is not None      # the original is untouched
    assert view.instrument.model_dump(exclude={"truth"}) == cfg.instrument.model_dump(exclude={"truth"})
    assert view.model_dump(exclude={"instrument"}) == cfg.model_dump(exclude={"instrument"})
    bare = ExperimentConfig.model_validate({"window": {"h_min": 0, "h_max": 1, "e_min": 1, "e_max": 5}})
    assert bare.without_truth() is bare and InstrumentConfig().without_truth().truth is None
    from tasai.physics.tas import TASModel
    assert TASModel(cfg.instrument).config.truth is None


def test_nothing_planner_side_holds_the_truth_in_process(monkeypatch):
    import tasai.planning.policy as pol
    from tasai.run.controller import Controller
    from tasai.messages import AuditRequest

    ctxs, requests = [], []
    init = pol.LoopContext.__init__

    def spy(obj, *a, **k):
        init(obj, *a, **k)
        ctxs.append(obj)
    monkeypatch.setattr(pol.LoopContext, "__init__", spy)
    cfg, _ = load_config(None, SHORT)
    ctl = Controller(cfg)
    decide = ctl.auditor.decide

    def audited(req: AuditRequest):
        requests.append(req)
        return decide(req)
    ctl.auditor.decide = audited
    try:
        res = ctl.run()
    finally:
        ctl.close()
    assert len(res.measurements) == 20 and res.summary["leader"]
    # the driver behind the bus does hold it (the search can find it) ...
    assert _holds_truth(ctl.instrument), "the search should find the truth in the in-process driver"
    # ... and nothing the planner holds or hands out does
    assert ctl.cfg.instrument.truth is None and ctl.model.config.truth is None
    assert ctxs and requests
    for i, ctx in enumerate(ctxs[:: max(1, len(ctxs) // 6)]):
        assert ctx.instrument.config.truth is None
        assert not _holds_truth(ctx), f"LoopContext {i}"
    for req in requests:
        assert not _holds_truth(req)
        assert str(J1) not in req.model_dump_json() and str(J2) not in req.model_dump_json()
    hits = _holds_truth(ctl, exclude=[ctl.instrument, ctl._closers, ctl._publisher])
    assert not hits, hits[:5]
    assert str(J1) not in repr(res.summary)


def test_truth_free_config_cannot_run_in_process(tmp_path):
    """Without [truth] the in-process simulated instrument has nothing to count: a clear error naming the table."""
    from tasai.run.controller import run_experiment
    from tasai.errors import ConfigError
    cfg, _ = load_config(None, ["run.budget=5"])
    with pytest.raises(ConfigError, match="instrument.truth"):
        run_experiment(cfg.without_truth(), out=tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_report_draws_the_truth_only_labelled_and_works_without_it():
    """`tasai report` may read the truth only to draw it, labelled; a truth-free run folder (a --connect
    planner) draws the leader's fitted map instead, without building the simulated instrument."""
    from tasai.commands.report import _Run
    from tasai.run.controller import run_experiment
    cfg, raw = load_config(None, SHORT[:4] + ["run.budget=12"])
    res = run_experiment(cfg)
    meas = [m.model_dump(mode="json") for m in res.measurements]
    H, E, I = _Run(raw, meas, res.summary).truth_map()
    assert np.isfinite(I).any()
    free = cfg.without_truth().model_dump(mode="json")
    run = _Run(free, meas, res.summary)          # a --connect planner's folder: no truth, no simulated driver
    assert run.truth_map() is None
    H2, E2, I2 = run.fit_map()
    assert np.isfinite(I2).any()
    assert _Run(free, meas, None).cm is None     # nothing to draw a fitted map from without a summary
