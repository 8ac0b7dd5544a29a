"""Convolution lowering that avoids XLA:CPU's slow convolution kernels.

XLA:CPU runs some convolutions far below its matrix-multiply speed (small feature maps with many
channels, and the weight gradients at most ResNet stage sizes), where the same product written as
shifted slices and one matmul runs at matmul speed (measured by benchmarks/conv_grads.py; current
tables in benchmarks/README.md, "Convolution lowering on the CPU"). `conv_general_dilated`
is a drop-in for `jax.lax.conv_general_dilated` (flax's `nn.Conv` takes it as its
`conv_general_dilated` attribute, so parameters and checkpoints are unchanged): on the CPU backend
it lowers NHWC/HWIO convolutions (any stride, padding and kernel dilation; dense or depthwise) to
`kh*kw` strided slices concatenated along channels and one `dot`; on GPU/TPU, and for anything
else (input dilation, grouped convolutions that are not depthwise), it calls XLA's convolution.

`conv_implementation("xla" | "im2col" | "auto")` picks the lowering for the code traced inside it
(default "auto": on the CPU, im2col for the convolutions where it is faster — see _MIN_COUT and
_MAX_PIXELS — and XLA's kernel for the rest, where stride-1 convolutions with many inputs and
few outputs (or at least twice as many inputs as outputs) take their gradients as two matmuls
instead of XLA's — see _GRAD_MIN_CIN — and
strided ones with few inputs their weight gradient as one — see _WGRAD_MAX_COLUMNS); the
choice is made at trace time, so a jitted function keeps the lowering it was traced with.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
from typing import Iterator, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

IMPLEMENTATIONS = ("auto", "xla", "im2col")
_IMPL: contextvars.ContextVar[str] = contextvars.ContextVar("codeps_jax_conv_impl", default="auto")

# Where "auto" uses im2col for a dense k x k convolution (k > 1; 1x1 and depthwise convolutions
# always take the slice path, which copies nothing): at least _MIN_COUT output channels — with
# fewer, the k*k-times-larger im2col matrix makes it memory-bound and slower than XLA's kernel —
# and at most _MAX_PIXELS output pixels per image, the small maps where XLA:CPU's kernels fall
# off. On large maps XLA's kernels are as fast and im2col only costs memory and compile time.
# Measured by benchmarks/conv_grads.py (single convolutions) and benchmarks/adapt_step.py --conv
# (the whole step); current tables in benchmarks/README.md.
_MIN_COUT = 64
_MAX_PIXELS = 512
# Where "auto" keeps XLA's forward kernel but computes the gradients as two matmuls (see
# `_conv_matmul_grads`): stride-1, undilated k x k convolutions (k > 1) with at least _GRAD_MIN_CIN
# inputs and at most _GRAD_MAX_COUT outputs, where XLA:CPU's own backward takes several times its
# forward and the matmul form of input and weight gradient is faster; with fewer inputs or more
# outputs XLA's gradients are as fast or faster.
# Also with at least _GRAD_MIN_IN_PER_OUT times as many inputs as outputs, however many outputs
# (see `_matmul_grads_pay`: the decoders' 1280->256, 640->128 and 256->128); square ones do not
# gain. Measured by benchmarks/conv_grads.py per convolution and benchmarks/step_parts.py
# (--set NAME=INT) in the step; current tables in benchmarks/README.md.
_GRAD_MIN_CIN = 64
_GRAD_MAX_COUT = 64
_GRAD_MIN_IN_PER_OUT = 2
# Where "auto" keeps XLA's forward kernel and input gradient but computes the weight gradient as
# one matmul of the input's columns (see `_conv_input_columns_grad`): strided, undilated k x k
# convolutions whose columns are narrow, kh*kw*Cin <= _WGRAD_MAX_COLUMNS (e.g. a ResNet stem, the
# pose network's 7x7, stride 2, 6->64), whose weight gradient XLA:CPU computes many times slower
# than its forward. Measured by benchmarks/conv_grads.py; current table in benchmarks/README.md.
_WGRAD_MAX_COLUMNS = 576
# flax's NHWC / HWIO / NHWC dimension numbers for 2-D convolutions.
_NHWC = lax.ConvDimensionNumbers(lhs_spec=(0, 3, 1, 2), rhs_spec=(3, 2, 0, 1), out_spec=(0, 3, 1, 2))


@contextlib.contextmanager
def conv_implementation(name: str) -> Iterator[None]:
    """Use lowering `name` ("auto", "xla", "im2col") for convolutions traced in this context."""
    if name not in IMPLEMENTATIONS:
        raise ValueError(f"conv implementation must be one of {IMPLEMENTATIONS}, got {name!r}")
    token = _IMPL.set(name)
    try:
        yield
    finally:
        _IMPL.reset(token)


def current_implementation() -> str:
    """"xla", or "im2col" where convolutions traced now may take it ("auto" resolved by backend;
    under "auto" each convolution still falls back to XLA where im2col does not pay)."""
    name = _IMPL.get()
    if name == "auto":
        return "im2col" if jax.default_backend() == "cpu" else "xla"
    return name


def _is_nhwc(dimension_numbers, ndim: int) -> bool:
    if ndim != 4:
        return False
    if dimension_numbers is None:
        return False
    if isinstance(dimension_numbers, lax.ConvDimensionNumbers):
        return tuple(dimension_numbers) == tuple(_NHWC)
    return tuple(dimension_numbers) == ("NHWC", "HWIO", "NHWC")


def conv_general_dilated(lhs: jax.Array, rhs: jax.Array, window_strides: Sequence[int],
                         padding, lhs_dilation: Sequence[int] | None = None,
                         rhs_dilation: Sequence[int] | None = None, dimension_numbers=None,
                         feature_group_count: int = 1, batch_group_count: int = 1,
                         precision=None, preferred_element_type=None) -> jax.Array:
    """`lax.conv_general_dilated` with the im2col lowering on the CPU (see the module docstring).

    Args (as lax): lhs [N, H, W, Cin]; rhs [kh, kw, Cin / groups, Cout]; padding "SAME", "VALID"
    or ((top, bottom), (left, right)).
    Returns:
      [N, Ho, Wo, Cout].
    """
    def native():
        return lax.conv_general_dilated(
            lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation,
            rhs_dilation=rhs_dilation, dimension_numbers=dimension_numbers,
            feature_group_count=feature_group_count, batch_group_count=batch_group_count,
            precision=precision, preferred_element_type=preferred_element_type)

    cin = lhs.shape[-1]
    depthwise = feature_group_count == cin and rhs.shape[2] == 1 and rhs.shape[3] == cin
    if (current_implementation() != "im2col" or not _is_nhwc(dimension_numbers, lhs.ndim)
            or batch_group_count != 1 or any(d != 1 for d in (lhs_dilation or (1, 1)))
            or (feature_group_count != 1 and not depthwise)):
        return native()
    kh, kw = rhs.shape[:2]
    sh, sw = window_strides
    dh, dw = rhs_dilation or (1, 1)
    if isinstance(padding, str):
        pads = lax.padtype_to_pads(lhs.shape[1:3], ((kh - 1) * dh + 1, (kw - 1) * dw + 1),
                                   window_strides, padding)
    else:
        pads = [tuple(p) for p in padding]
    x = jnp.pad(lhs, ((0, 0), pads[0], pads[1], (0, 0)))
    n, h, w, _ = x.shape
    ho = (h - (kh - 1) * dh - 1) // sh + 1
    wo = (w - (kw - 1) * dw - 1) // sw + 1
    if ho < 1 or wo < 1:
        return native()  # let XLA report the empty output the same way it always does
    if _IMPL.get() == "auto" and not (depthwise or kh * kw == 1
                                      or (rhs.shape[3] >= _MIN_COUT and ho * wo <= _MAX_PIXELS)):
        plain = (dh == dw == 1 and not depthwise and feature_group_count == 1
                 and precision is None and preferred_element_type is None)
        if plain and sh == sw == 1 and _matmul_grads_pay(cin, rhs.shape[3]):
            return _conv_matmul_grads(lhs, rhs, tuple(pads))
        if plain and (sh > 1 or sw > 1) and kh * kw * cin <= _WGRAD_MAX_COLUMNS:
            return _conv_input_columns_grad(lhs, rhs, (sh, sw), tuple(pads))
        return native()

    taps = _taps(x, (kh, kw), (sh, sw), (dh, dw), (ho, wo))
    if depthwise:  # one multiply-accumulate per tap, per channel
        out = sum(t * rhs[i // kw, i % kw, 0] for i, t in enumerate(taps))
        return out.astype(preferred_element_type) if preferred_element_type else out
    cols = taps[0] if len(taps) == 1 else jnp.concatenate(taps, -1)
    return jnp.dot(cols, rhs.reshape(kh * kw * cin, rhs.shape[3]), precision=precision,
                   preferred_element_type=preferred_element_type)


def _matmul_grads_pay(cin: int, cout: int) -> bool:
    """Whether a stride-1 k x k convolution (k > 1) takes its gradients as two matmuls."""
    return cin >= _GRAD_MIN_CIN and (cout <= _GRAD_MAX_COUT or cin >= _GRAD_MIN_IN_PER_OUT * cout)


def _taps(padded: jax.Array, kernel_hw: tuple[int, int], strides: tuple[int, int],
          dilation: tuple[int, int], out_hw: tuple[int, int]) -> list[jax.Array]:
    """The kh*kw views [N, Ho, Wo, C] of a padded input [N, Hp, Wp, C] that the kernel's taps
    (a, b) see, in row-major tap order (concatenated along channels: the im2col columns)."""
    kh, kw = kernel_hw
    sh, sw = strides
    dh, dw = dilation
    ho, wo = out_hw
    n, _, _, c = padded.shape
    return [lax.slice(padded, (0, a * dh, b * dw, 0),
                      (n, a * dh + (ho - 1) * sh + 1, b * dw + (wo - 1) * sw + 1, c),
                      (1, sh, sw, 1)) for a in range(kh) for b in range(kw)]


def _xla_conv(x: jax.Array, kernel: jax.Array, strides, pads) -> jax.Array:
    """XLA's NHWC/HWIO convolution, the forward of the two custom-gradient forms below."""
    return lax.conv_general_dilated(x, kernel, strides, pads, dimension_numbers=_NHWC)


