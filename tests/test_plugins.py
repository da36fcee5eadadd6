"""Plugin manager tests in the style of pytest/datasette/conda: a fresh manager per test, fake plugins
registered and unregistered, and guard tests that every hook is documented and tested."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

import tasai
from tasai import (AuditorSpec, BackendSpec, DataReaderSpec, DiscoveryPolicySpec, InstrumentDriverSpec,
                   LLMProviderSpec, RefinementPolicySpec, SequencerSpec, hookimpl)
from tasai.api import DataReader, Normalisation, ScanFile, numeric_table, read_scan, scan_points
from tasai import hookspecs
from tasai.errors import PluginError
from tasai.plugins import BUILTIN_PLUGINS, Registry, get_plugin_manager

DATA = Path(__file__).parent / "plugins" / "data"
ROOT = Path(__file__).parent.parent


@pytest.fixture
def pm():
    return get_plugin_manager(load_entrypoints=False)


class KitchenSink:
    """Implements every hook once."""
    __name__ = "KitchenSink"

    @hookimpl
    def tasai_forward_backends(self):
        yield BackendSpec(name="ks_backend", factory=lambda model, **kw: ("backend", model, kw), summary="ks",
                          models=("m",))

    @hookimpl
    def tasai_discovery_policies(self):
        yield DiscoveryPolicySpec(name="ks_discovery", factory=lambda **kw: ("discovery", kw), summary="ks")

    @hookimpl
    def tasai_refinement_policies(self):
        yield RefinementPolicySpec(name="ks_refinement", factory=lambda **kw: ("refinement", kw), summary="ks")

    @hookimpl
    def tasai_sequencers(self):
        yield SequencerSpec(name="ks_sequencer", factory=lambda **kw: ("sequencer", kw), summary="ks")

    @hookimpl
    def tasai_auditors(self):
        yield AuditorSpec(name="ks_auditor", factory=lambda **kw: ("auditor", kw), summary="ks")

    @hookimpl
    def tasai_llm_providers(self):
        yield LLMProviderSpec(name="ks_provider", factory=lambda **kw: ("provider", kw), summary="ks",
                              key_env_var="KS_API_KEY", needs_key="ks")

    @hookimpl
    def tasai_instrument_drivers(self):
        yield InstrumentDriverSpec(name="ks_instrument", factory=lambda cfg: ("instrument", cfg), summary="ks")

    @hookimpl
    def tasai_data_readers(self):
        yield DataReaderSpec(name="ks_reader", factory=KsReader, summary="ks", extensions=(".ks",))


class KsReader(DataReader):
    """A reader of a made-up format: a first line 'KSFORMAT', then 'h k l E counts time' rows."""

    def sniff(self, path, head):
        return head.startswith("KSFORMAT")

    def read(self, path):
        lines = path.read_text().splitlines()
        names = ["h", "k", "l", "E", "counts", "time"]
        data, line_no = numeric_table(path, [(i + 2, ln) for i, ln in enumerate(lines[1:])], names)
        return ScanFile(path=str(path), format="ks", columns=names, data=data, roles={n: n for n in names},
                        lines=line_no, norm=Normalisation("time", "time", 1.0, "ks files count in seconds"))


@pytest.fixture
def ks(pm):
    pm.register(KitchenSink(), name="undo-kitchen-sink")
    try:
        yield Registry(pm)
    finally:
        pm.unregister(name="undo-kitchen-sink")


def _one(reg, kind, name):
    e = reg.entry(kind, name)
    assert e.plugin == "undo-kitchen-sink"
    return reg.create(kind, name, *(("m",) if kind == "backend" else ("cfg",) if kind == "instrument" else ()))


def test_hook_tasai_forward_backends(ks):
    assert _one(ks, "backend", "ks_backend") == ("backend", "m", {})
    assert ks.as_json("backend")[[r["name"] for r in ks.as_json("backend")].index("ks_backend")]["models"] == ["m"]


def test_hook_tasai_discovery_policies(ks):
    assert _one(ks, "discovery", "ks_discovery")[0] == "discovery"


def test_hook_tasai_refinement_policies(ks):
    assert _one(ks, "refinement", "ks_refinement")[0] == "refinement"


def test_hook_tasai_sequencers(ks):
    assert _one(ks, "sequencer", "ks_sequencer")[0] == "sequencer"


def test_hook_tasai_auditors(ks):
    assert _one(ks, "auditor", "ks_auditor")[0] == "auditor"


def test_hook_tasai_llm_providers(ks):
    assert _one(ks, "provider", "ks_provider")[0] == "provider"
    row = [r for r in ks.as_json("provider") if r["name"] == "ks_provider"][0]
    assert row["key_env_var"] == "KS_API_KEY"


def test_hook_tasai_data_readers(ks, tmp_path):
    reader = _one(ks, "reader", "ks_reader")
    assert isinstance(reader, KsReader)
    assert [r for r in ks.as_json("reader") if r["name"] == "ks_reader"][0]["extensions"] == [".ks"]
    f = tmp_path / "x.anything"
    f.write_text("KSFORMAT\n1 0 0 2.5 40 2\n")
    scan = read_scan(f, registry=ks)              # found by content, through the registry
    [p] = scan_points(scan)
    assert scan.format == "ks" and (p["h"], p["E"], p["counts"], p["intensity"]) == (1.0, 2.5, 40.0, 20.0)


def test_hook_tasai_instrument_drivers(ks):
    assert _one(ks, "instrument", "ks_instrument") == ("instrument", "cfg")


@pytest.mark.parametrize("hook", sorted(hookspecs.HOOK_KINDS))
def test_every_hook_has_a_test(hook):
    assert f"test_hook_{hook}" in globals(), f"Plugin hook is missing tests: {hook}"


@pytest.mark.parametrize("hook", sorted(hookspecs.HOOK_KINDS))
def test_every_hook_is_documented(hook):
    doc = (ROOT / "docs" / "plugin_hooks.md").read_text()
    assert f"## {hook}()" in doc, f"Missing from docs/plugin_hooks.md: {hook}()"
    fn = getattr(hookspecs, hook)
    assert fn.__doc__ and "**Example:**" in fn.__doc__ and "hookimpl" in fn.__doc__


def test_all_hookspecs_are_registration_hooks(pm):
    names = {n for n in dir(pm.hook) if n.startswith("tasai_")}
    assert names == set(hookspecs.HOOK_KINDS)


def test_builtins_registered_under_entry_point_names(pm):
    for name in BUILTIN_PLUGINS:
        assert pm.has_plugin(name)
    pm.check_pending()


def test_builtins_declared_as_entry_points():
    import tomllib
    eps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["tasai"]
    assert eps == BUILTIN_PLUGINS


def test_unknown_name_lists_available(ks):
    with pytest.raises(PluginError) as e:
        ks.get("sequencer", "no_such_thing")
    msg = str(e.value)
    assert "Unknown sequencer 'no_such_thing'" in msg and "ks_sequencer" in msg


def test_unknown_kind(ks):
    with pytest.raises(PluginError, match="unknown plugin kind"):
        ks.get("nonsense", "x")


def test_name_clash_names_both(pm):
    class A:
        __name__ = "A"

        @hookimpl
        def tasai_sequencers(self):
            yield SequencerSpec(name="dup", factory=lambda **kw: 1, summary="a")

    class B:
        __name__ = "B"

        @hookimpl
        def tasai_sequencers(self):
            yield SequencerSpec(name="dup", factory=lambda **kw: 2, summary="b")

    pm.register(A(), name="plugin-a")
    pm.register(B(), name="plugin-b")
    try:
        with pytest.raises(PluginError) as e:
            Registry(pm)
        assert "plugin-a" in str(e.value) and "plugin-b" in str(e.value) and "'dup'" in str(e.value)
    finally:
        pm.unregister(name="plugin-a")
        pm.unregister(name="plugin-b")


def test_wrong_spec_type_is_an_error(pm):
    class Bad:
        __name__ = "Bad"

        @hookimpl
        def tasai_sequencers(self):
            yield AuditorSpec(name="x", factory=lambda **kw: 1, summary="wrong kind")

    pm.register(Bad(), name="bad")
    try:
        with pytest.raises(PluginError, match="expected SequencerSpec"):
            Registry(pm)
    finally:
        pm.unregister(name="bad")


def test_misspelled_hook_fails_loudly(pm):
    class Typo:
        @hookimpl
        def tasai_forward_model(self):  # singular: not a hook
            return []

    pm.register(Typo(), name="typo")
    with pytest.raises(Exception, match="unknown hook 'tasai_forward_model'"):
        pm.check_pending()
    pm.unregister(name="typo")


def test_spec_validation():
    with pytest.raises(ValueError, match="summary"):
        SequencerSpec(name="x", factory=lambda: 1, summary="")
    with pytest.raises(ValueError, match="name"):
        SequencerSpec(name="bad name!", factory=lambda: 1, summary="s")


def test_third_party_entry_point_loads_and_broken_one_is_skipped(monkeypatch):
    monkeypatch.syspath_prepend(str(DATA))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        pm = get_plugin_manager(load_entrypoints=True)
    msgs = [str(x.message) for x in w]
    assert any('"broken"' in m and "tasai-broken-plugin" in m and "skipped" in m for m in msgs), msgs
    reg = Registry(pm)
    e = reg.entry("backend", "fake_flat")
    assert e.distribution == "tasai-fake-plugin" and e.version == "1.0" and e.plugin == "fake"
    assert "centre_first" in reg.names("discovery")


def test_disable_plugins_env(monkeypatch):
    monkeypatch.syspath_prepend(str(DATA))
    monkeypatch.setenv("TASAI_DISABLE_PLUGINS", "fake,broken")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        reg = Registry(get_plugin_manager())
    assert "fake_flat" not in reg.names("backend")


def test_builtin_cannot_be_disabled(monkeypatch):
    monkeypatch.setenv("TASAI_DISABLE_PLUGINS", "analytic")
    with pytest.raises(PluginError, match="cannot be disabled"):
        get_plugin_manager()


def test_broken_builtin_is_fatal(monkeypatch):
    import tasai.plugins as P
    monkeypatch.setitem(P.BUILTIN_PLUGINS, "ghost_builtin", "tasai_plugins.does_not_exist")
    with pytest.raises(PluginError, match='Error importing built-in plugin "ghost_builtin"'):
        get_plugin_manager(load_entrypoints=False)


def _cli(*args, env_extra=None, cwd=None):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", **(env_extra or {}))
    return subprocess.run([sys.executable, "-m", "tasai", *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=120)


def test_cli_plugins_json_lists_builtins_by_kind():
    r = _cli("plugins", "--json")
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    kinds = {row["kind"] for row in rows}
    assert {"backend", "instrument", "discovery", "refinement", "sequencer", "auditor", "provider"} <= kinds
    for row in rows:
        assert set(row) >= {"name", "kind", "distribution", "version", "summary"}


def test_plugins_list_their_options_with_defaults_and_descriptions():
    from pydantic import BaseModel, Field

    from tasai.plugins import options_summary
    rows = {r["name"]: r for r in json.loads(_cli("plugins", "--kind", "auditor", "--json").stdout)}
    md = rows["max_disagreement"]["options"]
    assert md["mode_rule"]["default"] == "physics" and "hybrid router" in md["mode_rule"]["description"]
    assert md["router"]["default"]["entropy_min"] == 0.2
    text = _cli("plugins", "--kind", "auditor").stdout
    assert "      margin_min = 0.35   # loggp_active when p1 - p2 < this" in text

    class Opt(BaseModel):
        need: float = Field(description="no default")
        k: int = 3
    assert options_summary(Opt) == {"need": {"default": None, "description": "no default", "required": True},
                                    "k": {"default": 3, "description": ""}}
    assert options_summary(None) is None


def test_cli_plugins_shows_third_party_distribution():
    r = _cli("plugins", "--kind", "backend", "--json", env_extra={"PYTHONPATH": str(DATA)})
    assert r.returncode == 0, r.stderr
    rows = {row["name"]: row for row in json.loads(r.stdout)}
    assert rows["fake_flat"]["distribution"] == "tasai-fake-plugin"
    assert "broken" in r.stderr  # the broken plugin is named in a warning


@pytest.mark.slow  # ~40 s: a subprocess run with a third-party distribution on the path
def test_third_party_plugin_selectable_in_a_config(tmp_path):
    """A policy from an installed third-party distribution (no change to tasai) runs a real experiment."""
    out = tmp_path / "run"
    r = _cli("run", "--out", str(out), "-q", "--set", 'discovery.policy="centre_first"', "--set", "run.budget=10",
             "--set", "discovery.grid_points=0", "--set", "discovery.max_points=10", "--set", "window.n_h=21",
             "--set", "window.n_e=20", env_extra={"PYTHONPATH": str(DATA)})
    assert r.returncode == 0, r.stderr[-2000:]
    recs = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    pols = {rec["data"]["provenance"]["policy"] for rec in recs if rec["kind"] == "measurement"}
    assert pols == {"centre_first"}


def test_third_party_provider_joins_a_committee_configured_in_the_toml(tmp_path):
    """A provider from an installed third-party distribution (its entry point only) sits on an LLM committee
    named in the config; the committee's decisions are its replies, not fallbacks."""
    out = tmp_path / "run"
    members = '[{provider="site_rules"}, {provider="site_rules", model="rules-v2"}, {provider="site_rules"}]'
    r = _cli("run", str(ROOT / "examples" / "ghost_optic.toml"), "--out", str(out), "-q", "--set",
             "audit.auditor=llm_committee", "--set", f"audit.committee.members={members}", "--set", "run.budget=14",
             env_extra={"PYTHONPATH": str(DATA)})
    assert r.returncode == 0, r.stderr[-2000:]
    recs = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    audits = [rec["data"]["decision"] for rec in recs if rec["kind"] == "audit"]
    calls = [rec["data"]["data"] for rec in recs if rec["kind"] == "event" and rec["data"]["type"] == "llm_call"]
    assert audits and not any(a["fallback"] for a in audits)
    assert {a["provider"] for a in audits} == {"site_rules"} and audits[0]["inject_ids"] == ["D00"]
    assert {c["model"] for c in calls} == {"rules-v1", "rules-v2"} and all(c["valid"] for c in calls)


def test_cli_output_into_a_closed_pipe_is_quiet():
    """`tasai plugins --kind refinement | head -1`: the reader leaves early; no traceback, exit 141."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    p = subprocess.Popen([sys.executable, "-m", "tasai", "plugins", "--kind", "refinement"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, env=env)
    p.stdout.close()                     # the reader is gone before the first write (like `head -0`)
    err = p.stderr.read().decode()
    assert p.wait(60) == 141 and "Traceback" not in err and "Exception ignored" not in err, err
