"""Forward passes of the network: encoder features, relative poses of triplets, and the
prediction of depth, semantics, instances and their panoptic fusion (`predict`), as the jitted
steps and the evaluation use them. Images arrive as uint8 or float NHWC."""

from __future__ import annotations

import functools
from typing import Callable, Mapping

import jax
import jax.numpy as jnp

from codeps_jax.classes import LABEL_DIVISOR, THING_IDS
from codeps_jax.method import panoptic
from codeps_jax.config import EvalConfig
from codeps_jax.method.image_ops import to_float
from codeps_jax.models.codeps import CoDEPSNet, pooled_features


def encode_frames(net, params, batch_stats, images, train):
    """The encoder's five stage features of images float [B, H, W, 3], and its new batch stats."""
    return net.encode(params["encoder"], batch_stats["encoder"], images, train=train)


def pose_variables(tree):
    return {"pose_encoder": tree["pose_encoder"], "pose_head": tree["pose_head"]}


def pair_poses(net, params, batch_stats, triplets, train):
    """float [B, 3, H, W, 3] -> (poses [B, 2, 4, 4] (t->t-1, t->t+1), new pose batch stats)."""
    (to_prev, to_next), stats = net.poses(pose_variables(params), pose_variables(batch_stats),
                                          triplets[:, 0], triplets[:, 1], triplets[:, 2],
                                          train=train)
    return jnp.stack([to_prev, to_next], axis=1), stats


def predict_panoptic(net: CoDEPSNet, params: Mapping, batch_stats: Mapping, features,
                     post: EvalConfig, logits: jax.Array | None = None) -> dict:
    """Depth, semantics, instances and their panoptic fusion from encoder features.

    `logits` [B, H, W, C], when the caller already has the semantic head's output, is reused.

    Returns dict: depth float [B, H, W], semantic uint8 [B, H, W], semantic_logits float
    [B, H, W, C], center float [B, H, W], offset float [B, H, W, 2] (y, x), panoptic int32
    [B, H, W] (class * 1000 + id).
    """
    _, depth = net.depth(params["depth_head"], features)
    if logits is None:
        logits = net.semantics(params["semantic_head"], features)
    inst, _ = net.instances(params["instance_head"], batch_stats["instance_head"], features,
                            train=False)
    semantic = jnp.argmax(logits, axis=-1)
    fuse = functools.partial(panoptic.panoptic_fusion, thing_ids=THING_IDS,
                             label_divisor=LABEL_DIVISOR, threshold=post.center_threshold,
                             nms_kernel=post.nms_kernel, top_k=post.top_k)
    pan = jax.vmap(fuse)(semantic, inst["center"], inst["offset"])
    return {
        "depth": depth[..., 0],
        "semantic": semantic.astype(jnp.uint8),
        "semantic_logits": logits,
        "center": inst["center"][..., 0],
        "offset": inst["offset"],
        "panoptic": pan.astype(jnp.int32),
    }


def predict(net: CoDEPSNet, params: Mapping, batch_stats: Mapping, images: jax.Array,
            post: EvalConfig = EvalConfig()) -> dict:
    """Inference of the (EMA) model on images uint8/float [B, H, W, 3]; see `predict_panoptic`.

    Also returns `features` float [B, C], the pooled last-stage encoder features.
    """
    feats, _ = encode_frames(net, params, batch_stats, to_float(images), False)
    out = predict_panoptic(net, params, batch_stats, feats, post)
    out["features"] = pooled_features(feats)
    return out


def predict_pose(net: CoDEPSNet, params: Mapping, batch_stats: Mapping, cur: jax.Array,
                 nxt: jax.Array) -> jax.Array:
    """The transform t -> t+1, float [B, 4, 4], from frames uint8/float [B, H, W, 3]."""
    cur, nxt = to_float(cur), to_float(nxt)
    (_, to_next), _ = net.poses(pose_variables(params), pose_variables(batch_stats), cur, cur, nxt,
                                train=False)
    return to_next



def make_frame_predict(net: CoDEPSNet, post: EvalConfig) -> Callable:
    """The jitted prediction of one online frame `(params, stats, triplet uint8 [3, H, W, 3])`:
    `predict` of frame t (depth, semantics, panoptic, pooled features, batch of 1) and
    `pose_prev` [1, 4, 4], the camera motion t -> t-1 (eval-mode pose network)."""
    def predict_frame(params, stats, triplet):
        out = predict(net, params, stats, triplet[1:2], post)
        frames = to_float(triplet)
        pose = lambda tree: {k: tree[k] for k in ("pose_encoder", "pose_head")}
        (to_prev, _), _ = net.poses(pose(params), pose(stats), frames[0:1], frames[1:2],
                                    frames[1:2], train=False)
        out["pose_prev"] = to_prev
        return out

    return jax.jit(predict_frame)
