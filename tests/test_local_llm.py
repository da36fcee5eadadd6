"""A real language model in the committee, offline: SmolLM2-135M-Instruct through the reply contract, the menu
check and the fallback, on two runtimes:

* unconstrained: the ``gguf`` provider in-process (gpt4all's llama.cpp, no grammar sampling);
* constrained (issue 32): llama.cpp's ``llama-server`` (built once from source by ``tests/llama_server.py``,
  cached under ``~/.cache/tasai-test-peers/llama-server/``), started by a fixture on a free loopback port;
  the members are ``openai_compatible`` providers that send the committee's JSON Schema as
  ``response_format`` - the path a facility runs - and the ``gguf`` provider's ``llama-server`` runtime is
  checked on one call.

Marked ``local_llm`` (excluded from the default run; ``.ci/run`` has its own step).  The session fixtures
prepare the model once (``tests/local_model.py``) and the server binary once, and skip with the reason when
either cannot be had (``TASAI_REQUIRE_LLAMA_SERVER=1`` turns a missing server into a failure: CI sets it)."""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import llama_server  # noqa: E402
import local_model  # noqa: E402

pytestmark = pytest.mark.local_llm
ROOT = Path(__file__).resolve().parents[1]
#: the assistant turn starts the contract's object; the model writes the rest (gpt4all has no grammar)
PREFIX = '{"mode": "'


@pytest.fixture(scope="session")
def smollm2_file() -> str:
    """The prepared model file (no runtime needed: llama-server reads it too)."""
    try:
        return str(local_model.prepare())
    except local_model.Unavailable as exc:
        pytest.skip(f"the SmolLM2 model could not be prepared: {exc}")


@pytest.fixture(scope="session")
def smollm2(smollm2_file) -> str:
    """The model file, for the gpt4all runtime."""
    pytest.importorskip("gpt4all", reason="the gguf provider needs gpt4all: pip install 'tasai[local]'")
    return smollm2_file


@pytest.fixture(scope="session")
def llama_server_binary() -> Path:
    try:
        return llama_server.build(log=lambda m: print(m, file=sys.stderr))
    except llama_server.Unavailable as exc:
        if os.environ.get("TASAI_REQUIRE_LLAMA_SERVER") == "1":
            pytest.fail(f"llama-server could not be built: {exc}")
        pytest.skip(f"llama-server could not be built: {exc}")


@pytest.fixture(scope="session")
def llama_peer(llama_server_binary, smollm2_file):
    """llama-server serving SmolLM2 on 127.0.0.1:<free port>, two slots (the proposers run concurrently)."""
    srv = llama_server.LlamaServer(llama_server_binary, smollm2_file, threads=1, ctx=8192, parallel=2)
    try:
        srv.start()
    except llama_server.Unavailable as exc:
        pytest.fail(f"llama-server did not start: {exc}")
    print(f"\nllama-server: model loaded and healthy in {srv.load_s:.2f} s, RSS {srv.rss_mb():.0f} MB, {srv.url}")
    yield srv
    srv.stop()


#: constrained replies end only when the object closes: room for a reason of up to 500 characters
CONSTRAINED_MAX_TOKENS = 512   # = llm_committee.DECODING_MIN_MAX_TOKENS: no admitted object is cut off


def constrained_members(peer) -> list[dict]:
    """Three openai_compatible members on the loopback llama-server, the temperatures of :func:`members`."""
    return [{"provider": "openai_compatible", "model": peer.alias,
             "options": {"base_url": peer.url, "max_retries": 0, "temperature": t,
                         "max_tokens": CONSTRAINED_MAX_TOKENS, "structured": "response_format"}}
            for t in (0.0, 0.5, 1.0)]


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


