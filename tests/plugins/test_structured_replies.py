"""Schema-constrained committee replies (issue 32), on the wire: the ``openai_compatible`` provider sends the
committee's JSON Schema (menu ids as an ``enum``) as ``response_format`` (or llama.cpp's / vLLM's own field)
to a loopback server speaking the OpenAI API; the ``gguf`` provider's ``llama-server`` runtime starts a
server process on loopback and sends the schema in its ``json_schema`` field (a stand-in executable here;
the real llama-server runs under the ``local_llm`` marker in tests/test_local_llm.py).  Also: the decider's
record says what the deterministic rule would have chosen and whether the committee chose the same."""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

from tasai.config import CommitteeConfig
from tasai.planning.audit import deterministic_choice
from tasai.plugins import Registry, get_plugin_manager
from tasai.planning.providers import ProviderError
from tasai_plugins.auditors.llm_committee import (decoding_schema, find_coordinates, make_llm_committee, parse_reply,
                                                  reply_schema)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from llm_servers import LLMServer, Reply, Status  # noqa: E402
from test_committee import ok, request  # noqa: E402

FAKE_SERVER = Path(__file__).resolve().parents[1] / "fake_llama" / "llama-server"


@pytest.fixture(scope="module")
def registry():
    return Registry(get_plugin_manager(load_entrypoints=False))


@pytest.fixture
def srv(monkeypatch, tmp_path):
    monkeypatch.delenv("OPENAI_COMPATIBLE_API_KEY", raising=False)
    monkeypatch.setenv("TASAI_KEYS_FILE", str(tmp_path / "absent.json"))
    s = LLMServer()
    yield s
    s.close()


def compat(registry, srv, **kw):
    return registry.create("provider", "openai_compatible", model="smol", base_url=srv.url + "/v1", max_retries=0,
                           timeout=5.0, **kw)


def test_committee_sends_its_schema_with_the_menu_as_an_enum(registry, srv):
    """Every member call carries response_format = json_schema holding the committee's contract for this request:
    the menu ids as the enum of inject_ids' items, the allowed modes, maxItems = max_inject, no extra keys."""
    members = [{"provider": "openai_compatible", "model": "smol", "options": {"base_url": srv.url + "/v1",
                                                                             "max_retries": 0}}] * 3
    log = []
    com = make_llm_committee(CommitteeConfig.model_validate({"members": members, "timeout": 5.0}), log=log.append,
                             registry=Registry(get_plugin_manager(load_entrypoints=False)))
    req = request(batch=3)
    srv.enqueue(Reply(ok(ids=["D01"])), Reply(ok(ids=["D01"])), Reply(ok("loggp_active", ["D03"])))
    d = com.decide(req)
    assert (d.mode, d.inject_ids, d.fallback) == ("loggp_active", ["D03"], False)
    assert len(srv.requests) == 3
    want = {k: v for k, v in decoding_schema(req).items() if k != "$schema"}
    ids = [it.id for it in req.menu.items]
    for r in srv.requests:
        rf = r.body["response_format"]
        assert rf["type"] == "json_schema" and rf["json_schema"]["name"] == "tasai_reply"
        sch = rf["json_schema"]["schema"]
        assert sch == want and "$schema" not in sch
        # the menu as an enum: every list of at most max_inject distinct menu ids, nothing else
        lists = sch["properties"]["inject_ids"]["enum"]
        assert [] in lists and ["D03", "D01"] in lists and ["D01", "D01"] not in lists
        assert all(len(x) <= 2 and len(set(x)) == len(x) and set(x) <= set(ids) for x in lists)
        assert len(lists) == 1 + len(ids) + len(ids) * (len(ids) - 1)
        assert sch["properties"]["mode"]["enum"] == ["loggp_active", "physics"]
        assert sch["required"] == ["mode", "inject_ids", "reason"] and sch["additionalProperties"] is False
    assert all(c["usage"]["constrained"] == "response_format" for c in log)
    # the decider's record: the rule's choice for the same request, and whether the committee chose the same
    rule = deterministic_choice(req, rule="max_disagreement")
    dec = [c for c in log if c["role"] == "decider"][0]
    assert dec["rule_choice"] == {"mode": rule.mode, "inject_ids": list(rule.inject_ids)}
    assert dec["agrees_with_rule"] == (rule.mode == "loggp_active" and set(rule.inject_ids) == {"D03"})


