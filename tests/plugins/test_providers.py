"""LLM providers against loopback servers (official SDKs, unpatched) and fake CLI executables."""
from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

import pytest

from tasai.errors import ConfigError
from tasai.plugins import Registry, get_plugin_manager
from tasai.planning.providers import ProviderError, ProviderReply, get_key
from tasai.specs import LLMProviderSpec

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from llm_servers import LLMServer, Raw, Reply, Sleep, Status  # noqa: E402

FAKE = Path(__file__).resolve().parents[1] / "fake_cli"
SECRET = "sk-SECRET-do-not-log-4242"
KEY_VARS = ("ANTHROPIC_API_KEY", "OPENAI_API_KEY", "GEMINI_API_KEY", "GOOGLE_API_KEY", "OPENAI_COMPATIBLE_API_KEY")


@pytest.fixture(scope="module")
def registry():
    return Registry(get_plugin_manager(load_entrypoints=False))


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    for v in KEY_VARS:
        monkeypatch.delenv(v, raising=False)
    monkeypatch.setenv("TASAI_KEYS_FILE", str(tmp_path / "no-such-keys.json"))
    return monkeypatch


@pytest.fixture
def srv():
    s = LLMServer()
    yield s
    s.close()


SDK = {  # provider name -> (extra options, env var, expected path)
    "anthropic": ({}, "ANTHROPIC_API_KEY", "/v1/messages"),
    "openai": ({}, "OPENAI_API_KEY", "/v1/chat/completions"),
    "openai_responses": ({"api": "responses"}, "OPENAI_API_KEY", "/v1/responses"),
    "gemini": ({}, "GEMINI_API_KEY", "/v1beta/models/m-test:generateContent"),
    "openai_compatible": ({}, None, "/v1/chat/completions"),
}


def make(registry, name, srv, **kw):
    extra, _, _ = SDK[name]
    real = "openai" if name == "openai_responses" else name
    base = srv.url + "/v1" if real in ("openai", "openai_compatible") else srv.url
    opts = {"model": "m-test", "base_url": base, "max_retries": 0, "timeout": 5.0, **extra, **kw}
    return registry.create("provider", real, **opts)


# ------------------------------------------------------------------------------------------ registration


def test_specs_declare_keys_and_options(registry):
    got = {e.name: e.spec for e in registry.entries("provider")}
    assert set(got) >= {"anthropic", "openai", "gemini", "openai_compatible", "claude_cli", "gemini_cli", "codex_cli"}
    assert got["anthropic"].key_env_var == "ANTHROPIC_API_KEY" and got["anthropic"].needs_key == "anthropic"
    assert got["openai"].key_env_var == "OPENAI_API_KEY" and got["gemini"].key_env_var == "GEMINI_API_KEY"
    assert got["openai_compatible"].needs_key is None            # key optional
    for n in ("claude_cli", "gemini_cli", "codex_cli"):
        assert got[n].needs_key is None and got[n].key_env_var is None
    for spec in got.values():
        assert isinstance(spec, LLMProviderSpec) and spec.options is not None
        assert {"model", "timeout"} <= set(spec.options.model_fields)


def test_bad_option_names_the_key(registry):
    with pytest.raises(ConfigError, match=r"timeout"):
        registry.create("provider", "anthropic", timeout=-1)
    with pytest.raises(ConfigError, match=r"unknown key"):
        registry.create("provider", "openai", temprature=0.2)
    with pytest.raises(ConfigError, match=r"base_url"):
        registry.create("provider", "openai_compatible", model="llama")


# ------------------------------------------------------------------------------------------ normal replies


@pytest.mark.parametrize("name", list(SDK))
def test_sdk_normal_reply(registry, srv, clean_env, name):
    _, var, path = SDK[name]
    if var:
        clean_env.setenv(var, SECRET)
    srv.enqueue(Reply('{"mode": "physics"}'))
    p = make(registry, name, srv)
    r = p.complete("the prompt packet", system="the system text", timeout=5.0)
    assert isinstance(r, ProviderReply)
    assert r.text == '{"mode": "physics"}' and r.model == "m-test" and r.latency_s > 0
    assert r.provider == ("openai" if name == "openai_responses" else name)
    assert r.usage.get("output_tokens", 0) >= 1 and r.usage.get("input_tokens", 0) >= 1
    (req,) = srv.requests
    assert req.path == path
    body = json.dumps(req.body)
    assert "the prompt packet" in body and "the system text" in body
    if name != "gemini":
        assert req.body["model"] == "m-test"
    if var:  # the key travels in a header, never in the body
        assert any(SECRET in v for v in req.headers.values()) and SECRET not in body
    assert SECRET not in repr(p)


def test_openai_compatible_needs_no_key(registry, srv, clean_env):
    srv.enqueue(Reply("ok"))
    p = make(registry, "openai_compatible", srv)
    assert p.complete("hi").text == "ok"


# ------------------------------------------------------------------------------------------ failures


