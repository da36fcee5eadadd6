"""`.ci/run` runs the README's two commands verbatim: the main job in a fresh venv with the base install
only, then the test command; and the slow tests; any failing step makes it exit non-zero."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).parent.parent


def _readme_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    part = text.split("## Two commands", 1)[1].split("\n## ", 1)[0]
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", part, re.S)]


def test_ci_runs_the_readme_commands_verbatim():
    main_job, tests = _readme_commands()
    assert main_job == "pip install -e . && tasai run"
    ci = (ROOT / ".ci" / "run").read_text()
    lines = [ln.strip() for ln in ci.splitlines()]
    assert main_job in lines and tests in lines
    assert lines.index(main_job) < lines.index(tests) < next(i for i, ln in enumerate(lines) if ln.startswith("python -m pytest -q -m 'slow"))
    # the main job runs in its own fresh venv (no --system-site-packages), before anything is installed
    assert 'python -m venv "$base_venv"' in ci and "system-site-packages" not in ci
    assert ci.index('python -m venv "$base_venv"') < ci.index(main_job) < ci.index(tests)
    # the test command runs in a second fresh venv (a new user's: venv's bundled setuptools, no site packages)
    assert ci.index('python -m venv "$test_venv"') < ci.index('source "$test_venv/bin/activate"') < ci.index(tests)
    # honest exit code: every step's failure is recorded and returned
    assert ci.count("fail ") >= 4 and ci.rstrip().endswith('exit "$status"') and "set -e" not in ci
