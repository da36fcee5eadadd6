from __future__ import annotations

import json

import pytest

from tasai.errors import UsageError, ValidationError
from tasai.messages import Measurement, MeasurementRequest, Provenance
from tasai.data.runlog import RunLog, read_records
from tasai.schemas import SCHEMA_NAMES, decode, encode, schema, validate


def _req(i=0, **kw):
    d = dict(id=f"r-{i}", seq=i, run_id="r", h=0.5, k=0.5, l=0.0, E=3.0, count_time=60.0,
             provenance=Provenance(phase="physics", policy="info_rate"))
    d.update(kw)
    return MeasurementRequest(**d)


def test_request_needs_exactly_one_of_time_or_monitor():
    with pytest.raises(Exception, match="exactly one"):
        _req(count_time=None)
    with pytest.raises(Exception, match="exactly one"):
        _req(monitor=1e5)
    with pytest.raises(Exception, match="finite"):
        _req(E=float("nan"))


def test_all_schemas_export_and_check():
    import jsonschema
    for name in SCHEMA_NAMES:
        s = schema(name)
        jsonschema.validators.validator_for(s).check_schema(s)


def test_wire_round_trip_and_rejection():
    r = _req()
    text = encode("measurement-request", r)
    assert decode("measurement-request", text) == r
    bad = json.loads(text)
    bad["count_time"] = -1
    with pytest.raises(ValidationError, match="count_time"):
        validate("measurement-request", bad)
    bad = json.loads(text)
    bad["smuggled"] = "H=0.3"
    with pytest.raises(ValidationError):
        decode("measurement-request", json.dumps(bad))
    with pytest.raises(ValidationError, match="not valid JSON"):
        decode("measurement-request", b"{nope")


def test_runlog_atomic_create_and_torn_line(tmp_path):
    folder = tmp_path / "run1"
    log = RunLog.create(folder, {"a": 1}, "x = 1\n")
    assert (folder / "config.json").is_file() and (folder / "config.toml").read_text() == "x = 1\n"
    log.append("request", _req().model_dump(mode="json"))
    log.close()
    with open(folder / "log.jsonl", "a") as f:
        f.write('{"kind": "measurement", "data": {"tru')  # killed mid-write
    assert [r["kind"] for r in read_records(folder)] == ["request"]
    log2 = RunLog.open(folder)
    log2.append("event", {"type": "run_resumed", "seq": 0, "t": 0.0, "data": {}})
    log2.close()
    kinds = [r["kind"] for r in read_records(folder)]
    assert kinds == ["request", "event"]
    with pytest.raises(UsageError, match="already exists"):
        RunLog.create(folder, {"a": 1})
    with pytest.raises(UsageError, match="not a tasai run folder"):
        RunLog.open(tmp_path)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp leftovers


def test_runlog_checkpoint_and_summary(tmp_path):
    log = RunLog.create(tmp_path / "r", {})
    p = log.checkpoint("grid", {"n": 1})
    log.write_summary({"n_measurements": 0})
    assert json.loads(p.read_text()) == {"n": 1}
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["n_measurements"] == 0


def test_config_key_order_survives_the_run_folder(tmp_path):
    """A resumed run rebuilds its config from config.json: key order (a model's parameter order) must survive."""
    from tasai.config import builtin_config
    raw = builtin_config("pilot")
    log = RunLog.create(tmp_path / "r", raw)
    back = log.config()
    assert list(back["models"][3]["params"]) == list(raw["models"][3]["params"]) == \
        ["J1", "J2", "D", "S", "amplitude", "background"]
    assert back == raw


# ------------------------------------------------------------------------------- fast validation schemas


