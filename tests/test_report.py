"""``tasai report``: the markdown report of a run folder, its audit section and warnings."""

import pytest

from tasai.bench.ghost_optic import load_example
from tasai.cli import main
from tasai.commands.report import audit_lines
from tasai.config import load_config
from tasai.controller import run_experiment
from tasai.runlog import read_records


def test_report_lists_every_audited_batch_and_the_warnings(tmp_path):
    pytest.importorskip("matplotlib")
    cfg, _ = load_config(data=load_example("trap", None))            # max_disagreement_all, batch 2
    run_experiment(cfg, out=tmp_path / "run")
    assert main(["report", str(tmp_path / "run"), "--no-map"]) == 0
    text = (tmp_path / "run" / "report.md").read_text()
    audits = [r["data"] for r in read_records(tmp_path / "run") if r["kind"] == "audit"]
    assert len(audits) == 2 and "## Audit" in text and "max_disagreement_all; 2 audited batches" in text
    for a in audits:
        items = {it["id"]: it for it in a["menu"]["items"]}
        for i in a["decision"]["inject_ids"]:
            assert f"{i} ({items[i]['h']:.3g}, {items[i]['E']:.3g} meV" in text
    assert "## Warnings" not in text
    cfg, _ = load_config(data=load_example("trap", None), overrides=["audit.auditor=none"])
    run_experiment(cfg, out=tmp_path / "none")
    assert main(["report", str(tmp_path / "none"), "--no-map"]) == 0
    text = (tmp_path / "none" / "report.md").read_text()
    assert "## Audit" not in text and "## Warnings" in text and "no_information" in text


def test_audit_lines_fallbacks_and_llm_calls():
    menu = {"leader": "A", "competitors": ["B"], "items": [
        {"id": "D00", "h": 0.5, "k": 0.5, "l": 0.0, "E": 3.0, "G": {"B": 4.0}}]}
    recs = [
        {"kind": "audit", "data": {"batch": 1, "menu": menu, "decision": {
            "auditor": "llm_committee", "mode": "physics", "inject_ids": ["D00"], "fallback": False,
            "reason": "D00 | splits A from B", "provider": "anthropic", "model": "m1"}}},
        {"kind": "audit", "data": {"batch": 2, "menu": menu, "decision": {
            "auditor": "llm_committee", "mode": "physics", "inject_ids": [], "fallback": True,
            "fallback_reason": "decider gemini: timeout", "provider": None, "model": None}}},
        *[{"kind": "event", "data": {"type": "llm_call", "data": {
            "provider": p, "model": m, "latency_s": t, "valid": v, "problem": pr}}}
          for p, m, t, v, pr in [("anthropic", "m1", 1.0, True, None), ("anthropic", "m1", 3.0, True, None),
                                 ("gemini", "g", 2.0, False, "timeout: 2 s")]],
    ]
    out = "\n".join(audit_lines(recs))
    assert "2 audited batches, 1 menu probes injected, 1 fallbacks" in out
    assert "D00 (0.5, 3 meV, G 4)" in out and "(anthropic/m1)" in out
    assert "D00 / splits A from B" in out                               # a table cell never breaks the row
    assert "**fallback**: decider gemini: timeout" in out
    assert "| anthropic | m1 | 2 | 2 | 2 | - |" in out and "| gemini | g | 1 | 0 | 2 | timeout |" in out
    assert audit_lines([]) == []
