"""benchmarks/memory_peak.py: the reading of XLA's live-range dump on a program whose peak is
known, its dumps with the program already in the persistent cache, the one restructuring it
compiles that changes arithmetic (the row-wise weight gradient) against jax's own gradient, and
(slow) the script on the tiny network's step."""

import importlib.util
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
sys.path.insert(0, str(BENCH))  # the script imports adapt_step from its own folder
_SPEC = importlib.util.spec_from_file_location("memory_peak", BENCH / "memory_peak.py")
memory_peak = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(memory_peak)


def test_the_peak_of_a_known_program_is_its_three_live_arrays(tmp_path):
    """sum(sin(x) @ cos(x)) on a 512x512 float32 x: at the matmul, x (the argument), sin(x) and
    cos(x) are live, 1 MiB each; nothing else of that size."""
    f = jax.jit(lambda x: jnp.sum(jnp.sin(x) @ jnp.cos(x)))
    memory_peak.compile_dumped(f.lower(jnp.ones((512, 512), jnp.float32)), tmp_path, ".*lambda.*")
    peak = memory_peak.peak_buffers(tmp_path, "jit__lambda")
    big = [b for b in peak["buffers"] if b[0] >= 2**20]
    assert [b[0] for b in big] == [2**20] * 3
    assert peak["bytes"] == sum(b[0] for b in peak["buffers"]) < 3 * 2**20 + 1024
    assert all(b[2] == "f32[512,512]{1,0}" for b in big)
    assert sorted(b[3] for b in big) == ["jit(<lambda>)/cos", "jit(<lambda>)/sin", "parameter:x"]
    assert dict(memory_peak.by_op(big)) == {"(arguments)": 2**20, "cos": 2**20, "sin": 2**20}
    with pytest.raises(FileNotFoundError, match="no_such_module"):
        memory_peak.peak_buffers(tmp_path, "no_such_module")


@pytest.mark.parametrize("stride", [1, 2])
def test_the_rowwise_weight_gradient_is_the_gradient(stride):
    """The `wgrad_rows` variant's backward: the input and weight gradients of a 7x7 convolution
    (6 -> 8 channels, the pose stem's kernel) equal jax's gradients of XLA's convolution."""
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, 20, 24, 6)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(7, 7, 6, 8)), jnp.float32)
    pads = ((3, 3), (3, 3))
    conv = lambda x, k: lax.conv_general_dilated(x, k, (stride, stride), pads,
                                                 dimension_numbers=("NHWC", "HWIO", "NHWC"))
    y, vjp = jax.vjp(conv, x, k)
    dy = jnp.asarray(rng.normal(size=y.shape), jnp.float32)
    dx_ref, dk_ref = vjp(dy)
    dx, dk = memory_peak._wgrad_rows_bwd((stride, stride), pads, (x, k), dy)
    np.testing.assert_allclose(dx, dx_ref, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(dk, dk_ref, rtol=1e-5, atol=1e-3)


# One process per call: jax decides once per process whether it uses the persistent cache.
_CACHED_COMPILE = textwrap.dedent("""
    import sys
    import jax, jax.numpy as jnp
    import memory_peak
    cache, dump, mode = sys.argv[1:]
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if mode == "no_cache":
        memory_peak.no_compilation_cache()
    lowered = jax.jit(lambda x: jnp.sum(jnp.tanh(x) @ x)).lower(jnp.ones((64, 64)))
    if mode == "fill":
        lowered.compile()
    else:
        memory_peak.compile_dumped(lowered, dump, ".*lambda.*")
""")


def test_the_dump_is_written_when_the_program_is_in_the_persistent_cache(tmp_path):
    """A process fills the persistent cache with a program; another that compiles it with the
    dumps on loads it from there and writes no live-range dump, unless the cache is off."""
    cache = tmp_path / "cache"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        filter(None, [str(BENCH), str(ROOT), os.environ.get("PYTHONPATH")])))

    def run(mode):
        dump = tmp_path / mode
        subprocess.run([sys.executable, "-c", _CACHED_COMPILE, str(cache), str(dump), mode],
                       env=env, check=True, timeout=300)
        return sorted(p.name for p in dump.glob("*live-range.txt")) if dump.exists() else []

    run("fill")
    assert list(cache.iterdir()), "the first process wrote no cache entry"
    assert run("cache") == []  # loaded, not compiled: what made the script fail on a warm cache
    assert len(run("no_cache")) == 1


@pytest.mark.slow
def test_memory_peak_reports_the_peak_of_the_compiled_step(tmp_path):
    """The script on the tiny network's step (ResNet-18, 32x64), with a variant: the JSON it
    promises, and a peak made of the donated arguments and the temporaries."""
    out = tmp_path / "memory_peak.json"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT),
                                                                    os.environ.get("PYTHONPATH")])))
    proc = subprocess.run(
        [sys.executable, str(BENCH / "memory_peak.py"), "--encoder", "18", "--target-size", "32,64",
         "--source-size", "32,64", "--variant", "remat_pose", "--top", "5", "--json", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    r = json.loads(out.read_text())
    assert (r["target_size"], r["source_size"], r["encoder"], r["variant"]) == (
        [32, 64], [32, 64], 18, "remat_pose")
    for key in ("arguments_gb", "temporaries_gb", "peak_live_gb"):
        assert math.isfinite(r[key]) and r[key] > 0, (key, r[key])
    # the state is donated: the outputs alias the arguments
    assert r["aliased_gb"] == pytest.approx(r["outputs_gb"], rel=0.01)
    # what is live at the peak is arguments and temporaries, the arguments among it at most all
    assert r["peak_live_gb"] <= r["arguments_gb"] + r["temporaries_gb"] + 1e-3
    groups = dict(r["peak_by_op_gb"])
    assert 0 < groups["(arguments)"] <= r["arguments_gb"] + 1e-4
    assert len(r["peak_by_op_gb"]) == len(r["peak_largest"]) == 5
    sizes = [b["gb"] for b in r["peak_largest"]]
    assert sizes == sorted(sizes, reverse=True) and r["peak_buffers"] >= 5
