"""What the adaptation step's memory peak is made of, by XLA's own buffer assignment.

    python benchmarks/memory_peak.py --encoder 101 --target-size 192,704 --source-size 256,512 \
        --json benchmarks/results/memory_peak_cpu_192x704.json

Compiles the step as the online loop does (from the train state's and the batch's shapes) with
XLA's dumps of the step's module on, into a temporary folder, and reports
`memory_analysis()` (arguments: the train state; temporaries: one block per call) and the buffers
live at the peak of XLA's schedule (its live-range dump), grouped by the `op_name` of the
instruction that defines them (`jvp(...)`: the forward, `transpose(jvp(...))`: the backward).
Nothing runs. The persistent compilation cache is off in this process: an executable loaded from
it is not compiled, so XLA would write no dump.

`--variant` compiles the step with one of the restructurings tried against the peak instead (none
of them is the project's code): `remat_photometric` wraps the photometric and smoothness terms
in `jax.checkpoint` (the warps and SSIM maps recomputed in the backward pass), `remat_pose` the
pose network's passes, `wgrad_rows` computes the strided convolutions' weight gradient one kernel
row at a time (a 7x smaller column matrix for the pose network's 7x7 stem).
"""

from __future__ import annotations

import argparse
import collections
import re
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp

from adapt_step import adapt_setup, commit, parse_hw, write_json
from codeps_jax.method import adaptation, losses, prediction
from codeps_jax.online.batches import abstract_batch, batch_spec
from codeps_jax.runtime import conv

VARIANTS = ("none", "remat_photometric", "remat_pose", "wgrad_rows")

_PEAK = re.compile(r"\s*Live ranges at (\d+) \(peak\):")
_LIVE = re.compile(r"\s*(\S+?)(\{[^}]*\})?: (\d+) bytes")
_DEFINE = re.compile(r"\s*(?:ROOT )?%(\S+) = (\S+) ([\w-]+)\(.*?op_name=\"([^\"]*)\"")


def peak_buffers(dump_dir: Path | str, module: str) -> dict:
    """The buffers live at the peak of XLA's schedule of `module` (a name in the dump's files).

    Reads `*{module}.cpu_after_optimizations-live-range.txt` (the peak's buffers and sizes) and the
    optimized HLO beside it (each buffer's shape and op_name; a parameter's op_name is the
    argument's name, prefixed "parameter:").
    Returns {"time": schedule step of the peak, "bytes": sum, "buffers": [(bytes, name, shape,
    op_name)] largest first}.
    """
    dump_dir = Path(dump_dir)
    ranges = sorted(dump_dir.glob(f"*{module}.cpu_after_optimizations-live-range.txt"))
    if len(ranges) != 1:
        raise FileNotFoundError(f"{dump_dir}: expected one live-range dump of module {module!r}, "
                                f"found {[p.name for p in ranges]}")
    hlo = ranges[0].with_name(ranges[0].name.replace("-live-range", ""))
    defined = {}
    for line in hlo.read_text().splitlines():
        m = _DEFINE.match(line)
        if m:
            op = m.group(4)
            defined[m.group(1)] = (m.group(2), f"parameter:{op}" if m.group(3) == "parameter" else op)
    lines = ranges[0].read_text().splitlines()
    start = next((i for i, l in enumerate(lines) if _PEAK.match(l)), None)
    if start is None:
        raise ValueError(f"{ranges[0]}: no 'Live ranges at ... (peak):' section")
    buffers = []
    for line in lines[start + 1:]:
        m = _LIVE.match(line)
        if not m:
            break
        shape, op = defined.get(m.group(1), ("", ""))
        buffers.append((int(m.group(3)), m.group(1), shape, op))
    buffers.sort(key=lambda b: -b[0])
    return {"time": int(_PEAK.match(lines[start]).group(1)), "bytes": sum(b[0] for b in buffers),
            "buffers": buffers}


def no_compilation_cache() -> None:
    """Turns the persistent compilation cache off in this process; call it before the first
    compile (jax decides once per process whether it uses the cache). An executable loaded from
    the cache is not compiled, so XLA would write no dump for `compile_dumped`."""
    jax.config.update("jax_enable_compilation_cache", False)


def compile_dumped(lowered, dump_dir: Path | str, module_re: str):
    """`lowered.compile()` with XLA's text dumps (HLO after each pass, buffer assignment, live
    ranges) of the modules matching `module_re` written into `dump_dir`."""
    return lowered.compile(compiler_options={
        "xla_dump_to": str(dump_dir), "xla_dump_hlo_as_text": True,
        "xla_dump_hlo_module_re": module_re})


