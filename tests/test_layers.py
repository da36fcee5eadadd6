"""The kernel's folders are layers: a module imports only its own layer and the layers below it.

Bottom to top: the shared vocabulary (tasai/*.py: config, errors, messages, the instrument interface, plugin
specs and registry), physics, planning and inference, data, run, integrations; bench and commands sit on top
(and nothing below imports commands, the CLI layer).  Lazy imports inside functions count too.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KERNEL = ROOT / "tasai"

BELOW = {
    "vocabulary": set(),
    "physics": {"vocabulary"},
    "planning": {"vocabulary", "physics"},
    "inference": {"vocabulary", "physics"},
    "data": {"vocabulary", "physics", "planning", "inference"},
    "run": {"vocabulary", "physics", "planning", "inference", "data"},
    "integrations": {"vocabulary", "physics", "planning", "inference", "data", "run"},
    "bench": {"vocabulary", "physics", "planning", "inference", "data", "run", "integrations"},
}
# the faces: they re-export or dispatch to everything
FACES = {"api", "cli", "__main__", "__init__"}


def layer_of(module: str) -> str | None:
    """``tasai.physics.tas`` -> ``physics``; ``tasai.config`` -> ``vocabulary``; faces -> None."""
    parts = module.split(".")
    if parts[0] != "tasai":
        return None
    if len(parts) == 1:
        return None
    if (KERNEL / parts[1]).is_dir():
        return parts[1]
    return None if parts[1] in FACES else "vocabulary"


def imports(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}:{node.lineno}: relative import; the kernel imports absolutely"
            if node.module:
                if node.module == "tasai":
                    out += [(node.lineno, f"tasai.{a.name}") for a in node.names
                            if (KERNEL / f"{a.name}.py").exists() or (KERNEL / a.name).is_dir()]
                else:
                    out.append((node.lineno, node.module))
    return out


def violations() -> list[str]:
    bad = []
    for path in sorted(KERNEL.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        here = layer_of(".".join(rel.parts).removesuffix(".__init__"))
        if here is None or here == "commands":
            continue
        for line, target in imports(path):
            parts = target.split(".")
            if parts[0] != "tasai" or len(parts) == 1:
                continue
            if parts[1] in FACES:
                bad.append(f"{rel}.py:{line} ({here}) imports {target} (a face)")
                continue
            there = layer_of(target)
            if there != here and there not in BELOW.get(here, set()):
                bad.append(f"{rel}.py:{line} ({here}) imports {target} ({there})")
    return bad


def test_every_import_points_down_the_layers():
    assert violations() == []


def test_the_guard_sees_an_upward_import(tmp_path, monkeypatch):
    fake = tmp_path / "tasai"
    (fake / "physics").mkdir(parents=True)
    (fake / "run").mkdir()
    (fake / "physics" / "x.py").write_text("def f():\n    from tasai.run.controller import Controller\n")
    (fake / "config.py").write_text("from tasai.physics import tas\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    monkeypatch.setattr(sys.modules[__name__], "KERNEL", fake)
    got = violations()
    assert any("physics/x.py:2" in v and "tasai.run.controller" in v for v in got), got
    assert any("config.py:1" in v and "(vocabulary) imports tasai.physics" in v for v in got), got
