"""Long runs that survive: SIGKILL or SIGTERM + --resume gives the uninterrupted metrics, bad frames
are skipped, a failing or interrupted save keeps the previous checkpoint, a saved run state restores
exactly."""

import copy
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from codeps_jax.errors import CheckpointError
from codeps_jax.files.run_state import latest_run, list_checkpoints, load_run, save_run
from codeps_jax.method.state import create_train_state

ROOT = Path(__file__).resolve().parent.parent
TINY = str(ROOT / "configs" / "synthetic_tiny.yaml")


def _cmd(*args):
    return [sys.executable, "-m", "codeps_jax.cli", *map(str, args)]


def _run(*args, timeout=1500):
    proc = subprocess.run(_cmd(*args), capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


@pytest.fixture(scope="module")
def start(tmp_path_factory, untrained_checkpoint):
    """(root, cache, checkpoint): the runs start from an init + save checkpoint; what is resumed
    is the online state, whatever the weights."""
    root = tmp_path_factory.mktemp("resume")
    return root, root / "cache", untrained_checkpoint


def _common(root, cache, ckpt):
    return ["--config", TINY, "--set", f"cache_dir={cache}", "--set", "adapt.checkpoint_every=2",
            "--checkpoint", ckpt, "--max-frames", 14]


@pytest.fixture(scope="module")
def straight(start):
    """metrics.json and curve.jsonl of the uninterrupted run."""
    root, cache, ckpt = start
    _run("adapt", *_common(root, cache, ckpt), "--out", root / "straight")
    return (json.loads((root / "straight" / "metrics.json").read_text()),
            (root / "straight" / "curve.jsonl").read_text())


def _wait_for_checkpoint(proc, ckpt_root, frame, rng):
    """Waits until a checkpoint at `frame` or later exists, then a random 0-1.5 s; returns the
    newest frame seen then."""
    deadline = time.time() + 1200
    while time.time() < deadline and proc.poll() is None:
        done = [f for f, _ in list_checkpoints(ckpt_root)]
        if done and done[-1] >= frame:
            time.sleep(rng.uniform(0.0, 1.5))  # land anywhere: mid-step, mid-save, ...
            return done[-1]
        time.sleep(0.05)
    return None


def _assert_resume_equals_straight(start, out, straight):
    _run("adapt", *_common(*start), "--out", out, "--resume")
    assert json.loads((out / "metrics.json").read_text()) == straight[0]
    assert (out / "curve.jsonl").read_text() == straight[1]


@pytest.mark.slow
def test_sigkill_then_resume_equals_uninterrupted(start, straight):
    root = start[0]
    out = root / "killed"
    rng = random.Random(int(time.time()))
    kill_after = rng.choice([2, 4, 6])  # frames whose checkpoint must exist before the kill
    proc = subprocess.Popen(_cmd("adapt", *_common(*start), "--out", out),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for_checkpoint(proc, out / "checkpoints", kill_after, rng)
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "metrics.json").exists(), "the run finished before it could be killed"
    assert latest_run(out / "checkpoints") is not None
    _assert_resume_equals_straight(start, out, straight)


@pytest.mark.slow
def test_sigterm_saves_a_checkpoint_then_resume_equals_uninterrupted(start, straight):
    root = start[0]
    out = root / "terminated"
    rng = random.Random(int(time.time()) + 1)
    log_path = root / "terminated.log"  # a file, not a pipe that could fill up and block the run
    with open(log_path, "w") as log:
        proc = subprocess.Popen(_cmd("adapt", *_common(*start), "--out", out),
                                stdout=subprocess.DEVNULL, stderr=log)
        seen = _wait_for_checkpoint(proc, out / "checkpoints", rng.choice([2, 4]), rng)
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=600)
    err = log_path.read_text()
    assert proc.returncode == 2 and "interrupted; checkpoint saved" in err, err[-4000:]
    assert not (out / "metrics.json").exists()
    ckpt_root = out / "checkpoints"
    # the save finished before the process exited: complete, no temporary directory left over
    assert not [p for p in ckpt_root.iterdir() if ".orbax-checkpoint-tmp" in p.name]
    assert list_checkpoints(ckpt_root)[-1][0] >= seen
    _assert_resume_equals_straight(start, out, straight)