def by_op(buffers, depth: int = 3) -> list[tuple[str, int]]:
    """[(op_name's first `depth` components past the jit(...) prefix, bytes)], largest first;
    the parameters (the step's arguments: the train state and the batch) are one group,
    "(arguments)", the buffers without an op_name another, "(no op_name)"."""
    groups = collections.Counter()
    for size, _, _, op in buffers:
        if op.startswith("parameter:"):
            groups["(arguments)"] += size
            continue
        parts = op.split("/")[1:] if op.startswith("jit(") else op.split("/")
        groups["/".join(parts[:depth]) if op else "(no op_name)"] += size
    return groups.most_common()


def _wgrad_rows_bwd(strides, pads, residuals, dy):
    """`conv._conv_input_columns_grad`'s backward with the weight gradient one kernel row at a
    time (the same sums; a column matrix of kw*Cin instead of kh*kw*Cin)."""
    x, kernel = residuals
    kh, kw, cin, cout = kernel.shape
    _, vjp = jax.vjp(lambda x: conv._xla_conv(x, kernel, strides, pads), x)
    padded = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
    taps = conv._taps(padded, (kh, kw), strides, (1, 1), dy.shape[1:3])
    flat = dy.reshape(-1, cout)
    rows = [jnp.dot(jnp.concatenate(taps[a * kw:(a + 1) * kw], -1).reshape(-1, kw * cin).T, flat)
            for a in range(kh)]
    return vjp(dy)[0], jnp.stack(rows).reshape(kh, kw, cin, cout)


def apply_variant(name: str) -> None:
    """Patches this process's step for `--variant name` (see the module docstring)."""
    if name == "remat_photometric":
        losses.photometric_and_smoothness = jax.checkpoint(losses.photometric_and_smoothness,
                                                          static_argnums=(6,))
    elif name == "remat_pose":
        prediction.pair_poses = jax.checkpoint(prediction.pair_poses, static_argnums=(0, 4))
    elif name == "wgrad_rows":
        conv._conv_input_columns_grad.defvjp(conv._conv_input_columns_grad_fwd, _wgrad_rows_bwd)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target-size", type=parse_hw, default=(192, 704))
    ap.add_argument("--source-size", type=parse_hw, default=(256, 512))
    ap.add_argument("--encoder", type=int, default=101)
    ap.add_argument("--variant", choices=VARIANTS, default="none")
    ap.add_argument("--top", type=int, default=15, help="groups and buffers listed")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    no_compilation_cache()
    apply_variant(args.variant)
    net, variables, config, tx, new_state = adapt_setup(args.encoder, args.source_size,
                                                        with_state=False)
    step = adaptation.make_adapt_step(net, tx, config.adapt, config.losses, config.eval)
    batch = abstract_batch(batch_spec(config, args.target_size, args.source_size))
    lowered = step.lower(jax.eval_shape(new_state, variables), batch)
    with tempfile.TemporaryDirectory() as dump:
        compiled = compile_dumped(lowered, dump, ".*adapt_step.*")
        peak = peak_buffers(dump, "jit_adapt_step")
    m = compiled.memory_analysis()
    gb = lambda b: round(b / 1e9, 4)
    result = {
        "target_size": list(args.target_size), "source_size": list(args.source_size),
        "encoder": args.encoder, "variant": args.variant, "commit": commit(),
        "jax": jax.__version__, "device": str(jax.devices()[0].device_kind),
        "arguments_gb": gb(m.argument_size_in_bytes), "outputs_gb": gb(m.output_size_in_bytes),
        "aliased_gb": gb(m.alias_size_in_bytes), "temporaries_gb": gb(m.temp_size_in_bytes),
        "peak_time": peak["time"], "peak_live_gb": gb(peak["bytes"]),
        "peak_buffers": len(peak["buffers"]),
        "peak_by_op_gb": [[op, gb(size)] for op, size in by_op(peak["buffers"])[:args.top]],
        "peak_largest": [{"gb": gb(size), "name": name, "shape": shape, "op_name": op}
                         for size, name, shape, op in peak["buffers"][:args.top]],
    }
    print(f"{args.variant}: arguments {result['arguments_gb']:.2f} GB, temporaries "
          f"{result['temporaries_gb']:.2f} GB; live at the peak ({result['peak_buffers']} buffers) "
          f"{result['peak_live_gb']:.2f} GB:")
    for op, size in result["peak_by_op_gb"]:
        print(f"  {size:7.3f} GB  {op}")
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
