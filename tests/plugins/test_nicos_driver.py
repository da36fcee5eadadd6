"""The nicos driver's checks that need no daemon (the daemon tests are tests/test_nicos.py, marked nicos)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from tasai.config import load_config
from tasai.errors import ConfigError, MissingDependencyError

ROOT = Path(__file__).resolve().parents[2]
PILOT = ROOT / "examples" / "pilot_nicos.toml"


def _inst(*overrides):
    cfg, _ = load_config(str(PILOT), list(overrides))
    return cfg.instrument


def test_registered_and_imports_without_nicos():
    """Registering the plugin imports nothing of NICOS (GPL-2, installed separately): only building it does."""
    import subprocess
    code = ("import sys; from tasai.plugins import Registry; s = Registry().get('instrument', 'nicos'); "
            "print(s.summary); print(sorted(m for m in sys.modules if m == 'nicos' or m.startswith('nicos.')))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    summary, mods = r.stdout.strip().splitlines()[-2:]
    assert "NICOS" in summary and mods == "[]"


def test_password_env_unset_names_the_variable(monkeypatch):
    from tasai_plugins.instruments.nicos import NicosTAS
    monkeypatch.delenv("MY_NICOS_PW", raising=False)
    with pytest.raises(ConfigError) as ei:
        NicosTAS(_inst("instrument.options.password_env=MY_NICOS_PW"))
    assert "MY_NICOS_PW" in str(ei.value) and str(ei.value).startswith("instrument.options.password_env")


def test_unknown_option_is_named(monkeypatch):
    from tasai_plugins.instruments.nicos import NicosTAS
    monkeypatch.setenv("TASAI_NICOS_PASSWORD", "x")
    with pytest.raises(ConfigError) as ei:
        NicosTAS(_inst("instrument.options.prot=1"))
    assert "instrument.options.prot" in str(ei.value)


def test_nicos_root_must_be_a_nicos_tree(monkeypatch, tmp_path):
    from tasai_plugins.instruments.nicos import NicosTAS
    monkeypatch.setenv("TASAI_NICOS_PASSWORD", "x")
    with pytest.raises(ConfigError) as ei:
        NicosTAS(_inst(f"instrument.options.nicos_root={tmp_path}"))
    assert "nicos_root" in str(ei.value) and "not a NICOS checkout" in str(ei.value)


def test_missing_client_says_how_to_install(monkeypatch):
    from tasai_plugins.instruments import nicos as drv
    if "nicos" in sys.modules:
        pytest.skip("a NICOS client is importable in this process")
    monkeypatch.setenv("TASAI_NICOS_PASSWORD", "x")
    monkeypatch.delenv("NICOS_ROOT", raising=False)
    monkeypatch.setitem(sys.modules, "nicos", None)      # not importable, whatever is installed
    with pytest.raises(MissingDependencyError) as ei:
        drv.NicosTAS(_inst())
    assert "tasai[nicos]" in str(ei.value) and "GPL-2" in str(ei.value)


SCANFILE = """\
### NICOS data file, created at 2026-12-16 16:18:19
#                    number : 7
#                      info : tasai run-s0-00012
### Device positions and sample environment state
#                 mth_value : 14.320 deg
#                 stt_value : -35.137 deg
#                 tas_value : [1.0000, 1.0000, 0.0000, 15.0000] rlu rlu rlu meV
### Scan data
# ;\tt\tmon\tctr
# ;\ts\tcts\tcts
;\t1.000\t1000\t42
### End of NICOS data file p0_00000007.dat
"""


def test_scanfile_parser_reads_what_recovery_needs():
    from tasai_plugins.instruments.nicos import _parse_scanfile
    p = _parse_scanfile(SCANFILE, "tas", {"a1": "mth", "a4": "stt"})
    assert p["info"] == "tasai run-s0-00012" and p["pos"] == [1.0, 1.0, 0.0, 15.0]
    assert p["names"] == ["t", "mon", "ctr"] and p["rows"] == [[1.0, 1000.0, 42.0]]
    assert p["motors"] == {"a1": 14.32, "a4": -35.137}
    # a count killed before it finished: header, no data row - proof that nothing was counted
    cut = SCANFILE.split(";\t1.000")[0]
    assert _parse_scanfile(cut, "tas", {})["rows"] == []
