"""Forward + backward of single convolutions: XLA's kernel against this project's CPU lowering.

    python benchmarks/conv_grads.py --json benchmarks/results/conv_grads_cpu.json
    python benchmarks/conv_grads.py --shapes "4,128,256,240,14;10,192,704,6,64,7,2" --repeats 5

A shape is "B,H,W,Cin,Cout[,k,stride]" (input size; k x k kernel, default 3x3, stride 1, padding
k // 2); the default shapes are the adaptation step's at ResNet-101, 192x704 target / 256x512
source (semantic head, decoders, the pose network's stem and stages). For each: the forward
under `conv_implementation("xla")`, and the jitted gradient of sum(y^2) with respect to input and
kernel under "xla" and under "auto" (which, where `runtime/conv.py` says so, keeps XLA's forward
and takes the gradients as matmuls), with the largest relative difference of the two gradients.
Medians over `--repeats` calls after one warm-up call (the compile), milliseconds.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from adapt_step import commit, write_json
from codeps_jax.runtime.conv import conv_general_dilated, conv_implementation

DEFAULT_SHAPES = ("4,256,512,240,14;4,128,256,240,14;5,96,352,64,32;5,48,176,128,64;"
                  "10,48,176,64,64;5,24,88,256,128;10,24,88,128,128;5,192,704,16,16;"
                  "5,96,352,32,16;10,192,704,6,64,7,2;10,96,352,6,64,7,2;10,48,176,64,128,3,2")
DN = ("NHWC", "HWIO", "NHWC")


def _median_ms(fn, *args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def _conv(impl: str, k: int, stride: int):
    pad = ((k // 2, k // 2), (k // 2, k // 2))

    def conv(x, w):
        with conv_implementation(impl):
            return conv_general_dilated(x, w, (stride, stride), pad, dimension_numbers=DN)
    return conv


def measure(shape: tuple[int, ...], repeats: int, seed: int = 0) -> dict:
    """Times one shape (B, H, W, Cin, Cout, k, stride); returns its row of the JSON."""
    b, h, w, cin, cout, k, stride = shape
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.standard_normal((b, h, w, cin), np.float32))
    kernel = jnp.asarray(rng.standard_normal((k, k, cin, cout), np.float32) / np.sqrt(k * k * cin))
    grads = {impl: jax.jit(jax.grad(lambda x, w, f=_conv(impl, k, stride): jnp.sum(f(x, w) ** 2),
                                    argnums=(0, 1))) for impl in ("xla", "auto")}
    ref, ours = grads["xla"](x, kernel), grads["auto"](x, kernel)
    rel = max(float(jnp.max(jnp.abs(a - r)) / jnp.max(jnp.abs(r))) for a, r in zip(ours, ref))
    row = {"shape": list(shape),
           "forward_ms": _median_ms(jax.jit(_conv("xla", k, stride)), x, kernel, repeats=repeats),
           "xla_fwd_bwd_ms": _median_ms(grads["xla"], x, kernel, repeats=repeats),
           "auto_fwd_bwd_ms": _median_ms(grads["auto"], x, kernel, repeats=repeats),
           "max_rel_grad_diff": rel}
    row["speedup"] = row["xla_fwd_bwd_ms"] / row["auto_fwd_bwd_ms"]
    return row


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--shapes", default=DEFAULT_SHAPES, help='"B,H,W,Cin,Cout[,k,stride];..."')
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    try:
        shapes = [tuple(int(v) for v in s.split(",")) for s in args.shapes.split(";") if s.strip()]
    except ValueError:
        shapes = []
    if not shapes or any(len(s) not in (5, 7) or min(s) < 1 for s in shapes):
        parser.error(f"--shapes: expected positive 'B,H,W,Cin,Cout[,k,stride];...', "
                     f"got {args.shapes!r}")
    shapes = [s if len(s) == 7 else (*s, 3, 1) for s in shapes]
    rows = []
    print("| conv, B x input HxW | XLA fwd ms | XLA fwd+bwd ms | auto fwd+bwd ms | speed-up |")
    print("|---|---:|---:|---:|---:|")
    for shape in shapes:
        row = measure(shape, args.repeats)
        rows.append(row)
        b, h, w, cin, cout, k, stride = shape
        print(f"| {k}x{k}/{stride} {cin}->{cout}, {b} x {h}x{w} | {row['forward_ms']:.1f} | "
              f"{row['xla_fwd_bwd_ms']:.1f} | {row['auto_fwd_bwd_ms']:.1f} | "
              f"{row['speedup']:.2f}x |", flush=True)
    result = {"device": str(jax.devices()[0]),
              "platform": platform.processor() or platform.machine(),
              "cpu_count": os.cpu_count(),
              "jax": jax.__version__, "commit": commit(), "repeats": args.repeats, "rows": rows}
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