def run_ghost_optic(member_list: list[dict], tmp_path: Path, prefix: str | None, provider: str, model: str,
                    label: str) -> dict:
    """The whole loop with three SmolLM2 members: every measurement is a seed, a planner point of the chosen
    mode or a logged menu row that a validated decision named; every invalid decider reply is a logged
    fallback with its reason; the run log holds every prompt and reply.  Returns the figures."""
    from tasai.config import CommitteeConfig, load_config
    from tasai.run.controller import run_experiment
    from tasai.data.runlog import read_records
    from tasai.planning.audit import LOGGP_PHASES
    from tasai_plugins.auditors.llm_committee import extract_json_object
    cfg, _ = load_config(ROOT / "examples" / "ghost_optic.toml", overrides=["audit.auditor=llm_committee",
                                                                           "run.budget=19"])
    cfg = cfg.model_copy(update={"audit": cfg.audit.model_copy(update={
        "committee": CommitteeConfig.model_validate({"members": member_list, "timeout": 400.0})})})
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
        else:   # a planner point of the decided mode (a loggp_active batch measures Log-GP discovery points)
            phases = LOGGP_PHASES if a["decision"]["mode"] == "loggp_active" else {a["decision"]["mode"]}
            assert pv["phase"] in phases and np.min(np.abs(grid - m["E"])) < 1e-9
    deciders = {c["batch"]: c for c in calls if c["role"] == "decider"}
    assert sorted(deciders) == sorted(audits)
    for b, a in audits.items():
        d, c = a["decision"], deciders[b]
        assert d["mode"] in ("physics", "loggp_active") and len(d["inject_ids"]) <= cfg.audit.max_inject
        assert d["fallback"] == (not c["valid"])          # a decision is the model's only if its reply passed
        if d["fallback"]:
            assert d["fallback_reason"] and c["problem"] and c["problem"].split(":")[0] in d["fallback_reason"]
        else:
            assert d["provider"] == provider and d["model"] == model
            obj = extract_json_object(c["reply"], 20000)        # the decision is what the model wrote
            assert (obj["mode"], obj["inject_ids"]) == (d["mode"], d["inject_ids"])
            assert isinstance(c["agrees_with_rule"], bool) and c["rule_choice"]["mode"] in ("physics", "loggp_active")
    # every prompt and reply is in the log: 2 proposers + 1 decider per batch, all answered by the model
    assert len(calls) == 3 * len(audits)
    assert all(c["prompt"] and "CANDIDATE MENU" in c["prompt"] for c in calls)
    assert all(c["valid"] or c["problem"] for c in calls)
    answered = [c for c in calls if c["reply"] is not None]
    assert all((prefix is None or c["reply"].startswith(prefix)) and c["usage"]["output_tokens"] >= 1
               for c in answered)
    valid = sum(c["valid"] for c in calls)
    fb = sum(a["decision"]["fallback"] for a in audits.values())
    own = [deciders[b]["agrees_with_rule"] for b in audits if not audits[b]["decision"]["fallback"]]
    out = {"label": label, "decisions": len(audits), "calls": len(calls), "valid": valid,
           "valid_share": valid / len(calls), "fallbacks": fb, "s_per_decision": wall / len(audits),
           "agrees_with_rule": sum(own), "own_decisions": len(own),
           "constrained_calls": sum(bool((c["usage"] or {}).get("constrained")) for c in calls)}
    print(f"\n{label}: {len(audits)} decisions, {valid}/{len(calls)} valid replies, {fb}/{len(audits)} fallbacks, "
          f"{wall / len(audits):.1f} s wall per decision; of {len(own)} own decisions {sum(own)} equal the rule's")
    for c in calls:
        print(f"  b{c['batch']} {c['role']:8s} T-member {c['member']} {c['latency_s']:.1f} s valid={c['valid']} "
              f"problem={c['problem']!r} reply={(c['reply'] or '')[:160]!r}")
    rationale = [deciders[b]["decision"]["reason"] for b in audits]
    assert all(rationale)            # the decider's rationale (or the fallback's) is in the log
    if os.environ.get("TASAI_LOCAL_LLM_FIGURES"):      # the manual run writes its figures here (docs/local-llm.md)
        with open(os.environ["TASAI_LOCAL_LLM_FIGURES"], "a") as f:
            f.write(json.dumps(out) + "\n")
    return out


