"""``tasai report``: the markdown report of a run folder, its audit section and warnings."""

import numpy as np
import pytest

from tasai.bench.ghost_optic import load_example
from tasai.cli import main
from tasai.commands.report import audit_lines
from tasai.config import load_config
from tasai.run.controller import run_experiment
from tasai.data.runlog import read_records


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
    assert "## Audit" not in text and "## Warnings" in text
    assert "- The refinement policy 'info_rate' sees zero information at every candidate" in text
    assert "{'" not in text and "no_information" not in text                 # sentences, not raw dicts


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


def test_warning_sentences():
    from tasai.commands.report import _group_warnings, warning_sentence
    rep = {"event": "nested_repair", "model": "M3", "from": "M1", "chi2_before": 784.69, "chi2_after": 784.68}
    assert warning_sentence(rep) == ("The fit of M3 came out worse than that of M1, which is nested in it, and was "
                                     "restarted from M1's optimum (chi2 785 -> 785).")
    frz = {"event": "freeze", "models": ["M1", "M2"], "values": {"background": 0.4667}}
    assert warning_sentence(frz) == "At the handoff background = 0.467 counts/s was fixed for models M1, M2."
    assert warning_sentence({"event": "auditor_unavailable", "detail": "auditor x: no key"}) == "Auditor x: no key."
    assert warning_sentence({"event": "odd_thing", "n": 3}) == "Odd thing: n 3."
    grouped = _group_warnings([rep, dict(rep, chi2_before=1.0), frz])
    assert grouped[0].endswith("restarted from M1's optimum. (2 times)") and len(grouped) == 2


def test_phase_bands_never_overlap_and_audit_is_marked_not_banded():
    from tasai.commands.report import _bands
    summary = {"phases": [{"phase": "grid", "start": 0, "end": 25}, {"phase": "physics", "start": 25, "end": 40},
                          {"phase": "audit", "start": 30, "end": 35}, {"phase": "physics", "start": 35, "end": 50},
                          {"phase": "mapping", "start": 48, "end": None}]}
    bands = _bands(summary, ["grid"] * 60)
    assert bands == [("grid", 0, 25), ("physics", 25, 50), ("mapping", 50, 60)]
    assert all(a[2] <= b[1] for a, b in zip(bands, bands[1:]))
    assert _bands(None, ["seed", "seed", "grid", "audit", "grid"]) == [("seed", 0, 2), ("grid", 2, 5)]


def test_pilot_report_figures(tmp_path):
    """A short pilot: the four figures, the fitted dispersion and residuals from the run's own models, and the
    parameters per batch boundary (logged in batch_planned with exact log-odds)."""
    import json

    from PIL import Image

    from tasai.commands.report import _Run
    cfg, raw = load_config(None, ["run.budget=10", "discovery.grid_points=5", "window.n_h=31", "window.n_e=30",
                                  "inference.mcmc=false"])
    res = run_experiment(cfg, out=tmp_path / "p", raw=raw)
    assert main(["report", str(tmp_path / "p")]) == 0
    for f in ("map.png", "residuals.png", "posterior.png", "params.png"):
        w, h = Image.open(tmp_path / "p" / f).size
        assert w >= 800 and h >= 400, f
    text = (tmp_path / "p" / "report.md").read_text()
    assert "![Parameters of M4 against the number of measurements](params.png)" in text and " meV" in text
    ev = [r["data"]["data"] for r in read_records(tmp_path / "p") if r["kind"] == "event"
          and r["data"]["type"] == "batch_planned"]
    assert len(ev) == 2 and all(set(e["fits"]) == {"M1", "M2", "M3", "M4"} for e in ev)
    last = ev[-1]
    # the logged fit is the controller's fit at that boundary (the summary may differ: the handoff refits the
    # models with the background frozen after the last discovery batch)
    assert last["fits"]["M4"]["params"]["J1"][0] == pytest.approx(res.history[-1]["fits"]["M4"]["params"]["J1"][0],
                                                                  rel=1e-12)
    # exact log-odds even where the posterior rounds to 0 or 1
    p = last["posterior"]["M4"]
    if 1e-12 < p < 1 - 1e-12:
        assert last["log10_odds"]["M4"] == pytest.approx(np.log10(p / (1 - p)), rel=1e-6)
    json.dumps(last)    # finite numbers or null only
    rn = _Run(raw, [r["data"] for r in read_records(tmp_path / "p") if r["kind"] == "measurement"], res.summary)
    fit = rn.fitted(rn.hkl, rn.E)
    z = (rn.I - fit) / rn.sig
    assert np.isfinite(z).all() and np.median(np.abs(z)) < 3          # the leader describes its own data
    H, Ed = rn.dispersion()
    assert np.isfinite(Ed).any() and Ed.shape[0] == len(H)
    # a repeat is found as a group of indices at one (H, E)
    rn.H, rn.E = np.array([0.5, 0.5, 0.7]), np.array([3.0, 3.0, 4.0])
    assert [g.tolist() for g in rn.repeats()] == [[0, 1]]