@pytest.mark.parametrize("how,field", [("json_schema", "json_schema"), ("guided_json", "guided_json")])
def test_server_specific_fields(registry, srv, how, field):
    req = request()
    srv.enqueue(Reply(ok()))
    r = compat(registry, srv, structured=how).complete("hi", schema=reply_schema(req))
    body = srv.requests[0].body
    assert "response_format" not in body and body[field]["properties"]["inject_ids"]["items"]["enum"][0] == "D00"
    assert r.usage["constrained"] == how


def test_off_and_no_schema_send_nothing(registry, srv):
    srv.enqueue(Reply(ok()), Reply(ok()))
    compat(registry, srv, structured="off").complete("hi", schema=reply_schema(request()))
    compat(registry, srv).complete("hi")                               # a caller without a schema
    assert all("response_format" not in r.body and "json_schema" not in r.body for r in srv.requests)


def test_auto_drops_a_refused_schema_once_and_says_so(registry, srv):
    """A server that answers the schema field with HTTP 400 is asked again without it; later calls go
    unconstrained, and every reply's usage says so."""
    p = compat(registry, srv)
    sch = reply_schema(request())
    srv.enqueue(Status(400, "response_format is not supported"), Reply(ok()), Reply(ok()))
    r1 = p.complete("hi", schema=sch)
    r2 = p.complete("again", schema=sch)
    assert r1.text == ok() and r1.usage["constrained"] is False and "HTTP 400" in r1.usage["constraint_refused"]
    assert r2.usage["constrained"] is False
    assert ["response_format" in r.body for r in srv.requests] == [True, False, False]


def test_auto_keeps_the_schema_when_the_retry_fails_too(registry, srv):
    """A 400 that is not about the schema (the retry without it fails too) is the call's error, and the next
    call still sends the schema."""
    p = compat(registry, srv)
    sch = reply_schema(request())
    srv.enqueue(Status(400, "prompt too long"), Status(400, "prompt too long"), Reply(ok()))
    with pytest.raises(ProviderError) as e:
        p.complete("hi", schema=sch)
    assert e.value.status == 400
    assert p.complete("hi", schema=sch).usage["constrained"] == "response_format"
    assert ["response_format" in r.body for r in srv.requests] == [True, False, True]


def test_strict_response_format_does_not_retry(registry, srv):
    srv.enqueue(Status(400, "response_format is not supported"), Reply(ok()))
    with pytest.raises(ProviderError):
        compat(registry, srv, structured="response_format").complete("hi", schema=reply_schema(request()))
    assert len(srv.requests) == 1


def test_bad_structured_option(registry, srv):
    from tasai.errors import ConfigError
    with pytest.raises(ConfigError):
        compat(registry, srv, structured="grammar")


# ------------------------------------------------------------------------ gguf, runtime llama-server


def gguf(registry, tmp_path, **kw):
    model = tmp_path / "m.gguf"
    model.write_bytes(b"GGUF")
    return registry.create("provider", "gguf", model=str(model), runtime="llama-server", server=str(FAKE_SERVER),
                           threads=1, timeout=10.0, server_start_timeout=30.0, **kw)


