"""`codeps-jax study` end to end on the tiny world: killed (SIGKILL) after its first runs, it
continues with only the missing runs, and a study run again reuses every run."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "synthetic_tiny.yaml"


def _args(out, cache, checkpoint):
    return [sys.executable, "-m", "codeps_jax.cli", "study", "--config", str(TINY),
            "--checkpoint", str(checkpoint), "--set", "target.num_frames=5", "--seeds", "2",
            "--arm", "codeps", "--cache", str(cache), "--out", str(out)]


def test_a_killed_study_continues_and_a_repeated_one_reuses_its_runs(tmp_path, untrained_checkpoint):
    out, cache = tmp_path / "study", tmp_path / "cache"
    args = _args(out, cache, untrained_checkpoint)
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 900
    done = lambda: sorted(out.glob("runs/*/*/run.json"))
    while len(done()) < 2 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    proc.kill()
    proc.wait()
    first = done()
    assert 2 <= len(first) < 4, proc.stdout.read().decode()[-3000:]
    assert not (out / "study.json").exists()
    mtimes = {p: p.stat().st_mtime_ns for p in first}

    resumed = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"4 runs, {len(first)} already done, {4 - len(first)} to run" in resumed.stderr
    assert {p: p.stat().st_mtime_ns for p in first} == mtimes  # the finished runs were not redone
    result = json.loads((out / "study.json").read_text())
    assert sorted((r["arm"], r["stream"]) for r in result["runs"]) == [
        ("codeps", "0"), ("codeps", "1"), ("only_source", "0"), ("only_source", "1")]
    d = result["results"]["codeps"]["protocol_1.miou"]["difference"]
    by_run = {(r["arm"], r["stream"]): r["metrics"]["protocol_1"]["miou"] for r in result["runs"]}
    assert d["values"] == pytest.approx([by_run["codeps", s] - by_run["only_source", s]
                                         for s in "01"])
    assert "| codeps |" in resumed.stdout
    # a finished run keeps its results, not its checkpoints or adapted model (a study has dozens)
    for r in result["runs"]:
        folder = out / r["folder"]
        assert (folder / "metrics.json").is_file() and (folder / "curve.jsonl").is_file()
        assert not (folder / "checkpoints").exists() and not (folder / "adapted").exists()

    again = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "4 runs, 4 already done, 0 to run" in again.stderr
    assert json.loads((out / "study.json").read_text())["results"] == result["results"]
