"""Depth, semantic, instance and pose heads of CoDEPS (layouts of the PyTorch release), NHWC."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from codeps_jax.runtime.conv import Conv

DECODER_CHANNELS = (16, 32, 64, 128, 256)
# torch.nn.Conv2d's default init: kaiming_uniform(a=sqrt(5)) == uniform(+-1/sqrt(fan_in)).
_torch_default_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


# ----------------------------------------------------------------------------- resizing


def resize_bilinear_half_pixel(x: jax.Array, hw: tuple[int, int]) -> jax.Array:
    """Bilinear resize == torch F.interpolate(mode="bilinear", align_corners=False).

    Args:
      x: [B, H, W, C] float.
      hw: output (H', W').

    Returns:
      [B, H', W', C], same dtype. No antialiasing (torch does not antialias either).
    """
    if x.ndim != 4:
        raise ValueError(f"resize expects [B, H, W, C], got shape {x.shape}")
    shape = (x.shape[0], hw[0], hw[1], x.shape[3])
    return jax.image.resize(x, shape, method="bilinear", antialias=False)


def _interp_axis_align_corners(x: jax.Array, out_size: int, axis: int) -> jax.Array:
    in_size = x.shape[axis]
    if out_size == 1 or in_size == 1:
        src = jnp.zeros((out_size,), jnp.float32)
    else:
        src = jnp.arange(out_size, dtype=jnp.float32) * ((in_size - 1) / (out_size - 1))
    i0 = jnp.clip(jnp.floor(src).astype(jnp.int32), 0, in_size - 1)
    i1 = jnp.minimum(i0 + 1, in_size - 1)
    w = (src - i0.astype(jnp.float32)).astype(x.dtype)
    shape = [1] * x.ndim
    shape[axis] = out_size
    w = w.reshape(shape)
    return jnp.take(x, i0, axis=axis) * (1 - w) + jnp.take(x, i1, axis=axis) * w


def resize_bilinear_align_corners(x: jax.Array, hw: tuple[int, int]) -> jax.Array:
    """Bilinear resize == torch F.interpolate(mode="bilinear", align_corners=True).

    Corner pixels of input and output coincide: source coordinate = dst * (in - 1) / (out - 1).

    Args:
      x: [B, H, W, C] float.
      hw: output (H', W').

    Returns:
      [B, H', W', C], same dtype.
    """
    if x.ndim != 4:
        raise ValueError(f"resize expects [B, H, W, C], got shape {x.shape}")
    x = _interp_axis_align_corners(x, hw[0], axis=1)
    return _interp_axis_align_corners(x, hw[1], axis=2)


def upsample_nearest_2x(x: jax.Array) -> jax.Array:
    """Nearest-neighbour x2 upsampling of [B, H, W, C] -> [B, 2H, 2W, C] (torch "nearest")."""
    return jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)


# ----------------------------------------------------------------------------- building blocks


def _conv3x3(features: int, name: str) -> nn.Conv:
    return Conv(features, (3, 3), padding=((1, 1), (1, 1)), kernel_init=_torch_default_init,
                name=name)


def _conv1x1(features: int, name: str, use_bias: bool = True) -> nn.Conv:
    return Conv(features, (1, 1), padding=((0, 0), (0, 0)), use_bias=use_bias,
                kernel_init=_torch_default_init, name=name)


def _bn(train: bool, name: str) -> nn.BatchNorm:
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, name=name)


def _check_features(features: Sequence[jax.Array]) -> None:
    if len(features) != 5 or any(f.ndim != 4 for f in features):
        raise ValueError("heads expect the 5 encoder features [B, h, w, c]; got shapes "
                         f"{[getattr(f, 'shape', None) for f in features]}")


def _concat_skip(x: jax.Array, skip: jax.Array, level: int) -> jax.Array:
    if skip.shape[1:3] != x.shape[1:3]:
        raise ValueError(f"decoder level {level}: skip feature has spatial size {skip.shape[1:3]}, "
                         f"expected {x.shape[1:3]} (are H and W multiples of 32?)")
    return jnp.concatenate([x, skip], axis=-1)


def _monodepth_decoder(features: Sequence[jax.Array]) -> dict[int, jax.Array]:
    """Monodepth2 decoder trunk shared by the depth and semantic heads.

    Called inside a compact method, so its convolutions (upconvs_0_{i}, upconvs_1_{i}, i = 4..0;
    torch upconvs_{0,1}.{i}.0) become direct children of the calling head.

    Returns:
      {i: output of upconv_1 at level i}, of size (H / 2**i, W / 2**i) with DECODER_CHANNELS[i]
      channels, where (H, W) is the input image size.
    """
    _check_features(features)
    x = features[-1]
    outputs = {}
    for i in range(4, -1, -1):
        x = nn.elu(_conv3x3(DECODER_CHANNELS[i], f"upconvs_0_{i}")(x))
        x = upsample_nearest_2x(x)
        if i > 0:
            x = _concat_skip(x, features[i - 1], i)
        x = nn.elu(_conv3x3(DECODER_CHANNELS[i], f"upconvs_1_{i}")(x))
        outputs[i] = x
    return outputs


class DepthHead(nn.Module):
    """Monodepth2 depth decoder; returns the sigmoid disparity at full resolution.

    Parameters: upconvs_0_{i}, upconvs_1_{i} (i = 4..0), dispconvs_{s} (s = 0..3; torch
    dispconvs.{s}.1). The disparity convs at scales 1-3 exist so that release weights convert and
    fit; their outputs are unused (XLA prunes them under jit).
    """

    @nn.compact
    def __call__(self, features: Sequence[jax.Array]) -> jax.Array:
        """Predict disparity.

        Args:
          features: the 5 encoder features (1/2 .. 1/32), [B, h_i, w_i, c_i] float32.

        Returns:
          disp [B, H, W, 1] float32 in (0, 1), where (H, W) = 2 x the size of features[0].
        """
        decoded = _monodepth_decoder(features)
        disp = None
        for s in range(4):
            # Reflection padding, as the release's nn.ReflectionPad2d(1) before the 3x3 conv.
            padded = jnp.pad(decoded[s], ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")
            d = Conv(1, (3, 3), padding="VALID", kernel_init=_torch_default_init,
                     name=f"dispconvs_{s}")(padded)
            if s == 0:
                disp = nn.sigmoid(d)
        return disp


class SemanticHead(nn.Module):
    """Semantic head with GUDA fusion: decoder levels 3..0 resized to full size, fused by 3x3 conv.

    Parameters: upconvs_0_{i}, upconvs_1_{i} (i = 4..0), semconv_guda.

    Attributes:
      num_classes: number of output logits.
    """

    num_classes: int = 14

    @nn.compact
    def __call__(self, features: Sequence[jax.Array]) -> jax.Array:
        """Predict semantic logits.

        Args:
          features: the 5 encoder features (1/2 .. 1/32).

        Returns:
          logits [B, H, W, num_classes] float32 (the release applies a softmax here; we do not).
        """
        decoded = _monodepth_decoder(features)
        hw = decoded[0].shape[1:3]
        fused = [resize_bilinear_half_pixel(decoded[i], hw) if i > 0 else decoded[i]
                 for i in (3, 2, 1, 0)]
        fused = jnp.concatenate(fused, axis=-1)  # 128 + 64 + 32 + 16 = 240 channels
        return _conv3x3(self.num_classes, "semconv_guda")(fused)


class _SeparableConv(nn.Module):
    """Depthwise 5x5 + BN + ReLU, then 1x1 + BN + ReLU (Panoptic-DeepLab's separable conv block).

    Parameters: depthwise, depthwise_bn, pointwise, pointwise_bn (torch indices 0, 1, 3, 4).

    Attributes:
      features: output channels of the pointwise conv.
    """

    features: int

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
        channels = x.shape[-1]
        x = Conv(channels, (5, 5), padding=((2, 2), (2, 2)), feature_group_count=channels,
                 use_bias=False, kernel_init=_torch_default_init, name="depthwise")(x)
        x = nn.relu(_bn(train, "depthwise_bn")(x))
        x = _conv1x1(self.features, "pointwise", use_bias=False)(x)
        return nn.relu(_bn(train, "pointwise_bn")(x))


class _InstanceDecoder(nn.Module):
    """Panoptic-DeepLab decoder on layer4 with skips from layer3, layer2, layer1.

    Parameters: conv (torch decoder.net.conv.0), project_{j}/{conv, bn}, fuse_{j}/(separable).
    """

    @nn.compact
    def __call__(self, features: Sequence[jax.Array], *, train: bool) -> jax.Array:
        x = _conv1x1(256, "conv", use_bias=False)(features[-1])
        for j, (project_ch, out_ch) in enumerate(zip((64, 32, 16), (256, 128, 128))):
            skip = _conv1x1(project_ch, f"project_{j}_conv", use_bias=False)(features[-(j + 2)])
            skip = nn.relu(_bn(train, f"project_{j}_bn")(skip))
            x = resize_bilinear_align_corners(x, skip.shape[1:3])
            x = jnp.concatenate([x, skip], axis=-1)
            x = _SeparableConv(out_ch, name=f"fuse_{j}")(x, train=train)
        return x


class _InstanceOutput(nn.Module):
    """One Panoptic-DeepLab prediction branch: x2, separable conv to 32, x2, 1x1 conv.

    Parameters: depth_conv/(separable), conv (with bias).

    Attributes:
      out_channels: channels of the prediction.
    """

    out_channels: int

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
        x = resize_bilinear_align_corners(x, (2 * x.shape[1], 2 * x.shape[2]))
        x = _SeparableConv(32, name="depth_conv")(x, train=train)
        x = resize_bilinear_align_corners(x, (2 * x.shape[1], 2 * x.shape[2]))
        return _conv1x1(self.out_channels, "conv")(x)


class InstanceHead(nn.Module):
    """Panoptic-DeepLab instance head: shared decoder, center/offset branches, optional thing mask.

    Parameters: decoder, center_head, offset_head[, thing_mask_head].

    Attributes:
      thing_mask: whether the (optional) thing-mask branch exists.
    """

    thing_mask: bool = False

    @nn.compact
    def __call__(self, features: Sequence[jax.Array], *, train: bool) -> dict[str, jax.Array]:
        """Predict instance centres and offsets.

        Args:
          features: the 5 encoder features (1/2 .. 1/32).
          train: BatchNorm in training mode (uses and updates batch statistics).

        Returns:
          {"center": [B, H, W, 1] (no activation), "offset": [B, H, W, 2] (y, x), no activation;
           with thing_mask also "thing_mask": [B, H, W, 2] logits (the release applies a softmax)}.
          (H, W) = 4 x the size of features[1] (layer1).
        """
        _check_features(features)
        x = _InstanceDecoder(name="decoder")(features, train=train)
        out = {"center": _InstanceOutput(1, name="center_head")(x, train=train),
               "offset": _InstanceOutput(2, name="offset_head")(x, train=train)}
        if self.thing_mask:
            out["thing_mask"] = _InstanceOutput(2, name="thing_mask_head")(x, train=train)
        return out


class PoseHead(nn.Module):
    """Monodepth2 pose decoder on the pose encoder's last feature.

    Parameters: net_0 (squeeze 1x1, 512->256), net_1, net_2 (3x3, 256->256), net_3 (1x1, 256->12).
    """

    @nn.compact
    def __call__(self, features: Sequence[jax.Array]) -> tuple[jax.Array, jax.Array]:
        """Predict the relative motion of a frame pair.

        Args:
          features: the 5 pose-encoder features; only the last one [B, h, w, 512] is used.

        Returns:
          (axisangle [B, 3], translation [B, 3]) float32: the first of the two 6-vectors the
          layer predicts (as the release), spatially averaged and scaled by 0.01.
        """
        x = features[-1]
        if x.ndim != 4:
            raise ValueError(f"PoseHead expects [B, h, w, c] last features, got shape {x.shape}")
        x = nn.relu(_conv1x1(256, "net_0")(x))
        x = nn.relu(_conv3x3(256, "net_1")(x))
        x = nn.relu(_conv3x3(256, "net_2")(x))
        x = _conv1x1(12, "net_3")(x)
        out = 0.01 * jnp.mean(x, axis=(1, 2)).reshape(-1, 2, 6)
        return out[:, 0, :3], out[:, 0, 3:]
