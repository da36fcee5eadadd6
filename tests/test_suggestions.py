"""Unknown config keys and plugin names name the nearest valid one (difflib), at every depth of the
config and for every plugin kind; with nothing close, the error lists what is allowed."""
from __future__ import annotations

import copy

import pytest

from tasai.config import builtin_config, validate_config, validate_options
from tasai.errors import ConfigError, PluginError, did_you_mean
from tasai.plugins import Registry, get_plugin_manager


@pytest.fixture(scope="module")
def pilot():
    return builtin_config("pilot")


def _set(path, value):
    def mut(d):
        node = d
        for p in path[:-1]:
            node = node[p]
        node[path[-1]] = value
    return mut


@pytest.mark.parametrize("mutate, expected", [
    (_set(["run", "seeed"], 1), "run.seeed: unknown key. Did you mean 'seed'?"),
    (_set(["instrument", "motors", "vh"], 1), "instrument.motors.vh: unknown key. Did you mean 'v_h'?"),
    (_set(["models", 0, "prir"], 1), "models[0].prir: unknown key. Did you mean 'prior'?"),
    (_set(["models", 0, "params", "J1", "prior_man"], 1),
     "models[0].params.J1.prior_man: unknown key. Did you mean 'prior_mean'?"),
    (_set(["audit"], {"auditor": "none", "committee": {"members": [{"provider": "a", "modl": "m"}]}}),
     "audit.committee.members[0].modl: unknown key. Did you mean 'model'?"),
    (_set(["instrument", "truth", "parms"], {}), "instrument.truth.parms: unknown key. Did you mean 'params'?"),
    (_set(["trth"], {}), "trth: unknown key. Did you mean 'truth'?"),
    (_set(["zzzz"], {}), "zzzz: unknown key; allowed: run, instrument,"),
])
def test_unknown_config_keys_suggest_the_nearest(pilot, mutate, expected):
    d = copy.deepcopy(pilot)
    mutate(d)
    with pytest.raises(ConfigError) as exc:
        validate_config(d)
    assert expected in str(exc.value)


def test_unknown_option_of_a_plugin_suggests_the_nearest():
    reg = Registry(get_plugin_manager(load_entrypoints=False))
    with pytest.raises(ConfigError, match=r"refinement:info_rate\.options\.gama: unknown key\. Did you mean "
                                          r"'gamma'\? \(see `tasai plugins --json`\)"):
        reg.create("refinement", "info_rate", gama=0.5)
    spec = reg.get("discovery", "grid")
    field = next(iter(spec.options.model_fields))
    with pytest.raises(ConfigError, match=f"discovery.options.{field}x: unknown key. Did you mean '{field}'"):
        validate_options(spec.options, {field + "x": 1}, where="discovery")


@pytest.mark.parametrize("kind, name, nearest", [
    ("backend", "analytc", "analytic"),
    ("discovery", "enhanced_logp", "enhanced_loggp"),
    ("refinement", "inforate", "info_rate"),
    ("sequencer", "gredy", "greedy"),
    ("auditor", "max_disagrement", "max_disagreement"),
    ("provider", "claude-cli", "claude_cli"),
    ("instrument", "simulated_TAS", "simulated_tas"),
])
def test_unknown_plugin_names_suggest_the_nearest(kind, name, nearest):
    reg = Registry(get_plugin_manager(load_entrypoints=False))
    with pytest.raises(PluginError) as exc:
        reg.get(kind, name)
    msg = str(exc.value)
    assert f"'{name}'. Did you mean '{nearest}'? Choose one of: " in msg, msg


def test_unknown_plugin_kind():
    reg = Registry(get_plugin_manager(load_entrypoints=False))
    with pytest.raises(PluginError, match="unknown plugin kind 'backends'. Did you mean 'backend'?"):
        reg.entries("backends")


@pytest.mark.parametrize("backend, model, nearest", [
    ("analytic", "afm_sqare", "afm_square"),
    ("pyspinw", "afm_sqare", "afm_square"),
    ("sunny", "fm_squar", "fm_square"),
])
def test_unknown_backend_models_suggest_the_nearest(backend, model, nearest):
    reg = Registry(get_plugin_manager(load_entrypoints=False))
    with pytest.raises(ConfigError, match=f"unknown {backend} model '{model}'; Did you mean '{nearest}'?"):
        reg.create("backend", backend, model)


def test_did_you_mean():
    assert did_you_mean("budgte", ["budget", "batch_size"]) == " Did you mean 'budget'?"
    assert did_you_mean("COUNT_TIME", ["count_time"]) == " Did you mean 'count_time'?"
    assert did_you_mean("qqqq", ["budget", "seed"]) == ""
    assert did_you_mean(3, ["budget"]) == ""