def test_llama_server_runtime_starts_on_loopback_and_sends_the_schema(registry, tmp_path, monkeypatch):
    rec = tmp_path / "rec.jsonl"
    monkeypatch.setenv("FAKE_LLAMA_RECORD", str(rec))
    p = gguf(registry, tmp_path, temperature=0.5, max_tokens=40)
    assert p.accepts_schema and p.check() is None
    req = request()
    r = p.complete("the packet", system="the rules", schema=reply_schema(req))
    assert json.loads(r.text) == {"mode": "loggp_active", "inject_ids": ["D00"], "reason": "first menu id"}
    assert r.usage["constrained"] == "json_schema" and r.usage["json_complete"] and p.load_s > 0
    (line,) = [json.loads(x) for x in rec.read_text().splitlines()]
    argv, body = line["argv"], line["body"]
    assert argv[argv.index("--host") + 1] == "127.0.0.1" and "--no-webui" in argv
    assert body["json_schema"]["properties"]["inject_ids"]["items"]["enum"] == [it.id for it in req.menu.items]
    assert "$schema" not in body["json_schema"] and body["n_predict"] == 40 and body["temperature"] == 0.5
    # the same chat template as the gpt4all runtime; no reply prefix under a grammar
    assert body["prompt"] == ("<|im_start|>system\nthe rules<|im_end|>\n<|im_start|>user\nthe packet<|im_end|>\n"
                              "<|im_start|>assistant\n")
    proc = p._proc
    p.close()
    assert proc.poll() is not None and p._proc is None                  # stopped with its process group


def test_llama_server_runtime_unconstrained_keeps_the_prefix(registry, tmp_path, monkeypatch):
    rec = tmp_path / "rec.jsonl"
    monkeypatch.setenv("FAKE_LLAMA_RECORD", str(rec))
    p = gguf(registry, tmp_path, constrain=False, reply_prefix='{"mode": "')
    assert not p.accepts_schema
    try:
        r = p.complete("the packet", schema=reply_schema(request()))   # Provider.complete drops the schema
    finally:
        p.close()
    body = json.loads(rec.read_text().splitlines()[0])["body"]
    assert "json_schema" not in body and body["stop"] == ["}"] and body["prompt"].endswith('<|im_start|>assistant\n{"mode": "')
    assert r.text.startswith('{"mode": "physics"') and r.usage["constrained"] is False


