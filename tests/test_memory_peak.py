"""benchmarks/memory_peak.py: the reading of XLA's live-range dump on a program whose peak is
known, and the one restructuring it compiles that changes arithmetic (the row-wise weight
gradient) against jax's own gradient."""

import importlib.util
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))  # the script imports adapt_step from its own folder
_SPEC = importlib.util.spec_from_file_location("memory_peak", BENCH / "memory_peak.py")
memory_peak = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(memory_peak)


def test_the_peak_of_a_known_program_is_its_three_live_arrays(tmp_path):
    """sum(sin(x) @ cos(x)) on a 512x512 float32 x: at the matmul, x (the argument), sin(x) and
    cos(x) are live, 1 MiB each; nothing else of that size."""
    f = jax.jit(lambda x: jnp.sum(jnp.sin(x) @ jnp.cos(x)))
    f.lower(jnp.ones((512, 512), jnp.float32)).compile(compiler_options={
        "xla_dump_to": str(tmp_path), "xla_dump_hlo_as_text": True,
        "xla_dump_hlo_module_re": ".*lambda.*"})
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
