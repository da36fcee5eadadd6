"""PySpinW backend on the real pyspinw (Rust core): agreement with the analytic models, supercell
intensities, the AFM chain presets, user descriptions (table, .toml, .py) and their errors."""
from pathlib import Path

import numpy as np
import pytest

from tasai.config import ObservationConfig
from tasai.errors import ConfigError
from tasai.physics.observation import ObservationModel
from tasai.plugins import Registry

try:  # through the backend: it imports pyspinw's calculation without its Qt viewer when Qt is absent
    from tasai_plugins.backends.pyspinw_backend import _import_pyspinw
    _import_pyspinw()
except Exception as exc:  # noqa: BLE001
    pytest.skip(f"pyspinw not importable: {exc}", allow_module_level=True)

ROOT = Path(__file__).resolve().parents[2]
PILOT = dict(J1=1.25, J2=0.20, D=0.020, S=2.5)
LAT = (4.0, 4.0, 10.0)


@pytest.fixture(scope="module")
def reg():
    return Registry()


@pytest.fixture(scope="module")
def afm(reg):
    return reg.create("backend", "pyspinw", "afm_square")


@pytest.fixture(scope="module")
def points():
    rng = np.random.default_rng(11)
    H = np.linspace(0.013, 1.69, 40)
    return {"hh0": np.c_[H, H, 0 * H], "general": rng.uniform(-1.6, 1.6, (40, 3))}


def _omega_afm(p, q):
    S, J1, J2, D = p["S"], p["J1"], p["J2"], p["D"]
    ch, ck = np.cos(2 * np.pi * q[:, 0]), np.cos(2 * np.pi * q[:, 1])
    A = 4 * S * J1 - 4 * S * J2 * (1 - ch * ck) + D * (2 * S - 1)
    B = 4 * S * J1 * 0.5 * (ch + ck)
    return np.sqrt(A * A - B * B)


@pytest.mark.parametrize("cut", ["hh0", "general"])
@pytest.mark.parametrize("p", [PILOT, dict(J1=5.3, J2=0.6, D=0.28, S=1.0)])
def test_fm_matches_analytic(reg, points, cut, p):
    q = points[cut]
    ps = reg.create("backend", "pyspinw", "fm_square", lattice=LAT).modes(p, q)
    an = reg.create("backend", "analytic", "fm_square", lattice=LAT).modes(p, q)
    assert ps.energies.shape == (len(q), 1)
    np.testing.assert_allclose(ps.energies, an.energies, rtol=0, atol=1e-8)
    np.testing.assert_allclose(ps.weights / ps.weights[0], an.weights / an.weights[0], rtol=1e-6)
    np.testing.assert_allclose(ps.weights, an.weights, rtol=1e-6)   # same unit: S_perp/(S/2)


@pytest.mark.parametrize("cut", ["hh0", "general"])
def test_afm_matches_analytic_in_the_supercell(reg, afm, points, cut):
    q = points[cut]
    ps = afm.modes(PILOT, q)
    an = reg.create("backend", "analytic", "afm_square", lattice=LAT).modes(PILOT, q)
    assert ps.energies.shape == (len(q), 4)                  # 2x2 supercell: 4 E > 0 modes
    # the folded spectrum: omega(Q) twice and omega(Q + (1/2, 0, 0)) twice
    fold = np.sort(np.c_[_omega_afm(PILOT, q), _omega_afm(PILOT, q), _omega_afm(PILOT, q + [0.5, 0, 0]),
                         _omega_afm(PILOT, q + [0.5, 0, 0])], 1)
    np.testing.assert_allclose(np.sort(ps.energies, 1), fold, rtol=0, atol=1e-8)
    on = np.abs(ps.energies - an.energies) < 1e-7
    w_on = (ps.weights * on).sum(1)
    np.testing.assert_allclose(w_on, an.weights[:, 0], rtol=1e-6)       # S_perp per spin, incl. S/2
    np.testing.assert_allclose(w_on / w_on[0], an.weights[:, 0] / an.weights[0, 0], rtol=1e-6)
    assert (ps.weights * ~on).sum(1).max() < 1e-9 * an.weights.max()    # folded copies carry no weight