def _wire_samples(tmp_path):
    """Real payloads of every schema: a short audited trap run's log, its menus and decisions, an audit
    request built from its state, and its config."""
    from tasai.planning import audit
    from tasai.bench.ghost_optic import load_example
    from tasai.config import load_config
    from tasai.run.controller import run_experiment
    from tasai.messages import CandidateMenu
    from tasai.planning.policy import Dataset
    cfg, _ = load_config(data=load_example("trap", None), overrides=["run.budget=6"])
    run_experiment(cfg, out=tmp_path / "run")
    recs = list(read_records(tmp_path / "run"))
    kinds = {"request": "measurement-request", "measurement": "measurement", "event": "run-event"}
    out = {name: [] for name in SCHEMA_NAMES}
    for r in recs:
        if r["kind"] in kinds:
            out[kinds[r["kind"]]].append(r["data"])
        elif r["kind"] == "audit":
            out["candidate-menu"].append(r["data"]["menu"])
            out["audit-decision"].append(r["data"]["decision"])
    d = Dataset.empty()
    for m in out["measurement"]:
        d.append(m["h"], (m["h"], m["k"], m["l"]), m["E"], m["intensity"], m["sigma"], 60.0, "seed")
    menu = CandidateMenu.model_validate(out["candidate-menu"][0])
    req = audit.make_audit_request(run_id="r", batch=1, batch_size=2, data=d, budget=8, max_inject=2,
                                   posterior={"M4": 0.5, "M2": 0.3, "M3": 0.2}, menu=menu, window={"E": (0.13, 1)},
                                   families=cfg.audit.menu.families, last_mode="physics", points_since_loggp=2,
                                   scenario="trap", n_recent=4)
    out["audit-request"].append(req.model_dump(mode="json"))
    out["audit-reply"].append({"decision": out["audit-decision"][0], "calls": []})
    out["audit-reply"].append({"decision": out["audit-decision"][-1], "calls": [
        {"auditor": "llm_committee", "role": "decider", "provider": "openai", "model": "m", "prompt": "p",
         "reply": "{}", "latency_s": 0.5, "valid": False, "problem": "schema: ..."}]})
    out["experiment-config"].append(json.loads((tmp_path / "run" / "config.json").read_text()))
    out["refusal"].append({"request_id": "r-1", "run_id": "r", "seq": 1, "reason": "unreachable",
                           "detail": "A4 = 130 deg > 120"})
    return out


def test_validation_schema_accepts_exactly_what_the_exported_schema_accepts(tmp_path):
    """The wire validators check the compact form (tasai.schemas.validation_schema); on real payloads and on
    random mutations of them (a field removed, replaced by another JSON value, an extra key) both forms
    agree on every instance."""
    import copy

    import jsonschema
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st
    from tasai.schemas import _validator, validation_schema

    samples = _wire_samples(tmp_path)
    full = {n: jsonschema.validators.validator_for(schema(n))(schema(n)) for n in SCHEMA_NAMES}
    fast = {n: _validator(n) for n in SCHEMA_NAMES}
    for n in SCHEMA_NAMES:
        assert fast[n].schema == validation_schema(schema(n)) and "title" not in json.dumps(fast[n].schema)
        assert samples[n], n
        for p in samples[n]:
            full_ok = full[n].is_valid(p)
            assert full_ok == fast[n].is_valid(p), (n, p)
            if n != "refusal":
                assert full_ok, (n, p)

    def paths(x, prefix=()):
        yield prefix
        if isinstance(x, dict):
            for k, v in x.items():
                yield from paths(v, prefix + (k,))
        elif isinstance(x, list):
            for i, v in enumerate(x[:3]):
                yield from paths(v, prefix + (i,))

    def mutated(base, path, how, value):
        base = copy.deepcopy(base)
        parent = base
        for k in path[:-1]:
            parent = parent[k]
        if how == "replace":
            parent[path[-1]] = value
        elif how == "delete" and isinstance(parent, dict):
            del parent[path[-1]]
        elif isinstance(parent, dict):
            parent["zz_extra"] = value
        return base

    # every field of one sample per message schema (80 fields spread over the config), replaced by each
    # boundary value or deleted
    for n in SCHEMA_NAMES:
        base = samples[n][-1]
        fields = [p for p in paths(base) if p]
        for path in fields[::max(1, len(fields) // 80)]:
            for how, value in [("delete", None), ("extra", 1)] + [("replace", v) for v in
                                                                  (None, -1, -0.5, 0, 1, 2.5, "x", "", [], {}, True)]:
                x = mutated(base, path, how, value)
                assert full[n].is_valid(x) == fast[n].is_valid(x), (n, path, how, value)

    json_values = st.recursive(
        st.none() | st.booleans() | st.integers(-3, 3) | st.integers(-10**6, 10**6)
        | st.floats(-1e3, 1e6, allow_nan=False)
        | st.text(max_size=5), lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c, max_size=3),
        max_leaves=6)

    @settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
    @given(st.sampled_from(SCHEMA_NAMES), st.data(), json_values, st.sampled_from(["replace", "delete", "extra"]))
    def check(name, data, value, how):
        base = data.draw(st.sampled_from(samples[name]))
        path = data.draw(st.sampled_from([p for p in paths(base) if p]))
        x = mutated(base, path, how, value)
        assert full[name].is_valid(x) == fast[name].is_valid(x), (name, path, how, value)

    check()