@pytest.mark.slow
def test_corrupt_frames_in_a_folder_stream_are_skipped(start, tmp_path):
    _, cache, ckpt = start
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
    proc = _run("adapt", "--config", TINY, "--set", f"cache_dir={cache}", "--checkpoint", ckpt,
                "--out", out, "--stream", folder,
                "--intrinsics", ",".join(str(float(v)) for v in k),
                "--set", "source_val.kind=null")
    metrics = json.loads((out / "metrics.json").read_text())
    # 8 triplets (frames 1..8 as t); each bad file spoils the triplets that contain it
    bad_items = {i for i in range(8) if {i, i + 1, i + 2} & {4, 7}}
    assert metrics["skipped_frames"] == len(bad_items)
    assert "0004.png" in proc.stderr and "0007.png" in proc.stderr
    assert metrics["target_buffer_size"] <= 8 - len(bad_items)


def _tiny_train_state(seed: int):
    """A real TrainState (params, Adam moments, PRNG key, int32 counters) with random values."""
    rng = np.random.default_rng(seed)
    params = {"depth_head": {"conv": {"kernel": jnp.asarray(rng.normal(size=(3, 3, 2, 4)), jnp.float32),
                                      "bias": jnp.asarray(rng.normal(size=4), jnp.float32)}}}
    tx = optax.adam(1e-3)
    state = create_train_state({"params": params, "batch_stats": {"depth_head": {"mean": jnp.ones(4)}}},
                               tx=tx, trainable=("depth_head",), key=jax.random.PRNGKey(seed),
                               motion_window=5)
    grads = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape), x.dtype), state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    return state.replace(params=optax.apply_updates(state.params, updates), opt_state=opt_state,
                         step=jnp.int32(7), motion_count=jnp.int32(3),
                         motion_window=jnp.asarray(rng.random(5), jnp.float32))


def _host_state(seed: int) -> dict:
    """Host state as online.py builds it: arrays of several dtypes (empty ones too), RNG states
    with 128-bit ints, nested dicts/lists of Python values."""
    rng = np.random.default_rng(seed)
    rng.random(3)
    return {"method": "codeps", "n_frames": 14, "stage": 0, "position": seed,
            "curve": [{"frame": 0, "miou": 0.25, "pq": None, "abs_rel": 0.1 + seed}],
            "skipped": ["0004.png: empty file"], "finished": [],
            "target_buffer": {"size": 2, "items": {"frames": rng.integers(0, 256, (2, 3, 4, 6, 3), np.uint8),
                                                   "semantic": rng.integers(0, 19, (2, 4, 6), np.int32)},
                              "domain_ids": np.array([0, 0], np.int64), "domain_names": ["target"],
                              "features": rng.normal(size=(2, 8)), "similarity": rng.normal(size=(2, 2)),
                              "empty": np.zeros((0, 8), np.float64), "flags": np.array([True, False]),
                              "scalar": np.array(2.5, np.float32), "count": np.int64(3),
                              "rng": copy.deepcopy(rng.bit_generator.state)}}


def _assert_identical(got, want):
    """Same tree structure, same leaf types, dtypes and values (bit for bit)."""
    got_leaves, got_def = jax.tree.flatten(got)
    want_leaves, want_def = jax.tree.flatten(want)
    assert got_def == want_def
    for g, w in zip(got_leaves, want_leaves):
        if isinstance(w, (np.ndarray, jax.Array)):
            g, w = np.asarray(g), np.asarray(w)
            assert g.dtype == w.dtype and g.shape == w.shape
            assert g.tobytes() == w.tobytes()
        else:
            assert type(g) is type(w) and g == w


