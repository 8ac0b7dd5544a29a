"""The README's Quickstart is what CI runs: exactly two commands, the second one is the test run."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def quickstart(which):
    return subprocess.run([sys.executable, str(ROOT / ".ci" / "quickstart.py"), which],
                          capture_output=True, text=True, check=True).stdout.strip()


def test_quickstart_has_the_demo_and_the_tests():
    demo, tests = quickstart("demo"), quickstart("test")
    assert "pip install ." in demo and demo.endswith("codeps-jax demo")
    assert ".[test,torch]" in tests and "pytest" in tests


def test_ci_runs_the_readme_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "quickstart.py test" in ci and 'bash -c "set -eo pipefail; $cmd"' in ci


def test_console_script_is_declared():
    assert 'codeps-jax = "codeps_jax.cli:main"' in (ROOT / "pyproject.toml").read_text()
