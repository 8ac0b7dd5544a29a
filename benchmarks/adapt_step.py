"""Per-frame cost of online adaptation: the jitted step plus the host work around it.

One "frame" is what the online loop does per incoming image: assemble the batch from the replay
buffers (1 online + 2 target-replay + 2 source-replay triplets), run `adapt_step` (which also makes
the 2 mixed images), update the target buffer with the returned features and accumulate the
protocol-1 metrics. Warm-up (compile) is excluded and reported separately.

  python benchmarks/adapt_step.py --target-size 96,352 --source-size 128,256 --encoder 101 \
      --iters 7 --json benchmarks/results/adapt_cpu_small.json
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from codeps_jax import steps
from codeps_jax.classes import NUM_CLASSES
from codeps_jax.config import Config
from codeps_jax.data.sample import Sample
from codeps_jax.models.codeps import CoDEPSNet
from codeps_jax.models.conv import IMPLEMENTATIONS, conv_implementation
from codeps_jax.evaluation import ProtocolMetrics
from codeps_jax.batches import assemble_batch, make_target_buffer, source_spec
from codeps_jax.buffers import SourceBuffer
from codeps_jax.state import create_train_state, make_optimizer


def parse_hw(text):
    """"H,W" -> (H, W), for the size arguments."""
    h, w = (int(v) for v in text.split(","))
    return h, w


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2


def device_peak_gb() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 1024 ** 3


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        return "unknown"


def write_json(path, result) -> None:
    """Writes a benchmark's result (creating the folder), the one place all scripts do it."""
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(result, indent=1) + "\n")


def timed(fn, *args, iters=3):
    """(compile_s, median_s) of a jitted fn."""
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return compile_s, statistics.median(times)


