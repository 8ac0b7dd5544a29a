"""Long runs that survive: SIGKILL + --resume gives the uninterrupted metrics, bad frames are skipped,
a failing save keeps the previous checkpoint."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from codeps_jax.errors import CheckpointError
from codeps_jax.run_state import latest_run, list_checkpoints, load_run, save_run

ROOT = Path(__file__).resolve().parent.parent
TINY = str(ROOT / "configs" / "synthetic_tiny.yaml")
pytestmark = pytest.mark.slow


def _cmd(*args):
    return [sys.executable, "-m", "codeps_jax.cli", *map(str, args)]


def _run(*args, timeout=1500):
    proc = subprocess.run(_cmd(*args), capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("resume")
    cache = root / "cache"
    _run("pretrain", "--config", TINY, "--set", f"cache_dir={cache}", "--set", "pretrain.steps=2",
         "--out", root / "pretrained")
    return root, cache


def test_sigkill_then_resume_equals_uninterrupted(pretrained):
    root, cache = pretrained
    common = ["--config", TINY, "--set", f"cache_dir={cache}", "--set", "adapt.checkpoint_every=2",
              "--checkpoint", root / "pretrained", "--max-frames", 14]
    _run("adapt", *common, "--out", root / "straight")
    expected = json.loads((root / "straight" / "metrics.json").read_text())

    out = root / "killed"
    rng = random.Random(int(time.time()))
    kill_after = rng.choice([2, 4, 6])  # frames whose checkpoint must exist before the kill
    proc = subprocess.Popen(_cmd("adapt", *common, "--out", out), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 1200
    while time.time() < deadline and proc.poll() is None:
        done = [f for f, _ in list_checkpoints(out / "checkpoints")]
        if done and done[-1] >= kill_after:
            time.sleep(rng.uniform(0.0, 1.5))  # land anywhere: mid-step, mid-save, ...
            break
        time.sleep(0.05)
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "metrics.json").exists(), "the run finished before it could be killed"
    assert latest_run(out / "checkpoints") is not None

    _run("adapt", *common, "--out", out, "--resume")
    resumed = json.loads((out / "metrics.json").read_text())
    assert resumed == expected
    curve = (out / "curve.jsonl").read_text()
    assert curve == (root / "straight" / "curve.jsonl").read_text()


def test_corrupt_frames_in_a_folder_stream_are_skipped(pretrained, tmp_path):
    root, cache = pretrained
    from codeps_jax.data.synthetic import render_sequence
    seq = render_sequence("target", 10, (32, 96), seed=5)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, rgb in enumerate(seq["rgb"]):
        cv2.imwrite(str(folder / f"{i:04d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    (folder / "0004.png").write_bytes(b"")                       # zero bytes
    data = (folder / "0007.png").read_bytes()
    (folder / "0007.png").write_bytes(data[: len(data) // 2])     # truncated
    k = seq["intrinsics"]
    out = tmp_path / "out"
    proc = _run("adapt", "--config", TINY, "--set", f"cache_dir={cache}", "--checkpoint",
                root / "pretrained", "--out", out, "--stream", folder,
                "--intrinsics", ",".join(str(float(v)) for v in k),
                "--set", "source_val.kind=null")
    metrics = json.loads((out / "metrics.json").read_text())
    # 8 triplets (frames 1..8 as t); each bad file spoils the triplets that contain it
    bad_items = {i for i in range(8) if {i, i + 1, i + 2} & {4, 7}}
    assert metrics["skipped_frames"] == len(bad_items)
    assert "0004.png" in proc.stderr and "0007.png" in proc.stderr
    assert metrics["target_buffer_size"] <= 8 - len(bad_items)


def test_failed_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    state = {"w": jnp.arange(4.0)}
    save_run(tmp_path, 2, state, {"position": 2, "arr": np.ones(3)}, keep=2)

    def disk_full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", disk_full)
    with pytest.raises(CheckpointError, match="previous checkpoint is kept"):
        save_run(tmp_path, 4, {"w": jnp.arange(4.0) + 1}, {"position": 4}, keep=2)
    monkeypatch.undo()
    path = latest_run(tmp_path)
    assert path.name == "frame_000002"
    restored, host = load_run(path, state)
    np.testing.assert_array_equal(np.asarray(restored["w"]), np.arange(4.0))
    assert host["position"] == 2 and np.array_equal(host["arr"], np.ones(3))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]


def test_checkpoints_are_pruned_and_incomplete_ones_ignored(tmp_path):
    for frame in (1, 2, 3):
        save_run(tmp_path, frame, {"w": jnp.full(2, float(frame))}, {"position": frame}, keep=2)
    assert [f for f, _ in list_checkpoints(tmp_path)] == [2, 3]
    (tmp_path / "frame_000009").mkdir()  # a save killed before its COMPLETE marker
    assert latest_run(tmp_path).name == "frame_000003"
    with pytest.raises(CheckpointError, match="incomplete"):
        load_run(tmp_path / "frame_000009", {"w": jnp.zeros(2)})
