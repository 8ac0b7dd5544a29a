"""The README's Quickstart is what CI runs: exactly two commands, the second one is the test run;
CI (.ci/run) runs that line and then the slow tests it leaves out; the console script it installs
starts the command line.

CI's script runs here in a sandbox: a copy of .ci/, README.md and pyproject.toml with a probe test
folder (one plain test, one marked slow), and a stand-in `python3 -m venv` whose environment's
`pip` only records its arguments and whose `python -m pytest` records them and runs the real
pytest (in this process's interpreter, one worker) on the probe tests.
"""

import os
import shlex
import shutil
import subprocess
import sys
import textwrap
from importlib.metadata import entry_points
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# `python3` on the sandbox's PATH: `-m venv DIR` makes a stand-in environment, anything else runs
# this process's interpreter (.ci/quickstart.py).
FAKE_PYTHON3 = textwrap.dedent("""\
    #!/usr/bin/env bash
    if [ "$1" = "-m" ] && [ "$2" = "venv" ]; then
        mkdir -p "$3/bin"
        printf 'export PATH="%s/bin:$PATH"\\n' "$(cd "$3" && pwd)" > "$3/bin/activate"
        cp "$FAKE_TOOL" "$3/bin/python" && cp "$FAKE_TOOL" "$3/bin/pip"
        exit 0
    fi
    exec "$REAL_PYTHON" "$@"
    """)
# The environment's `python` and `pip`: a line per call in $EVENTS; `python -m pytest` then runs
# pytest itself, in one process (-n 0: the worker count does not change the selection).
FAKE_TOOL = textwrap.dedent("""\
    #!/usr/bin/env bash
    printf '%q ' "$(basename "$0")" "$@" >> "$EVENTS"; echo >> "$EVENTS"
    if [ "$(basename "$0")" = python ] && [ "$1" = "-m" ] && [ "$2" = "pytest" ]; then
        shift 2
        exec "$REAL_PYTHON" -m pytest "$@" -n 0 -p no:cacheprovider
    fi
    exit 0
    """)
PROBE = textwrap.dedent("""\
    import os
    import pytest

    def _ran(name):
        with open(os.environ["EVENTS"], "a") as f:
            f.write(f"ran {name}\\n")
        assert os.environ.get("PROBE_FAIL") != name

    def test_plain():
        _ran("test_plain")
    """)
SLOW_PROBE = textwrap.dedent("""\

    @pytest.mark.slow
    def test_slow():
        _ran("test_slow")
    """)


def quickstart(which, root=ROOT):
    return subprocess.run([sys.executable, str(root / ".ci" / "quickstart.py"), which],
                          capture_output=True, text=True, check=True).stdout.strip()


def readme_test_commands():
    """The README's test line as the argv of each command it chains with `&&`."""
    commands, current = [], []
    for word in shlex.split(quickstart("test")):
        if word == "&&":
            commands.append(current)
            current = []
        else:
            current.append(word)
    return commands + [current]


def run_ci(tmp_path, *, slow_probe=True, fail=None):
    """.ci/run in the sandbox: (exit code, its output, the recorded events as argv lists)."""
    repo, bin_dir = tmp_path / "repo", tmp_path / "bin"
    shutil.copytree(ROOT / ".ci", repo / ".ci")
    for name in ("README.md", "pyproject.toml"):
        shutil.copy(ROOT / name, repo / name)
    (repo / "tests").mkdir()
    (repo / "tests" / "test_probe.py").write_text(PROBE + (SLOW_PROBE if slow_probe else ""))
    bin_dir.mkdir()
    for path, text in ((bin_dir / "python3", FAKE_PYTHON3), (tmp_path / "tool", FAKE_TOOL)):
        path.write_text(text)
        path.chmod(0o755)
    events = tmp_path / "events"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST_", "VIRTUAL_ENV"))}
    env.update(PATH=os.pathsep.join([str(bin_dir), env.get("PATH", "")]), EVENTS=str(events),
               FAKE_TOOL=str(tmp_path / "tool"), REAL_PYTHON=sys.executable)
    if fail:
        env["PROBE_FAIL"] = fail
    proc = subprocess.run(["bash", str(repo / ".ci" / "run")], env=env, capture_output=True,
                          text=True, check=False, timeout=300)
    lines = events.read_text().splitlines() if events.exists() else []
    return proc.returncode, proc.stdout + proc.stderr, [shlex.split(line) for line in lines]


def test_quickstart_has_the_demo_and_the_tests():
    demo, tests = quickstart("demo"), quickstart("test")
    assert "pip install ." in demo and demo.endswith("codeps-jax demo")
    assert ".[test,torch]" in tests and "pytest" in tests


def test_ci_runs_the_readme_command_which_leaves_out_the_slow_tests_then_runs_them(tmp_path):
    """The README's test line, run as written, runs the plain tests and not the slow ones (the
    marker selection is pyproject.toml's); CI's next pytest run then runs exactly the slow ones."""
    readme = readme_test_commands()
    assert readme[-1][:3] == ["python", "-m", "pytest"], readme
    rc, output, events = run_ci(tmp_path)
    assert rc == 0, output[-3000:]
    start = next((i for i in range(len(events)) if events[i:i + len(readme)] == readme), None)
    assert start is not None, (readme, events)
    after = events[start + len(readme):]
    assert after[0] == ["ran", "test_plain"], events
    assert after[1][:3] == ["python", "-m", "pytest"] and after[2:] == [["ran", "test_slow"]], events


@pytest.mark.parametrize("case", ["failing_test", "no_slow_tests"])
def test_ci_fails_when_a_test_fails_or_the_slow_tests_are_gone(tmp_path, case):
    """A failing test in the README's run stops CI before the slow tests; an empty slow selection
    (pytest's exit code 5) fails it too, so that the end-to-end tests cannot vanish unnoticed."""
    rc, output, events = run_ci(tmp_path, slow_probe=case != "no_slow_tests",
                                fail="test_plain" if case == "failing_test" else None)
    assert rc != 0, output[-3000:]
    assert ["ran", "test_plain"] in events
    if case == "failing_test":
        assert events[-1] == ["ran", "test_plain"], events  # nothing ran after the failure
    else:
        assert events[-1][:3] == ["python", "-m", "pytest"], events  # the slow run selected none


def test_console_script_starts_the_command_line():
    """The installed `codeps-jax` entry point is `codeps_jax.cli.main`, and the script that pip
    put beside this interpreter answers --help."""
    from codeps_jax import cli

    (entry,) = entry_points(group="console_scripts", name="codeps-jax")
    assert entry.load() is cli.main
    script = shutil.which("codeps-jax", path=str(Path(sys.executable).parent))
    assert script, f"no codeps-jax script beside {sys.executable}: is the project installed?"
    proc = subprocess.run([script, "--help"], capture_output=True, text=True, check=False,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.startswith("usage: codeps-jax") and "demo" in proc.stdout
