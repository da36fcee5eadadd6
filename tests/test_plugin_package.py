"""The example third-party distribution (``examples/plugin-package/``) installed with pip, found through
its entry points by the tasai under test, and used for a real experiment; and the nearest-name
suggestions an author meets when a config misspells one of its names."""
from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
PACKAGE = ROOT / "examples" / "plugin-package"


def _setuptools_builds_wheels() -> bool:
    """The installed setuptools can build the example's wheel without build isolation: it meets the example's
    ``build-system.requires`` (setuptools>=69) and has a ``bdist_wheel`` command (its own since 70.1, else
    the ``wheel`` package's).  A fresh venv's bundled setuptools 65 has neither: pip then builds in an
    isolated environment (downloading setuptools) instead of failing with "invalid command 'bdist_wheel'"."""
    if importlib.util.find_spec("setuptools") is None:
        return False
    from importlib.metadata import version
    try:
        major, minor = (int(x) for x in version("setuptools").split(".")[:2])
    except ValueError:
        return False
    if (major, minor) < (69, 0):
        return False
    return (major, minor) >= (70, 1) or importlib.util.find_spec("wheel") is not None


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """pip-installs a copy of the example package into its own target folder (the source tree stays
    clean); returns the environment that puts it on the path of the tasai under test."""
    tmp = tmp_path_factory.mktemp("plugin-package")
    src = tmp / "src"
    shutil.copytree(PACKAGE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    site = tmp / "site"
    cmd = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site), str(src)]
    if _setuptools_builds_wheels():
        cmd.insert(5, "--no-build-isolation")  # build with the installed setuptools: no download
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join([str(site)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env.pop("TASAI_DISABLE_PLUGIN_AUTOLOAD", None)
    return env, src


def _tasai(env, *args, cwd=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "tasai", *args], capture_output=True, text=True, env=env,
                          cwd=cwd, timeout=timeout)


def test_entry_points_are_found(installed):
    env, _ = installed
    p = _tasai(env, "plugins", "--json")
    assert p.returncode == 0, p.stderr
    rows = {(r["kind"], r["name"]): r for r in json.loads(p.stdout)}
    chain, box = rows[("backend", "chain")], rows[("instrument", "box_tas")]
    assert chain["distribution"] == box["distribution"] == "tasai-example-chain"
    assert chain["plugin"] == "example_chain" and box["plugin"] == "example_box_tas"
    assert chain["models"] == ["fm_chain"]
    assert set(box["options"]) == {"fwhm_e", "q_max", "seed"}


def test_a_real_experiment_with_the_installed_plugins(installed, tmp_path):
    env, src = installed
    out = tmp_path / "run"
    p = _tasai(env, "run", str(src / "chain.toml"), "--out", str(out), cwd=tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_measurements"] == 40
    assert summary["leader"] == "gapped"   # the truth has a gap of 0.8 meV
    fit = summary["models"]["gapped"]["params"]
    assert fit["J"]["value"] == pytest.approx(1.0, abs=0.05)
    assert fit["Delta"]["value"] == pytest.approx(0.8, abs=0.1)
    log = (out / "log.jsonl").read_text()
    assert log.count('"box-tas-example"') >= 40   # every measurement came from the example driver


@pytest.mark.parametrize("override, expected", [
    ("instrument.driver=box_ts", "Unknown instrument driver 'box_ts'. Did you mean 'box_tas'?"),
    ("truth.backend=chian", "Unknown forward backend 'chian'. Did you mean 'chain'?"),
    ("instrument.options.fwhm=0.3", "instrument.options.fwhm: unknown key. Did you mean 'fwhm_e'?"),
    ("truth.model=fm_chian", "unknown chain model 'fm_chian'; Did you mean 'fm_chain'?"),
    ("run.budgte=10", "run.budgte: unknown key. Did you mean 'budget'?"),
])
def test_misspelled_names_suggest_the_nearest(installed, tmp_path, override, expected):
    env, src = installed
    p = _tasai(env, "run", str(src / "chain.toml"), "--set", override, "--out", str(tmp_path / "r"), cwd=tmp_path)
    assert p.returncode == 2, p.stdout + p.stderr
    assert expected in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "r").exists()   # a bad name fails before any run folder exists
