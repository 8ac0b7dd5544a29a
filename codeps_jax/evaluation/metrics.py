"""Evaluation metrics: depth errors, semantic IoU, panoptic quality, and their accumulators.

Reductions: depth metrics are computed per image and averaged over images (as Monodepth2); semantic
IoU comes from a confusion matrix summed over all pixels of all images; PQ sums per-class TP / FP /
FN / IoU over all frames, then averages over classes. Accumulators live on the host and keep plain
numpy / Python state (``state_dict()`` is JSON-able).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from codeps_jax.classes import IGNORE_LABEL, LABEL_DIVISOR, NUM_CLASSES, THING_IDS

__all__ = [
    "DEPTH_METRICS",
    "depth_errors",
    "DepthAccumulator",
    "confusion_matrix",
    "iou_from_confusion",
    "SemanticAccumulator",
    "panoptic_matching",
    "PanopticAccumulator",
]

DEPTH_METRICS: tuple[str, ...] = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


# --------------------------------------------------------------------------------------------------
# Depth
# --------------------------------------------------------------------------------------------------


def _masked_lower_median(values: jax.Array, mask: jax.Array) -> jax.Array:
    """torch.median of ``values[mask]`` with static shapes: the lower middle value for an even count.

    Masked-out values become +inf and sort last, so the median is element (count - 1) // 2 of the
    sorted array. NaN when the mask is empty.
    """
    flat = jnp.where(mask, values, jnp.inf).reshape(-1)
    ordered = jnp.sort(flat)
    count = jnp.sum(mask)
    lower = ordered[jnp.clip((count - 1) // 2, 0, flat.size - 1)]
    return jnp.where(count > 0, lower, jnp.nan)


def depth_errors(
    pred: jax.Array,
    gt: jax.Array,
    *,
    min_depth: float = 0.1,
    max_depth: float = 80.0,
    median_scaling: bool = True,
) -> dict[str, jax.Array]:
    """The seven standard depth metrics of one image (Eigen et al.), following the CoDEPS release.

    Valid pixels have ``gt > 0`` (no range mask, no crop). With ``median_scaling`` the prediction is
    multiplied by median(gt) / median(pred) over the valid pixels, each the *lower* middle value for
    an even count (torch.median); then both the ground truth and the prediction are clamped to
    [min_depth, max_depth] and every valid pixel enters the means. Jittable (masks, no boolean
    indexing); vmap it for a batch.

    Args:
      pred: [H, W] predicted depth in metres (> 0).
      gt: [H, W] ground-truth depth in metres; pixels with gt <= 0 are invalid.
      min_depth, max_depth: the range both maps are clamped to after the scaling.
      median_scaling: apply per-image median scaling.

    Returns:
      dict of float32 scalars abs_rel, sq_rel, rmse, rmse_log (means over valid pixels) and a1, a2,
      a3 (fractions of valid pixels with max(gt/pred, pred/gt) < 1.25, 1.25², 1.25³); all NaN when
      the image has no valid pixel.
    """
    if pred.ndim != 2:
        raise ValueError(f"pred must be [H, W], got shape {pred.shape}")
    if gt.shape != pred.shape:
        raise ValueError(f"gt shape {gt.shape} != pred shape {pred.shape}")
    if not 0 < min_depth < max_depth:
        raise ValueError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    return _depth_errors(pred, gt, float(min_depth), float(max_depth), bool(median_scaling))


@functools.partial(jax.jit, static_argnums=(2, 3, 4))
def _depth_errors(pred, gt, min_depth, max_depth, median_scaling):
    pred = pred.astype(jnp.float32)
    gt = gt.astype(jnp.float32)
    mask = gt > 0
    if median_scaling:
        pred = pred * (_masked_lower_median(gt, mask) / _masked_lower_median(pred, mask))
    gt = jnp.clip(gt, min_depth, max_depth)
    pred = jnp.clip(pred, min_depth, max_depth)
    safe_gt = jnp.where(mask, gt, 1.0)
    safe_pred = jnp.where(mask, pred, 1.0)
    count = jnp.sum(mask)

    def mean(x):
        return jnp.sum(jnp.where(mask, x, 0.0)) / count  # NaN (0/0) without valid pixels

    thresh = jnp.maximum(safe_gt / safe_pred, safe_pred / safe_gt)
    diff = safe_gt - safe_pred
    return {
        "abs_rel": mean(jnp.abs(diff) / safe_gt),
        "sq_rel": mean(diff**2 / safe_gt),
        "rmse": jnp.sqrt(mean(diff**2)),
        "rmse_log": jnp.sqrt(mean((jnp.log(safe_gt) - jnp.log(safe_pred)) ** 2)),
        "a1": mean((thresh < 1.25).astype(jnp.float32)),
        "a2": mean((thresh < 1.25**2).astype(jnp.float32)),
        "a3": mean((thresh < 1.25**3).astype(jnp.float32)),
    }


class DepthAccumulator:
    """Mean over images of the per-image :func:`depth_errors` (Monodepth2's reduction).

    Images whose metrics are not finite (no valid ground-truth pixel) are skipped and counted in
    ``skipped``.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.sums = {name: 0.0 for name in DEPTH_METRICS}
        self.count = 0
        self.skipped = 0

    def update(self, errors: Mapping[str, Any]) -> None:
        """Adds one image (scalars) or a batch (arrays [B], e.g. ``jax.vmap(depth_errors)``)."""
        missing = set(DEPTH_METRICS) - set(errors)
        if missing:
            raise ValueError(f"depth errors lack {sorted(missing)}")
        values = np.stack([np.asarray(errors[n], np.float64).reshape(-1) for n in DEPTH_METRICS])
        finite = np.all(np.isfinite(values), axis=0)
        for name, row in zip(DEPTH_METRICS, values):
            self.sums[name] += float(row[finite].sum())
        self.count += int(finite.sum())
        self.skipped += int((~finite).sum())

    def result(self) -> dict[str, float]:
        """Means over the counted images (NaN before any), plus ``count``."""
        nan = float("nan")
        out = {n: (self.sums[n] / self.count if self.count else nan) for n in DEPTH_METRICS}
        out["count"] = self.count
        return out

    def state_dict(self) -> dict[str, Any]:
        return {"sums": dict(self.sums), "count": self.count, "skipped": self.skipped}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        sums = state["sums"]
        if set(sums) != set(DEPTH_METRICS):
            raise ValueError(f"depth accumulator state has metrics {sorted(sums)}")
        self.sums = {n: float(sums[n]) for n in DEPTH_METRICS}
        self.count = int(state["count"])
        self.skipped = int(state.get("skipped", 0))


# --------------------------------------------------------------------------------------------------
# Semantic segmentation
# --------------------------------------------------------------------------------------------------


def confusion_matrix(
    pred: jax.Array, gt: jax.Array, num_classes: int, ignore: int = IGNORE_LABEL
) -> jax.Array:
    """Pixel confusion matrix, rows = ground truth, columns = prediction (jitted).

    Pixels whose ground truth is ``ignore`` (or outside [0, num_classes)) are not counted, nor are
    pixels whose prediction is outside [0, num_classes) (pass the argmax of the logits).

    Args:
      pred: [...] int predicted classes.
      gt: [...] int ground-truth classes, same shape.
      num_classes: C.
      ignore: the void label.

    Returns:
      [C, C] int32 counts summed over all pixels (and the batch, if any).
    """
    if pred.shape != gt.shape:
        raise ValueError(f"pred shape {pred.shape} != gt shape {gt.shape}")
    if num_classes < 1:
        raise ValueError(f"num_classes must be positive, got {num_classes}")
    return _confusion_matrix(pred, gt, int(num_classes), int(ignore))


@functools.partial(jax.jit, static_argnums=(2, 3))
def _confusion_matrix(pred, gt, num_classes, ignore):
    pred = pred.astype(jnp.int32).reshape(-1)
    gt = gt.astype(jnp.int32).reshape(-1)
    keep = (gt != ignore) & (gt >= 0) & (gt < num_classes) & (pred >= 0) & (pred < num_classes)
    # Dropped pixels go to an extra bin that is sliced off.
    bins = jnp.where(keep, gt * num_classes + pred, num_classes * num_classes)
    counts = jax.ops.segment_sum(
        jnp.ones_like(bins), bins, num_segments=num_classes * num_classes + 1
    )
    return counts[:-1].reshape(num_classes, num_classes)


def iou_from_confusion(
    confusion: np.ndarray, exclude: Sequence[int] = ()
) -> tuple[np.ndarray, float]:
    """Per-class IoU and their mean over the classes present in the ground truth.

    Excluded classes are removed from the evaluation as the release does: their rows (pixels
    labelled with them) and their columns (pixels predicted as them) leave the confusion matrix,
    so a pixel of class c predicted as an excluded class counts against neither.

    Args:
      confusion: [C, C] counts (rows ground truth, columns prediction).
      exclude: classes not evaluated (e.g. sky on SemanticKITTI).

    Returns:
      iou: [C] float64 in [0, 1], NaN for classes absent from the ground truth and for excluded ones;
      miou: mean of the non-NaN entries (NaN if none).
    """
    confusion = np.asarray(confusion, np.float64)
    if confusion.ndim != 2 or confusion.shape[0] != confusion.shape[1]:
        raise ValueError(f"confusion must be [C, C], got shape {confusion.shape}")
    excluded = [c for c in set(exclude) if 0 <= c < len(confusion)]
    confusion = confusion.copy()
    confusion[excluded, :] = 0
    confusion[:, excluded] = 0
    tp = np.diag(confusion)
    gt_area = confusion.sum(1)
    union = gt_area + confusion.sum(0) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(gt_area > 0, tp / union, np.nan)
    counted = iou[~np.isnan(iou)]
    return iou, float(counted.mean()) if counted.size else float("nan")


class SemanticAccumulator:
    """Confusion matrix summed over images → per-class IoU and mIoU (fractions in [0, 1])."""

    def __init__(self, num_classes: int = NUM_CLASSES, exclude: Sequence[int] = ()) -> None:
        if num_classes < 1:
            raise ValueError(f"num_classes must be positive, got {num_classes}")
        bad = [c for c in exclude if not 0 <= c < num_classes]
        if bad:
            raise ValueError(f"exclude names classes outside [0, {num_classes}): {bad}")
        self.num_classes = int(num_classes)
        self.exclude = tuple(int(c) for c in exclude)
        self.reset()

    def reset(self) -> None:
        self.confusion = np.zeros((self.num_classes, self.num_classes), np.int64)

    def update(self, pred, gt) -> None:
        """Adds predictions and labels of any matching shape ([H, W] or [B, H, W])."""
        self.add_confusion(confusion_matrix(jnp.asarray(pred), jnp.asarray(gt), self.num_classes))

    def add_confusion(self, confusion) -> None:
        """Adds a precomputed [C, C] confusion matrix (e.g. from a jitted eval step)."""
        confusion = np.asarray(confusion)
        if confusion.shape != self.confusion.shape:
            raise ValueError(f"confusion shape {confusion.shape} != {self.confusion.shape}")
        self.confusion += confusion.astype(np.int64)

    def result(self) -> dict[str, Any]:
        """{"miou": float, "iou": list of C floats (NaN for classes absent from the GT)}."""
        iou, miou = iou_from_confusion(self.confusion, self.exclude)
        return {"miou": miou, "iou": [float(v) for v in iou]}

    def state_dict(self) -> dict[str, Any]:
        return {"num_classes": self.num_classes, "confusion": self.confusion.tolist()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        confusion = np.asarray(state["confusion"], np.int64)
        if int(state["num_classes"]) != self.num_classes or confusion.shape != self.confusion.shape:
            raise ValueError(
                f"semantic accumulator state is for {state['num_classes']} classes, "
                f"this one has {self.num_classes}"
            )
        self.confusion = confusion


# --------------------------------------------------------------------------------------------------
# Panoptic quality (host, numpy: the matching is data dependent)
# --------------------------------------------------------------------------------------------------


def panoptic_matching(
    pred: np.ndarray,
    gt: np.ndarray,
    num_classes: int,
    *,
    thing_ids: Sequence[int] = THING_IDS,
    label_divisor: int = LABEL_DIVISOR,
    ignore_label: int = IGNORE_LABEL,
) -> dict[str, np.ndarray]:
    """Per-class PQ statistics of one frame (panopticapi's ``pq_compute_single_core``).

    Segments are the distinct values of a panoptic map (class = value // label_divisor); the value
    ``ignore_label * label_divisor`` (any value of class ``ignore_label``) is void. In the ground
    truth, the value ``c * label_divisor`` of a thing class ``c`` (thing pixels without an instance
    id) is the crowd region of class ``c``: it is never matched and never a false negative. A
    ground-truth and a predicted segment of the same class match when IoU > 0.5, where the union
    leaves out the predicted pixels on ground-truth void (but not those on crowd). Unmatched
    predicted segments of class ``c`` lying more than half on ground-truth void plus the crowd
    region of class ``c`` are not false positives.

    Args:
      pred: [H, W] int predicted panoptic map.
      gt: [H, W] int ground-truth panoptic map.
      num_classes: C; classes other than void must lie in [0, C).
      thing_ids: classes whose ground-truth value ``c * label_divisor`` is a crowd region.

    Returns:
      dict of [C] arrays: tp, fp, fn (int64) and iou (float64, sum of matched IoUs).
    """
    pred = np.asarray(pred).astype(np.int64)
    gt = np.asarray(gt).astype(np.int64)
    if pred.ndim != 2 or pred.shape != gt.shape:
        raise ValueError(f"pred and gt must be the same [H, W] shape, got {pred.shape}, {gt.shape}")
    pred_ids, pred_inv = np.unique(pred.reshape(-1), return_inverse=True)
    gt_ids, gt_inv = np.unique(gt.reshape(-1), return_inverse=True)
    pred_cls, gt_cls = pred_ids // label_divisor, gt_ids // label_divisor
    pred_void, gt_void = pred_cls == ignore_label, gt_cls == ignore_label
    for name, cls, void in (("pred", pred_cls, pred_void), ("gt", gt_cls, gt_void)):
        bad = cls[~void & ((cls < 0) | (cls >= num_classes))]
        if bad.size:
            raise ValueError(f"{name} panoptic map has classes outside [0, {num_classes}): {bad}")
    gt_crowd = ~gt_void & np.isin(gt_cls, np.asarray(thing_ids, np.int64)) & (
        gt_ids % label_divisor == 0
    )

    # Intersections [n_gt, n_pred] in one bincount.
    inter = np.bincount(
        gt_inv * len(pred_ids) + pred_inv, minlength=len(gt_ids) * len(pred_ids)
    ).reshape(len(gt_ids), len(pred_ids))
    gt_area, pred_area = inter.sum(1), inter.sum(0)
    pred_on_void = inter[gt_void].sum(0)
    same_class = gt_cls[:, None] == pred_cls[None, :]
    pred_on_crowd = np.sum(inter * (gt_crowd[:, None] & same_class), axis=0)

    tp = np.zeros(num_classes, np.int64)
    fp = np.zeros(num_classes, np.int64)
    fn = np.zeros(num_classes, np.int64)
    iou_sum = np.zeros(num_classes, np.float64)
    union = gt_area[:, None] + pred_area[None, :] - inter - pred_on_void[None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(inter > 0, inter / np.maximum(union, 1), 0.0)
    segment = ~gt_void & ~gt_crowd
    candidate = (iou > 0.5) & same_class & segment[:, None] & ~pred_void[None, :]
    # IoU > 0.5 makes matches unique: each segment has at most one partner.
    gi, pi = np.nonzero(candidate)
    np.add.at(tp, gt_cls[gi], 1)
    np.add.at(iou_sum, gt_cls[gi], iou[gi, pi])
    gt_matched = np.zeros(len(gt_ids), bool)
    pred_matched = np.zeros(len(pred_ids), bool)
    gt_matched[gi] = True
    pred_matched[pi] = True
    np.add.at(fn, gt_cls[~gt_matched & segment], 1)
    ignored = pred_on_void + pred_on_crowd > 0.5 * pred_area
    unmatched_pred = ~pred_matched & ~pred_void & ~ignored
    np.add.at(fp, pred_cls[unmatched_pred], 1)
    return {"tp": tp, "fp": fp, "fn": fn, "iou": iou_sum}


def _averages(tp, fp, fn, iou, classes) -> dict[str, float]:
    classes = [c for c in classes if tp[c] + fp[c] + fn[c] > 0]
    if not classes:
        return {"pq": float("nan"), "sq": float("nan"), "rq": float("nan")}
    c = np.asarray(classes)
    denom = tp[c] + 0.5 * fp[c] + 0.5 * fn[c]
    pq = iou[c] / denom
    sq = np.where(tp[c] > 0, iou[c] / np.maximum(tp[c], 1), 0.0)
    rq = tp[c] / denom
    return {"pq": 100 * float(pq.mean()), "sq": 100 * float(sq.mean()),
            "rq": 100 * float(rq.mean())}


class PanopticAccumulator:
    """Panoptic quality over frames: per-class TP / FP / FN / IoU sums, class-averaged PQ, SQ, RQ.

    Frames are matched by :func:`panoptic_matching` (panopticapi's rules, ground-truth crowd regions
    ``c * label_divisor`` of the thing classes included).

    Attributes:
      num_classes: C, classes 0..C-1.
      thing_ids: classes averaged into the ``_th`` numbers, the others into ``_st``; their
        ground-truth value ``c * label_divisor`` is a crowd region.
      exclude: classes left out of every average (e.g. sky on SemanticKITTI).
    """

    def __init__(
        self,
        num_classes: int = NUM_CLASSES,
        thing_ids: Sequence[int] = THING_IDS,
        *,
        exclude: Sequence[int] = (),
        label_divisor: int = LABEL_DIVISOR,
        ignore_label: int = IGNORE_LABEL,
    ) -> None:
        if num_classes < 1:
            raise ValueError(f"num_classes must be positive, got {num_classes}")
        bad = [c for c in (*thing_ids, *exclude) if not 0 <= c < num_classes]
        if bad:
            raise ValueError(f"thing_ids / exclude name classes outside [0, {num_classes}): {bad}")
        self.num_classes = int(num_classes)
        self.thing_ids = tuple(int(c) for c in thing_ids)
        self.exclude = tuple(int(c) for c in exclude)
        self.label_divisor = int(label_divisor)
        self.ignore_label = int(ignore_label)
        self.reset()

    def reset(self) -> None:
        self.tp = np.zeros(self.num_classes, np.int64)
        self.fp = np.zeros(self.num_classes, np.int64)
        self.fn = np.zeros(self.num_classes, np.int64)
        self.iou = np.zeros(self.num_classes, np.float64)

    def update(self, pred, gt) -> None:
        """Adds one frame [H, W] or a batch [B, H, W] of predicted and ground-truth maps."""
        pred, gt = np.asarray(pred), np.asarray(gt)
        if pred.shape != gt.shape or pred.ndim not in (2, 3):
            raise ValueError(f"expected matching [H, W] or [B, H, W], got {pred.shape}, {gt.shape}")
        for p, g in zip(pred.reshape(-1, *pred.shape[-2:]), gt.reshape(-1, *gt.shape[-2:])):
            stats = panoptic_matching(
                p, g, self.num_classes, thing_ids=self.thing_ids,
                label_divisor=self.label_divisor, ignore_label=self.ignore_label,
            )
            self.tp += stats["tp"]
            self.fp += stats["fp"]
            self.fn += stats["fn"]
            self.iou += stats["iou"]

    def result(self) -> dict[str, Any]:
        """pq, sq, rq (all classes), pq_th, sq_th, rq_th, pq_st, sq_st, rq_st in percent, averaged
        over the non-excluded classes with tp + fp + fn > 0 (NaN where there is none), and
        ``pq_per_class`` (list of C, NaN for classes that never appeared)."""
        counted = [c for c in range(self.num_classes) if c not in self.exclude]
        things = [c for c in counted if c in self.thing_ids]
        stuff = [c for c in counted if c not in self.thing_ids]
        out: dict[str, Any] = {}
        for suffix, classes in (("", counted), ("_th", things), ("_st", stuff)):
            for key, value in _averages(self.tp, self.fp, self.fn, self.iou, classes).items():
                out[key + suffix] = value
        denom = self.tp + 0.5 * self.fp + 0.5 * self.fn
        with np.errstate(invalid="ignore", divide="ignore"):
            per_class = np.where(denom > 0, 100 * self.iou / denom, np.nan)
        out["pq_per_class"] = [float(v) for v in per_class]
        return out

    def state_dict(self) -> dict[str, Any]:
        return {
            "num_classes": self.num_classes,
            "tp": self.tp.tolist(),
            "fp": self.fp.tolist(),
            "fn": self.fn.tolist(),
            "iou": self.iou.tolist(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if int(state["num_classes"]) != self.num_classes:
            raise ValueError(
                f"panoptic accumulator state is for {state['num_classes']} classes, "
                f"this one has {self.num_classes}"
            )
        arrays = {}
        for key in ("tp", "fp", "fn", "iou"):
            arrays[key] = np.asarray(state[key], np.float64 if key == "iou" else np.int64)
            if arrays[key].shape != (self.num_classes,):
                raise ValueError(f"panoptic state '{key}' has shape {arrays[key].shape}")
        self.tp, self.fp, self.fn, self.iou = (arrays[k] for k in ("tp", "fp", "fn", "iou"))
