from __future__ import annotations

import json

import pytest

from tasai.errors import UsageError, ValidationError
from tasai.models import Measurement, MeasurementRequest, Provenance
from tasai.runlog import RunLog, read_records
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