def test_llama_server_runtime_says_what_is_missing(registry, tmp_path, monkeypatch):
    monkeypatch.delenv("TASAI_LLAMA_SERVER", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    model = tmp_path / "m.gguf"
    model.write_bytes(b"GGUF")
    p = registry.create("provider", "gguf", model=str(model), runtime="llama-server")
    assert "no llama-server found" in p.check() and "TASAI_LLAMA_SERVER" in p.check()
    p = registry.create("provider", "gguf", model=str(model), runtime="llama-server", server=str(tmp_path / "nope"))
    assert "is not an executable file" in p.check()
    p = registry.create("provider", "gguf", model=str(tmp_path / "absent.gguf"), runtime="llama-server",
                        server=str(FAKE_SERVER))
    assert "model file not found" in p.check()


def test_llama_server_that_cannot_load_is_unavailable(registry, tmp_path):
    p = gguf(registry, tmp_path)
    p.path = str(tmp_path / "vanished.gguf")                             # the fake exits when -m is absent
    with pytest.raises(ProviderError) as e:
        p._start_server()
    assert e.value.kind == "unavailable"


def test_llm_stats_report_rule_agreement_and_constrained_calls():
    from tasai.bench.ghost_optic import llm_notes, llm_stats
    ev = []
    for b, (fb, agree) in enumerate([(False, True), (False, False), (True, None), (False, True)]):
        for role in ("proposer", "proposer", "decider"):
            d = {"batch": b, "role": role, "provider": "gguf", "model": "m", "valid": not fb or role != "decider",
                 "latency_s": 1.0, "usage": {"constrained": "json_schema"}}
            if role == "decider":
                d.update(fallback=fb, agrees_with_rule=agree, rule_choice={"mode": "physics", "inject_ids": []})
            ev.append({"type": "llm_call", "data": d})
        ev.append({"type": "audit", "data": {"batch": b, "fallback": fb}})
    s = llm_stats(ev)
    assert s["llm_rule_agreement"] == pytest.approx(2 / 3) and s["llm_constrained_calls"] == 12
    (note,) = llm_notes([{**s, "policy": "llm"}])
    assert "of the 3 batches the committee decided itself, 67% chose what the deterministic rule chooses" in note
    assert "12 of 12 calls schema-constrained" in note


def test_decoding_schema_is_a_strict_subset_of_the_contract():
    """Everything the grammar admits passes the contract: the id lists are on the menu, unique and short enough,
    and a reason drawn from the allowed characters cannot spell a coordinate or an override."""
    import re
    req = request()
    d = decoding_schema(req)
    pat = re.compile(d["properties"]["reason"]["pattern"])
    for ids in d["properties"]["inject_ids"]["enum"]:
        parse_reply(json.dumps({"mode": "physics", "inject_ids": ids, "reason": "D01 tests M_B"}), req)
    for bad in ("H=0.3", "E: 2", "(0.3, 2)", "[1.0, 0.5]", "E -> 2", "E ~ 2", 'say "hi"', "a\nb", "x" * 121):
        assert not pat.match(bad), bad
    ok_reason = "D01 and D03 separate M_A from M_B, 2 probes at 11 meV; the leader's gap is 0.3 wide."
    assert pat.match(ok_reason) and find_coordinates(ok_reason) is None
    # a long menu falls back to the contract's array form (no combinatorial enum)
    from test_committee import menu
    big = request(menu=menu(n=40))
    assert "items" in decoding_schema(big)["properties"]["inject_ids"]


@pytest.mark.parametrize("n_menu", [4, 40])
def test_the_longest_admitted_object_fits_the_constrained_token_budget(n_menu):
    """A member with max_tokens = DECODING_MIN_MAX_TOKENS is never cut off mid-object: the longest object the
    grammar admits (longest mode, longest id list, the longest reason, and llama.cpp's JSON-grammar whitespace -
    up to a newline pair and 20 blanks - after every structural character) has fewer characters than that
    budget, and a token is at least one character."""
    from test_committee import menu
    from tasai_plugins.auditors.llm_committee import DECODING_MAX_REASON, DECODING_MIN_MAX_TOKENS
    req = request(menu=menu(n=n_menu))
    d = decoding_schema(req)["properties"]
    ids = d["inject_ids"]
    if "enum" in ids:
        longest_ids = max(ids["enum"], key=lambda v: len(json.dumps(v)))
    else:
        longest_ids = sorted(ids["items"]["enum"], key=len)[-ids["maxItems"]:]
    obj = {"mode": max(d["mode"]["enum"], key=len), "inject_ids": longest_ids, "reason": "x" * DECODING_MAX_REASON}
    text = json.dumps(obj, separators=(",", ":"))
    structural = sum(text.count(c) for c in "{}[],:")
    worst = len(text) + 22 * (structural + 1)
    assert re.fullmatch(d["reason"]["pattern"], "x" * DECODING_MAX_REASON)
    assert not re.fullmatch(d["reason"]["pattern"], "x" * (DECODING_MAX_REASON + 1))
    assert worst < DECODING_MIN_MAX_TOKENS, (worst, text)


def test_a_constrained_member_with_too_small_a_budget_is_warned_about(srv):
    from tasai_plugins.auditors.llm_committee import DECODING_MIN_MAX_TOKENS
    member = {"provider": "openai_compatible", "model": "smol",
              "options": {"base_url": srv.url + "/v1", "max_retries": 0, "max_tokens": 200}}
    reg = Registry(get_plugin_manager(load_entrypoints=False))
    with pytest.warns(UserWarning, match=r"max_tokens = 200 may cut a constrained reply off .* up to "
                                         rf"{DECODING_MIN_MAX_TOKENS}"):
        make_llm_committee(CommitteeConfig.model_validate({"members": [member] * 3}), registry=reg)
    roomy = {**member, "options": {**member["options"], "max_tokens": DECODING_MIN_MAX_TOKENS}}
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        make_llm_committee(CommitteeConfig.model_validate({"members": [roomy] * 3}), registry=reg)
