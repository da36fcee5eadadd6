"""The ``gguf`` provider without a model (the default run): its options, one-line preflight errors, the chat
templates and the end-of-JSON detector.  The real model runs in ``tests/test_local_llm.py`` (``local_llm``)."""
from __future__ import annotations

import pytest

from tasai.api import ConfigError, ProviderError, default_registry
from tasai_plugins.providers import gguf


def make(**kw):
    return default_registry().create("provider", "gguf", **kw)


def test_registered_with_its_options():
    spec = default_registry().get("provider", "gguf")
    assert spec.options is gguf.GGUFOptions and spec.needs_key is None
    fields = set(gguf.GGUFOptions.model_fields)
    assert {"model", "context_length", "temperature", "max_tokens", "threads", "chat_template"} <= fields


def test_missing_model_file_is_one_line(tmp_path):
    p = make(model=str(tmp_path / "absent.gguf"))
    why = p.check()
    assert why is not None and "\n" not in why
    if gguf._runtime_installed():
        assert "model file not found" in why and "absent.gguf" in why and "option model" in why
    with pytest.raises(ProviderError) as ei:
        p.complete("hi")
    assert ei.value.kind == "unavailable"


def test_missing_runtime_names_the_extra(tmp_path, monkeypatch):
    f = tmp_path / "m.gguf"
    f.write_bytes(b"GGUF")
    monkeypatch.setattr(gguf, "_runtime_installed", lambda: False)
    why = make(model=str(f)).check()
    assert why == "gguf: unavailable: the gguf provider needs the gpt4all runtime: pip install 'tasai[local]' " \
                  "(gpt4all 2.8.2)"


def test_a_file_the_runtime_cannot_load_is_unavailable(tmp_path):
    pytest.importorskip("gpt4all")
    f = tmp_path / "broken.gguf"
    f.write_bytes(b"not a gguf file" * 100)
    p = make(model=str(f))
    assert p.check() is None
    with pytest.raises(ProviderError) as ei:
        p.complete("hi")
    assert ei.value.kind == "unavailable" and "broken.gguf" in str(ei.value)


@pytest.mark.parametrize("opts, field", [
    ({"chat_template": "no placeholder"}, "chat_template"),
    ({"chat_template": "U: {prompt}\nA:"}, "system_template"),
    ({"chat_template": "U: {prompt}\nA:", "system_template": "S:"}, "system_template"),
    ({"system_template": "no system"}, "system_template"),
])
def test_bad_templates_name_the_field(tmp_path, opts, field):
    with pytest.raises(ConfigError) as ei:
        make(model=str(tmp_path / "m.gguf"), **opts)
    assert field in str(ei.value)


def test_options_are_validated():
    from tasai.api import validate_options
    with pytest.raises(ConfigError, match="temperature"):
        validate_options(gguf.GGUFOptions, {"model": "m.gguf", "temperature": 5}, "audit.committee.members[0]")
    with pytest.raises(ConfigError, match=r"options\.tempreature.*temperature"):
        validate_options(gguf.GGUFOptions, {"model": "m.gguf", "tempreature": 0.1}, "audit.committee.members[0]")
    with pytest.raises(ConfigError, match=r"options\.model: required"):
        validate_options(gguf.GGUFOptions, {}, "audit.committee.members[0]")


def test_custom_template_and_brace_escaping(tmp_path):
    p = make(model=str(tmp_path / "m.gguf"), chat_template="<u>{prompt}</u><a>", system_template="<s>{system}</s>")
    assert (p.user_template, p.system_template) == ("<u>{prompt}</u><a>", "<s>{system}</s>")
    assert gguf._gpt4all_template('{"mode": "').format("x") == '{"mode": "'
    assert p.model == "m.gguf"


@pytest.mark.parametrize("pieces, done", [
    (['{"mode": "physics", ', '"inject_ids": [], "reason": "a } in a string"', '}', ' trailing'], True),
    (['{"a": {"b": 1}', ', "c": "\\"}"'], False),
    (['{"a": {"b": 1}', '}'], True),
    (['no object yet } }'], False),
])
def test_json_end_detector(pieces, done):
    e = gguf.JSONEnd()
    assert any(e.feed(p) for p in pieces) == done