FAILURES = [
    (Status(500, "boom"), "http", 500),
    (Status(429, "slow down"), "rate_limit", 429),
    (Status(401, "bad key"), "auth", 401),
    (Raw(b'{"id": "msg", "content": [ {not json'), "malformed", None),
    (Raw(b"<html>gateway</html>", content_type="text/html"), "malformed", None),
    (Sleep(3.0, Reply("too late")), "timeout", None),
]


@pytest.mark.parametrize("name", ["anthropic", "openai", "openai_responses", "gemini"])
@pytest.mark.parametrize("behaviour,kind,status", FAILURES, ids=lambda x: getattr(x, "__name__", None) or
                         (type(x).__name__ if not isinstance(x, (str, int)) else str(x)))
def test_sdk_failures_map_to_kinds(registry, srv, clean_env, name, behaviour, kind, status):
    _, var, _ = SDK[name]
    clean_env.setenv(var, SECRET)
    srv.enqueue(behaviour)
    p = make(registry, name, srv, timeout=0.4)
    t0 = time.monotonic()
    with pytest.raises(ProviderError) as ei:
        p.complete("hello", timeout=0.4)
    assert ei.value.kind == kind, str(ei.value)
    assert ei.value.status == status
    assert SECRET not in str(ei.value)
    assert len(srv.requests) == 1, "max_retries=0 must mean exactly one request"
    assert time.monotonic() - t0 < 2.5


NO_TEXT = {  # valid wire format, but no text to return
    "anthropic": {"id": "m", "type": "message", "role": "assistant", "model": "m-test", "content": [],
                  "stop_reason": "end_turn", "stop_sequence": None, "usage": {"input_tokens": 1, "output_tokens": 0}},
    "openai": {"id": "c", "object": "chat.completion", "created": 1, "model": "m-test", "choices": []},
    "gemini": {"candidates": [], "promptFeedback": {"blockReason": "SAFETY"}},
}


@pytest.mark.parametrize("name,kind", [("anthropic", "malformed"), ("openai", "malformed"), ("gemini", "refused")])
def test_reply_without_text(registry, srv, clean_env, name, kind):
    clean_env.setenv(SDK[name][1], SECRET)
    srv.enqueue(Raw(json.dumps(NO_TEXT[name]).encode()))
    with pytest.raises(ProviderError) as ei:
        make(registry, name, srv).complete("hello")
    assert ei.value.kind == kind


def test_connection_refused(registry, clean_env):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    clean_env.setenv("ANTHROPIC_API_KEY", SECRET)
    p = registry.create("provider", "anthropic", model="m", base_url=f"http://127.0.0.1:{port}", max_retries=0,
                        timeout=2.0)
    with pytest.raises(ProviderError) as ei:
        p.complete("hello")
    assert ei.value.kind == "connection"


# ------------------------------------------------------------------------------------------ keys


def test_missing_key_message_says_what_to_set(registry, srv, clean_env):
    p = make(registry, "anthropic", srv)
    with pytest.raises(ProviderError) as ei:
        p.complete("hello")
    assert ei.value.kind == "missing_key"
    assert ("No key found for provider 'anthropic' - set the ANTHROPIC_API_KEY environment variable or add it "
            "to the keys file") in str(ei.value)
    assert srv.requests == []  # nothing was sent


def test_check_reports_a_missing_key_without_calling_out(registry, srv, clean_env, monkeypatch):
    p = make(registry, "anthropic", srv)
    why = p.check()
    assert why and "missing_key" in why and "ANTHROPIC_API_KEY" in why
    monkeypatch.setenv("ANTHROPIC_API_KEY", "sk-ant-test")
    assert p.check() is None
    assert make(registry, "openai_compatible", srv).check() is None      # on-site endpoints need no key
    assert srv.requests == []


def test_key_lookup_order(tmp_path, clean_env):
    spec = LLMProviderSpec(name="anthropic", factory=lambda **k: None, summary="x", key_env_var="ANTHROPIC_API_KEY",
                           needs_key="anthropic")
    keys = tmp_path / "keys.json"
    keys.write_text(json.dumps({"anthropic": "from-file"}))
    clean_env.setenv("ANTHROPIC_API_KEY", "from-env")
    assert get_key(spec, "explicit", keys) == "explicit"
    assert get_key(spec, None, keys) == "from-file"
    assert get_key(spec, None, None) == "from-env"  # the default keys file is absent
    clean_env.setenv("TASAI_KEYS_FILE", str(keys))                                       # default file via env
    assert get_key(spec) == "from-file"
    clean_env.delenv("ANTHROPIC_API_KEY")
    keys.write_text("{}")
    with pytest.raises(ProviderError, match="ANTHROPIC_API_KEY"):
        get_key(spec)
    optional = LLMProviderSpec(name="local", factory=lambda **k: None, summary="x")
    assert get_key(optional) is None