def _gradient_columns(dy: jax.Array, kernel_hw: tuple[int, int], pads,
                      hw: tuple[int, int]) -> jax.Array:
    """[N, H, W, kh*kw*Cout]: tap (a, b) holds dy[p + pad - (a, b)] (zero outside dy).

    For y = conv(x, k) with stride 1 and padding `pads` (x [N, H, W, Cin], dy like y), the input
    gradient is dx[p] = sum_(a, b) dy[p + pad - (a, b)] k[a, b]^T and the weight gradient is
    dk[a, b] = sum_p x[p]^T dy[p + pad - (a, b)]: both are matmuls with these columns.
    """
    kh, kw = kernel_hw
    (top, _), (left, _) = pads
    h, w = hw
    padded = jnp.pad(dy, ((0, 0), (kh - 1, kh - 1), (kw - 1, kw - 1), (0, 0)))
    return jnp.concatenate(
        [lax.slice(padded, (0, top + kh - 1 - a, left + kw - 1 - b, 0),
                   (dy.shape[0], top + kh - 1 - a + h, left + kw - 1 - b + w, dy.shape[3]))
         for a in range(kh) for b in range(kw)], -1)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv_matmul_grads(x: jax.Array, kernel: jax.Array, pads) -> jax.Array:
    """Stride-1 NHWC/HWIO convolution: XLA's forward kernel, gradients as two matmuls.

    Args:
      x: [N, H, W, Cin]; kernel: [kh, kw, Cin, Cout]; pads: ((top, bottom), (left, right)).
    Returns:
      [N, H + top + bottom - kh + 1, W + left + right - kw + 1, Cout].
    """
    return _xla_conv(x, kernel, (1, 1), pads)


