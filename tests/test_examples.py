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
    """The README's TOML blocks validate as part of a config and its shell lines parse with tasai's CLI."""
    import re
    import shlex

    from tasai.bench.ghost_optic import load_example
    from tasai.cli import build_parser
    from tasai.config import load_config
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    blocks = re.findall(r"```toml\n(.*?)```", text, re.S)
    assert any("llm_committee" in b for b in blocks)
    for b in blocks:
        doc = tomllib.loads(b)
        if "audit" not in doc:
            continue
        raw = load_example("pilot", None)
        raw["audit"] = {**raw.get("audit", {}), **doc["audit"]}
        cfg, _ = load_config(data=raw)
        assert [m.provider for m in cfg.audit.committee.members]
    parser = build_parser()
    lines = [ln.split("#")[0].strip() for b in re.findall(r"```bash\n(.*?)```", text, re.S) for ln in b.splitlines()]
    cmds = [shlex.split(ln)[1:] for ln in lines if ln.startswith("tasai ")]
    assert len(cmds) >= 4
    for argv in cmds:
        parser.parse_args(argv)          # exits 2 (SystemExit) on an unknown command or option
