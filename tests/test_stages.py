"""A run over several target domains (S -> T1 -> T2): the command line's two-stage run, twice in
a row with one compilation cache, as a robot's second boot runs it (slow)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "configs" / "synthetic_tiny.yaml"
# two targets of different widths (as the shipped two-stage config: 384x1408, then 384x1280),
# each stage with its own EMA alpha: two update steps, two prediction programs
STAGES = """\
base: {tiny}
source_val: {{kind: null}}
adapt: {{checkpoint_every: 3}}
stages:
  - target: {{kind: synthetic, domain: target, split: train, num_frames: 10, height: 32, width: 96, seed: 1}}
    ema_alpha: 0.9
  - target: {{kind: synthetic, domain: dusk, split: train, num_frames: 10, height: 32, width: 64, seed: 2}}
    ema_alpha: 0.7
"""


def _adapt(config: Path, checkpoint: Path, out: Path, cache: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_COMPILATION_CACHE_DIR=str(cache))
    return subprocess.run(
        [sys.executable, "-m", "codeps_jax.cli", "adapt", "--config", str(config), "--set",
         f"cache_dir={out.parent / 'data'}", "--checkpoint", str(checkpoint), "--out", str(out)],
        env=env, capture_output=True, text=True, timeout=1500)


@pytest.mark.slow
def test_a_two_stage_run_twice_with_one_compilation_cache(untrained_checkpoint, tmp_path):
    """The first run (an empty cache) traces and stores both stages' update steps; the second, a
    fresh process, loads both (stored programs, XLA's executables) and must finish as the first
    did: a crash of a warm second run at stage 2 was once reported. Both runs' metrics are
    equal (the synchronous mode is deterministic), with each stage's protocols 1 and 2, and
    the curve counts frames on across the stages."""
    config = tmp_path / "two_stages.yaml"
    config.write_text(STAGES.format(tiny=TINY))
    cache = tmp_path / "xla"
    runs = []
    for name in ("cold", "warm"):
        proc = _adapt(config, untrained_checkpoint, tmp_path / name, cache)
        assert proc.returncode == 0, f"{name} run: exit {proc.returncode}\n{proc.stderr[-4000:]}"
        runs.append(proc)
    assert "update step loaded from" not in runs[0].stderr
    assert runs[1].stderr.count("update step loaded from") == 2  # stage 1's and stage 2's
    cold, warm = (json.loads((tmp_path / n / "metrics.json").read_text()) for n in ("cold", "warm"))
    assert cold == warm
    assert [s["domain"] for s in cold["stages"]] == ["target", "dusk"]
    assert cold["skipped_frames"] == 0
    for stage in cold["stages"]:  # the adapted 70 % of each stream, then protocol 2 on the rest
        n_adapt = round(0.7 * stage["frames"])
        assert stage["protocol_1"]["frames"] == n_adapt > 0
        assert stage["protocol_2"]["frames"] == stage["frames"] - n_adapt > 0
    assert cold["protocol_1"] == cold["stages"][1]["protocol_1"]  # the top level: the last stage
    curve = [json.loads(line) for line in (tmp_path / "cold" / "curve.jsonl").read_text().splitlines()]
    assert len(curve) == sum(s["protocol_1"]["frames"] for s in cold["stages"])
