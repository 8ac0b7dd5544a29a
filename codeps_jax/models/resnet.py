"""ResNet encoders (18/34/50/101) in the torchvision layout, returning the five stage features."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax

from codeps_jax.runtime.conv import Conv

# Blocks per stage and whether the stage is made of bottleneck blocks (torchvision's table).
STAGE_SIZES: dict[int, tuple[int, int, int, int]] = {
    18: (2, 2, 2, 2),
    34: (3, 4, 6, 3),
    50: (3, 4, 6, 3),
    101: (3, 4, 23, 3),
}
BOTTLENECK: dict[int, bool] = {18: False, 34: False, 50: True, 101: True}

# Test-only: one basic block per stage (flax's ImageNet example keeps a `_ResNet1` for its tests).
# ResNet-18's layers, channels and parameter names at half its blocks, so that tests of the
# plumbing around the network (steps, online loop, CLI) compile fast. Deliberately absent from
# STAGE_SIZES: no config (model.encoder_depth) and no checkpoint (architecture.json) can name it.
TEST_DEPTH = 10
_TEST_STAGE_SIZES = {TEST_DEPTH: (1, 1, 1, 1)}

# torchvision initialises convolutions with kaiming_normal_(mode="fan_out", nonlinearity="relu").
_kaiming_fan_out = nn.initializers.variance_scaling(2.0, "fan_out", "normal")


def feature_channels(depth: int) -> tuple[int, int, int, int, int]:
    """Channels of the five encoder features.

    Args:
      depth: ResNet depth, one of 18, 34, 50, 101 (or the test-only TEST_DEPTH).

    Returns:
      (c_1/2, c_1/4, c_1/8, c_1/16, c_1/32), e.g. (64, 256, 512, 1024, 2048) for ResNet-101.
    """
    _check_depth(depth)
    if BOTTLENECK.get(depth, False):
        return (64, 256, 512, 1024, 2048)
    return (64, 64, 128, 256, 512)


def _check_depth(depth: int) -> None:
    if depth not in STAGE_SIZES and depth not in _TEST_STAGE_SIZES:
        raise ValueError(f"ResNet depth must be one of {sorted(STAGE_SIZES)}, got {depth}")


def _conv(features: int, kernel: int, stride: int, name: str) -> nn.Conv:
    # Explicit symmetric zero padding (PyTorch semantics); "SAME" pads asymmetrically for stride 2.
    pad = kernel // 2
    return Conv(features, (kernel, kernel), strides=(stride, stride),
                padding=((pad, pad), (pad, pad)), use_bias=False,
                kernel_init=_kaiming_fan_out, name=name)


# PyTorch momentum 0.1 == Flax momentum 0.9 (weight of the old running value).
BN_MOMENTUM = 0.9


def _bn(train: bool, name: str) -> nn.BatchNorm:
    return nn.BatchNorm(use_running_average=not train, momentum=BN_MOMENTUM, epsilon=1e-5,
                        name=name)


def running_stats_in_turn(old, new):
    """The running statistics that K training-mode passes leave when they run one after another,
    from the K passes run side by side (under `jax.vmap`) from the same `old` statistics.

    Pass k alone gives new[k] = m * old + (1 - m) * u_k (u_k its batch moments, m = BN_MOMENTUM);
    in turn, r_k = m * r_{k-1} + (1 - m) * u_k = m * r_{k-1} + new[k] - m * old, from r_0 = old.

    Args:
      old: tree of the running statistics [...]; new: the same tree with a leading [K, ...] axis.
    Returns:
      tree like `old`.
    """
    def fold(o, n):
        r = n[0]
        for k in range(1, n.shape[0]):
            r = BN_MOMENTUM * r + (n[k] - BN_MOMENTUM * o)
        return r
    return jax.tree.map(fold, old, new)


class BasicBlock(nn.Module):
    """torchvision BasicBlock: two 3x3 convolutions with a residual connection.

    Attributes:
      planes: output channels.
      stride: stride of the first convolution (and of the downsample projection).
      downsample: whether the shortcut is a 1x1 conv + BN projection.
    """

    planes: int
    stride: int = 1
    downsample: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
        identity = x
        y = _conv(self.planes, 3, self.stride, "conv1")(x)
        y = nn.relu(_bn(train, "bn1")(y))
        y = _conv(self.planes, 3, 1, "conv2")(y)
        y = _bn(train, "bn2")(y)
        if self.downsample:
            identity = _conv(self.planes, 1, self.stride, "downsample_conv")(x)
            identity = _bn(train, "downsample_bn")(identity)
        return nn.relu(y + identity)


class Bottleneck(nn.Module):
    """torchvision Bottleneck (v1.5: the stride sits on the 3x3 convolution), expansion 4.

    Attributes:
      planes: width of the bottleneck; the block outputs 4 * planes channels.
      stride: stride of the 3x3 convolution (and of the downsample projection).
      downsample: whether the shortcut is a 1x1 conv + BN projection.
    """

    planes: int
    stride: int = 1
    downsample: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool) -> jax.Array:
        identity = x
        y = _conv(self.planes, 1, 1, "conv1")(x)
        y = nn.relu(_bn(train, "bn1")(y))
        y = _conv(self.planes, 3, self.stride, "conv2")(y)
        y = nn.relu(_bn(train, "bn2")(y))
        y = _conv(self.planes * 4, 1, 1, "conv3")(y)
        y = _bn(train, "bn3")(y)
        if self.downsample:
            identity = _conv(self.planes * 4, 1, self.stride, "downsample_conv")(x)
            identity = _bn(train, "downsample_bn")(identity)
        return nn.relu(y + identity)


class ResNet(nn.Module):
    """ResNet encoder with torchvision's layout; submodules are named like the torch keys.

    Parameter tree: conv1, bn1, layer{1..4}_{k}/{conv1, bn1, conv2, bn2[, conv3, bn3]
    [, downsample_conv, downsample_bn]} (torch: encoder.layer{n}.{k}.downsample.{0,1}).

    Attributes:
      depth: 18, 34, 50 or 101 (or the test-only TEST_DEPTH).
      in_channels: channels of the input (3 for one RGB image, 6 for two stacked frames).
    """

    depth: int = 18
    in_channels: int = 3

    @nn.compact
    def __call__(self, x: jax.Array, *, train: bool) -> tuple[jax.Array, ...]:
        """Run the encoder.

        Args:
          x: [B, H, W, in_channels] float32, already ImageNet-normalised. H and W should be
            multiples of 32 for the decoders to line up (not enforced here).
          train: BatchNorm uses batch statistics (and updates `batch_stats`) when True.

        Returns:
          Five features: relu(bn1(conv1)) at 1/2, layer1 (after the max pool) at 1/4, layer2 at
          1/8, layer3 at 1/16, layer4 at 1/32; channels as `feature_channels(depth)`.
        """
        _check_depth(self.depth)
        if x.ndim != 4 or x.shape[-1] != self.in_channels:
            raise ValueError(f"ResNet expects [B, H, W, {self.in_channels}], got shape {x.shape}")
        bottleneck = BOTTLENECK.get(self.depth, False)
        block_cls = Bottleneck if bottleneck else BasicBlock
        expansion = 4 if bottleneck else 1

        y = Conv(64, (7, 7), strides=(2, 2), padding=((3, 3), (3, 3)), use_bias=False,
                 kernel_init=_kaiming_fan_out, name="conv1")(x)
        y = nn.relu(_bn(train, "bn1")(y))
        features = [y]
        # max_pool pads with -inf, like torch.nn.MaxPool2d(3, 2, padding=1).
        y = nn.max_pool(y, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))
        in_planes = 64
        for stage, (num_blocks, planes) in enumerate(
                zip(stage_sizes(self.depth), (64, 128, 256, 512)), start=1):
            for k in range(num_blocks):
                stride = 2 if (k == 0 and stage > 1) else 1
                downsample = k == 0 and (stride != 1 or in_planes != planes * expansion)
                y = block_cls(planes, stride, downsample, name=f"layer{stage}_{k}")(y, train=train)
                in_planes = planes * expansion
            features.append(y)
        return tuple(features)


def stage_sizes(depth: int) -> Sequence[int]:
    """Blocks per stage for a ResNet depth (e.g. (3, 4, 23, 3) for 101)."""
    _check_depth(depth)
    return STAGE_SIZES.get(depth) or _TEST_STAGE_SIZES[depth]