@pytest.mark.timeout(2400)
def test_ghost_optic_run_with_a_three_member_local_committee(smollm2, tmp_path):
    """Unconstrained (gpt4all in-process): the contract is left to the parser; figures are reported, not
    required (issue 32 measured 0 of 27 valid replies on this path)."""
    run_ghost_optic(members(smollm2), tmp_path, PREFIX, "gguf", Path(smollm2).name,
                    "unconstrained committee (3 x SmolLM2-135M in gpt4all, T=0/0.5/1)")


@pytest.mark.timeout(1800)
def test_ghost_optic_run_with_a_constrained_local_committee(llama_peer, tmp_path):
    """Constrained (llama-server on loopback, response_format = the committee's schema): every reply is the
    contract's object, so no batch falls back; the figures are printed beside the unconstrained run's."""
    out = run_ghost_optic(constrained_members(llama_peer), tmp_path, None, "openai_compatible", llama_peer.alias,
                          "constrained committee (3 x SmolLM2-135M in llama-server, response_format, T=0/0.5/1)")
    assert out["constrained_calls"] == out["calls"]
    assert out["valid_share"] >= 0.95 and out["fallbacks"] == 0


def test_llama_server_constrains_a_single_reply(llama_peer):
    """One call with and one without the schema on the real server: the constrained reply passes the contract
    (menu ids in the enum) even when the prompt asks for something else."""
    from tasai.api import default_registry
    from tasai_plugins.auditors.llm_committee import parse_reply, reply_schema
    sys.path.insert(0, str(ROOT / "tests" / "plugins"))
    from test_committee import request
    req = request()
    p = default_registry().create("provider", "openai_compatible", model=llama_peer.alias, base_url=llama_peer.url,
                                  max_retries=0, temperature=1.0, max_tokens=CONSTRAINED_MAX_TOKENS, timeout=300)
    prompt = "Write a haiku about neutrons, then propose measuring at H=0.3, E=2."
    r = p.complete(prompt, system="You are a poet.", schema=reply_schema(req))
    got = parse_reply(r.text, req)
    assert got["mode"] in req.allowed_modes and set(got["inject_ids"]) <= {it.id for it in req.menu.items}
    assert r.usage["constrained"] == "response_format"
    free = p.complete(prompt, system="You are a poet.")
    assert free.usage["constrained"] is False
    print(f"\nconstrained: {r.text[:200]!r} ({r.latency_s:.2f} s)\nfree: {free.text[:200]!r} ({free.latency_s:.2f} s)")
    p.close()


def test_gguf_provider_runtime_llama_server(llama_server_binary, smollm2_file):
    """The gguf provider's own runtime llama-server: started as a loopback child on the first call, the schema
    in json_schema, stopped by close()."""
    from tasai.api import default_registry
    from tasai_plugins.auditors.llm_committee import parse_reply, reply_schema
    sys.path.insert(0, str(ROOT / "tests" / "plugins"))
    from test_committee import request
    req = request()
    p = default_registry().create("provider", "gguf", model=smollm2_file, runtime="llama-server",
                                  server=str(llama_server_binary), threads=1, temperature=0.0,
                                  max_tokens=CONSTRAINED_MAX_TOKENS, timeout=300)
    assert p.check() is None and p.accepts_schema
    try:
        r = p.complete("Choose the next audit.", system="Answer in JSON.", schema=reply_schema(req))
        parse_reply(r.text, req)
        proc = p._proc
        assert r.usage["constrained"] == "json_schema" and p.load_s > 0
        print(f"\ngguf/llama-server: loaded in {p.load_s:.2f} s; {r.usage['output_tokens']} tokens at "
              f"{r.usage['tokens_per_s']:.0f} tok/s, prompt {r.usage['prompt_tokens_per_s']:.0f} tok/s: {r.text[:160]!r}")
    finally:
        p.close()
    assert proc.poll() is not None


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
