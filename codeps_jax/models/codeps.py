"""CoDEPSNet: the shared encoder, pose network and the four heads as pure, jit-able functions."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Sequence

import flax
import jax
import jax.numpy as jnp
import numpy as np

from codeps_jax.models.heads import DepthHead, InstanceHead, PoseHead, SemanticHead
from codeps_jax.models.resnet import ResNet, running_stats_in_turn

MODULES = ("encoder", "pose_encoder", "depth_head", "pose_head", "semantic_head", "instance_head")

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

Features = tuple[jax.Array, ...]
Tree = Any


def normalize_imagenet(images: jax.Array) -> jax.Array:
    """ImageNet normalisation of [..., 3] float images in [0, 1] (per channel (x - mean) / std)."""
    mean = jnp.asarray(IMAGENET_MEAN, images.dtype)
    std = jnp.asarray(IMAGENET_STD, images.dtype)
    return (images - mean) / std


def axis_angle_to_matrix(axisangle: jax.Array) -> jax.Array:
    """Rodrigues' formula, as Monodepth2 / the release (axis = v / (|v| + 1e-7)).

    Args:
      axisangle: [B, 3] float32 rotation vectors (radians).

    Returns:
      [B, 4, 4] float32 homogeneous rotation matrices (zero translation).
    """
    if axisangle.ndim != 2 or axisangle.shape[-1] != 3:
        raise ValueError(f"axisangle must be [B, 3], got shape {axisangle.shape}")
    angle = jnp.linalg.norm(axisangle, axis=-1, keepdims=True)
    axis = axisangle / (angle + 1e-7)
    ca, sa = jnp.cos(angle)[:, 0], jnp.sin(angle)[:, 0]
    c = 1.0 - ca
    x, y, z = axis[:, 0], axis[:, 1], axis[:, 2]
    rot = jnp.stack([
        jnp.stack([x * x * c + ca, x * y * c - z * sa, z * x * c + y * sa], -1),
        jnp.stack([x * y * c + z * sa, y * y * c + ca, y * z * c - x * sa], -1),
        jnp.stack([z * x * c - y * sa, y * z * c + x * sa, z * z * c + ca], -1),
    ], axis=-2)
    out = jnp.zeros((axisangle.shape[0], 4, 4), axisangle.dtype)
    return out.at[:, :3, :3].set(rot).at[:, 3, 3].set(1.0)


def transformation_from_parameters(axisangle: jax.Array, translation: jax.Array,
                                   invert: bool = False) -> jax.Array:
    """4x4 transform from the pose head's (axis-angle, translation), as Monodepth2 / the release.

    Args:
      axisangle: [B, 3] float32.
      translation: [B, 3] float32.
      invert: False -> T(t) @ R; True -> R^T @ T(-t) (the inverse of T(t) @ R).

    Returns:
      [B, 4, 4] float32.
    """
    if translation.shape != axisangle.shape:
        raise ValueError(f"axisangle {axisangle.shape} and translation {translation.shape} differ")
    rot = axis_angle_to_matrix(axisangle)
    t = translation
    if invert:
        rot = jnp.swapaxes(rot, 1, 2)
        t = -t
    trans = jnp.broadcast_to(jnp.eye(4, dtype=rot.dtype), rot.shape).at[:, :3, 3].set(t)
    return rot @ trans if invert else trans @ rot


def pooled_features(features: Sequence[jax.Array]) -> jax.Array:
    """Global average pool of the last encoder stage.

    Args:
      features: the 5 encoder features; features[-1] is [B, h, w, C].

    Returns:
      [B, C] float32, the mean over h and w.
    """
    last = features[-1]
    if last.ndim != 4:
        raise ValueError(f"last feature must be [B, h, w, C], got shape {last.shape}")
    return jnp.mean(last, axis=(1, 2))


def _check_images(name: str, images: jax.Array) -> None:
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"{name} must be [B, H, W, 3] float in [0, 1], got shape {images.shape}")
    h, w = images.shape[1:3]
    if h % 32 or w % 32:
        raise ValueError(f"{name}: H and W must be multiples of 32, got shape {images.shape}")


def _init_kind(path: tuple[str, ...]) -> str:
    """Which initialiser a parameter gets: "normal" (ResNet kernels), "uniform" (head kernels),
    "one" (BN scale) or "zero" (biases)."""
    if path[-1] == "kernel":
        return "normal" if path[0] in ("encoder", "pose_encoder") else "uniform"
    return "one" if path[-1] == "scale" else "zero"


def _unflatten(flat: dict[tuple[str, ...], jax.Array], modules: Sequence[str]) -> dict:
    tree = flax.traverse_util.unflatten_dict(flat)
    return {m: tree.get(m, {}) for m in modules}  # modules without BN keep an empty subtree


@functools.lru_cache(maxsize=16)
def _abstract_variables_cached(net: "CoDEPSNet", image_hw: tuple[int, int]) -> dict[str, dict]:
    return jax.eval_shape(functools.partial(net._init_with_flax, image_hw=image_hw),
                          jax.random.key(0))


@dataclasses.dataclass(frozen=True)
class CoDEPSNet:
    """The CoDEPS network as pure functions of per-module variable subtrees.

    Attributes:
      encoder_depth: ResNet depth of the shared encoder (18, 34, 50, 101).
      pose_encoder_depth: ResNet depth of the pose encoder (6 input channels).
      num_classes: semantic classes.
      thing_mask: whether the instance head has the optional thing-mask branch.
      min_depth, max_depth: range of the disparity -> depth mapping (metres).
    """

    encoder_depth: int = 101
    pose_encoder_depth: int = 18
    num_classes: int = 14
    thing_mask: bool = False
    min_depth: float = 0.1
    max_depth: float = 100.0

    # ------------------------------------------------------------------ flax modules
    @property
    def encoder_module(self) -> ResNet:
        return ResNet(self.encoder_depth, in_channels=3)

    @property
    def pose_encoder_module(self) -> ResNet:
        return ResNet(self.pose_encoder_depth, in_channels=6)

    @property
    def depth_module(self) -> DepthHead:
        return DepthHead()

    @property
    def semantic_module(self) -> SemanticHead:
        return SemanticHead(self.num_classes)

    @property
    def instance_module(self) -> InstanceHead:
        return InstanceHead(self.thing_mask)

    @property
    def pose_module(self) -> PoseHead:
        return PoseHead()

    # ------------------------------------------------------------------ init
    def init(self, key: jax.Array, image_hw: tuple[int, int] = (64, 128)) -> dict[str, dict]:
        """Initialise all modules with torch's initialisers (kaiming-normal fan-out in the
        ResNets, uniform(+-1/sqrt(fan_in)) in the heads, zero biases, BN scale 1, bias 0, mean 0,
        var 1).

        The draws run on the host (numpy's PCG64 seeded with the key's data), so that `init` costs
        no XLA compilation: drawing ~300 parameters with jax.random compiles a program per
        parameter shape. The result is a deterministic function of `key`. Not traceable: use
        `abstract_variables` for shapes (e.g. under `jax.eval_shape`).

        Args:
          key: PRNG key (typed `jax.random.key` or raw `jax.random.PRNGKey`).
          image_hw: image size used to trace the modules (parameter shapes do not depend on it);
            multiples of 32.

        Returns:
          {"params": {m: subtree for m in MODULES}, "batch_stats": {m: subtree or {}}}, float32
          jax arrays.
        """
        h, w = (int(v) for v in image_hw)
        _check_images("image_hw", jax.ShapeDtypeStruct((1, h, w, 3), jnp.float32))
        if isinstance(key, jax.core.Tracer):
            raise TypeError("CoDEPSNet.init runs on the host and cannot be traced; "
                            "use CoDEPSNet.abstract_variables() for shapes")
        if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
        rng = np.random.default_rng(np.asarray(key).astype(np.uint32).ravel().tolist())
        abstract = self._abstract_variables((h, w))
        params = {}
        for path, leaf in flax.traverse_util.flatten_dict(abstract["params"]).items():
            kind = _init_kind(path)
            if kind == "normal":  # kaiming_normal_(mode="fan_out", nonlinearity="relu")
                kh, kw, _, cout = leaf.shape
                std = np.sqrt(2.0 / (kh * kw * cout))
                value = rng.standard_normal(leaf.shape, np.float32) * std
            elif kind == "uniform":  # torch Conv2d default: uniform(+-1/sqrt(fan_in))
                kh, kw, cin, _ = leaf.shape
                bound = 1.0 / np.sqrt(kh * kw * cin)
                value = rng.uniform(-bound, bound, leaf.shape).astype(np.float32)
            else:
                value = np.full(leaf.shape, 1.0 if kind == "one" else 0.0, np.float32)
            params[path] = jnp.asarray(value)
        stats = {path: jnp.full(leaf.shape, 1.0 if path[-1] == "var" else 0.0, jnp.float32)
                 for path, leaf in flax.traverse_util.flatten_dict(abstract["batch_stats"]).items()}
        return {"params": _unflatten(params, MODULES),
                "batch_stats": _unflatten(stats, MODULES)}

    def abstract_variables(self, image_hw: tuple[int, int] = (64, 128)) -> dict[str, dict]:
        """The variables' tree of `jax.ShapeDtypeStruct`s (what `init` returns), without drawing."""
        return self._abstract_variables(tuple(int(v) for v in image_hw))

    def _abstract_variables(self, image_hw: tuple[int, int]) -> dict[str, dict]:
        # Fresh containers around the cached (immutable) leaves, so callers may edit the tree.
        return jax.tree.map(lambda leaf: leaf, _abstract_variables_cached(self, image_hw))

    def _init_with_flax(self, key: jax.Array, image_hw: tuple[int, int]) -> dict[str, dict]:
        # Traced by eval_shape only (shapes and tree structure of the variables).
        keys = dict(zip(MODULES, jax.random.split(key, len(MODULES))))
        image = jnp.zeros((1, *image_hw, 3), jnp.float32)
        pair = jnp.concatenate([image, image], -1)
        variables = {
            "encoder": self.encoder_module.init(keys["encoder"], image, train=False),
            "pose_encoder": self.pose_encoder_module.init(keys["pose_encoder"], pair, train=False),
        }
        feats = self.encoder_module.apply(variables["encoder"], image, train=False)
        pose_feats = self.pose_encoder_module.apply(variables["pose_encoder"], pair, train=False)
        variables["depth_head"] = self.depth_module.init(keys["depth_head"], feats)
        variables["semantic_head"] = self.semantic_module.init(keys["semantic_head"], feats)
        variables["instance_head"] = self.instance_module.init(keys["instance_head"], feats,
                                                               train=False)
        variables["pose_head"] = self.pose_module.init(keys["pose_head"], pose_feats)
        return {
            "params": {m: dict(variables[m]["params"]) for m in MODULES},
            "batch_stats": {m: dict(variables[m].get("batch_stats", {})) for m in MODULES},
        }

    # ------------------------------------------------------------------ forward functions
    def encode(self, params: Tree, batch_stats: Tree, images: jax.Array, *,
               train: bool) -> tuple[Features, Tree]:
        """Shared encoder.

        Args:
          params, batch_stats: the "encoder" subtrees.
          images: [B, H, W, 3] float32 in [0, 1]; H, W multiples of 32. ImageNet-normalised here.
          train: BatchNorm in training mode (batch statistics used and updated).

        Returns:
          (five features at 1/2 .. 1/32, new batch_stats (unchanged when not training)).
        """
        _check_images("images", images)
        return self._apply_bn(self.encoder_module, params, batch_stats,
                              normalize_imagenet(images), train=train)

    def depth(self, params: Tree, features: Features) -> tuple[jax.Array, jax.Array]:
        """Depth head.

        Args:
          params: the "depth_head" subtree.
          features: the encoder features.

        Returns:
          (disp [B, H, W, 1] in (0, 1), depth [B, H, W, 1] metres in [min_depth, max_depth]),
          depth = 1 / (1/max_depth + (1/min_depth - 1/max_depth) * disp).
        """
        disp = self.depth_module.apply({"params": params}, features)
        min_disp, max_disp = 1.0 / self.max_depth, 1.0 / self.min_depth
        return disp, 1.0 / (min_disp + (max_disp - min_disp) * disp)

    def semantics(self, params: Tree, features: Features) -> jax.Array:
        """Semantic head.

        Args:
          params: the "semantic_head" subtree.
          features: the encoder features.

        Returns:
          logits [B, H, W, num_classes] float32 (no softmax).
        """
        return self.semantic_module.apply({"params": params}, features)

    def instances(self, params: Tree, batch_stats: Tree, features: Features, *,
                  train: bool) -> tuple[dict[str, jax.Array], Tree]:
        """Instance head.

        Args:
          params, batch_stats: the "instance_head" subtrees.
          features: the encoder features.
          train: BatchNorm in training mode.

        Returns:
          ({"center": [B, H, W, 1], "offset": [B, H, W, 2] (y, x), optionally "thing_mask":
          [B, H, W, 2] logits}, new batch_stats).
        """
        return self._apply_bn(self.instance_module, params, batch_stats, features, train=train)

    def poses(self, params: Tree, batch_stats: Tree, prev: jax.Array, cur: jax.Array,
              nxt: jax.Array, *, train: bool) -> tuple[tuple[jax.Array, jax.Array], Tree]:
        """Camera motion t -> t-1 and t -> t+1 (release ordering).

        (t-1, t) is fed and the result inverted for t -> t-1; (t, t+1) is fed for t -> t+1. In
        training mode BatchNorm normalises each pair with its own batch statistics and the pose
        encoder's running statistics are updated twice, pair (t-1, t) first, as the release's two
        passes do; the two pairs run as one vmapped pass (one trace and one compiled copy of the
        encoder instead of two, the same values).

        Args:
          params, batch_stats: {"pose_encoder": ..., "pose_head": ...} (pose_head has no BN).
          prev, cur, nxt: [B, H, W, 3] float32 in [0, 1], H, W multiples of 32.
          train: BatchNorm of the pose encoder in training mode.

        Returns:
          ((T_cur_to_prev [B, 4, 4], T_cur_to_next [B, 4, 4]), new batch_stats (same keys)).
        """
        for name, img in (("prev", prev), ("cur", cur), ("nxt", nxt)):
            _check_images(name, img)
        if not prev.shape == cur.shape == nxt.shape:
            raise ValueError(f"prev/cur/nxt shapes differ: {prev.shape}, {cur.shape}, {nxt.shape}")
        prev, cur, nxt = (normalize_imagenet(x) for x in (prev, cur, nxt))
        pair_prev = jnp.concatenate([prev, cur], -1)
        pair_next = jnp.concatenate([cur, nxt], -1)
        stats = batch_stats["pose_encoder"]
        encoder = functools.partial(self._apply_bn, self.pose_encoder_module,
                                    params["pose_encoder"])
        b = prev.shape[0]
        if train:
            feats, passes = jax.vmap(lambda x: encoder(stats, x, train=True))(
                jnp.stack([pair_prev, pair_next]))
            feats = tuple(f.reshape((2 * b,) + f.shape[2:]) for f in feats)
            stats = running_stats_in_turn(stats, passes)
        else:
            # With running statistics the pairs are independent: one call on both.
            feats, _ = encoder(stats, jnp.concatenate([pair_prev, pair_next], 0), train=False)
        head = {"params": params["pose_head"]}  # no BatchNorm: both pairs in one call
        axis_angle, translation = self.pose_module.apply(head, feats)
        to_prev = transformation_from_parameters(axis_angle[:b], translation[:b], invert=True)
        to_next = transformation_from_parameters(axis_angle[b:], translation[b:])
        return (to_prev, to_next), {**batch_stats, "pose_encoder": stats}

    @staticmethod
    def _apply_bn(module, params, batch_stats, x, *, train):
        variables = {"params": params, "batch_stats": batch_stats}
        if train:
            out, updated = module.apply(variables, x, train=True, mutable=["batch_stats"])
            return out, updated["batch_stats"]
        return module.apply(variables, x, train=False), batch_stats