def test_afm_gapless_goldstone_points_agree_and_are_finite(reg, afm):
    p = dict(PILOT, D=0.0)
    H = np.array([0.5, 1.0, 1.5, 0.501, 0.5004, 0.75])
    q = np.c_[H, H, 0 * H]
    ps = afm.modes(p, q)
    an = reg.create("backend", "analytic", "afm_square").modes(p, q)
    assert np.all(np.isfinite(ps.weights)) and np.all(np.isfinite(ps.energies))
    np.testing.assert_allclose(ps.weights.sum(1), an.weights[:, 0], rtol=1e-4, atol=1e-6)


def test_observation_intensities_agree(reg, afm, points):
    cfg = ObservationConfig(amplitude=100, background=0.5, temperature=5.0, form_factor="Fe3+", lattice=LAT,
                            lineshape="gaussian")
    q = np.repeat(points["hh0"][::4], 5, 0)
    E = np.tile([1.0, 3.0, 6.0, 9.0, 10.5], len(q) // 5)
    sig = np.full(len(E), 0.6)
    a = ObservationModel(reg.create("backend", "analytic", "afm_square"), cfg).intensity(PILOT, q, E, sig)
    b = ObservationModel(afm, cfg).intensity(PILOT, q, E, sig)
    np.testing.assert_allclose(b, a, rtol=1e-6)


def _chain(p, h):
    S, J, D = 1.0, p["J1"], p.get("D", 0.0)
    A, B = 2 * S * J + D * (2 * S - 1), 2 * S * J * np.cos(2 * np.pi * h)
    w = np.sqrt(A * A - B * B)
    return w, S / 2 * (A - B) / w


@pytest.mark.parametrize("model,p", [("blind_pyspinw_single", dict(J1=2.5)),
                                     ("blind_pyspinw_gapped", dict(J1=3.5, D=0.3))])
def test_blind_chain_presets(reg, model, p):
    m = reg.create("backend", "pyspinw", model)
    assert m.param_names == tuple(p)
    H = np.r_[np.linspace(0.02, 0.46, 12), np.linspace(0.54, 0.98, 12)]
    for k in (0.0, 0.3):
        q = np.c_[H, np.full_like(H, k), 0 * H]
        md = m.modes(p, q)
        w, wt = _chain(p, H)
        assert md.energies.shape == (len(H), 2)
        on = np.abs(md.energies - w[:, None]) < 1e-7
        assert on.any(1).all()
        np.testing.assert_allclose((md.weights * on).sum(1), wt, rtol=1e-6)
    at_k = m.modes(p, np.array([[0.5, 0, 0], [0.5, 0.2, 0.1], [1.0, 0, 0]]))
    assert np.all(np.isfinite(at_k.weights)) and np.all(np.isfinite(at_k.energies))
    if "D" not in p:   # gapless: the weight at k = 1/2 is capped by the q_res floor 2 pi S J1 q_res
        floor = 2 * np.pi * p["J1"] * 0.01
        assert at_k.weights[0].sum() == pytest.approx(0.5 * 4 * p["J1"] / floor, rel=1e-3)
    if "D" in p:
        assert m.modes(p, np.array([[0.5, 0, 0]])).energies.min() == pytest.approx(
            np.sqrt(0.3 * (4 * 3.5 + 0.3)), rel=1e-8)     # gap sqrt(D(2S-1) (4SJ + D(2S-1))), S = 1


def test_description_file_and_table_equal_preset(reg, afm, points):
    q = points["general"]
    ref = afm.modes(PILOT, q)
    path = ROOT / "examples" / "descriptions" / "pyspinw_afm.toml"
    from_file = reg.create("backend", "pyspinw", "custom", description=str(path))
    assert from_file.param_names == ("J1", "J2", "D", "S")
    np.testing.assert_allclose(from_file.modes(PILOT, q).energies, ref.energies, atol=1e-10)
    np.testing.assert_allclose(from_file.modes(PILOT, q).weights, ref.weights, rtol=1e-9, atol=1e-12)
    # explicit supercell + moments instead of a propagation vector, fixed S, and a negated parameter
    table = {"lattice": [4, 4, 10], "params": ["J1", "J2", "mD"], "supercell": [2, 2, 1],
             "sites": [{"name": "Fe", "S": 2.5}],
             "moments": [{"site": "Fe", "cell": [1, 0, 0], "direction": [0, 0, -1]},
                         {"site": "Fe", "cell": [0, 1, 0], "direction": [0, 0, -1]}],
             "couplings": [{"sites": ["Fe", "Fe"], "offset": o, "J": j} for o, j in
                           (([1, 0, 0], "J1"), ([0, 1, 0], "J1"), ([1, 1, 0], "J2"), ([1, -1, 0], "J2"))],
             "anisotropy": [{"site": "Fe", "D": "-mD"}]}
    m = reg.create("backend", "pyspinw", "custom", description=table)
    got = m.modes(dict(J1=1.25, J2=0.2, mD=-0.02), q)
    np.testing.assert_allclose(np.sort(got.energies, 1), np.sort(ref.energies, 1), atol=1e-10)
    np.testing.assert_allclose(got.weights.sum(1), ref.weights.sum(1), rtol=1e-9)


def test_description_python_file(reg, tmp_path):
    f = tmp_path / "chain.py"
    f.write_text("DESCRIPTION = dict(lattice=[3, 3, 6], params=['J'], sites=[dict(name='A', S=1.0)],\n"
                 "                   couplings=[dict(sites=['A', 'A'], offset=[1, 0, 0], J='-J')])\n")
    m = reg.create("backend", "pyspinw", "custom", description=str(f))
    h = np.linspace(0.05, 0.95, 7)
    md = m.modes(dict(J=2.0), np.c_[h, 0 * h, 0 * h])   # FM chain: omega = 2 S J (1 - cos 2 pi h)
    np.testing.assert_allclose(md.energies[:, 0], 4.0 * (1 - np.cos(2 * np.pi * h)), atol=1e-10)
    np.testing.assert_allclose(md.weights[:, 0], 0.5, rtol=1e-6)                  # S/2 per spin


def test_cache_builds_once_per_parameter_set(reg):
    m = reg.create("backend", "pyspinw", "afm_square", cache_size=2)
    q = np.array([[0.3, 0.3, 0.0]])
    m.modes(PILOT, q)
    m.modes(PILOT, q)
    assert m.builds == 1
    m.modes(dict(PILOT, J1=1.3), q)
    m.modes(dict(PILOT, J1=1.4), q)
    m.modes(dict(PILOT, J1=1.4), q)
    assert m.builds == 3 and len(m._cache) == 2


@pytest.mark.parametrize("desc,key,msg", [
    ({"lattice": [4, 4], "sites": [{"name": "A", "S": 1}]}, "description.lattice", "3 lengths"),
    ({"lattice": [4, 4, 4], "sites": [{"name": "A", "S": 1}], "params": ["J"],
      "couplings": [{"sites": ["A", "B"], "J": "J"}]}, "description", "unknown site 'B'"),
    ({"lattice": [4, 4, 4], "sites": [{"name": "A", "S": 1}],
      "couplings": [{"sites": ["A", "A"], "offset": [1, 0, 0], "J": "J"}]}, "description", "not listed in params"),
    ({"lattice": [4, 4, 4], "sites": [{"name": "A", "S": 1}], "params": ["J", "K"],
      "couplings": [{"sites": ["A", "A"], "offset": [1, 0, 0], "J": "J"}]}, "description", "used by no site"),
    ({"lattice": [4, 4, 4], "sites": [{"name": "A", "S": 1}], "propagation": [1 / 3, 0, 0]},
     "description", "components must be 0 or 1/2"),
    ({"lattice": [4, 4, 4], "sites": [{"name": "A", "S": 1, "colour": "red"}]}, "description.sites.0.colour",
     "Extra inputs"),
])
def test_bad_descriptions(reg, desc, key, msg):
    with pytest.raises(ConfigError, match=msg) as ei:
        reg.create("backend", "pyspinw", "custom", description=desc)
    assert ei.value.key.startswith("backend_options." + key)


def test_bad_models_and_params(reg, afm, tmp_path):
    with pytest.raises(ConfigError, match="needs a description"):
        reg.create("backend", "pyspinw", "custom")
    with pytest.raises(ConfigError, match="unknown pyspinw model 'triangle'"):
        reg.create("backend", "pyspinw", "triangle")
    with pytest.raises(ConfigError, match="does not exist"):
        reg.create("backend", "pyspinw", "custom", description=str(tmp_path / "missing.toml"))
    with pytest.raises(ConfigError, match=r"params\.J2"):
        afm.check_params(dict(PILOT, J2=0.9))
    md = afm.modes(dict(PILOT, J2=0.9), np.array([[0.3, 0.3, 0.0]]))
    assert np.all(md.weights == 0) and np.all(np.isfinite(md.energies))
    with pytest.raises(ConfigError, match=r"params\.S"):
        afm.modes(dict(PILOT, S=-1.0), np.array([[0.3, 0.3, 0.0]]))
    with pytest.raises(ConfigError, match=r"needs parameters \['D'\]"):
        afm.modes(dict(J1=1.0, J2=0.0, S=1.0), np.array([[0.3, 0.3, 0.0]]))


def test_pyspinw_is_imported_only_by_the_factory():
    import subprocess
    import sys
    code = ("import sys; from tasai.plugins import Registry; r = Registry(); r.get('backend', 'pyspinw'); "
            "assert 'pyspinw' not in sys.modules, 'registry build imported pyspinw'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_missing_pyspinw_is_a_clear_error(reg, monkeypatch):
    import sys
    from tasai.errors import MissingDependencyError
    monkeypatch.setitem(sys.modules, "pyspinw", None)
    with pytest.raises(MissingDependencyError, match=r"backend 'pyspinw' needs the pyspinw package \(pip install "
                                                     r"'pyspinw==1.1.0b2'"):
        reg.create("backend", "pyspinw", "afm_square")


_BLOCK = """
import importlib.abc, sys
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        top = name.split('.')[0]
        if top in ('PySide6', 'shiboken6', 'OpenGL', 'imageio'):
            if KIND == 'missing':
                raise ModuleNotFoundError('No module named ' + repr(name), name=name)
            raise ImportError('libGL.so.1: cannot open shared object file: No such file or directory')
sys.meta_path.insert(0, Block())
"""


@pytest.mark.parametrize("kind", ["missing", pytest.param("unloadable", marks=pytest.mark.slow)])
def test_pyspinw_computes_without_its_qt_viewer(kind):
    """The test install leaves out pyspinw's Qt viewer (PySide6, PyOpenGL, imageio): the backend still
    imports pyspinw's calculation - also where Qt is installed but cannot load (no libGL) - and computes
    exactly what this process computes; the viewer stand-in says what is missing."""
    import subprocess
    import sys
    code = f"KIND = {kind!r}\n" + _BLOCK + """
import numpy as np
from tasai.plugins import Registry
reg = Registry()
q = np.array([[0.6, 0.6, 0.0], [0.8, 0.8, 0.0]])
p = {"J1": 1.25, "J2": 0.2, "D": 0.02, "S": 2.5}
sw = reg.create("backend", "pyspinw", "afm_square").modes(p, q)
assert not any(m.split('.')[0] in ('PySide6', 'OpenGL', 'imageio') for m in sys.modules), 'a GUI module loaded'
import pyspinw
try:
    pyspinw.view(None)
except RuntimeError as exc:
    assert 'viewer needs PySide6' in str(exc)
else:
    raise AssertionError('the viewer stand-in did not refuse')
import json
print(json.dumps({"E": sw.energies.tolist(), "W": sw.weights.tolist()}))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    import json
    got = json.loads(r.stdout.strip().splitlines()[-1])
    q = np.array([[0.6, 0.6, 0.0], [0.8, 0.8, 0.0]])
    ref = Registry().create("backend", "pyspinw", "afm_square").modes({"J1": 1.25, "J2": 0.2, "D": 0.02, "S": 2.5}, q)
    np.testing.assert_allclose(got["E"], ref.energies, rtol=1e-12, atol=1e-12)   # the same calculation
    np.testing.assert_allclose(got["W"], ref.weights, rtol=1e-12, atol=1e-12)
