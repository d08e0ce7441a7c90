"""The README is the first screen: at most 150 lines, with the two set-up
commands that ``.ci/run`` runs; and no issue numbers anywhere in the tree."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SETUP = ("python3 -m venv .venv && .venv/bin/pip install -e . && .venv/bin/onlinecal demo",
         "python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && "
         ".venv/bin/python -m pytest -q")


def test_the_readme_fits_150_lines_and_keeps_the_two_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 150, len(lines)
    for command in SETUP:
        assert command in lines, command


def test_no_issue_numbers_in_the_tree():
    """Every file git tracks or would add (outside .git and ignored ones,
    such as .venv), as ``grep -rniE "issue ?[0-9]"`` would read it."""
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                            cwd=ROOT, capture_output=True, text=True, check=True).stdout
    pattern = re.compile(rb"issue ?[0-9]", re.IGNORECASE)
    hits = [name for name in listed.splitlines()
            if (ROOT / name).is_file() and pattern.search((ROOT / name).read_bytes())]
    assert hits == []