def _conv_matmul_grads_fwd(x, kernel, pads):
    return _xla_conv(x, kernel, (1, 1), pads), (x, kernel)


def _conv_matmul_grads_bwd(pads, residuals, dy):
    x, kernel = residuals
    kh, kw, cin, cout = kernel.shape
    cols = _gradient_columns(dy, (kh, kw), pads, x.shape[1:3])  # [N, H, W, kh*kw*Cout]
    kernel_t = kernel.reshape(kh * kw, cin, cout).transpose(0, 2, 1).reshape(kh * kw * cout, cin)
    dx = jnp.dot(cols, kernel_t)
    dk = jnp.dot(x.reshape(-1, cin).T, cols.reshape(-1, kh * kw * cout))  # [Cin, kh*kw*Cout]
    return dx, dk.reshape(cin, kh, kw, cout).transpose(1, 2, 0, 3)


_conv_matmul_grads.defvjp(_conv_matmul_grads_fwd, _conv_matmul_grads_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv_input_columns_grad(x: jax.Array, kernel: jax.Array, strides, pads) -> jax.Array:
    """NHWC/HWIO convolution: XLA's forward and input gradient, the weight gradient as a matmul.

    dk = columns(x)^T dy, the columns being the input's im2col taps ([N*Ho*Wo, kh*kw*Cin]).

    Args:
      x: [N, H, W, Cin]; kernel: [kh, kw, Cin, Cout]; strides: (sh, sw); pads: ((t, b), (l, r)).
    Returns:
      [N, Ho, Wo, Cout].
    """
    return _xla_conv(x, kernel, strides, pads)


def _conv_input_columns_grad_fwd(x, kernel, strides, pads):
    return _conv_input_columns_grad(x, kernel, strides, pads), (x, kernel)


def _conv_input_columns_grad_bwd(strides, pads, residuals, dy):
    x, kernel = residuals
    kh, kw, cin, cout = kernel.shape
    _, vjp = jax.vjp(lambda x: _xla_conv(x, kernel, strides, pads), x)
    padded = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
    cols = jnp.concatenate(_taps(padded, (kh, kw), strides, (1, 1), dy.shape[1:3]), -1)
    dk = jnp.dot(cols.reshape(-1, kh * kw * cin).T, dy.reshape(-1, cout))
    return vjp(dy)[0], dk.reshape(kh, kw, cin, cout)


_conv_input_columns_grad.defvjp(_conv_input_columns_grad_fwd, _conv_input_columns_grad_bwd)


# flax's nn.Conv with this lowering; the parameters ("kernel", "bias") are nn.Conv's.
Conv = functools.partial(nn.Conv, conv_general_dilated=conv_general_dilated)