def test_keys_file_errors_name_the_file_not_the_secret(tmp_path, clean_env):
    spec = LLMProviderSpec(name="openai", factory=lambda **k: None, summary="x", key_env_var="OPENAI_API_KEY",
                           needs_key="openai")
    bad = tmp_path / "keys.json"
    bad.write_text('{"openai": "' + SECRET + '",')
    with pytest.raises(ConfigError) as ei:
        get_key(spec, keys_file=bad)
    assert "keys_file" in str(ei.value) and "keys.json" in str(ei.value) and SECRET not in str(ei.value)
    with pytest.raises(ConfigError, match="not found"):
        get_key(spec, keys_file=tmp_path / "missing.json")
    bad.write_text(json.dumps({"openai": 42}))
    with pytest.raises(ConfigError, match="string"):
        get_key(spec, keys_file=bad)


def test_keys_file_option_reaches_the_sdk(registry, srv, clean_env, tmp_path):
    keys = tmp_path / "k.json"
    keys.write_text(json.dumps({"gemini": SECRET}))
    srv.enqueue(Reply("fine"))
    p = make(registry, "gemini", srv, keys_file=str(keys))
    assert p.complete("hi").text == "fine"
    assert srv.requests[0].headers.get("x-goog-api-key") == SECRET


# ------------------------------------------------------------------------------------------ CLI providers


def cli(registry, name, tmp_path, *, mode="reply", reply=None, expect=None, **kw):
    prog = {"claude_cli": "claude", "gemini_cli": "gemini", "codex_cli": "codex"}[name]
    env = {"FAKE_CLI_PYTHON": sys.executable, "FAKE_CLI_LOG": str(tmp_path / "cli.log"), "FAKE_CLI_MODE": mode}
    if reply is not None:
        env["FAKE_CLI_REPLY"] = reply
    if expect is not None:
        env["FAKE_CLI_EXPECT"] = json.dumps(expect)
    env.update(kw.pop("env", {}))
    return registry.create("provider", name, executable=str(FAKE / prog), env=env, **kw)


def cli_log(tmp_path):
    return [json.loads(line) for line in (tmp_path / "cli.log").read_text().splitlines()]


@pytest.mark.parametrize("name,model,expect", [
    ("claude_cli", "opus", ["-p", "--model", "opus"]),
    ("claude_cli", None, ["-p"]),
    ("gemini_cli", "gemini-3-pro", ["-m", "gemini-3-pro"]),
    ("codex_cli", None, ["exec", "-m", "gpt-5.2-codex", "-"]),
    ("codex_cli", "gpt-5.2", ["exec", "-m", "gpt-5.2", "-"]),
])
def test_cli_invocation_prompt_on_stdin(registry, tmp_path, name, model, expect):
    p = cli(registry, name, tmp_path, reply='{"mode": "physics"}\n', expect=expect, model=model, timeout=10)
    assert p.check() is None                                 # the (fake) CLI is on PATH
    r = p.complete("PROMPT-PACKET\nwith lines", system="SYSTEM-TEXT")
    assert r.text == '{"mode": "physics"}' and r.provider == name
    (rec,) = cli_log(tmp_path)
    assert rec["args"] == expect
    assert rec["stdin"].startswith("SYSTEM-TEXT") and "PROMPT-PACKET\nwith lines" in rec["stdin"]
    assert not any("PROMPT-PACKET" in a for a in rec["args"])  # never on the command line


def test_cli_hang_is_killed_with_its_children(registry, tmp_path):
    p = cli(registry, "gemini_cli", tmp_path, mode="hang", timeout=0.5)
    t0 = time.monotonic()
    with pytest.raises(ProviderError) as ei:
        p.complete("hello")
    elapsed = time.monotonic() - t0
    assert ei.value.kind == "timeout" and "killed" in str(ei.value)
    assert elapsed < 4.0  # the forked helper holding stdout did not keep us waiting


@pytest.mark.parametrize("mode,kind", [("fail", "process"), ("empty", "malformed"), ("huge", "malformed")])
def test_cli_failures(registry, tmp_path, mode, kind):
    p = cli(registry, "codex_cli", tmp_path, mode=mode, timeout=10, max_output_bytes=10_000,
            env={"FAKE_CLI_HUGE_BYTES": "50000"})
    with pytest.raises(ProviderError) as ei:
        p.complete("hello")
    assert ei.value.kind == kind
    if mode == "fail":
        assert "status 3" in str(ei.value) and "quota" in str(ei.value)


def test_cli_missing_executable(registry, tmp_path):
    p = registry.create("provider", "claude_cli", executable=str(tmp_path / "nope" / "claude"))
    with pytest.raises(ProviderError) as ei:
        p.complete("hello")
    assert ei.value.kind == "unavailable"
    p = registry.create("provider", "codex_cli", env={"PATH": str(tmp_path)})
    assert "not found on PATH" in p.check()                 # check() says so without running anything
    with pytest.raises(ProviderError, match="not found on PATH"):
        p.complete("hello")


def test_cli_uses_no_shell(registry, tmp_path):
    # a model name with shell metacharacters reaches the program as one literal argument
    evil = "m; touch " + str(tmp_path / "pwned")
    p = cli(registry, "claude_cli", tmp_path, reply="ok", model=evil, timeout=10)
    assert p.complete("x").text == "ok"
    assert cli_log(tmp_path)[0]["args"] == ["-p", "--model", evil]
    assert not os.path.exists(tmp_path / "pwned")
