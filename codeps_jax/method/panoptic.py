"""Panoptic-DeepLab instance targets (host, numpy) and jitted, static-shape post-processing."""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from codeps_jax.classes import IGNORE_LABEL, LABEL_DIVISOR, THING_IDS

__all__ = [
    "instance_targets",
    "panoptic_labels",
    "find_centers",
    "group_pixels",
    "panoptic_fusion",
]


def _check_thing_ids(thing_ids: Sequence[int]) -> tuple[int, ...]:
    ids = tuple(int(t) for t in thing_ids)
    if not ids:
        raise ValueError("thing_ids must name at least one class")
    if any(t < 0 or t >= IGNORE_LABEL for t in ids):
        raise ValueError(f"thing_ids must lie in [0, {IGNORE_LABEL}), got {ids}")
    return ids


# --------------------------------------------------------------------------------------------------
# Targets (host side, used by the data loaders)
# --------------------------------------------------------------------------------------------------


def instance_targets(
    semantic: np.ndarray,
    instance: np.ndarray,
    *,
    sigma: float = 8.0,
    thing_ids: Sequence[int] = THING_IDS,
    small_instance_area: int = 4096,
    small_instance_weight: float = 3.0,
    label_divisor: int = LABEL_DIVISOR,
    ignore_label: int = IGNORE_LABEL,
) -> dict[str, np.ndarray]:
    """Panoptic-DeepLab training targets for the centre, offset and semantic losses.

    An instance is a value ``v >= label_divisor`` of ``instance`` whose class ``v // label_divisor``
    is in ``thing_ids``; values below ``label_divisor`` mean "no instance" (crowd regions). Each
    instance contributes a Gaussian, cut off at ±(3σ+1) px, whose peak 1 sits at its mean pixel
    rounded to the nearest integer, halves to even (``np.round``), as in the CoDEPS release
    (Panoptic-DeepLab's ``PanopticTargetGenerator`` truncates instead); the heatmap is the maximum
    over instances. The offsets point to the unrounded mean pixel.

    Args:
      semantic: [H, W] integer class map (``ignore_label`` = void).
      instance: [H, W] int instance map (class * label_divisor + k).
      sigma: standard deviation of the centre Gaussian in pixels.
      thing_ids: classes that have instances.
      small_instance_area: instances with fewer pixels get ``small_instance_weight`` in the
        semantic weights (4096 at full Cityscapes resolution: scale it with the image area).
      small_instance_weight: semantic weight of small-instance pixels.
      label_divisor: instance ids are class * label_divisor + k.
      ignore_label: the void semantic label.

    Returns:
      dict with
        center: [H, W, 1] float32 in [0, 1];
        center_weights: [H, W] float32, 0 on void pixels, 1 elsewhere;
        offset: [H, W, 2] float32 (y, x), the instance's mean pixel minus the pixel, 0 elsewhere;
        offset_weights: [H, W] float32, 1 on thing-instance pixels, 0 elsewhere;
        semantic_weights: [H, W] float32, 0 on void, ``small_instance_weight`` on pixels of small
          thing instances, 1 elsewhere.
    """
    semantic = np.asarray(semantic)
    instance = np.asarray(instance)
    if semantic.ndim != 2:
        raise ValueError(f"semantic must be [H, W], got shape {semantic.shape}")
    if instance.shape != semantic.shape:
        raise ValueError(f"instance shape {instance.shape} != semantic shape {semantic.shape}")
    if sigma <= 0:
        raise ValueError(f"sigma must be positive, got {sigma}")
    things = _check_thing_ids(thing_ids)
    height, width = semantic.shape

    center = np.zeros((height, width), np.float32)
    offset = np.zeros((height, width, 2), np.float32)
    offset_weights = np.zeros((height, width), np.float32)
    semantic_weights = np.ones((height, width), np.float32)
    radius = int(round(3 * sigma + 1))

    ids = np.unique(instance)
    ids = ids[(ids >= label_divisor) & np.isin(ids // label_divisor, things)]
    for inst_id in ids:
        ys, xs = np.nonzero(instance == inst_id)
        cy, cx = ys.mean(), xs.mean()
        if ys.size < small_instance_area:
            semantic_weights[ys, xs] = small_instance_weight
        offset[ys, xs, 0] = cy - ys
        offset[ys, xs, 1] = cx - xs
        offset_weights[ys, xs] = 1.0
        py, px = int(np.round(cy)), int(np.round(cx))
        y0, y1 = max(0, py - radius), min(height, py + radius + 1)
        x0, x1 = max(0, px - radius), min(width, px + radius + 1)
        gy = np.arange(y0, y1, dtype=np.float64)[:, None] - py
        gx = np.arange(x0, x1, dtype=np.float64)[None, :] - px
        gaussian = np.exp(-(gy**2 + gx**2) / (2.0 * sigma**2)).astype(np.float32)
        np.maximum(center[y0:y1, x0:x1], gaussian, out=center[y0:y1, x0:x1])

    void = semantic == ignore_label
    semantic_weights[void] = 0.0
    center_weights = (~void).astype(np.float32)
    return {
        "center": center[..., None],
        "center_weights": center_weights,
        "offset": offset,
        "offset_weights": offset_weights,
        "semantic_weights": semantic_weights,
    }


def panoptic_labels(
    semantic: np.ndarray,
    instance: np.ndarray,
    *,
    thing_ids: Sequence[int] = THING_IDS,
    label_divisor: int = LABEL_DIVISOR,
    ignore_label: int = IGNORE_LABEL,
) -> np.ndarray:
    """Ground-truth panoptic map from semantic and instance labels (host side, numpy).

    Thing pixels with an instance id become ``class * label_divisor + k`` (``k = id %
    label_divisor``); stuff pixels ``class * label_divisor``; thing pixels without an instance id
    (crowd regions) too, ``class * label_divisor``, which
    :class:`codeps_jax.evaluation.metrics.PanopticAccumulator` treats as the class's crowd region (as
    panopticapi: neither matched nor missed); void pixels become ``ignore_label * label_divisor``.
    So that crowd keeps ``k = 0`` to itself, an instance with ``k = 0`` (Cityscapes counts from 0)
    takes the smallest ``k >= 1`` its class does not use.

    Args:
      semantic: [..., H, W] integer class map.
      instance: same shape, int instance map (class * label_divisor + k, < label_divisor = none).

    Returns:
      [..., H, W] int32 panoptic map, the encoding :func:`panoptic_fusion` produces.
    """
    semantic = np.asarray(semantic).astype(np.int64)
    instance = np.asarray(instance).astype(np.int64)
    if semantic.ndim < 2 or semantic.shape != instance.shape:
        raise ValueError(
            f"semantic and instance must share a [..., H, W] shape, got {semantic.shape} and "
            f"{instance.shape}"
        )
    things = _check_thing_ids(thing_ids)
    is_thing = np.isin(semantic, things)
    has_id = is_thing & (instance >= label_divisor)
    k = np.where(has_id, instance % label_divisor, 0)
    first = has_id & (k == 0)
    for cls in np.unique(semantic[first]):
        of_class = semantic == cls
        free = np.setdiff1d(np.arange(1, label_divisor), k[has_id & of_class])
        if free.size == 0:
            raise ValueError(f"class {cls} uses every instance id 1..{label_divisor - 1}")
        k = np.where(first & of_class, free[0], k)
    panoptic = semantic * label_divisor + k
    panoptic = np.where(semantic == ignore_label, ignore_label * label_divisor, panoptic)
    return panoptic.astype(np.int32)


# --------------------------------------------------------------------------------------------------
# Post-processing (jitted, static shapes)
# --------------------------------------------------------------------------------------------------


def _check_center(center) -> None:
    if center.ndim != 3 or center.shape[-1] != 1:
        raise ValueError(f"center must be [H, W, 1], got shape {center.shape}")


def find_centers(
    center: jax.Array,
    *,
    threshold: float = 0.1,
    nms_kernel: int = 7,
    top_k: int = 200,
) -> tuple[jax.Array, jax.Array]:
    """Instance centres: thresholded local maxima of the centre heatmap (Panoptic-DeepLab).

    A pixel is a centre if its score is > ``threshold`` and equals the maximum of its
    ``nms_kernel`` x ``nms_kernel`` neighbourhood (max-pool NMS, borders padded with -inf). The
    ``top_k`` highest-scoring candidates are kept, in descending score order.

    Args:
      center: [H, W, 1] float heatmap.
      threshold: minimum score of a centre.
      nms_kernel: odd max-pool window size.
      top_k: fixed number of centre slots.

    Returns:
      yx: [top_k, 2] int32 (y, x) pixel coordinates (arbitrary where not valid);
      valid: [top_k] bool, which slots hold a centre.
    """
    _check_center(center)
    if nms_kernel < 1 or nms_kernel % 2 == 0:
        raise ValueError(f"nms_kernel must be a positive odd integer, got {nms_kernel}")
    if top_k < 1:
        raise ValueError(f"top_k must be positive, got {top_k}")
    return _find_centers(center, float(threshold), int(nms_kernel), int(top_k))


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _find_centers(center, threshold, nms_kernel, top_k):
    height, width = center.shape[:2]
    heat = center[..., 0].astype(jnp.float32)
    # As Panoptic-DeepLab: scores at or below the threshold drop to -1 before the max-pool.
    heat = jnp.where(heat > threshold, heat, -1.0)
    pooled = jax.lax.reduce_window(
        heat, -jnp.inf, jax.lax.max, (nms_kernel, nms_kernel), (1, 1), "SAME"
    )
    scores = jnp.where(heat == pooled, heat, -1.0).reshape(-1)
    k = min(top_k, height * width)
    top_scores, top_index = jax.lax.top_k(scores, k)
    yx = jnp.stack([top_index // width, top_index % width], axis=-1).astype(jnp.int32)
    valid = top_scores > threshold
    if k < top_k:  # images smaller than top_k pixels: pad the slots
        yx = jnp.pad(yx, ((0, top_k - k), (0, 0)))
        valid = jnp.pad(valid, (0, top_k - k))
    return yx, valid


def group_pixels(offset: jax.Array, yx: jax.Array, valid: jax.Array) -> jax.Array:
    """Assigns each pixel to the nearest valid centre after moving it by its predicted offset.

    Args:
      offset: [H, W, 2] float (y, x) offsets from each pixel to its instance centre.
      yx: [K, 2] int centre coordinates (y, x), e.g. from :func:`find_centers`.
      valid: [K] bool, which centres exist; invalid centres are at distance +inf.

    Returns:
      [H, W] int32 index map: k + 1 for the nearest centre k (1..K); 0 everywhere when no centre
      is valid.
    """
    if offset.ndim != 3 or offset.shape[-1] != 2:
        raise ValueError(f"offset must be [H, W, 2], got shape {offset.shape}")
    if yx.ndim != 2 or yx.shape[-1] != 2:
        raise ValueError(f"yx must be [K, 2], got shape {yx.shape}")
    if valid.shape != yx.shape[:1]:
        raise ValueError(f"valid must be [K] = {yx.shape[:1]}, got shape {valid.shape}")
    return _group_pixels(offset, yx, valid)


# Elements of the [rows, W, K] distance block computed at once: bounds the temporary memory
# (a full [H, W, K] block is ~430 MB at 384x1408 with K = 200).
_DISTANCE_BLOCK = 1 << 24


@jax.jit
def _group_pixels(offset, yx, valid):
    height, width = offset.shape[:2]
    num_centers = yx.shape[0]
    ys, xs = jnp.meshgrid(
        jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32), indexing="ij"
    )
    target = jnp.stack([ys, xs], axis=-1) + offset.astype(jnp.float32)  # [H, W, 2]
    centers = yx.astype(jnp.float32)

    def nearest(row):  # [W, 2] -> [W]
        dist = jnp.sum((row[:, None, :] - centers[None, :, :]) ** 2, axis=-1)
        return jnp.argmin(jnp.where(valid[None, :], dist, jnp.inf), axis=-1)

    rows = max(1, min(height, _DISTANCE_BLOCK // max(1, width * num_centers)))
    index = jax.lax.map(nearest, target, batch_size=rows).astype(jnp.int32) + 1
    return jnp.where(jnp.any(valid), index, 0)


def panoptic_fusion(
    semantic: jax.Array,
    center: jax.Array,
    offset: jax.Array,
    *,
    thing_ids: Sequence[int] = THING_IDS,
    label_divisor: int = LABEL_DIVISOR,
    threshold: float = 0.1,
    nms_kernel: int = 7,
    top_k: int = 200,
    stuff_area: int = 0,
    ignore_label: int = IGNORE_LABEL,
) -> jax.Array:
    """Merges a semantic prediction and centre/offset predictions into a panoptic map.

    Panoptic-DeepLab's ``get_panoptic_segmentation`` with static shapes: thing pixels (semantic
    class in ``thing_ids``) are grouped to the nearest predicted centre; each instance takes the
    majority semantic class of its thing pixels (ties: the smaller class id) and gets an id 1, 2,
    ... counted per class in centre-score order. Stuff pixels get ``class * label_divisor``, or void
    when their class covers fewer than ``stuff_area`` pixels. Void (``ignore_label *
    label_divisor``): pixels whose semantic is ``ignore_label``, and thing pixels when no centre
    was found. Jit-able (jitted inside) and vmap-able over a leading batch axis.

    Args:
      semantic: [H, W] int class map in [0, 255] (e.g. argmax of the logits).
      center: [H, W, 1] float centre heatmap.
      offset: [H, W, 2] float (y, x) offsets.
      thing_ids: classes with instances.
      label_divisor: panoptic id = class * label_divisor + instance id.
      threshold, nms_kernel, top_k: see :func:`find_centers`.
      stuff_area: minimum area in pixels of a stuff class to be kept.
      ignore_label: void semantic label.

    Returns:
      [H, W] int32 panoptic map.
    """
    if semantic.ndim != 2:
        raise ValueError(f"semantic must be [H, W], got shape {semantic.shape}")
    _check_center(center)
    if center.shape[:2] != semantic.shape or offset.shape != (*semantic.shape, 2):
        raise ValueError(
            f"expected center [H, W, 1] and offset [H, W, 2] with [H, W] = {semantic.shape}, got "
            f"{center.shape} and {offset.shape}"
        )
    if top_k >= label_divisor:
        raise ValueError(f"top_k ({top_k}) must be below label_divisor ({label_divisor})")
    things = _check_thing_ids(thing_ids)
    yx, valid = find_centers(center, threshold=threshold, nms_kernel=nms_kernel, top_k=top_k)
    index = group_pixels(offset, yx, valid)
    return _merge(
        semantic, index, things, int(top_k), int(label_divisor), int(stuff_area), int(ignore_label)
    )


@functools.partial(jax.jit, static_argnums=(2, 3, 4, 5, 6))
def _merge(semantic, index, thing_ids, top_k, label_divisor, stuff_area, ignore_label):
    semantic = semantic.astype(jnp.int32)
    num_classes = max(thing_ids) + 1
    is_thing = jnp.isin(semantic, jnp.asarray(thing_ids, jnp.int32))
    index = jnp.where(is_thing, index, 0)  # 0 = not an instance pixel

    # Majority vote: per-instance class histogram over its thing pixels, static [K + 1, C].
    flat = (index * num_classes + jnp.where(is_thing, semantic, 0)).reshape(-1)
    counts = jax.ops.segment_sum(
        jnp.ones_like(flat), flat, num_segments=(top_k + 1) * num_classes
    ).reshape(top_k + 1, num_classes)
    counts = counts.at[0].set(0)
    instance_class = jnp.argmax(counts, axis=-1).astype(jnp.int32)  # [K + 1]
    nonempty = counts.sum(-1) > 0
    # Per-class ids 1, 2, ...: running count of non-empty instances of the same class.
    same = (instance_class[:, None] == instance_class[None, :]) & nonempty[None, :]
    earlier = jnp.tril(jnp.ones((top_k + 1, top_k + 1), bool))
    new_id = jnp.sum(same & earlier, axis=-1).astype(jnp.int32)
    thing_value = instance_class * label_divisor + new_id  # [K + 1]

    void_value = ignore_label * label_divisor
    class_area = jax.ops.segment_sum(
        jnp.ones(semantic.size, jnp.int32), jnp.clip(semantic, 0, 255).reshape(-1), num_segments=256
    )
    stuff_kept = class_area[jnp.clip(semantic, 0, 255)] >= stuff_area
    stuff_value = jnp.where(stuff_kept, semantic * label_divisor, void_value)

    thing_panoptic = jnp.where(index > 0, thing_value[index], void_value)
    panoptic = jnp.where(is_thing, thing_panoptic, stuff_value)
    return jnp.where(semantic == ignore_label, void_value, panoptic).astype(jnp.int32)
