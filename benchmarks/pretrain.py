"""Pretraining throughput (source triplets per second) of the data-parallel step on 1 and on N devices.

Each device count runs in a process of its own: on the CPU the N devices are forced host devices
(XLA_FLAGS=--xla_force_host_platform_device_count=N), which XLA reads once, when jax is first
imported, so the flag is set before that import. On a GPU machine the counts pick the first N
real devices ("all" = every visible device). The batch is global (divided among the devices) and
made of random images and targets; throughput = batch / median step time, the host->device copy of
each batch included, compile excluded.

  python benchmarks/pretrain.py --encoder 101 --size 512,1024 --batch 6 --devices 1,all \
      --iters 10 --json benchmarks/results/pretrain_gpu.json
  python benchmarks/pretrain.py --encoder 18 --size 64,128 --batch 4 --devices 1,2   # CPU

With --processes N it compares one process on one device with N processes (jax.distributed on
localhost, one device each: CUDA_VISIBLE_DEVICES=i on a GPU machine, the CPU with gloo
collectives elsewhere), each loading its 1/N of the global batch; the time of a step is process
0's.

  python benchmarks/pretrain.py --encoder 18 --size 32,64 --batch 4 --processes 2 --iters 3
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _pair(text: str) -> tuple[int, int]:
    # Not imported from adapt_step.py like the other helpers: that module imports jax, and the
    # arguments are parsed before XLA_FLAGS may be set.
    h, w = (int(v) for v in text.split(","))
    return h, w


def _counts(text: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    for t in items:
        if t != "all" and not (t.isdigit() and int(t) >= 1):
            raise argparse.ArgumentTypeError(f"device counts are positive integers or 'all', got {t!r}")
    return items


def synthetic_batch(batch: int, hw: tuple[int, int], num_classes: int, seed: int = 0) -> dict:
    """Random arrays shaped as `pretrain_step` reads them (values do not change the cost)."""
    import numpy as np

    h, w = hw
    rng = np.random.default_rng(seed)
    ones = np.ones((batch, h, w), np.float32)
    return {"frames": rng.integers(0, 256, (batch, 3, h, w, 3), dtype=np.uint8),
            "k": np.tile(np.array([0.6 * w, 0.6 * w, w / 2, h / 2], np.float32), (batch, 1)),
            "semantic": rng.integers(0, num_classes, (batch, h, w)).astype(np.uint8),
            "semantic_weights": ones, "center": rng.random((batch, h, w, 1), np.float32),
            "center_weights": ones, "offset": rng.standard_normal((batch, h, w, 2), np.float32),
            "offset_weights": ones}


def measure(count: str, args) -> dict:
    """Throughput on `count` devices (with --process-id: this process's `count` of the run's);
    jax is imported here, after XLA_FLAGS is set."""
    if count != "all":
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={count}".strip()

    import jax

    processes = 1
    if args.process_id is not None:
        from codeps_jax.config import DistributedConfig
        from codeps_jax.runtime import distributed

        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        distributed.initialize(DistributedConfig(enabled=True, coordinator=args.coordinator,
                                                 num_processes=args.processes,
                                                 process_id=args.process_id))
        processes = jax.process_count()

    # Its module imports jax; imported only now, after the flag.
    from adapt_step import commit, device_peak_gb, peak_rss_gb

    from codeps_jax.config import LossesConfig, PretrainConfig
    from codeps_jax.method import pretraining
    from codeps_jax.method.state import create_train_state, make_optimizer
    from codeps_jax.models.codeps import CoDEPSNet
    from codeps_jax.runtime.conv import conv_implementation

    available = jax.devices()
    n = len(available) if count == "all" or processes > 1 else int(count)
    if n > len(available):
        raise SystemExit(f"asked for {n} devices, jax sees {len(available)}: {available}")
    if args.batch % n:
        raise SystemExit(f"--batch {args.batch} is not divisible by {n} devices")
    devices = available[:n]
    net = CoDEPSNet(encoder_depth=args.encoder, pose_encoder_depth=18)
    k_init, k_state = jax.random.split(jax.random.PRNGKey(0))
    variables = net.init(k_init, args.size)
    tx = make_optimizer(1e-4)
    state = create_train_state(variables, tx=tx, trainable=tuple(variables["params"]), key=k_state)
    step = pretraining.make_pretrain_step(net, tx, PretrainConfig(), LossesConfig(), devices)
    state = step.place_state(state)
    # this process's rows of the global batch (all of them in a one-process run)
    host_batch = synthetic_batch(args.batch // processes, args.size, net.num_classes,
                                 seed=jax.process_index())

    from codeps_jax.runtime import distributed

    times, run = [], None
    for _ in range(args.iters + 1):  # call 0 compiles (and traces: inside the conv choice)
        t = time.perf_counter()
        batch = step.shard_batch(host_batch)
        if run is None:  # with several processes: until every one has compiled
            with conv_implementation(args.conv):
                run = distributed.compiled_together(step.jitted, state, batch, name="pretrain step",
                                                    timeout_s=600)
        state, terms = run(state, batch)
        jax.block_until_ready(terms)
        times.append(time.perf_counter() - t)
    median_s = statistics.median(times[1:])
    return {"processes": processes, "devices": n, "device": str(devices[0].device_kind), "platform": devices[0].platform,
            "encoder": args.encoder, "conv": args.conv, "size": list(args.size), "batch": args.batch,
            "per_device_batch": args.batch // n, "iters": args.iters, "median_s": median_s,
            "min_s": min(times[1:]), "max_s": max(times[1:]), "compile_s": times[0],
            "images_per_s": args.batch / median_s, "loss_finite": bool(jax.numpy.isfinite(terms["loss"])),
            "peak_rss_gb": peak_rss_gb(), "peak_device_gb": device_peak_gb(),
            "cpu_count": os.cpu_count(), "jax": jax.__version__, "commit": commit()}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--encoder", type=int, default=101)
    ap.add_argument("--size", type=_pair, default=(512, 1024), help="H,W (multiples of 32)")
    ap.add_argument("--batch", type=int, default=6, help="global batch (triplets per step)")
    ap.add_argument("--iters", type=int, default=5, help="timed steps after the compile")
    ap.add_argument("--devices", type=_counts, default=["1", "2"],
                    help="comma-separated device counts, or 'all' (one process each)")
    ap.add_argument("--conv", choices=("auto", "xla", "im2col"), default="auto",
                    help="convolution lowering (auto: im2col on the CPU where it is faster, else XLA's kernels)")
    ap.add_argument("--processes", type=int, default=None,
                    help="compare 1 process with this many (one device each) instead of --devices")
    ap.add_argument("--coordinator", default=None, help=argparse.SUPPRESS)  # the children's
    ap.add_argument("--process-id", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.iters < 1 or args.batch < 1:
        ap.error("--iters and --batch must be >= 1")
    if args.processes is not None and (args.processes < 2 or args.batch % args.processes):
        ap.error(f"--processes must be >= 2 and divide --batch {args.batch}")

    if args.process_id is not None:  # one process of a --processes run
        runs = [measure("1", args)]
    elif args.processes is not None:
        runs = _multi_process(args)
    elif len(args.devices) == 1:
        runs = [measure(args.devices[0], args)]
    else:
        runs = []
        passthrough = ["--encoder", str(args.encoder), "--size", ",".join(map(str, args.size)),
                       "--batch", str(args.batch), "--iters", str(args.iters), "--conv", args.conv]
        with tempfile.TemporaryDirectory() as tmp:
            for i, count in enumerate(args.devices):
                out = Path(tmp) / f"run{i}.json"
                subprocess.run([sys.executable, __file__, *passthrough, "--devices", count,
                                "--json", str(out)], check=True)
                runs.extend(json.loads(out.read_text())["runs"])
    if args.process_id not in (None, 0):  # process 0 reports the run
        return {"runs": runs}
    base = next((r for r in runs if r["devices"] == 1), None)
    for r in runs:
        r["speedup"] = None if base is None else r["images_per_s"] / base["images_per_s"]
        print(f"{r['processes']} process(es), {r['devices']} x {r['device']}: "
              f"{r['images_per_s']:.2f} images/s "
              f"(step {r['median_s'] * 1e3:.0f} ms, compile {r['compile_s']:.0f} s"
              + ("" if r["speedup"] is None else f", speedup {r['speedup']:.2f}") + ")", flush=True)
    result = {"encoder": args.encoder, "conv": args.conv, "size": list(args.size), "batch": args.batch,
              "iters": args.iters, "runs": runs}
    from adapt_step import write_json  # after the device-count children ran (it imports jax)

    write_json(args.json, result)
    return result


def _multi_process(args) -> list[dict]:
    """One process on one device, then `args.processes` processes on localhost."""
    import socket

    passthrough = ["--encoder", str(args.encoder), "--size", ",".join(map(str, args.size)),
                   "--batch", str(args.batch), "--iters", str(args.iters), "--conv", args.conv]
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "one.json"
        subprocess.run([sys.executable, __file__, *passthrough, "--devices", "1", "--json",
                        str(out)], check=True, env=dict(os.environ, CUDA_VISIBLE_DEVICES="0"))
        runs.extend(json.loads(out.read_text())["runs"])
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        out = Path(tmp) / "many.json"
        children = [subprocess.Popen(
            [sys.executable, __file__, *passthrough, "--processes", str(args.processes),
             "--coordinator", f"127.0.0.1:{port}", "--process-id", str(i), "--json", str(out)],
            env=dict(os.environ, CUDA_VISIBLE_DEVICES=str(i))) for i in range(args.processes)]
        try:
            codes = [c.wait() for c in children]
        finally:
            for c in children:
                if c.poll() is None:
                    c.kill()
        if any(codes):
            raise SystemExit(f"the {args.processes} processes exited with {codes}")
        runs.extend(json.loads(out.read_text())["runs"])
    return runs


if __name__ == "__main__":
    main()
