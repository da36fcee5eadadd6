"""The public plugin API (``tasai.api``): the built-in plugins import tasai only through it and never each
other, every public name resolves and is documented, and the scan that enforces this catches what it
should."""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

import tasai.api as api

ROOT = Path(__file__).parent.parent
PLUGINS = ROOT / "plugins"
PUBLIC = "tasai.api"

def _plugin_module(module: str | None, level: int, here: Path) -> Path | None:
    """The plugins/ file an import names (relative or ``tasai_plugins.*``), or None."""
    if level:
        base = here.parent
        for _ in range(level - 1):
            base = base.parent
        parts = (module or "").split(".") if module else []
    elif module and (module == "tasai_plugins" or module.startswith("tasai_plugins.")):
        base, parts = PLUGINS, module.split(".")[1:]
    else:
        return None
    target = base.joinpath(*parts) if parts else base
    return target.with_suffix(".py") if target.with_suffix(".py").exists() else target / "__init__.py"


def scan(source: str, path: Path) -> tuple[list[str], set[tuple[str, str]]]:
    """Problems with a plugin module's imports, and the sibling plugin modules it imports.

    A problem is: importing a tasai module other than ``tasai.api`` (``import tasai.x``, ``from tasai.x
    import``, ``from tasai import x``), a name ``tasai.api`` does not export, or an absolute
    ``import tasai_plugins...``.  Imports of other plugin modules are returned as (this, other) pairs."""
    problems: list[str] = []
    siblings: set[tuple[str, str]] = set()
    rel = path.relative_to(PLUGINS).as_posix() if path.is_relative_to(PLUGINS) else path.name
    for node in ast.walk(ast.parse(source)):
        where = f"{rel}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "tasai" or a.name.startswith("tasai."):
                    if a.name != PUBLIC:
                        problems.append(f"{where}: import {a.name} (import from {PUBLIC})")
                elif a.name.startswith("tasai_plugins"):
                    problems.append(f"{where}: import {a.name} (plugins never import each other)")
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            names = [a.name for a in node.names]
            if node.level == 0 and (mod == "tasai" or mod.startswith("tasai.")):
                if mod != PUBLIC:
                    problems.append(f"{where}: from {mod} import {', '.join(names)} (import from {PUBLIC})")
                    continue
                for n in names:
                    if n not in api.__all__:
                        problems.append(f"{where}: {n} is not part of {PUBLIC}.__all__")
                continue
            target = _plugin_module(mod, node.level, path)
            if target is None:
                continue
            other = target.relative_to(PLUGINS).as_posix() if target.is_relative_to(PLUGINS) else str(target)
            if other != rel:
                siblings.add((rel, other))
    return problems, siblings


def _plugin_files() -> list[Path]:
    return sorted(p for p in PLUGINS.rglob("*.py"))


def test_plugins_import_only_the_public_api():
    problems, siblings = [], set()
    for path in _plugin_files():
        p, s = scan(path.read_text(), path)
        problems += p
        siblings |= s
    assert not problems, "plugins import tasai only from tasai.api:\n" + "\n".join(problems)
    assert not siblings, ("plugins never import each other (move what they share into the kernel and export it "
                          "from tasai.api):\n" + "\n".join(f"{a} imports {b}" for a, b in sorted(siblings)))


@pytest.mark.parametrize("source, expected", [
    ("from tasai.config import validate_options", "from tasai.config import validate_options"),
    ("import tasai.physics.backend", "import tasai.physics.backend"),
    ("from tasai import noise", "from tasai import noise"),
    ("def f():\n    from tasai.plugins import default_registry", "from tasai.plugins import default_registry"),
    ("from tasai.api import _raise_pydantic", "_raise_pydantic is not part of tasai.api.__all__"),
    ("from tasai.api import build_driver_secretly", "build_driver_secretly is not part of"),
    ("import tasai_plugins.backends.analytic", "plugins never import each other"),
])
def test_scan_catches_private_imports(source, expected):
    problems, _ = scan(source, PLUGINS / "backends" / "probe.py")
    assert any(expected in p for p in problems), problems


def test_scan_passes_public_imports_and_reports_siblings():
    src = "from tasai.api import ForwardModel, Modes, hookimpl\nfrom .analytic import make\nimport numpy as np\n"
    problems, siblings = scan(src, PLUGINS / "backends" / "probe.py")
    assert problems == []
    assert siblings == {("backends/probe.py", "backends/analytic.py")}


@pytest.mark.parametrize("source, other", [
    ("from .basic import taken_mask", "policies/basic.py"),
    ("from . import basic", "policies/__init__.py"),
    ("from ..sequencers.basic import GreedySequencer", "sequencers/basic.py"),
    ("def f():\n    from tasai_plugins.backends.pyspinw_backend import make", "backends/pyspinw_backend.py"),
])
def test_scan_reports_every_form_of_cross_plugin_import(source, other):
    _, siblings = scan(source, PLUGINS / "policies" / "probe.py")
    assert siblings == {("policies/probe.py", other)}


def test_every_public_name_resolves_once_and_is_grouped():
    assert len(api.__all__) == len(set(api.__all__))
    for name in api.__all__:
        assert hasattr(api, name), name
    assert not [n for n in api.__all__ if n.startswith("_")]


def test_public_api_is_documented():
    doc = (ROOT / "docs" / "plugin_hooks.md").read_text()
    section = doc.split("## The public API", 1)
    assert len(section) == 2, "docs/plugin_hooks.md has no '## The public API' section"
    listed = set(re.findall(r"`([A-Za-z_][A-Za-z0-9_]*)[`(]", section[1].split("\n## ", 1)[0]))
    missing = [n for n in api.__all__ if n not in listed]
    assert not missing, f"public names missing from docs/plugin_hooks.md: {missing}"


def test_top_level_aliases_are_the_public_objects():
    import tasai
    for name in tasai.__all__:
        if name != "__version__" and name != "hookspec":
            assert getattr(tasai, name) is getattr(api, name), name


def test_the_example_plugin_package_imports_only_the_public_api():
    files = sorted((ROOT / "examples" / "plugin-package").rglob("*.py"))
    assert len(files) >= 3
    problems = [p for f in files for p in scan(f.read_text(), f)[0]]
    assert not problems, problems
