"""The im2col convolution lowering equals XLA's convolution (values and gradients)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from jax import lax

from codeps_jax.models.codeps import CoDEPSNet
from codeps_jax.runtime.conv import (Conv, conv_general_dilated, conv_implementation,
                                    current_implementation)
from codeps_jax.models.resnet import TEST_DEPTH

DN = ("NHWC", "HWIO", "NHWC")


def _pair(x, w, *, stride, padding, dilation=(1, 1), groups=1):
    """(im2col result, XLA result) of the same convolution."""
    args = dict(window_strides=(stride, stride), padding=padding, rhs_dilation=dilation,
                dimension_numbers=DN, feature_group_count=groups)
    with conv_implementation("im2col"):
        ours = conv_general_dilated(x, w, **args)
    return ours, lax.conv_general_dilated(x, w, **args)


def _random(shape, seed):
    return jax.random.normal(jax.random.PRNGKey(seed), shape, jnp.float32)


@pytest.mark.parametrize("hw,cin,cout,k,stride,padding", [
    ((16, 24), 3, 8, 7, 2, ((3, 3), (3, 3))),    # ResNet stem
    ((9, 13), 5, 6, 3, 1, ((1, 1), (1, 1))),     # odd sizes
    ((9, 13), 5, 6, 3, 2, ((1, 1), (1, 1))),     # stride 2, odd sizes
    ((8, 8), 4, 7, 1, 2, ((0, 0), (0, 0))),      # 1x1 downsample projection
    ((2, 4), 16, 16, 3, 1, ((1, 1), (1, 1))),    # the tiny-map case XLA:CPU is slow on
    ((6, 10), 3, 2, 3, 1, "VALID"),
    ((7, 10), 3, 2, 3, 2, "SAME"),               # asymmetric SAME padding
    ((6, 6), 2, 3, 3, 1, ((2, 0), (0, 1))),      # uneven explicit padding
])
def test_dense_conv_matches_xla(hw, cin, cout, k, stride, padding):
    x, w = _random((2, *hw, cin), 0), _random((k, k, cin, cout), 1)
    ours, ref = _pair(x, w, stride=stride, padding=padding)
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)


def test_dilated_and_depthwise_conv_match_xla():
    x = _random((2, 11, 12, 6), 0)
    ours, ref = _pair(x, _random((3, 3, 6, 4), 1), stride=1, padding=((2, 2), (2, 2)),
                      dilation=(2, 2))
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)
    ours, ref = _pair(x, _random((5, 5, 1, 6), 2), stride=1, padding=((2, 2), (2, 2)), groups=6)
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-5)


def test_grouped_conv_falls_back_to_xla():
    x = _random((1, 6, 6, 4), 0)
    ours, ref = _pair(x, _random((3, 3, 2, 4), 1), stride=1, padding="SAME", groups=2)
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-6)


@settings(max_examples=10, deadline=None)  # each example compiles two gradients of new shapes
@given(h=st.integers(1, 9), w=st.integers(1, 9), k=st.sampled_from([1, 3, 5]),
       stride=st.integers(1, 2), depthwise=st.booleans(), seed=st.integers(0, 1000))
def test_gradients_match_xla(h, w, k, stride, depthwise, seed):
    cin = 3
    x = _random((2, h, w, cin), seed)
    kernel = _random((k, k, 1 if depthwise else cin, cin if depthwise else 4), seed + 1)
    pad = ((k // 2, k // 2), (k // 2, k // 2))
    groups = cin if depthwise else 1
    probe = _random((2, (h - 1) // stride + 1, (w - 1) // stride + 1,
                     cin if depthwise else 4), seed + 2)

    def loss(impl, x, kernel):
        with conv_implementation(impl):
            y = conv_general_dilated(x, kernel, (stride, stride), pad, dimension_numbers=DN,
                                     feature_group_count=groups)
        return jnp.sum(y * probe)

    ours = jax.jit(jax.grad(lambda a, b: loss("im2col", a, b), argnums=(0, 1)))(x, kernel)
    ref = jax.grad(lambda a, b: loss("xla", a, b), argnums=(0, 1))(x, kernel)
    for a, b in zip(ours, ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)


# The test-only one-block-per-stage ResNet holds every convolution shape of ResNet-18 (each stage's
# strided first conv, its stride-1 conv, the 1x1 projection). Both compile the whole network's
# gradient twice (this file's costliest compiles), so they run with the slow tests; the default
# run checks every kind of convolution (dense, strided, dilated, depthwise, grouped, gradients)
# above.
@pytest.mark.slow
@pytest.mark.parametrize("depth", [TEST_DEPTH, 18])
def test_network_outputs_and_parameter_gradients_match_xla(depth):
    """The whole CoDEPS network: same parameters, same outputs and gradients under both lowerings."""
    net = CoDEPSNet(encoder_depth=depth, pose_encoder_depth=depth)
    variables = net.init(jax.random.PRNGKey(0), (64, 96))
    params, stats = variables["params"], variables["batch_stats"]
    images = jax.random.uniform(jax.random.PRNGKey(1), (2, 64, 96, 3))

    def loss(p, impl):
        with conv_implementation(impl):
            feats, _ = net.encode(p["encoder"], stats["encoder"], images, train=False)
            disp, _ = net.depth(p["depth_head"], feats)
            logits = net.semantics(p["semantic_head"], feats)
            inst, _ = net.instances(p["instance_head"], stats["instance_head"], feats, train=False)
        return (jnp.mean(disp * images[..., :1]) + jnp.mean(jnp.sin(logits))
                + jnp.mean(inst["center"] * inst["offset"][..., :1]))

    # Both jitted (XLA's convolution is the reference either way): eagerly, the reference
    # dispatches and compiles each operation on its own, slower than one jitted program.
    grad = jax.jit(jax.value_and_grad(loss), static_argnums=1)
    ref_v, ref_g = grad(params, "xla")
    ours_v, ours_g = grad(params, "im2col")
    np.testing.assert_allclose(ours_v, ref_v, rtol=1e-5)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ours_g), jax.tree.leaves(ref_g)):
        scale = float(jnp.max(jnp.abs(b))) + 1e-12
        assert float(jnp.max(jnp.abs(a - b))) <= 1e-3 * scale, jax.tree_util.keystr(path)


def test_conv_module_parameters_are_nn_conv_parameters():
    import flax.linen as nn
    x = jnp.ones((1, 5, 5, 3))
    ours = Conv(4, (3, 3)).init(jax.random.PRNGKey(0), x)
    ref = nn.Conv(4, (3, 3)).init(jax.random.PRNGKey(0), x)
    assert jax.tree.map(jnp.shape, ours) == jax.tree.map(jnp.shape, ref)
    np.testing.assert_array_equal(ours["params"]["kernel"], ref["params"]["kernel"])


def test_implementation_choice():
    assert current_implementation() == ("im2col" if jax.default_backend() == "cpu" else "xla")
    with conv_implementation("xla"):
        assert current_implementation() == "xla"
    with pytest.raises(ValueError, match="conv implementation"):
        with conv_implementation("winograd"):
            pass


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="'auto' is XLA's kernel off the CPU")
def test_auto_uses_im2col_only_where_it_pays():
    def lowered_to_xla(x_shape, w_shape, groups=1):
        fn = lambda x, w: conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=DN,
                                               feature_group_count=groups)
        jaxpr = jax.make_jaxpr(fn)(jnp.zeros(x_shape), jnp.zeros(w_shape))
        return "conv_general_dilated" in str(jaxpr)

    assert not lowered_to_xla((6, 2, 4, 128), (3, 3, 128, 128))    # small map, many outputs
    assert lowered_to_xla((6, 64, 128, 240), (3, 3, 240, 14))       # few outputs: memory-bound
    assert lowered_to_xla((2, 48, 176, 64), (3, 3, 64, 64))         # large map: XLA is as fast
    assert not lowered_to_xla((2, 48, 176, 64), (1, 1, 64, 256))    # 1x1: a plain matmul
    assert not lowered_to_xla((2, 48, 176, 64), (5, 5, 1, 64), groups=64)  # depthwise


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="'auto' is XLA's kernel off the CPU")
@pytest.mark.parametrize("hw,cin,cout,k,padding", [
    ((9, 13), 64, 14, 3, ((1, 1), (1, 1))),      # the semantic head's last conv, small
    ((7, 6), 96, 32, 3, ((2, 0), (0, 1))),       # uneven explicit padding
    ((8, 9), 64, 1, 3, "VALID"),                 # the disparity conv (reflection-padded input)
    ((24, 25), 256, 96, 3, "SAME"),              # many inputs and outputs (the decoders' 640->128)
    ((24, 25), 64, 64, 5, "SAME"),               # 5x5 on a map above _MAX_PIXELS
])
def test_matmul_gradients_match_xla(hw, cin, cout, k, padding):
    """Many inputs, few outputs: XLA's forward, the gradients as matmuls; same numbers."""
    x, w = _random((2, *hw, cin), 0), _random((k, k, cin, cout), 1)

    def loss(impl, x, w):
        with conv_implementation(impl):
            y = conv_general_dilated(x, w, (1, 1), padding, dimension_numbers=DN)
        return jnp.sum(jnp.sin(y))

    grad = lambda impl: jax.grad(functools.partial(loss, impl), argnums=(0, 1))
    # One convolution (the forward) in the gradient program under "auto", three under "xla".
    assert str(jax.make_jaxpr(grad("auto"))(x, w)).count("conv_general_dilated") == 1
    assert str(jax.make_jaxpr(grad("xla"))(x, w)).count("conv_general_dilated") == 3
    (v_ours, g_ours), (v_ref, g_ref) = (jax.jit(jax.value_and_grad(
        functools.partial(loss, impl), argnums=(0, 1)))(x, w) for impl in ("auto", "xla"))
    np.testing.assert_allclose(v_ours, v_ref, rtol=1e-6)
    for a, b in zip(g_ours, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(b))))


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="'auto' is XLA's kernel off the CPU")
def test_matmul_gradients_only_where_they_pay():
    def convs_in_gradient(x_shape, w_shape, stride=1):
        fn = lambda x, w: jnp.sum(conv_general_dilated(x, w, (stride, stride), "SAME",
                                                       dimension_numbers=DN))
        jaxpr = jax.make_jaxpr(jax.grad(fn, argnums=(0, 1)))(jnp.zeros(x_shape), jnp.zeros(w_shape))
        return str(jaxpr).count("conv_general_dilated")

    assert convs_in_gradient((1, 40, 40, 240), (3, 3, 240, 14)) == 1
    assert convs_in_gradient((1, 40, 40, 16), (3, 3, 16, 16)) == 3       # few inputs: XLA's
    assert convs_in_gradient((1, 40, 40, 128), (3, 3, 128, 128)) == 3    # many outputs: XLA's
    assert convs_in_gradient((1, 40, 40, 256), (3, 3, 256, 128)) == 1    # twice the inputs: matmuls
    assert convs_in_gradient((1, 40, 40, 256), (3, 3, 256, 256)) == 3    # square: XLA's
    assert convs_in_gradient((1, 40, 40, 32), (3, 3, 32, 16)) == 3       # few inputs: XLA's
    assert convs_in_gradient((1, 40, 40, 128), (3, 3, 128, 32), stride=2) == 3  # strided, wide


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="'auto' is XLA's kernel off the CPU")
@pytest.mark.parametrize("hw,cin,cout,k,stride,padding", [
    ((48, 50), 6, 64, 7, 2, ((3, 3), (3, 3))),   # the pose network's stem, output above 512 px
    ((31, 40), 3, 8, 3, 2, "SAME"),              # asymmetric SAME padding
    ((30, 41), 5, 7, 5, 3, "VALID"),
])
def test_strided_weight_gradient_from_input_columns_matches_xla(hw, cin, cout, k, stride, padding):
    """Strided, few inputs: XLA's forward and input gradient, the weight gradient as one matmul."""
    x, w = _random((2, *hw, cin), 0), _random((k, k, cin, cout), 1)

    def loss(impl, x, w):
        with conv_implementation(impl):
            y = conv_general_dilated(x, w, (stride, stride), padding, dimension_numbers=DN)
        return jnp.sum(jnp.sin(y))

    grads = {impl: jax.jit(jax.value_and_grad(functools.partial(loss, impl), argnums=(0, 1)))
             for impl in ("auto", "xla")}
    # Compiled: the forward and the input gradient are XLA's convolutions, the weight gradient
    # is the one matmul; only the weight gradient asked for: the input gradient is not computed.
    hlo = grads["auto"].lower(x, w).compile().as_text()
    assert (hlo.count(" convolution("), hlo.count(" dot(")) == (2, 1)
    weight_only = jax.jit(jax.grad(functools.partial(loss, "auto"), argnums=1))
    assert weight_only.lower(x, w).compile().as_text().count(" convolution(") == 1
    (v_ours, g_ours), (v_ref, g_ref) = grads["auto"](x, w), grads["xla"](x, w)
    np.testing.assert_allclose(v_ours, v_ref, rtol=1e-6)
    for a, b in zip(g_ours, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * float(jnp.max(jnp.abs(b))))
