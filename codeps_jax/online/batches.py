"""The host side of the training batches: panoptic targets, the replay buffers' items and
contents, and the fixed-shape adaptation batch of one online frame.

`Batching` is what the online run asks of them; `MethodBatching` (this module's functions) is the
method's, and an experiment that stores more of each frame and hands the step more implements its
own (experiments/ground_truth_mixing.py)."""

from __future__ import annotations

import logging
from typing import Any, Protocol

import jax
import numpy as np
from tqdm import tqdm

from codeps_jax.config import Config
from codeps_jax.data.feed import intrinsics_array
from codeps_jax.data.sample import Sample, resize_sample
from codeps_jax.errors import BadFrameError, UserError
from codeps_jax.method.adaptation import MixLabels, ema_pseudo_labels
from codeps_jax.method.panoptic import instance_targets
from codeps_jax.online.buffers import (SourceBuffer, TargetBuffer, effective_capacity,
                                       random_sample, rare_class_sample)

log = logging.getLogger("codeps_jax")


def panoptic_targets(sample: Sample, config: Config) -> dict[str, np.ndarray]:
    """Center/offset targets and CE pixel weights (3 on small instances, 0 on void, 1 elsewhere).

    The small-instance area (4096 px at Cityscapes' full 1024x2048) scales with the image area.
    """
    il = config.losses.instance_loss
    h, w = sample.hw
    area = max(1, int(round(il.small_instance_area * (h * w) / (1024 * 2048))))
    inst = sample.instance if sample.instance is not None else np.zeros(sample.hw, np.int32)
    return instance_targets(sample.semantic, inst, sigma=il.sigma, small_instance_area=area,
                            small_instance_weight=il.small_instance_weight)


def target_spec(hw: tuple[int, int]) -> dict:
    """Target-buffer items: frames and intrinsics."""
    h, w = hw
    return {"frames": ((3, h, w, 3), np.uint8), "intrinsics": ((4,), np.float32)}


def source_spec(hw: tuple[int, int]) -> dict:
    """Source-buffer items: frames, intrinsics, labels and the CE pixel weights of the labels."""
    h, w = hw
    return {"frames": ((3, h, w, 3), np.uint8), "intrinsics": ((4,), np.float32),
            "semantic": ((h, w), np.uint8), "semantic_weights": ((h, w), np.float32)}


def build_source_buffer(config: Config, source: Any, hw: tuple[int, int]) -> SourceBuffer:
    """The offline source buffer: rare class sampling (or random) over the labelled source set."""
    rb = config.replay_buffer
    spec = source_spec(hw)
    capacity = min(effective_capacity(rb.source_size, spec, rb.max_bytes), len(source))
    rng = np.random.default_rng(config.seed + 17)
    if rb.source_sampling == "rcs":
        counts = source.class_pixel_counts()
        picks = rare_class_sample(counts, capacity, temperature=rb.temperature, rng=rng)
    else:
        picks = random_sample(len(source), capacity, rng)
    picks = np.sort(picks)  # slots in dataset order, as the release stores its source buffer
    buffer = SourceBuffer(spec, len(picks), seed=config.seed + 1)
    for i in tqdm(picks, desc="source buffer", leave=False, dynamic_ncols=True):
        try:
            s = resize_sample(source[int(i)], hw)
        except BadFrameError as e:
            log.warning("source buffer: skipping %s", e)
            continue
        if s.semantic is None:
            raise UserError(f"source sample {s.name!r} has no semantic labels")
        buffer.add({"frames": s.frames, "intrinsics": intrinsics_array(s), "semantic": s.semantic,
                    "semantic_weights": panoptic_targets(s, config)["semantic_weights"]}, domain=s.domain or "source")
    if len(buffer) == 0:
        raise UserError("the source buffer is empty: no usable source frame")
    log.info("source buffer: %d items, %.1f MB", len(buffer), buffer.nbytes / 1e6)
    return buffer


def make_target_buffer(config: Config, hw: tuple[int, int], feature_dim: int,
                       spec: dict | None = None) -> TargetBuffer:
    """The empty target buffer of the config, at feed size `hw`, for pooled features of
    `feature_dim`; its items are `target_spec(hw)` unless `spec` says otherwise (an experiment
    that stores more of each frame)."""
    rb = config.replay_buffer
    spec = target_spec(hw) if spec is None else spec
    capacity = effective_capacity(rb.target_size, spec, rb.max_bytes)
    if capacity < 1:
        raise UserError(f"replay_buffer.max_bytes={rb.max_bytes} leaves room for no target frame")
    return TargetBuffer(spec, capacity, feature_dim, threshold=rb.similarity_threshold,
                        strategy=rb.target_sampling, seed=config.seed + 2)


def target_item(sample: Sample, hw: tuple[int, int], config: Config) -> dict:
    """What the target buffer stores of an online frame: the frame at the buffer's size `hw`
    (stages may stream at other sizes) and its intrinsics."""
    buffered = resize_sample(sample, hw)
    return {"frames": buffered.frames, "intrinsics": intrinsics_array(buffered)}


