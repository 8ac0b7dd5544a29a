"""Multi-process data-parallel pretraining: real processes on localhost (CPU devices, gloo)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from codeps_jax.errors import UserError
from codeps_jax.runtime import distributed

ROOT = Path(__file__).resolve().parents[1]
CHILD = Path(__file__).with_name("multiprocess_pretrain.py")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int = 1) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               XLA_FLAGS=" ".join(filter(None, [os.environ.get("XLA_FLAGS"),  # conftest's
                                                 f"--xla_force_host_platform_device_count={devices}"])))
    return env


@contextlib.contextmanager
def _processes():
    """A list to start children into; whatever still runs at the end is killed."""
    procs: list[subprocess.Popen] = []
    try:
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()  # SIGKILL: jax catches SIGTERM (its preemption notifier)
            p.wait(timeout=60)


def _start(procs, out: Path, name: str, *args, devices: int = 1) -> subprocess.Popen:
    out.mkdir(parents=True, exist_ok=True)
    p = subprocess.Popen([sys.executable, "-u", str(CHILD), str(out), *map(str, args)],
                         env=_env(devices), cwd=ROOT, stdout=open(out / f"{name}.out", "w"),
                         stderr=open(out / f"{name}.err", "w"))
    procs.append(p)
    return p


def _wait(p: subprocess.Popen, out: Path, name: str, timeout: float) -> int:
    try:
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{name} still runs after {timeout} s:\n{(out / f'{name}.err').read_text()[-3000:]}")


def _flat(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def test_each_process_loads_its_own_rows_of_the_single_process_stream():
    """Without skipped frames the processes' indices, batch by batch in process order, are the
    stream one process loads; each epoch's images are loaded once, by one process."""
    size, local, n, batches = 7, 2, 3, 9
    streams = [distributed.source_positions(np.random.default_rng(5), size, local, i, n)
               for i in range(n)]
    merged = [next(s) for _ in range(batches) for s in streams for _ in range(local)]
    single = distributed.source_positions(np.random.default_rng(5), size, local * n)
    assert merged == [next(single) for _ in range(len(merged))]
    rng = np.random.default_rng(5)
    expected = np.concatenate([rng.permutation(size) for _ in range(len(merged) // size + 1)])
    assert merged == expected[:len(merged)].tolist()
    for epoch in range(len(merged) // size):
        assert sorted(merged[epoch * size:(epoch + 1) * size]) == list(range(size))


def test_the_batch_must_split_over_the_processes():
    assert distributed.local_batch_size(6, 3) == 2
    with pytest.raises(UserError, match="pretrain.batch_size.*6.*4 processes"):
        distributed.local_batch_size(6, 4)


def test_online_adaptation_refuses_distributed(tmp_path, capsys):
    from codeps_jax import cli

    args = ["adapt", "--config", str(ROOT / "configs" / "synthetic_tiny.yaml"), "--checkpoint",
            str(tmp_path / "none"), "--out", str(tmp_path / "out")]
    for extra in (["--distributed"], ["--set", "distributed.enabled=true"]):
        assert cli.main([*args, *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("codeps-jax adapt: error: the online adaptation runs in one process")
        assert "pretrain" in err


def test_explicit_addresses_need_all_three(tmp_path, capsys):
    from codeps_jax import cli

    assert cli.main(["pretrain", "--config", str(ROOT / "configs" / "synthetic_tiny.yaml"),
                     "--out", str(tmp_path), "--distributed", "--coordinator",
                     "127.0.0.1:1234"]) == 2
    assert "give all of coordinator, num_processes and process_id" in capsys.readouterr().err
    assert cli.main(["pretrain", "--config", str(ROOT / "configs" / "synthetic_tiny.yaml"),
                     "--out", str(tmp_path), "--coordinator", "127.0.0.1:1234"]) == 2
    assert "need --distributed" in capsys.readouterr().err


@pytest.mark.slow
def test_two_processes_train_what_one_process_trains_on_the_same_global_batch(tmp_path):
    """Two processes of one CPU device each against one process of two devices: the same
    program partitioned the same way over the same global batch (the data sharding of
    `source_positions`); the gradient and BatchNorm all-reduces add two operands, in either
    order the same sum, so the parameters agree bit for bit, between the two processes too.
    (One device against two differs by reduction-order rounding: test_steps measures that.)
    Process 1 starts its pretraining 40 s after process 0, longer than the 30 s XLA:CPU's gloo
    collectives wait for a peer: the processes meet at a barrier once the step is compiled."""
    port, two, one = _free_port(), tmp_path / "two", tmp_path / "one"
    with _processes() as procs:
        pair = [_start(procs, two, f"p{i}", 2, f"127.0.0.1:{port}", 2, i, 300, 40 * i)
                for i in (0, 1)]
        ref = _start(procs, one, "p0", 2, devices=2)
        for out, i, p in ((two, 0, pair[0]), (two, 1, pair[1]), (one, 0, ref)):
            assert _wait(p, out, f"p{i}", 1500) == 0, (out / f"p{i}.err").read_text()[-3000:]
    p0, p1, single = (_flat(d / f"params-{i}.npz") for d, i in ((two, 0), (two, 1), (one, 0)))
    assert p0.keys() == p1.keys() == single.keys() and len(p0) > 10
    for k in p0:
        np.testing.assert_array_equal(p0[k], p1[k], err_msg=k)
        np.testing.assert_array_equal(p0[k], single[k], err_msg=k)
    assert "done 0 2 2" in (two / "p0.out").read_text()  # process 0 of 2, 2 devices in all
    # process 0 alone wrote the log; the model, written by both through orbax, loads in one
    log = json.loads((two / "pretrain_log.json").read_text())
    assert log["processes"] == 2 and [h["step"] for h in log["history"]] == [0, 1]
    import jax
    import orbax.checkpoint as ocp

    with ocp.StandardCheckpointer() as checkpointer:
        restored = checkpointer.restore((two / "model").absolute())
    flat = {jax.tree_util.keystr(k): np.asarray(v)
            for k, v in jax.tree_util.tree_flatten_with_path(restored)[0]}
    assert flat.keys() == p0.keys()
    for k in p0:
        np.testing.assert_array_equal(flat[k], p0[k], err_msg=k)


@pytest.mark.slow
def test_a_process_that_does_not_arrive_to_compile_in_time_fails_the_others(tmp_path):
    """Process 1 starts its pretraining 3 initialisation timeouts late: process 0, having
    compiled, waits at the barrier that long and stops with an error naming the config key; so
    does process 1 when it arrives at a barrier process 0 has left."""
    port, timeout = _free_port(), 20
    with _processes() as procs:
        pair = [_start(procs, tmp_path, f"p{i}", 1, f"127.0.0.1:{port}", 2, i, timeout,
                       3 * timeout * i) for i in (0, 1)]
        rcs = [_wait(p, tmp_path, f"p{i}", 600) for i, p in enumerate(pair)]
    for i, rc in enumerate(rcs):
        err = (tmp_path / f"p{i}.err").read_text()
        assert rc != 0, err[-3000:]
        assert ("not every process had compiled the pretrain step within 20 s (config key "
                "'distributed.initialization_timeout_s')") in err, err[-3000:]


@pytest.mark.slow
def test_a_dead_process_stops_the_other_with_an_error(tmp_path):
    """Process 1 is killed once both joined: process 0 (the coordinator) stops within the
    heartbeat timeout instead of waiting for it forever."""
    port, timeout = _free_port(), 10
    with _processes() as procs:
        pair = [_start(procs, tmp_path, f"p{i}", 10000, f"127.0.0.1:{port}", 2, i, timeout)
                for i in (0, 1)]
        deadline = time.monotonic() + 600
        while not all("joined" in (tmp_path / f"p{i}.out").read_text() for i in (0, 1)):
            assert all(p.poll() is None for p in pair), (tmp_path / "p0.err").read_text()[-3000:]
            assert time.monotonic() < deadline, "the processes did not join"
            time.sleep(0.5)
        pair[1].send_signal(signal.SIGKILL)
        t = time.monotonic()
        rc = _wait(pair[0], tmp_path, "p0", 10 * timeout + 120)
        waited = time.monotonic() - t
    err = (tmp_path / "p0.err").read_text()
    assert rc != 0, err[-3000:]
    assert "another task died" in err or "heartbeat" in err.lower(), err[-3000:]
    assert waited < 10 * timeout + 120


@pytest.mark.slow
def test_a_missing_process_fails_the_initialisation_in_time(tmp_path):
    """Process 0 of 2 alone: the wait for process 1 ends after the initialisation timeout."""
    port, timeout = _free_port(), 5
    with _processes() as procs:
        p = _start(procs, tmp_path, "p0", 1, f"127.0.0.1:{port}", 2, 0, timeout)
        t = time.monotonic()
        rc = _wait(p, tmp_path, "p0", 300)
        waited = time.monotonic() - t
    err = (tmp_path / "p0.err").read_text()
    assert rc != 0 and "joined" not in (tmp_path / "p0.out").read_text(), err[-3000:]
    assert "DEADLINE_EXCEEDED" in err, err[-3000:]
    assert waited < 300
