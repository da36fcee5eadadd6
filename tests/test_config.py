"""Config loading, --set overrides and the one-line error contract."""
from __future__ import annotations

import pytest

from tasai.cli import main
from tasai.config import apply_overrides, builtin_config, load_config, parse_value, validate_config
from tasai.errors import ConfigError


def test_builtin_pilot_validates():
    cfg, raw = load_config(None)
    assert cfg.run.budget == 90 and [m.name for m in cfg.models] == ["M1", "M2", "M3", "M4"]
    assert cfg.instrument.truth.params["J1"] == 1.25


def test_set_truth_alias_and_model_by_name():
    cfg, _ = load_config(None, ["truth.params.J1=1.3", "models.M4.params.J1.max=4.5", "run.budget=40"])
    assert cfg.instrument.truth.params["J1"] == 1.3 and cfg.instrument.truth.params["J2"] == 0.2
    assert cfg.models[3].params["J1"].max == 4.5 and cfg.run.budget == 40


def test_parse_value():
    assert parse_value("3") == 3 and parse_value("0.5") == 0.5 and parse_value("true") is True
    assert parse_value("[1, 2]") == [1, 2] and parse_value("hello") == "hello" and parse_value('"x"') == "x"


@pytest.mark.parametrize("override,key", [
    (["run.budget=-3"], "run.budget"),
    (["run.batch_size=abc"], "run.batch_size"),
    (["window.e_max=0.1"], "window"),
    (["run.bugdet=3"], "run.bugdet"),
    (["models.M4.params.J1.min=9"], "models[3].params.J1"),
    (["models.M9.prior=1"], "models.M9"),
    (["instrument.noise.kind=\"laplace\""], "instrument.noise.kind"),
])
def test_bad_values_name_the_key(override, key):
    with pytest.raises(ConfigError) as e:
        load_config(None, override)
    assert str(e.value).startswith(key), str(e.value)


def test_unknown_key_message():
    with pytest.raises(ConfigError, match="unknown key"):
        validate_config({**builtin_config("pilot"), "bogus": 1})


def test_nested_in_must_exist():
    raw = builtin_config("pilot")
    raw["models"][0]["nested_in"] = ["M7"]
    with pytest.raises(ConfigError, match="nested_in"):
        validate_config(raw)


def test_override_syntax_errors():
    with pytest.raises(ConfigError, match="dotted.key=value"):
        apply_overrides({}, ["novalue"])
    with pytest.raises(ConfigError, match="index 9"):
        apply_overrides({"models": []}, ["models.9.prior=1"])


def _run_cli(capsys, *args):
    rc = main(list(args))
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_malformed_config_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nbudget = 3")
    out = tmp_path / "run"
    rc, _, err = _run_cli(capsys, "run", str(bad), "--out", str(out), "-q")
    assert rc == 2 and "malformed TOML" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_cli_out_of_range_exits_2(tmp_path, capsys):
    out = tmp_path / "run"
    rc, _, err = _run_cli(capsys, "run", "--set", "run.budget=0", "--out", str(out), "-q")
    assert rc == 2 and err.startswith("tasai: error: run.budget") and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_cli_unknown_plugin_exits_2(tmp_path, capsys):
    out = tmp_path / "run"
    rc, _, err = _run_cli(capsys, "run", "--set", 'sequencer.name="warp_drive"', "--out", str(out), "-q")
    assert rc == 2 and "warp_drive" in err and "Choose one of" in err and "Traceback" not in err
    assert not out.exists()


def test_cli_missing_file_exits_2(capsys, tmp_path):
    rc, _, err = _run_cli(capsys, "run", str(tmp_path / "nope.toml"), "-q")
    assert rc == 2 and "config file not found" in err


def test_cli_usage_error_exits_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["run", "--seed", "notanint"])
    assert e.value.code == 2


def test_schema_command(capsys):
    import json
    assert main(["schema", "measurement-request"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["title"] == "MeasurementRequest" and "provenance" in s["properties"]
    rc, _, err = _run_cli(capsys, "schema", "nope")
    assert rc == 2 and "Choose one of" in err


def test_inference_exploration_is_configurable_and_reaches_the_engine(tmp_path):
    import subprocess
    import sys
    from tasai.config import load_config
    from tasai.run.controller import Controller
    cfg, _ = load_config(None, ["inference.explore=40", "inference.explore_polish=3", "inference.basin_dchi2=4"])
    ctl = Controller(cfg)
    try:
        assert (ctl.engine.explore, ctl.engine.explore_polish, ctl.engine.basin_dchi2) == (40, 3, 4.0)
    finally:
        ctl.close()
    ctl = Controller(load_config(None, [])[0])
    try:
        assert ctl.engine.explore == 0          # off by default
    finally:
        ctl.close()
    r = subprocess.run([sys.executable, "-m", "tasai", "run", "--out", str(tmp_path / "x"), "-q",
                        "--set", "inference.explore=-1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "inference.explore" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x").exists()
