"""Sunny backend: the description -> Sunny.jl translation (pure Python, always run), the missing-dependency
error, and Julia-dependent comparisons (marked ``julia``, skipped where Julia/Sunny.jl cannot be loaded)."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from tasai.errors import ConfigError, MissingDependencyError
from tasai.plugins import Registry
from tasai_plugins.backends import sunny_backend as sb

ROOT = Path(__file__).resolve().parents[2]
PILOT = dict(J1=1.25, J2=0.20, D=0.020, S=2.5)


def _julia_reason():
    if importlib.util.find_spec("juliacall") is None:
        return "juliacall is not installed (pip install 'tasai[sunny]')"
    try:
        sb._import_julia()
    except MissingDependencyError as exc:
        return str(exc)
    return None


def test_registered():
    spec = Registry().get("backend", "sunny")
    assert set(spec.models) == {"custom", "fm_square", "afm_square", "blind_pyspinw_single", "blind_pyspinw_gapped"}


def test_afm_commands_as_data():
    desc, stable, floor = sb.resolve("afm_square")
    cmds = sb.sunny_commands(desc, PILOT)
    fns = [c["fn"] for c in cmds]
    assert fns[:3] == ["lattice_vectors", "Crystal", "System"]
    assert cmds[0]["args"] == [4.0, 4.0, 10.0, 90.0, 90.0, 90.0]
    assert cmds[1]["args"][1:] == [[[0.0, 0.0, 0.0]], 1] and cmds[1]["kwargs"] == {"types": ["M"]}   # P1
    assert cmds[2]["args"][1] == {"julia": "[1 => Moment(s=2.5, g=2)]"} and cmds[2]["args"][2] == {"julia": ":dipole"}
    assert cmds[2]["kwargs"] == {"dims": (2, 2, 1)}
    dip = {c["args"][2]: c["args"][1] for c in cmds if c["fn"] == "set_dipole!"}
    assert dip == {(1, 1, 1, 1): [0.0, 0.0, 1.0], (2, 2, 1, 1): [0.0, 0.0, 1.0],
                   (2, 1, 1, 1): [-0.0, -0.0, -1.0], (1, 2, 1, 1): [-0.0, -0.0, -1.0]}
    ex = [(c["args"][1], c["args"][2]["julia"]) for c in cmds if c["fn"] == "set_exchange!"]
    assert ex == [(1.25, "Bond(1, 1, [1, 0, 0])"), (1.25, "Bond(1, 1, [0, 1, 0])"),
                  (0.2, "Bond(1, 1, [1, 1, 0])"), (0.2, "Bond(1, 1, [1, -1, 0])")]
    (on,) = [c for c in cmds if c["fn"] == "set_onsite_coupling!"]
    # :dipole mode renormalises single-ion terms by (1 - 1/2S): D is passed as is (tasai's D(2S-1) gap)
    assert on["args"][1] == {"julia": "S -> -0.02*(0.0*S[1] + 0.0*S[2] + 1.0*S[3])^2"} and on["args"][2] == 1
    assert cmds[-1]["fn"] == "SpinWaveTheory" and cmds[-1]["kwargs"] == {"measure": {"julia": "ssf_perp(sys)"}}
    assert stable(dict(PILOT, J2=0.7))[0] == "J2" and floor(PILOT) > 0


def test_fm_preset_signs_and_source():
    desc, _, _ = sb.resolve("fm_square", lattice=(3.0, 3.0, 8.0))
    cmds = sb.sunny_commands(desc, dict(J1=5.0, J2=0.5, D=0.1, S=1.0))
    assert [c["args"][1] for c in cmds if c["fn"] == "set_exchange!"] == [-5.0, -5.0, -0.5, -0.5]  # FM: J < 0
    assert not any(c["fn"] == "set_dipole!" and c["args"][1][2] < 0 for c in cmds)
    src = sb.julia_source(cmds, "build_fm")
    assert src.startswith("function build_fm()") and src.rstrip().endswith("end")
    assert "latvecs = lattice_vectors(3.0, 3.0, 8.0, 90.0, 90.0, 90.0)" in src
    assert "sys = System(cryst, [1 => Moment(s=1.0, g=2)], :dipole; dims=(1, 1, 1))" in src
    assert "set_dipole!(sys, [0.0, 0.0, 1.0], (1, 1, 1, 1))" in src
    assert "swt = SpinWaveTheory(sys; measure=ssf_perp(sys))" in src and "return swt" in src


def test_custom_description_translation_two_sites():
    desc = {"lattice": [5.0, 5.0, 7.0, 90, 90, 120], "params": ["J", "Jp", "D"],
            "sites": [{"name": "A", "S": 1.5, "position": [0, 0, 0]},
                      {"name": "B", "S": 1.5, "position": [0.5, 0, 0], "direction": [0, 0, -1]}],
            "couplings": [{"sites": ["A", "B"], "J": "J"}, {"sites": ["B", "A"], "offset": [1, 0, 0], "J": "-Jp"}],
            "anisotropy": [{"site": "B", "axis": [1, 1, 0], "D": "D"}]}
    d, _, _ = sb.resolve("custom", description=desc)
    cmds = sb.sunny_commands(d, dict(J=2.0, Jp=0.5, D=0.3))
    assert cmds[0]["args"] == [5.0, 5.0, 7.0, 90.0, 90.0, 120.0]
    assert cmds[1]["args"][1] == [[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]] and cmds[1]["kwargs"]["types"] == ["A", "B"]
    assert "2 => Moment(s=1.5, g=2)" in cmds[2]["args"][1]["julia"]
    assert [(c["args"][1], c["args"][2]["julia"]) for c in cmds if c["fn"] == "set_exchange!"] == [
        (2.0, "Bond(1, 2, [0, 0, 0])"), (-0.5, "Bond(2, 1, [1, 0, 0])")]
    assert [c["args"][1:] for c in cmds if c["fn"] == "set_dipole!"] == [
        [[0.0, 0.0, 1.0], (1, 1, 1, 1)], [[0.0, 0.0, -1.0], (1, 1, 1, 2)]]
    (on,) = [c for c in cmds if c["fn"] == "set_onsite_coupling!"]
    r = float(1 / np.sqrt(2))
    assert on["args"][2] == 2 and on["args"][1]["julia"] == f"S -> -0.3*({r!r}*S[1] + {r!r}*S[2] + 0.0*S[3])^2"


def test_description_errors_are_config_errors():
    with pytest.raises(ConfigError, match="unknown sunny model"):
        sb.resolve("kagome")
    with pytest.raises(ConfigError, match="needs a description"):
        sb.resolve("custom")
    with pytest.raises(ConfigError, match=r"spin length of site 'M' must be > 0"):
        d, _, _ = sb.resolve("afm_square")
        sb.sunny_commands(d, dict(PILOT, S=0.0))


def test_presets_refuse_the_options_they_do_not_take_like_pyspinw():
    # the presets are tasai.api.magnet_preset for both LSWT backends: the same one-line errors
    with pytest.raises(ConfigError, match=r"backend_options.lattice: preset 'blind_pyspinw_single' has its own"):
        sb.resolve("blind_pyspinw_single", lattice=(3.0, 3.0, 8.0))
    with pytest.raises(ConfigError, match=r"backend_options.q_res: q_res applies to afm_square only"):
        sb.resolve("fm_square", q_res=0.02)
    with pytest.raises(ConfigError, match=r"backend_options.lattice: need three positive lengths"):
        sb.resolve("afm_square", lattice=(3.0, -1.0, 8.0))
    desc, stable, floor = sb.resolve("blind_pyspinw_gapped", q_res=0.02)
    assert desc.params == ["J1", "D"] and stable(dict(J1=-1.0, D=0.1))[0] == "J1"
    assert floor(dict(J1=1.0, D=0.1)) == pytest.approx(2 * np.pi * 0.02)


@pytest.mark.skipif(_julia_reason() is None, reason="Julia and Sunny.jl are available here")
def test_missing_dependency_error_names_what_and_how():
    with pytest.raises(MissingDependencyError) as ei:
        Registry().create("backend", "sunny", "afm_square")
    msg = str(ei.value)
    assert "backend 'sunny'" in msg and "juliacall" in msg
    assert "pip install 'tasai[sunny]'" in msg and "Julia >= 1.10" in msg and "add Sunny" in msg
    # a bad description is reported before the dependency (config errors first)
    with pytest.raises(ConfigError):
        Registry().create("backend", "sunny", "custom", description={"lattice": [1, 1], "sites": []})


@pytest.mark.julia
@pytest.mark.skipif(_julia_reason() is not None, reason=f"needs Julia + Sunny.jl: {_julia_reason()}")
def test_sunny_matches_pyspinw_and_analytic():
    reg = Registry()
    sunny = reg.create("backend", "sunny", "afm_square")
    an = reg.create("backend", "analytic", "afm_square", lattice=(4.0, 4.0, 10.0))
    rng = np.random.default_rng(5)
    q = np.r_[np.c_[np.linspace(0.05, 1.6, 20), np.linspace(0.05, 1.6, 20), np.zeros(20)], rng.uniform(-1, 1, (10, 3))]
    s, a = sunny.modes(PILOT, q), an.modes(PILOT, q)
    on = np.abs(s.energies - a.energies) < 1e-7
    assert on.any(1).all()
    np.testing.assert_allclose((s.weights * on).sum(1), a.weights[:, 0], rtol=1e-6)
    f = reg.create("backend", "sunny", "custom", description=str(ROOT / "examples" / "descriptions" / "pyspinw_afm.toml"))
    np.testing.assert_allclose(np.sort(f.modes(PILOT, q).energies, 1), np.sort(s.energies, 1), atol=1e-9)


def test_grown_description_translation_matrices_symmetry_and_conventions():
    """Exchange matrices (with the space group's images), plane / K / matrix single-ion terms and the
    classical convention reach Sunny as 3x3 matrices and explicit quadratic forms."""
    root = Path(__file__).resolve().parents[2]
    d, _, _ = sb.resolve("custom", description=str(root / "examples" / "descriptions" / "tutorials" / "sw09_kagome_dm.toml"))
    with pytest.raises(ConfigError, match="ground_state"):
        sb.sunny_commands(d, {"J": 1.0, "Dz": -0.08})        # Sunny takes the order as given
    desc = d.model_dump()
    desc.update(ground_state="given")
    d, _, _ = sb.resolve("custom", description=desc)
    cmds = sb.sunny_commands(d, {"J": 1.0, "Dz": -0.08})
    ex = [c for c in cmds if c["fn"] == "set_exchange!"]
    assert len(ex) == 6                                       # every image of the representative, in P1
    for c, b in zip(ex, d.bonds()):
        M = np.array([[float(x) for x in row.split()] for row in c["args"][1]["julia"].strip("[]").split(";")])
        np.testing.assert_allclose(M, d.bond_matrix(b, {"J": 1.0, "Dz": -0.08}), atol=1e-15)
    # classical YVO3: -K1 S_x^2 goes to Sunny's :dipole divided by (1 - 1/(2S)) (S = 1/2: refused, no quadrupole)
    y, _, _ = sb.resolve("custom", description=str(root / "examples" / "descriptions" / "tutorials" / "sw14_yvo3.toml"))
    ydesc = y.model_dump()
    ydesc.update(ground_state="given", sites=[dict(s, S=1.5) for s in ydesc["sites"]])
    y, _, _ = sb.resolve("custom", description=ydesc)
    p = dict(Jab=2.6, Jc=3.1, delta=0.35, K1=0.90, K2=0.97, d=1.15)
    on = [c for c in sb.sunny_commands(y, p) if c["fn"] == "set_onsite_coupling!"]
    f = 1 - 1 / 3
    assert [c["args"][1]["julia"] for c in on] == [f"S -> {-0.9 / f!r}*S[1]*S[1]"] * 2
    ydesc.update(sites=[dict(s, S=0.5) for s in ydesc["sites"]])
    y, _, _ = sb.resolve("custom", description=ydesc)
    with pytest.raises(ConfigError, match="no quadrupolar single-ion term"):
        sb.sunny_commands(y, p)
