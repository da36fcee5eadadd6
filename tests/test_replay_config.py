"""The MnTe replay config (examples/mnte/replay-mnte.toml) validates and builds its five nested candidates without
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
    assert cfg.observation.resolution_fallback == 3.0
    assert [m.name for m in models] == ["J1", "J1J2", "J1J3", "J1J2D", "J1J3D"]
    free = {m.name: {p for p in m.free if p[0] in "JD"} for m in models}
    assert free == {"J1": {"J1"}, "J1J2": {"J1", "J2"}, "J1J3": {"J1", "J3"}, "J1J2D": {"J1", "J2", "D"},
                    "J1J3D": {"J1", "J3", "D"}}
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


def test_the_cut_determines_every_candidate_and_not_all_three_couplings(monkeypatch):
    """The candidate set's rule (docs/replay.md "What one cut determines"), from the design alone: every
    candidate's parameters move the modes along (1+h, 0, 1+h) by >= 0.1 meV rms per prior sigma in every
    direction (median over prior draws); J1, J2, J3 free together do not (< 0.05 meV), and the
    mean-field Neel combination is nearly orthogonal to that direction, so a T_N prior could not lift it."""
    from tasai.bench.replay import design
    monkeypatch.chdir(ROOT)
    cfg, _ = load_config(CONFIG)
    d = design(cfg, draws=16)
    for name in ["J1", "J1J2", "J1J3", "J1J2D", "J1J3D"]:
        assert d["models"][name]["determined"], (name, d["models"][name]["median_min_rms_meV"])
    allj = d["models"]["all couplings"]
    assert not allj["determined"] and allj["median_min_rms_meV"] < 0.05
    assert d["neel_cosine_with_weakest"] < 0.2
