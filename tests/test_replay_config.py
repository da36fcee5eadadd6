"""The MnTe replay config (examples/mnte/replay-mnte.toml) validates and builds its four nested candidates without
the data folder (the data are read only when the instrument is built: tests/test_replay.py, marker realdata)."""
from pathlib import Path

import pytest

from tasai.config import load_config
from tasai.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "examples" / "mnte" / "replay-mnte.toml"


def test_replay_config_validates_and_builds_the_nested_candidates(monkeypatch):
    from tasai.inference import build_candidates
    monkeypatch.chdir(ROOT)
    cfg, _ = load_config(CONFIG)
    assert cfg.instrument.driver == "replay" and cfg.observation.resolution == "linearised"
    models = build_candidates(cfg)
    assert [m.name for m in models] == ["J1", "J1J2", "J1J2J3", "J1J2J3D"]
    free = {m.name: {p for p in m.free if p[0] in "JD"} for m in models}
    assert free == {"J1": {"J1"}, "J1J2": {"J1", "J2"}, "J1J2J3": {"J1", "J2", "J3"}, "J1J2J3D": {"J1", "J2", "J3", "D"}}
    for m in models:        # amplitude, background and the magnon linewidth are fitted in every candidate
        assert {"amplitude", "background", "gamma"} <= set(m.free)


def test_bad_replay_options_are_one_line_naming_the_key(tmp_path):
    from tasai.run.controller import build_instrument
    cfg, _ = load_config(CONFIG, ['instrument.options.data="/no/such/folder"'])
    with pytest.raises(ConfigError, match=r"instrument.options.data: '/no/such/folder' does not exist"):
        build_instrument(cfg)
    cfg, _ = load_config(CONFIG, ['instrument.options.spurions=["Ei=5Ef"]', f'instrument.options.data="{tmp_path}"'])
    with pytest.raises(ConfigError, match=r"instrument.options.spurions: unknown spurion 'Ei=5Ef'"):
        build_instrument(cfg)