def batch_spec(config: Config, target_hw: tuple[int, int], source_hw: tuple[int, int]) -> dict:
    """{name: (shape, dtype)} of every batch `assemble_batch` gives for online frames of size
    `target_hw` and source items of size `source_hw` (the step compiles from these before the
    first batch, the train state or the source buffer exist)."""
    nt, ns = config.adapt.batch.target_replay, config.adapt.batch.source_replay
    (ht, wt), (hs, ws) = target_hw, source_hw if ns else (1, 1)
    return {"online": ((3, ht, wt, 3), np.uint8), "online_k": ((4,), np.float32),
            "target": ((nt, 3, ht, wt, 3), np.uint8), "target_k": ((nt, 4), np.float32),
            "target_valid": ((nt,), np.float32),
            "source": ((ns, 3, hs, ws, 3) if ns else (0, 1, 1, 1, 3), np.uint8),
            "source_k": ((ns, 4), np.float32), "source_semantic": ((ns, hs, ws), np.uint8),
            "source_weights": ((ns, hs, ws), np.float32)}


def abstract_batch(spec: dict) -> dict:
    """A `batch_spec` ({name: (shape, dtype)}) as {name: jax.ShapeDtypeStruct}: the batch argument
    a step compiles from ahead of the first batch (`compiled.Step.compile_ahead`)."""
    return {k: jax.ShapeDtypeStruct(shape, dtype) for k, (shape, dtype) in spec.items()}


def assemble_batch(sample: Sample, target_buffer: TargetBuffer, source_buffer: SourceBuffer,
                   config: Config) -> dict:
    """One fixed-shape numpy batch.

    The target replay slots are drawn as `TargetBuffer.sample` draws them: distinct items, or with
    replacement while the buffer holds fewer items than slots (one item fills both slots, each
    jittered on its own in the step). Only an empty buffer leaves slots empty: copies of the online
    frame with target_valid 0.
    """
    nt, ns = config.adapt.batch.target_replay, config.adapt.batch.source_replay
    k = intrinsics_array(sample)
    batch = {"online": sample.frames, "online_k": k}
    t_idx = target_buffer.sample(nt) if nt else np.zeros(0, np.int64)
    tgt = target_buffer.get(t_idx) if len(t_idx) else {"frames": np.zeros((0,) + sample.frames.shape, np.uint8),
                                                       "intrinsics": np.zeros((0, 4), np.float32)}
    if len(t_idx) and tgt["frames"].shape[2:4] != sample.frames.shape[1:3]:
        # replay frames of an earlier stage (S -> T1 -> T2) at another size: fit them to this one
        fitted = [resize_sample(Sample(frames=f, intrinsics=tuple(float(v) for v in kk)), sample.hw)
                  for f, kk in zip(tgt["frames"], tgt["intrinsics"])]
        tgt = {"frames": np.stack([r.frames for r in fitted]),
               "intrinsics": np.stack([intrinsics_array(r) for r in fitted])}
    pad = nt - len(t_idx)
    batch["target"] = np.concatenate([tgt["frames"], np.repeat(sample.frames[None], pad, 0)])
    batch["target_k"] = np.concatenate([tgt["intrinsics"], np.repeat(k[None], pad, 0)])
    batch["target_valid"] = np.concatenate([np.ones(len(t_idx)), np.zeros(pad)]).astype(np.float32)
    if ns:
        src = source_buffer.get(source_buffer.sample(ns))
    else:  # baselines without source replay: empty, fixed-shape placeholders
        src = {n: np.zeros((0, 1, 1, 1, 3) if n == "frames" else (0, 4) if n == "intrinsics"
                           else (0, 1, 1), np.uint8 if n in ("frames", "semantic") else np.float32)
               for n in ("frames", "intrinsics", "semantic", "semantic_weights")}
    batch["source"] = src["frames"]
    batch["source_k"] = src["intrinsics"]
    batch["source_semantic"] = src["semantic"]
    batch["source_weights"] = src["semantic_weights"]
    return batch


class Batching(Protocol):
    """Where the online run's target-buffer items and update batches come from, and which labels
    the update's mixes paste (the signatures of this module's functions)."""

    def make_target_buffer(self, config: Config, hw: tuple[int, int],
                           feature_dim: int) -> TargetBuffer: ...

    def target_item(self, sample: Sample, hw: tuple[int, int], config: Config) -> dict: ...

    def batch_spec(self, config: Config, target_hw: tuple[int, int],
                   source_hw: tuple[int, int]) -> dict: ...

    def assemble_batch(self, sample: Sample, target_buffer: TargetBuffer,
                       source_buffer: SourceBuffer, config: Config) -> dict: ...

    @property
    def mix_labels(self) -> MixLabels: ...


class MethodBatching:
    """The method's batching: this module's functions, and the EMA model's pseudo-labels."""

    make_target_buffer = staticmethod(make_target_buffer)
    target_item = staticmethod(target_item)
    batch_spec = staticmethod(batch_spec)
    assemble_batch = staticmethod(assemble_batch)
    mix_labels = staticmethod(ema_pseudo_labels)