def breakdown(net, variables, batch, adapt, iters):
    """Medians of the step's parts, each jitted on its own at the step's shapes."""
    p, s = variables["params"], variables["batch_stats"]
    online = steps.to_float(jnp.asarray(batch["online"]))[None]
    target = steps.to_float(jnp.asarray(batch["target"]))
    source = steps.to_float(jnp.asarray(batch["source"]))
    group_t = jnp.concatenate([online, target])
    m = adapt.batch.mixed
    group_s = jnp.concatenate([source[:, 1], source[:m, 1]])
    out = {}

    enc = jax.jit(lambda p, s, a, b: (net.encode(p, s, a, train=False)[0],
                                      net.encode(p, s, b, train=False)[0]))
    out["encoder"] = timed(enc, p["encoder"], s["encoder"], group_t[:, 1], group_s, iters=iters)[1]
    feats_t, feats_s = enc(p["encoder"], s["encoder"], group_t[:, 1], group_s)

    def heads_loss(hp, ft, fs):
        _, d1 = net.depth(hp["depth_head"], ft)
        _, d2 = net.depth(hp["depth_head"], jax.tree.map(lambda f: f[:source.shape[0]], fs))
        logits = net.semantics(hp["semantic_head"], fs)
        return d1.mean() + d2.mean() + logits.mean()

    hp = {k: p[k] for k in ("depth_head", "semantic_head")}
    out["heads_fwd_bwd"] = timed(jax.jit(jax.grad(heads_loss)), hp, feats_t, feats_s, iters=iters)[1]

    pv = {k: p[k] for k in ("pose_encoder", "pose_head")}
    sv = {k: s[k] for k in ("pose_encoder", "pose_head")}

    def pose_loss(pv, a, b):
        (x, y), _ = net.poses(pv, sv, a[:, 0], a[:, 1], a[:, 2], train=True)
        (z, w), _ = net.poses(pv, sv, b[:, 0], b[:, 1], b[:, 2], train=True)
        return x.sum() + y.sum() + z.sum() + w.sum()

    out["pose_net_fwd_bwd"] = timed(jax.jit(jax.grad(pose_loss)), pv, group_t, source,
                                    iters=iters)[1]

    def mixing(key, src_u8, src_sem, src_k, tgt, tgt_k):
        pseudo = jnp.zeros(tgt.shape[:3], jnp.int32)
        return steps.mixed_images(key, source_t=src_u8, source_sem=src_sem, source_k=src_k,
                                   mix_targets=tgt, mix_target_labels=pseudo, target_k=tgt_k,
                                   mixing=adapt.mixing, jitter=adapt.color_jitter)

    out["mixing"] = timed(jax.jit(mixing), jax.random.PRNGKey(0), jnp.asarray(batch["source"][:m, 1]),
                          jnp.asarray(batch["source_semantic"][:m]), jnp.asarray(batch["source_k"][:m]),
                          group_t[:m, 1], jnp.asarray(np.stack([batch["online_k"]] * m)),
                          iters=iters)[1]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target-size", type=parse_hw, default=(96, 352))
    ap.add_argument("--source-size", type=parse_hw, default=(128, 256))
    ap.add_argument("--encoder", type=int, default=101)
    ap.add_argument("--iters", type=int, default=7, help="timed frames after warm-up (>= 5)")
    ap.add_argument("--no-breakdown", action="store_true")
    ap.add_argument("--conv", choices=IMPLEMENTATIONS, default="auto",
                    help="convolution lowering (auto: im2col on the CPU where it is faster, else XLA's kernels)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    with conv_implementation(args.conv):  # steps are traced on their first call, inside
        return _run(args)


def _run(args):
    (ht, wt), (hs, ws) = args.target_size, args.source_size
    rng = np.random.default_rng(0)
    net = CoDEPSNet(encoder_depth=args.encoder, pose_encoder_depth=18)
    variables = net.init(jax.random.PRNGKey(0), (hs, ws))
    config = Config()
    tx = make_optimizer(1e-4)
    state = create_train_state(variables, tx=tx, trainable=config.adapt.trainable.modules(),
                               key=jax.random.PRNGKey(1))
    step = steps.make_adapt_step(net, tx, config.adapt, config.losses, config.eval)

    source = SourceBuffer(source_spec((hs, ws)), 8, seed=0)
    for _ in range(8):
        source.add({"frames": rng.integers(0, 256, (3, hs, ws, 3), dtype=np.uint8),
                    "intrinsics": np.array([1.1 * ws, 1.1 * ws, ws / 2, hs / 2], np.float32),
                    "semantic": rng.integers(0, NUM_CLASSES, (hs, ws)).astype(np.uint8),
                    "semantic_weights": np.ones((hs, ws), np.float32)})
    feat_dim = 2048 if args.encoder >= 50 else 512
    target = make_target_buffer(config, (ht, wt), feat_dim)
    metrics = ProtocolMetrics()

    def frame(i):
        sample = Sample(frames=rng.integers(0, 256, (3, ht, wt, 3), dtype=np.uint8),
                        intrinsics=(0.39 * wt, 0.39 * wt, wt / 2, hs / 2),
                        semantic=rng.integers(0, NUM_CLASSES, (ht, wt)).astype(np.uint8),
                        instance=np.zeros((ht, wt), np.int32),
                        depth=rng.uniform(1, 80, (ht, wt)).astype(np.float32), name=str(i))
        return sample

    def iteration(state, sample):
        t0 = time.perf_counter()
        batch = assemble_batch(sample, target, source, config)
        t1 = time.perf_counter()
        state, out = step(state, batch)
        out = jax.device_get(out)
        t2 = time.perf_counter()
        target.maybe_add({"frames": sample.frames, "intrinsics": np.asarray(sample.intrinsics, np.float32)},
                         out["features"])
        metrics.update(out, sample)
        t3 = time.perf_counter()
        return state, (t3 - t0, (t1 - t0) + (t3 - t2), out)

    t = time.perf_counter()
    state, (_, _, out) = iteration(state, frame(0))
    compile_s = time.perf_counter() - t
    state, _ = iteration(state, frame(1))  # second warm-up: the target slots start to fill
    totals, hosts = [], []
    for i in range(max(5, args.iters)):
        state, (total, host, out) = iteration(state, frame(i + 2))
        totals.append(total)
        hosts.append(host)
    result = {
        "target_size": [ht, wt], "source_size": [hs, ws], "encoder": args.encoder,
        "conv": args.conv,
        "device": str(jax.devices()[0].device_kind), "platform": platform.processor() or platform.machine(),
        "cpu_count": __import__("os").cpu_count(), "jax": jax.__version__, "commit": commit(),
        "iters": len(totals), "median_s": statistics.median(totals), "min_s": min(totals),
        "max_s": max(totals), "frames_per_s": 1.0 / statistics.median(totals),
        "compile_s": compile_s, "peak_rss_gb": peak_rss_gb(), "peak_device_gb": device_peak_gb(),
        "breakdown": {"host": statistics.median(hosts)},
    }
    print(json.dumps(result, indent=1), flush=True)  # the headline numbers, before the breakdown
    if not args.no_breakdown:
        # the state's arrays, not `variables`: those were donated to the first step
        current = {"params": state.params, "batch_stats": state.batch_stats}
        result["breakdown"].update(breakdown(net, current, assemble_batch(frame(99), target, source, config),
                                             config.adapt, iters=3))
    result["peak_rss_gb"] = peak_rss_gb()
    print(json.dumps(result, indent=1))
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