def test_save_then_load_restores_everything_exactly(tmp_path):
    state, host = _tiny_train_state(1), _host_state(1)
    path = save_run(tmp_path, 50, state, host, keep=2)
    assert path == tmp_path / "frame_000050" and list_checkpoints(tmp_path) == [(50, path)]
    restored, restored_host = load_run(path, _tiny_train_state(2))  # another state as the template
    assert isinstance(restored, type(state))
    _assert_identical(restored, jax.device_get(state))
    expected_host = dict(host, target_buffer=dict(host["target_buffer"], count=3))  # np.int64 -> int
    _assert_identical(restored_host, expected_host)
    saved_rng, restored_rng = np.random.default_rng(), np.random.default_rng()
    saved_rng.bit_generator.state = host["target_buffer"]["rng"]
    restored_rng.bit_generator.state = restored_host["target_buffer"]["rng"]
    assert np.array_equal(saved_rng.random(5), restored_rng.random(5))


def test_failed_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    state = {"w": jnp.arange(4.0)}
    save_run(tmp_path, 2, state, {"position": 2, "arr": np.ones(3)}, keep=2)

    def disk_full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", disk_full)
    with pytest.raises(CheckpointError, match=r"frame_000004 .*No space left.*previous checkpoint is kept"):
        save_run(tmp_path, 4, {"w": jnp.arange(4.0) + 1}, {"position": 4, "arr": np.zeros(3)}, keep=2)
    monkeypatch.undo()
    leftovers = [p for p in tmp_path.iterdir() if ".orbax-checkpoint-tmp" in p.name]
    assert leftovers  # the interrupted save's temporary directory ...
    assert list_checkpoints(tmp_path) == [(2, tmp_path / "frame_000002")]  # ... is not a checkpoint
    path = latest_run(tmp_path)
    assert path.name == "frame_000002"
    restored, host = load_run(path, state)
    np.testing.assert_array_equal(np.asarray(restored["w"]), np.arange(4.0))
    assert host["position"] == 2 and np.array_equal(host["arr"], np.ones(3))
    with pytest.raises(CheckpointError, match="incomplete"):
        load_run(leftovers[0], state)
    save_run(tmp_path, 6, state, {"position": 6}, keep=2)  # the next save removes the leftover
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame_000002", "frame_000006"]


def test_a_save_killed_before_it_was_finalized_is_ignored(tmp_path):
    save_run(tmp_path, 3, {"w": jnp.full(2, 3.0)}, {"position": 3}, keep=2)
    # a kill after every item was written but before orbax's rename: the whole tree, tmp-named
    shutil.copytree(tmp_path / "frame_000003", tmp_path / "frame_000009.orbax-checkpoint-tmp-1700000000")
    assert [f for f, _ in list_checkpoints(tmp_path)] == [3]
    assert latest_run(tmp_path).name == "frame_000003"
    with pytest.raises(CheckpointError, match="incomplete"):
        load_run(tmp_path / "frame_000009.orbax-checkpoint-tmp-1700000000", {"w": jnp.zeros(2)})
    with pytest.raises(CheckpointError, match="incomplete"):
        load_run(tmp_path / "frame_000009", {"w": jnp.zeros(2)})


