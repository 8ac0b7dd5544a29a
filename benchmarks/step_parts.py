"""The adaptation step's trained parts under two settings of the CPU convolution lowering, interleaved.

    python benchmarks/step_parts.py --encoder 101 --target-size 192,704 --source-size 256,512 \
        --set _GRAD_MIN_IN_PER_OUT=1000000000 --rounds 7 --json benchmarks/results/step_parts.json

Times the jitted gradient of the depth and semantic heads (on frozen-encoder features of 3 target
and 4 source-size images, as the step has them) and of the pose network (the online triplet, the
target replay and the source replay, each its own training-mode pass), each compiled twice: with
`codeps_jax.runtime.conv` as it is ("default") and with the module constants given by `--set`
("variant"; read at trace time, so a threshold of the "auto" lowering can be moved without editing
the code). The four programs then run in turn, round after round, in one process, so that the
machine's drift from minute to minute falls on both settings alike (and the order is reversed
every other round, so that neither setting always runs first); the first round (warm-up) is left
out. Each program's median and, per part, the median over the rounds of default ÷ variant
seconds (> 1: the variant is faster) are printed and written to the JSON, with each program's
count of `dot` instructions (which tells whether the setting changed the program at all).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from adapt_step import commit, parse_hw, part_losses, write_json
from codeps_jax.method import image_ops
from codeps_jax.models.codeps import CoDEPSNet
from codeps_jax.runtime import conv


def parse_setting(text: str) -> tuple[str, int]:
    """"NAME=INT" -> (NAME, INT), NAME an integer constant of codeps_jax.runtime.conv."""
    name, sep, value = text.partition("=")
    if not sep or not isinstance(getattr(conv, name, None), int):
        ints = sorted(n for n, v in vars(conv).items() if n.lstrip("_").isupper() and isinstance(v, int))
        raise argparse.ArgumentTypeError(f"--set {text!r}: expected NAME=INT with NAME one of {ints}")
    try:
        return name, int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--set {text!r}: {value!r} is not an integer") from None


def trained_parts(net: CoDEPSNet, variables: dict, target_hw, source_hw, seed: int = 0):
    """{part: (loss fn, args)} of the step's trained parts at its shapes (random images; the losses
    are adapt_step.part_losses)."""
    p, s = variables["params"], variables["batch_stats"]
    rng = np.random.default_rng(seed)
    frames = lambda n, hw: image_ops.to_float(jnp.asarray(rng.integers(0, 256, (n, 3, *hw, 3), np.uint8)))
    target, source = frames(3, target_hw), frames(2, source_hw)  # online + 2 replay; 2 replay
    enc = jax.jit(lambda p, s, x: net.encode(p, s, x, train=False)[0])
    feats_t = enc(p["encoder"], s["encoder"], target[:, 1])
    feats_s = enc(p["encoder"], s["encoder"], jnp.concatenate([source[:, 1], source[:, 1]]))

    heads, pose = part_losses(net, s, source.shape[0])
    return {"heads": (heads, ({k: p[k] for k in ("depth_head", "semantic_head")}, feats_t, feats_s)),
            "pose_network": (pose, ({k: p[k] for k in ("pose_encoder", "pose_head")},
                                    target[:1], target[1:], source))}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--encoder", type=int, default=101, choices=(18, 34, 50, 101))
    parser.add_argument("--target-size", type=parse_hw, default=(192, 704))
    parser.add_argument("--source-size", type=parse_hw, default=(256, 512))
    parser.add_argument("--set", type=parse_setting, action="append", required=True,
                        dest="settings", help="NAME=INT of codeps_jax.runtime.conv for the variant")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if args.rounds < 1:
        parser.error(f"--rounds must be >= 1, got {args.rounds}")

    net = CoDEPSNet(encoder_depth=args.encoder, pose_encoder_depth=18)
    variables = net.init(jax.random.PRNGKey(0), args.source_size)
    parts = trained_parts(net, variables, args.target_size, args.source_size)
    default = {name: getattr(conv, name) for name, _ in args.settings}
    programs = {}
    for setting, values in (("default", default), ("variant", dict(args.settings))):
        for name, value in values.items():
            setattr(conv, name, value)
        try:
            with conv.conv_implementation("auto"):
                for part, (fn, fn_args) in parts.items():
                    compiled = jax.jit(jax.grad(fn)).lower(*fn_args).compile()
                    programs[(part, setting)] = (compiled, fn_args, compiled.as_text().count(" dot("))
        finally:
            for name, value in default.items():
                setattr(conv, name, value)
        print(f"compiled the {setting} programs", file=sys.stderr, flush=True)

    times = {key: [] for key in programs}
    order = list(programs)
    for r in range(args.rounds + 1):
        for key in (order if r % 2 else order[::-1]):  # the order reversed every other round
            compiled, fn_args, _ = programs[key]
            start = time.perf_counter()
            jax.block_until_ready(compiled(*fn_args))
            if r:  # round 0 warms up
                times[key].append(time.perf_counter() - start)

    result = {"target_size": list(args.target_size), "source_size": list(args.source_size),
              "encoder": args.encoder, "variant": dict(args.settings), "default": default,
              "rounds": args.rounds, "device": str(jax.devices()[0]),
              "platform": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
              "jax": jax.__version__, "commit": commit(), "parts": {}}
    print("| part | default s | variant s | default/variant (median per round) | dots default, variant |")
    print("|---|---:|---:|---:|---|")
    for part in parts:
        d, v = times[(part, "default")], times[(part, "variant")]
        ratios = [a / b for a, b in zip(d, v)]
        row = {"default_s": statistics.median(d), "variant_s": statistics.median(v),
               "default_times_s": d, "variant_times_s": v, "speedup": statistics.median(ratios),
               "speedup_per_round": ratios, "dots_default": programs[(part, "default")][2],
               "dots_variant": programs[(part, "variant")][2]}
        result["parts"][part] = row
        print(f"| {part} | {row['default_s']:.3f} | {row['variant_s']:.3f} | {row['speedup']:.3f} | "
              f"{row['dots_default']}, {row['dots_variant']} |", flush=True)
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
