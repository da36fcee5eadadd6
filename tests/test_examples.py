from pathlib import Path

import pytest

from tasai.config import load_config

ROOT = Path(__file__).parent.parent


def test_examples_pilot_is_the_builtin():
    assert (ROOT / "examples" / "pilot.toml").read_text() == (ROOT / "tasai" / "configs" / "pilot.toml").read_text()


@pytest.mark.parametrize("path", sorted((ROOT / "examples").glob("*.toml")), ids=lambda p: p.name)
def test_every_example_validates(path):
    load_config(path)
