"""The code base is ruff-clean under the project's configuration (pyproject.toml [tool.ruff]).

Runs in the README's test command, so CI lints every submission with the ruff version the test
extras install."""
from __future__ import annotations

import subprocess
import sys

from conftest import REPO


def test_ruff_check_is_clean():
    run = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache",
                          "--output-format", "concise", str(REPO)],
                         capture_output=True, text=True, cwd=REPO)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
