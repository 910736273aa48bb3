"""The README's promises about setting up: it starts with the two commands (demo, tests) and CI runs the second."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEMO = 'python -m pip install torch==2.13.0 && python -m pip install -e . && interact demo'
TESTS = 'python -m pip install torch==2.13.0 && python -m pip install -e ".[dev]" && python -m pytest'


def test_readme_starts_with_the_two_setup_commands():
    first_block = re.search(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), re.S).group(1)
    assert first_block.splitlines() == [DEMO, TESTS]


def test_ci_runs_the_readme_test_command():
    assert (ROOT / ".ci" / "run").read_text().splitlines()[-1] == TESTS


def test_readme_states_the_times_and_the_install_size():
    text = (ROOT / "README.md").read_text()
    quick = " ".join(text[text.index("## Quickstart"):text.index("## Commands")].split())
    assert "**How long.**" in quick and "first run after installing" in quick and "load average" in quick
    assert "**Install size.**" in quick and "--index-url https://download.pytorch.org/whl/cpu" in quick
