"""A real language model in the committee, offline: the ``gguf`` provider running SmolLM2-135M-Instruct
in-process (gpt4all's llama.cpp), through the reply contract, the menu check and the fallback.

Marked ``local_llm`` (excluded from the default run; ``.ci/run`` has its own step).  The session fixture
prepares the model once (``tests/local_model.py``, cached under ``~/.cache/tasai-test-peers/``) and skips
with the reason when the runtime or the model cannot be had."""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import local_model  # noqa: E402

pytestmark = pytest.mark.local_llm
ROOT = Path(__file__).resolve().parents[1]
#: the assistant turn starts the contract's object; the model writes the rest (gpt4all has no grammar)
PREFIX = '{"mode": "'


@pytest.fixture(scope="session")
def smollm2() -> str:
    pytest.importorskip("gpt4all", reason="the gguf provider needs gpt4all: pip install 'tasai[local]'")
    try:
        return str(local_model.prepare())
    except local_model.Unavailable as exc:
        pytest.skip(f"the SmolLM2 model could not be prepared: {exc}")


def members(path: str) -> list[dict]:
    """Three local members that differ in temperature (and so in their replies)."""
    return [{"provider": "gguf", "options": {"model": path, "temperature": t, "threads": 1, "max_tokens": 60,
                                             "reply_prefix": PREFIX, "timeout": 400}}
            for t in (0.0, 0.5, 1.0)]


def test_provider_generates_and_reports(smollm2):
    from tasai.api import default_registry
    p = default_registry().create("provider", "gguf", model=smollm2, max_tokens=24, reply_prefix=PREFIX,
                                  temperature=0.0)
    assert p.check() is None
    r = p.complete("Reply with the JSON object {\"mode\": \"physics\"}.", system="Answer in JSON.")
    assert r.text.startswith(PREFIX) and len(r.text) > len(PREFIX)
    assert r.provider == "gguf" and r.model == Path(smollm2).name and r.latency_s > 0
    assert r.usage["output_tokens"] >= 1 and p.stats["calls"] == 1
    # greedy decoding is reproducible
    assert p.complete("Reply with the JSON object {\"mode\": \"physics\"}.", system="Answer in JSON.").text == r.text
    p.close()


@pytest.mark.timeout(2400)
def test_ghost_optic_run_with_a_three_member_local_committee(smollm2, tmp_path):
    """The whole loop with three SmolLM2 members: every measurement is a seed, a planner point of the chosen
    mode or a logged menu row that a validated decision named; every invalid decider reply is a logged
    fallback with its reason; the run log holds every prompt and reply."""
    from tasai.config import CommitteeConfig, load_config
    from tasai.run.controller import run_experiment
    from tasai.data.runlog import read_records
    from tasai_plugins.auditors.llm_committee import extract_json_object
    cfg, _ = load_config(ROOT / "examples" / "ghost_optic.toml", overrides=["audit.auditor=llm_committee",
                                                                           "run.budget=19"])
    cfg = cfg.model_copy(update={"audit": cfg.audit.model_copy(update={
        "committee": CommitteeConfig.model_validate({"members": members(smollm2), "timeout": 400.0})})})
    t0 = time.monotonic()
    run_experiment(cfg, out=tmp_path / "run")
    wall = time.monotonic() - t0
    recs = read_records(tmp_path / "run")
    audits = {r["data"]["batch"]: r["data"] for r in recs if r["kind"] == "audit"}
    meas = [r["data"] for r in recs if r["kind"] == "measurement"]
    calls = [r["data"]["data"] for r in recs if r["kind"] == "event" and r["data"]["type"] == "llm_call"]
    assert len(meas) == 19 and len(audits) == 3
    grid = np.linspace(0.0, 20.0, 401)
    for m in meas:
        pv = m["provenance"]
        if pv["phase"] == "seed":
            assert [m["h"], m["E"]] in [list(x) for x in cfg.seeds]
            continue
        a = audits[pv["batch"]]
        if pv["phase"] == "audit":
            rows = {it["id"]: it for it in a["menu"]["items"]}
            assert pv["menu_id"] in a["decision"]["inject_ids"] and pv["menu_id"] in rows
            it = rows[pv["menu_id"]]
            assert (m["h"], m["k"], m["l"], m["E"]) == (it["h"], it["k"], it["l"], it["E"])
        else:
            assert pv["phase"] == a["decision"]["mode"] and np.min(np.abs(grid - m["E"])) < 1e-9
    deciders = {c["batch"]: c for c in calls if c["role"] == "decider"}
    assert sorted(deciders) == sorted(audits)
    for b, a in audits.items():
        d, c = a["decision"], deciders[b]
        assert d["mode"] in ("physics", "loggp_active") and len(d["inject_ids"]) <= cfg.audit.max_inject
        assert d["fallback"] == (not c["valid"])          # a decision is the model's only if its reply passed
        if d["fallback"]:
            assert d["fallback_reason"] and c["problem"] and c["problem"].split(":")[0] in d["fallback_reason"]
        else:
            assert d["provider"] == "gguf" and d["model"] == Path(smollm2).name
            obj = extract_json_object(c["reply"], 20000)        # the decision is what the model wrote
            assert (obj["mode"], obj["inject_ids"]) == (d["mode"], d["inject_ids"])
    # every prompt and reply is in the log: 2 proposers + 1 decider per batch, all answered by the model
    assert len(calls) == 3 * len(audits)
    assert all(c["prompt"] and "CANDIDATE MENU" in c["prompt"] for c in calls)
    assert all(c["valid"] or c["problem"] for c in calls)
    answered = [c for c in calls if c["reply"] is not None]
    assert all(c["reply"].startswith(PREFIX) and c["usage"]["output_tokens"] >= 1 for c in answered)
    valid = sum(c["valid"] for c in calls)
    fb = sum(a["decision"]["fallback"] for a in audits.values())
    print(f"\nlocal committee (3 x SmolLM2-135M, T=0/0.5/1): {len(audits)} decisions, {valid}/{len(calls)} valid "
          f"replies, {fb}/{len(audits)} fallbacks, {wall / len(audits):.1f} s wall per decision")
    for c in calls:
        print(f"  b{c['batch']} {c['role']:8s} T-member {c['member']} {c['latency_s']:.1f} s valid={c['valid']} "
              f"problem={c['problem']!r} reply={(c['reply'] or '')[:160]!r}")


@pytest.mark.timeout(3600)
def test_ghost_optic_bench_llm_row_with_the_local_committee(smollm2):
    """The bench's llm row runs on the local committee and reports valid-reply share, fallback batches and
    seconds per decision (budget 14: two audited batches at most, to keep the CI step bounded)."""
    from tasai.bench import ghost_optic
    out = ghost_optic.run(ghost_optic.Protocol(policies=["max_disagreement", "llm"], llm_members=members(smollm2),
                                               budget=14, overrides=["audit.committee.timeout=400"]),
                          [0], lambda s: None)
    assert "llm" not in out.skipped
    (row,) = [r for r in out.runs if r["policy"] == "llm"]
    assert row["llm_members"] == f"gguf:{Path(smollm2).name}"
    assert 1 <= row["llm_batches"] <= 2 and row["llm_calls"] == 3 * row["llm_batches"]
    assert 0.0 <= row["llm_valid_fraction"] <= 1.0 and 0 <= row["llm_fallback_batches"] <= row["llm_batches"]
    assert row["llm_s_per_decision"] > 0
    assert any(n.startswith("llm: providers/models gguf:") and "s per decision" in n for n in out.notes)
