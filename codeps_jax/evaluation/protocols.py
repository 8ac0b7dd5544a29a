"""Scoring a model as the paper's protocols do: semantic IoU, PQ and depth errors over a stream."""

from __future__ import annotations

import functools
import logging
import math
from typing import Any, Callable, Iterable

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from codeps_jax.classes import CLASS_NAMES, NUM_CLASSES, THING_IDS
from codeps_jax.config import Config, EvalConfig
from codeps_jax.data.sample import Sample
from codeps_jax.errors import BadFrameError, UserError
from codeps_jax.evaluation.metrics import (DepthAccumulator, PanopticAccumulator,
                                           SemanticAccumulator, depth_errors)
from codeps_jax.method import prediction
from codeps_jax.method.panoptic import instance_targets, panoptic_fusion, panoptic_labels
from codeps_jax.models.codeps import CoDEPSNet

log = logging.getLogger("codeps_jax")


def gt_panoptic(semantic: np.ndarray, instance: np.ndarray | None, *,
                ground_truth: str = "panopticapi", sigma: float = 8.0,
                post: EvalConfig = EvalConfig()) -> np.ndarray:
    """Ground-truth panoptic map [H, W] for PQ (class*1000 + k, void 255*1000).

    "panopticapi": :func:`panoptic_labels`; thing pixels without an instance id are crowd
    regions, which PQ ignores as panopticapi does (no instance map: all thing pixels are crowd).
    "release": as the CoDEPS release, the panoptic fusion (`post`) of the ground-truth semantics
    with the centre heatmap and offsets of :func:`instance_targets` (`sigma`), so crowd pixels join
    the nearest instance, and thing pixels become void when the frame has no instance.
    """
    inst = np.zeros(semantic.shape, np.int32) if instance is None else instance
    if ground_truth == "panopticapi":
        return panoptic_labels(semantic, inst)
    if ground_truth != "release":
        raise ValueError(f"unknown panoptic ground truth {ground_truth!r}")
    t = instance_targets(semantic, inst, sigma=sigma)
    pan = panoptic_fusion(jnp.asarray(semantic, jnp.int32), jnp.asarray(t["center"]),
                          jnp.asarray(t["offset"]), threshold=post.center_threshold,
                          nms_kernel=post.nms_kernel, top_k=post.top_k)
    return np.asarray(pan)


def panoptic_ground_truth(config: Config) -> Callable[[np.ndarray, np.ndarray | None], np.ndarray]:
    """:func:`gt_panoptic` with the config's `eval.panoptic_ground_truth` and its settings."""
    return functools.partial(gt_panoptic, ground_truth=config.eval.panoptic_ground_truth,
                             sigma=config.losses.instance_loss.sigma, post=config.eval)