def test_a_checkpoint_half_deleted_by_a_pruning_is_skipped_then_removed(tmp_path):
    """Orbax prunes by deleting in place: a kill (or a look) midway meets a step directory that has
    lost its metadata marker. Listing and loading the others work; the next save removes it."""
    for frame in (2, 4):
        save_run(tmp_path, frame, {"w": jnp.full(2, float(frame))}, {"position": frame}, keep=2)
    (tmp_path / "frame_000002" / "_CHECKPOINT_METADATA").unlink()
    shutil.rmtree(tmp_path / "frame_000002" / "host")
    assert list_checkpoints(tmp_path) == [(4, tmp_path / "frame_000004")]
    restored, host = load_run(latest_run(tmp_path), {"w": jnp.zeros(2)})
    assert host == {"position": 4} and np.array_equal(restored["w"], np.full(2, 4.0, np.float32))
    with pytest.raises(CheckpointError, match="incomplete"):
        load_run(tmp_path / "frame_000002", {"w": jnp.zeros(2)})
    save_run(tmp_path, 6, {"w": jnp.full(2, 6.0)}, {"position": 6}, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame_000004", "frame_000006"]


def test_checkpoints_are_pruned_and_corrupt_ones_rejected(tmp_path):
    for frame in (1, 2, 3):
        save_run(tmp_path, frame, {"w": jnp.full(2, float(frame))}, {"position": frame}, keep=2)
    assert [f for f, _ in list_checkpoints(tmp_path)] == [2, 3]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frame_000002", "frame_000003"]
    # saving a frame again (the checkpoint at a stage boundary) replaces it
    save_run(tmp_path, 3, {"w": jnp.full(2, 30.0)}, {"position": 30}, keep=2)
    assert [f for f, _ in list_checkpoints(tmp_path)] == [2, 3]
    restored, host = load_run(latest_run(tmp_path), {"w": jnp.zeros(2)})
    assert host == {"position": 30} and np.array_equal(restored["w"], np.full(2, 30.0, np.float32))
    (tmp_path / "frame_000003" / "arrays" / "host.npz").write_bytes(b"not an npz")
    with pytest.raises(CheckpointError, match="frame_000003 cannot be read"):
        load_run(tmp_path / "frame_000003", {"w": jnp.zeros(2)})
    shutil.rmtree(tmp_path / "frame_000002" / "state")
    with pytest.raises(CheckpointError, match="frame_000002 cannot be read"):
        load_run(tmp_path / "frame_000002", {"w": jnp.zeros(2)})
    with pytest.raises(CheckpointError, match="not a checkpoint directory"):
        load_run(tmp_path / "elsewhere", {"w": jnp.zeros(2)})


_SAVES_RSS = """
import sys, tempfile
from pathlib import Path
import jax.numpy as jnp
from codeps_jax.files import run_state
from codeps_jax.runtime import host_memory
if sys.argv[1] == "no-trim":
    host_memory.trim = lambda: False
def rss_mib():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
state = {f"w{i}": jnp.full((128, 1024), float(i)) for i in range(400)}  # 400 x 0.5 MiB
with tempfile.TemporaryDirectory() as root:
    before = rss_mib()
    for k in range(1, 5):
        run_state.save_run(Path(root), k, state, {"position": k}, keep=1)
    print(rss_mib() - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc and glibc's malloc")
def test_saves_hand_the_host_copy_of_the_state_back():
    """A save copies the state to the host; once written, those pages go back to the system
    (malloc_trim), where glibc would keep them: a long run's resident memory grew with every
    save. Four saves of a 200 MiB state in many leaves leave the process's resident memory
    almost where it was, and the same saves without the trim do not.

    Whether glibc keeps freed pages by itself depends on its dynamic thresholds (it returns the
    top of the heap once more than its trim threshold lies free there, and that threshold moves
    with the first large `free`), so the order in which the save's threads freed their copies
    decided it: one CI run kept 20 MiB without the trim where this machine keeps 225 MiB. The
    subprocesses pin both thresholds high (environment variables glibc reads at start), so that
    malloc keeps what it frees, as the soak's long run saw it do, and the trim alone can hand it
    back."""
    env = {**os.environ, "MALLOC_TRIM_THRESHOLD_": str(16 << 30),
           "MALLOC_MMAP_THRESHOLD_": str(32 << 20)}
    grown = {mode: float(subprocess.run([sys.executable, "-c", _SAVES_RSS, mode], check=True,
                                        env=env, capture_output=True,
                                        text=True).stdout.split()[-1])
             for mode in ("trim", "no-trim")}
    assert grown["trim"] < 50, grown  # MiB, of the 200 MiB copied four times
    assert grown["no-trim"] > 100, grown  # what the trim is for (glibc keeps freed heap pages)
