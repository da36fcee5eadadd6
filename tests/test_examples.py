import tomllib
from pathlib import Path

import pytest

from tasai.config import load_config

ROOT = Path(__file__).parent.parent


def test_examples_pilot_is_the_builtin():
    assert (ROOT / "examples" / "pilot.toml").read_text() == (ROOT / "tasai" / "configs" / "pilot.toml").read_text()


@pytest.mark.parametrize("path", sorted((ROOT / "examples").glob("*.toml")), ids=lambda p: p.name)
def test_every_example_validates(path):
    load_config(path)


def test_readme_snippets_are_real():
    """The README's (and docs/audit.md's) TOML blocks validate as part of a config and the README's shell lines
    parse with tasai's CLI."""
    import re
    import shlex

    from tasai.bench.ghost_optic import load_example
    from tasai.cli import build_parser
    from tasai.config import load_config
    root = Path(__file__).resolve().parents[1]
    text = (root / "README.md").read_text()
    blocks = re.findall(r"```toml\n(.*?)```", text, re.S)
    assert any("llm_committee" in b for b in blocks)
    audit_doc = re.findall(r"```toml\n(.*?)```", (root / "docs" / "audit.md").read_text(), re.S)
    assert len(audit_doc) == 3
    blocks += audit_doc
    for b in blocks:
        doc = tomllib.loads(b)
        if "audit" not in doc:
            continue
        raw = load_example("pilot", None)
        raw["audit"] = {**raw.get("audit", {}), **doc["audit"]}
        cfg, _ = load_config(data=raw)
        a = doc["audit"]
        assert [m.provider for m in cfg.audit.committee.members] == [m["provider"] for m in
                                                                     a.get("committee", {}).get("members", [])]
        assert [f.name for f in cfg.audit.menu.families] == [f["name"] for f in a.get("menu", {}).get("families", [])]
        assert cfg.audit.auditor == a["auditor"]
    parser = build_parser()
    lines = [ln.split("#")[0].strip() for b in re.findall(r"```bash\n(.*?)```", text, re.S) for ln in b.splitlines()]
    cmds = [shlex.split(ln)[1:] for ln in lines if ln.startswith("tasai ")]
    assert len(cmds) >= 4
    for argv in cmds:
        parser.parse_args(argv)          # exits 2 (SystemExit) on an unknown command or option