class ProtocolMetrics:
    """Accumulates semantic IoU, PQ and depth errors of one protocol, checkpointable.

    With ``depth_labelled_only`` depth is averaged over the frames with a semantic label only (the
    evaluation sets of protocols 2 and 3 consist of the labelled frames); otherwise over every frame
    with depth (protocol 1 scores the whole online stream). ``panoptic_gt`` builds the PQ ground
    truth of a frame from its semantic and instance maps.
    """

    def __init__(self, exclude: tuple[int, ...] = (), min_depth=0.1, max_depth=80.0, *,
                 depth_labelled_only: bool = False,
                 panoptic_gt: Callable[[np.ndarray, np.ndarray | None], np.ndarray] = gt_panoptic):
        self.exclude = exclude
        self.panoptic_gt = panoptic_gt
        self.min_depth, self.max_depth = min_depth, max_depth
        self.depth_labelled_only = depth_labelled_only
        self.semantic = SemanticAccumulator(NUM_CLASSES, exclude=exclude)
        self.panoptic = PanopticAccumulator(NUM_CLASSES, THING_IDS, exclude=exclude)
        self.depth = DepthAccumulator()
        self.frames = 0
        self.labelled = 0

    def update(self, pred: dict, sample: Sample) -> None:
        self.frames += 1
        if sample.semantic is not None:
            self.labelled += 1
            self.semantic.update(pred["semantic"], sample.semantic)
            self.panoptic.update(pred["panoptic"], self.panoptic_gt(sample.semantic, sample.instance))
        depth_counts = sample.semantic is not None or not self.depth_labelled_only
        if depth_counts and sample.depth is not None and np.any(sample.depth > 0):
            errs = _depth_errors(pred["depth"], sample.depth, self.min_depth, self.max_depth)
            self.depth.update(jax.device_get(errs))

    def result(self) -> dict:
        out: dict[str, Any] = {"frames": self.frames, "labelled_frames": self.labelled}
        if self.labelled:
            sem = self.semantic.result()
            pan = self.panoptic.result()
            out.update(miou=_pct(sem["miou"]), pq=_nan(pan["pq"]), sq=_nan(pan["sq"]),
                       rq=_nan(pan["rq"]), pq_th=_nan(pan.get("pq_th")), pq_st=_nan(pan.get("pq_st")),
                       class_iou={n: _pct(v) for n, v in zip(CLASS_NAMES, sem["iou"])})
        else:
            out.update(miou=None, pq=None, sq=None, rq=None, class_iou={})
        d = self.depth.result() if self.depth.count else {}
        for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"):
            out[k] = _nan(d.get(k))
        return out

    def state_dict(self) -> dict:
        return {"semantic": self.semantic.state_dict(), "panoptic": self.panoptic.state_dict(),
                "depth": self.depth.state_dict(), "frames": self.frames, "labelled": self.labelled}

    def load_state_dict(self, d: dict) -> None:
        self.semantic.load_state_dict(d["semantic"])
        self.panoptic.load_state_dict(d["panoptic"])
        self.depth.load_state_dict(d["depth"])
        self.frames, self.labelled = int(d["frames"]), int(d["labelled"])


def _depth_errors(pred, gt, min_depth, max_depth):
    return depth_errors(jnp.asarray(pred), jnp.asarray(gt, jnp.float32), min_depth=min_depth,
                        max_depth=max_depth)  # jitted inside, min/max static


def _pct(v) -> float | None:
    v = _nan(v)
    return None if v is None else 100.0 * v


def _nan(v) -> float | None:
    if v is None:
        return None
    v = float(v)
    return None if math.isnan(v) else v


def exclude_ids(config: Config) -> tuple[int, ...]:
    """The class ids of `eval.exclude_classes` (a UserError naming any unknown class)."""
    bad = [n for n in config.eval.exclude_classes if n not in CLASS_NAMES]
    if bad:
        raise UserError(f"config key 'eval.exclude_classes' names unknown classes {bad}")
    return tuple(CLASS_NAMES.index(n) for n in config.eval.exclude_classes)


def make_predict(net: CoDEPSNet, config: Config) -> Callable:
    """The jitted frozen-model prediction `(params, stats, images) -> outputs` with `config.eval`."""
    return jax.jit(lambda params, stats, images: prediction.predict(net, params, stats, images,
                                                               config.eval))


def evaluate(net: CoDEPSNet, params: dict, batch_stats: dict, dataset: Any, config: Config, *,
             indices: Iterable[int] | None = None, predict_fn: Callable | None = None,
             desc: str = "evaluate", skipped: list | None = None) -> dict:
    """Metrics of a frozen model (EMA params) over `dataset[indices]`; bad frames are skipped.

    Depth is averaged over the labelled frames only (the release evaluates protocols 2 and 3 on the
    frames that have a semantic label); semantics and PQ are over the labelled frames anyway.
    """
    predict_fn = predict_fn or make_predict(net, config)
    acc = ProtocolMetrics(exclude_ids(config), config.eval.min_depth, config.eval.max_depth,
                          depth_labelled_only=True, panoptic_gt=panoptic_ground_truth(config))
    indices = list(range(len(dataset))) if indices is None else list(indices)
    for i in tqdm(indices, desc=desc, leave=False, dynamic_ncols=True):
        try:
            sample = dataset[i]
        except BadFrameError as e:
            log.warning("skipping frame %d: %s", i, e)
            if skipped is not None:
                skipped.append(str(e))
            continue
        out = jax.device_get(predict_fn(params, batch_stats, sample.frames[1][None]))
        acc.update({k: v[0] for k, v in out.items()}, sample)
    return acc.result()
