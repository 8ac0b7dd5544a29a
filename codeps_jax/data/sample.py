"""The one sample type every loader and stream yields: a frame triplet with optional labels."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Sample:
    """Frames t-1, t, t+1 of one camera with the labels of frame t, at the feed size.

    Attributes:
      frames: uint8 [3, H, W, 3] RGB, in temporal order (t-1, t, t+1).
      intrinsics: (fx, fy, cx, cy) in pixels of the feed size.
      semantic: uint8 [H, W], our 14 classes, 255 void; None for an unlabeled frame.
      instance: int32 [H, W], class*1000 + k for thing pixels, 0 elsewhere; None if unknown.
      depth: float32 [H, W] metres, 0 where unknown; None if there is no depth ground truth.
      name: a stable identifier (file stem or "<sequence>/<index>"), used in logs and outputs.
      domain: the domain tag carried into the replay buffers ("source", "kitti360", ...).
    """

    frames: np.ndarray
    intrinsics: tuple[float, float, float, float]
    semantic: np.ndarray | None = None
    instance: np.ndarray | None = None
    depth: np.ndarray | None = None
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
        fx, fy, _, _ = self.intrinsics
        if not (np.isfinite(self.intrinsics).all() and fx > 0 and fy > 0):
            raise ValueError(f"sample {self.name!r}: invalid intrinsics {self.intrinsics}")

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.frames.shape[1]), int(self.frames.shape[2])
