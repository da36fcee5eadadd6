"""The benchmarks' LLM rows run for real when a committee is configured: three SDK providers (Anthropic,
OpenAI, Gemini) against loopback servers speaking their wire formats, through the real loop, and the rows
state which providers and models answered, how many replies passed the contract and how often the
deterministic rule stood in."""
from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from llm_servers import LLMServer, Reply  # noqa: E402

MEMBERS = [("anthropic", "claude-test"), ("openai", "gpt-test"), ("gemini", "gemini-test")]


def first_menu_id(api, body) -> Reply:
    """A well-behaved model: physics mode, the first menu row it was shown (rows read 'Dxx | family | ...')."""
    text = json.dumps(body)
    ids = re.findall(r"(D\d{2}) \| ", text)   # (the JSON-escaped newline before a row is no word boundary)
    pick = ids[:1]
    return Reply(json.dumps({"mode": "physics", "inject_ids": pick,
                             "reason": f"{pick[0] if pick else 'no row'} has the largest falsification value"}))


@pytest.fixture
def committee(monkeypatch, tmp_path):
    for k, v in {"ANTHROPIC_API_KEY": "sk-ant-test", "OPENAI_API_KEY": "sk-oai-test", "GEMINI_API_KEY": "g-test"}.items():
        monkeypatch.setenv(k, v)
    monkeypatch.delenv("GOOGLE_API_KEY", raising=False)
    monkeypatch.setenv("TASAI_KEYS_FILE", str(tmp_path / "absent.json"))
    servers = [LLMServer(first_menu_id) for _ in MEMBERS]
    members = [{"provider": name, "model": model,
                "options": {"base_url": s.url + ("/v1" if name == "openai" else ""), "max_retries": 0}}
               for (name, model), s in zip(MEMBERS, servers)]
    yield members, servers
    for s in servers:
        s.close()


def _check_llm_rows(rows, servers, notes):
    assert rows and all(r["policy"] == "llm" for r in rows)
    for r in rows:
        assert r["llm_members"] == "anthropic:claude-test, gemini:gemini-test, openai:gpt-test"
        assert r["llm_batches"] > 0 and r["llm_calls"] == 3 * r["llm_batches"]   # two proposers + a decider
        assert r["llm_valid_fraction"] == 1.0 and r["llm_fallback_batches"] == 0
    assert all(s.requests for s in servers)                                      # every SDK really called out
    assert any(n.startswith("llm: providers/models anthropic:claude-test") and "0 of" in n for n in notes)


@pytest.mark.timeout(300)
def test_ghost_optic_llm_row_runs_with_a_configured_committee(committee):
    from tasai.bench import ghost_optic
    members, servers = committee
    # the paper's fixed-rival protocol, where the first menu row is the true optic line (decisive at 9)
    out = ghost_optic.run(ghost_optic.Protocol(policies=["llm"], llm_members=members, rival="fixed"), [0],
                          lambda s: None)
    assert "llm" not in out.skipped
    _check_llm_rows(out.runs, servers, out.notes)
    r = out.runs[0]
    # the committee's pick, the first menu row (the top falsification value), was measured first; once M_A is
    # refuted the menu is empty (no live competitor) and the model nominates nothing
    inj = [h["injected"] for h in out.extra["traces"]["llm"]["0"] if h["mode"] != "seed"]
    assert inj[0] == ["D00"] and all(i in ([], ["D00"]) for i in inj)
    assert r["time_to_decisive"] == 9 and r["wrong_leader_dwell"] == 0
    # the headline row's committee saw the shipped (generic) hint, not the benchmark designer's
    sent = "\n".join(json.dumps(q.body) for s in servers for q in s.requests)
    assert "A spin-wave experiment along a one-dimensional cut" in sent
    assert "well sampled" not in sent and "weak additional mode" not in sent


@pytest.mark.timeout(300)
def test_designer_hint_is_a_labelled_variant(committee):
    from tasai.bench import ghost_optic
    members, servers = committee
    out = ghost_optic.run(ghost_optic.Protocol(policies=["llm"], llm_members=members, llm_hint="designer", budget=9),
                          [0], lambda s: None)
    assert [r["policy"] for r in out.runs] == ["llm_designer_hint"]
    sent = "\n".join(json.dumps(q.body) for s in servers for q in s.requests)
    assert "well sampled" in sent


@pytest.mark.timeout(300)
def test_pilot_llm_variant_runs_with_a_configured_committee(committee):
    from tasai.bench import pilot
    members, servers = committee
    out = pilot.run(pilot.Protocol(variants=["llm"], llm_members=members, budget=50), [0], lambda s: None)
    assert "llm" not in out.skipped
    _check_llm_rows(out.runs, servers, out.notes)
    assert out.runs[0]["n_measurements"] == 50     # the discovery phase takes up to 40, then audited batches
    assert "CANDIDATE MENU" in json.dumps(servers[1].requests[0].body)


def test_llm_rows_are_skipped_without_members():
    from tasai.bench import pilot
    out = pilot.run(pilot.Protocol(variants=["llm"]), [0], lambda s: None)
    assert out.runs == [] and out.skipped["llm"].startswith("skipped: no provider configured")


def test_llm_row_with_an_uncallable_member_is_skipped_with_the_reason(monkeypatch, tmp_path):
    """A member without its API key, or a CLI that is not installed, skips the row and says what to set -
    instead of running every batch on the deterministic fallback under the name 'llm'."""
    from tasai.bench import ghost_optic, pilot
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    monkeypatch.setenv("ANTHROPIC_API_KEY", "sk-ant-test")
    monkeypatch.setenv("TASAI_KEYS_FILE", str(tmp_path / "absent.json"))
    members = [{"provider": "anthropic", "model": "m"}, {"provider": "openai", "model": "m"},
               {"provider": "claude_cli", "options": {"executable": "no-such-claude-binary"}}]
    out = ghost_optic.run(ghost_optic.Protocol(policies=["llm"], llm_members=members), [0], lambda s: None)
    why = out.skipped["llm"]
    assert out.runs == [] and why.startswith("skipped: ")
    assert "member 1 (openai)" in why and "OPENAI_API_KEY" in why and "member 0" not in why
    assert "member 2 (claude_cli)" in why and "no-such-claude-binary" in why
    out = pilot.run(pilot.Protocol(variants=["llm"], llm_members=members[1:2]), [0], lambda s: None)
    assert out.runs == [] and "OPENAI_API_KEY" in out.skipped["llm"]


def test_llm_members_are_validated_like_a_config():
    from tasai.bench import ghost_optic
    from tasai.errors import ConfigError
    with pytest.raises(ConfigError, match=r"audit.committee.members\[0\].modle"):
        ghost_optic.run(ghost_optic.Protocol(policies=["llm"], llm_members=[{"provider": "openai", "modle": "x"}]),
                        [0], lambda s: None)
