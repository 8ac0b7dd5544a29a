"""The one sample type every loader and stream yields: a frame triplet with optional labels."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from PIL import Image


@dataclasses.dataclass(frozen=True)
class Sample:
    """Frames t-1, t, t+1 of one camera with the labels of frame t, at the feed size.

    Attributes:
      frames: uint8 [3, H, W, 3] RGB, in temporal order (t-1, t, t+1).
      intrinsics: (fx, fy, cx, cy) in pixels of the feed size.
      semantic: uint8 [H, W], our 14 classes, 255 void; None for an unlabeled frame.
      instance: int32 [H, W], class*1000 + k for thing pixels, 0 elsewhere; None if unknown.
      depth: float32 [H, W] metres, 0 where unknown; None if there is no depth ground truth.
      motion: float32 [2, 4, 4] true transforms from camera t to cameras t-1 and t+1 (the T of
        `losses.photometric_loss`); None where the camera motion is unknown (all real data).
      name: a stable identifier (file stem or "<sequence>/<index>"), used in logs and outputs.
      domain: the domain tag carried into the replay buffers ("source", "kitti360", ...).
    """

    frames: np.ndarray
    intrinsics: tuple[float, float, float, float]
    semantic: np.ndarray | None = None
    instance: np.ndarray | None = None
    depth: np.ndarray | None = None
    motion: np.ndarray | None = None
    name: str = ""
    domain: str = ""

    def __post_init__(self):
        f = self.frames
        if f.dtype != np.uint8 or f.ndim != 4 or f.shape[0] != 3 or f.shape[-1] != 3:
            raise ValueError(
                f"sample {self.name!r}: frames must be uint8 [3, H, W, 3], got {f.dtype} {f.shape}")
        hw = f.shape[1:3]
        for key in ("semantic", "instance", "depth"):
            value = getattr(self, key)
            if value is not None and value.shape != hw:
                raise ValueError(
                    f"sample {self.name!r}: {key} has shape {value.shape}, expected {hw}")
        if self.motion is not None and self.motion.shape != (2, 4, 4):
            raise ValueError(
                f"sample {self.name!r}: motion has shape {self.motion.shape}, expected (2, 4, 4)")
        fx, fy, _, _ = self.intrinsics
        if not (np.isfinite(self.intrinsics).all() and fx > 0 and fy > 0):
            raise ValueError(f"sample {self.name!r}: invalid intrinsics {self.intrinsics}")

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.frames.shape[1]), int(self.frames.shape[2])


def resize_image(img: np.ndarray, hw) -> np.ndarray:
    """uint8 [H, W, 3] RGB -> [h, w, 3] with Pillow's Lanczos filter (antialiased when shrinking).

    The release's rule (torchvision ``Resize(..., LANCZOS)`` on PIL images, i.e. Pillow's
    ``Image.resize``); the one RGB resize of the project: every loader, stream and `resize_sample`.
    """
    if hw is None or tuple(img.shape[:2]) == tuple(hw):
        return img
    h, w = (int(v) for v in hw)
    out = Image.fromarray(np.ascontiguousarray(img, np.uint8)).resize(
        (w, h), Image.Resampling.LANCZOS)
    return np.asarray(out, np.uint8).copy()


def _nearest_index(n_in: int, n_out: int) -> np.ndarray:
    # The source index cv2.INTER_NEAREST takes for each output index (floor(i * n_in / n_out) in
    # cv2's double arithmetic), read off cv2 itself so that the two never disagree.
    src = np.arange(n_in, dtype=np.int32)[:, None]
    return cv2.resize(src, (1, n_out), interpolation=cv2.INTER_NEAREST)[:, 0].astype(np.int64)


def resize_labels(labels: np.ndarray, hw) -> np.ndarray:
    """Nearest-neighbour resize (any dtype, [H, W, ...]): labels, instance ids, sparse depth.

    The release's rule, cv2.INTER_NEAREST: output pixel i takes source pixel floor(i * H / h)
    (the top-left one of its footprint, not the centre one), in rows and columns alike.
    """
    if hw is None or tuple(labels.shape[:2]) == tuple(hw):
        return labels
    h, w = hw
    rows = _nearest_index(labels.shape[0], int(h))
    cols = _nearest_index(labels.shape[1], int(w))
    return np.ascontiguousarray(labels[rows][:, cols])


def rescale_intrinsics(k, old_hw, new_hw) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) at ``old_hw`` -> at ``new_hw`` (fx' = fx W'/W, cx' = cx W'/W; y with H)."""
    fx, fy, cx, cy = (float(v) for v in k)
    if new_hw is None:
        return fx, fy, cx, cy
    sy, sx = new_hw[0] / old_hw[0], new_hw[1] / old_hw[1]
    return fx * sx, fy * sy, cx * sx, cy * sy


def resize_sample(sample: Sample, hw) -> Sample:
    """The sample at feed size `hw` (frames Lanczos, labels and depth nearest, K rescaled)."""
    if hw is None or sample.hw == tuple(hw):
        return sample
    nearest = lambda a: None if a is None else resize_labels(a, hw)
    return dataclasses.replace(
        sample, frames=np.stack([resize_image(f, hw) for f in sample.frames]),
        intrinsics=rescale_intrinsics(sample.intrinsics, sample.hw, hw),
        semantic=nearest(sample.semantic), instance=nearest(sample.instance),
        depth=nearest(sample.depth))
