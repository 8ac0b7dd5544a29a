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


def test_the_readme_command_leaves_out_the_slow_tests_and_ci_runs_them_after_it():
    import shlex
    import tomllib

    options = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    addopts = shlex.split(options["addopts"])
    assert addopts[addopts.index("-m") + 1] == "not slow" and "-ra" in addopts
    assert any(m.startswith("slow:") for m in options["markers"])
    lines = [l.strip() for l in (ROOT / ".ci" / "run").read_text().splitlines()]
    readme_run = lines.index('bash -c "set -eo pipefail; $cmd"')
    assert "python -m pytest -m slow" in lines[readme_run + 1:]


def test_console_script_is_declared():
    assert 'codeps-jax = "codeps_jax.cli:main"' in (ROOT / "pyproject.toml").read_text()
