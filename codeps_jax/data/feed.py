"""What the runs feed on: the dataset or stream a config names, its feed size, checked frames."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from codeps_jax.config import DataConfig
from codeps_jax.data.datasets import open_dataset
from codeps_jax.data.sample import Sample, resize_sample
from codeps_jax.errors import BadFrameError, UserError


def open_data(cfg: DataConfig, cache_dir: str | None, *, stream: str | None = None) -> Any:
    """The dataset or stream a DataConfig describes (`stream` overrides it with a folder/video)."""
    if stream is not None:
        kind = "video" if Path(stream).is_file() else "folder"
        return open_dataset(kind, root=stream, hw=cfg.hw, intrinsics=cfg.intrinsics,
                            domain=cfg.domain or "stream")
    return open_dataset(cfg.kind, root=cfg.root, split=cfg.split, hw=cfg.hw, domain=cfg.domain,
                        num_frames=cfg.num_frames, seed=cfg.seed, intrinsics=cfg.intrinsics,
                        sequence=cfg.sequence, supersample=cfg.supersample, cache_dir=cache_dir)


def intrinsics_array(sample: Sample) -> np.ndarray:
    """The sample's (fx, fy, cx, cy) as float32 [4], as the buffers and batches store them."""
    return np.asarray(sample.intrinsics, np.float32)


def check_size(hw: tuple[int, int], what: str) -> None:
    """A UserError naming `what` unless both sides of the feed size are multiples of 32."""
    if hw[0] % 32 or hw[1] % 32:
        raise UserError(f"{what}: image size {hw[0]}x{hw[1]} must be a multiple of 32 in both "
                        f"dimensions (set height/width in the config)")


def checked_sample(sample: Sample, index: int) -> Sample:
    """Rejects frames whose float inputs are not finite (a BadFrameError, so the frame is skipped)."""
    if not np.isfinite(np.asarray(sample.intrinsics, np.float64)).all():
        raise BadFrameError(f"frame {index} ({sample.name}): non-finite intrinsics {sample.intrinsics}")
    if sample.depth is not None and not np.isfinite(sample.depth).all():
        raise BadFrameError(f"frame {index} ({sample.name}): non-finite values in the depth map")
    return sample


class Resized:
    """A dataset view that resizes each sample to a fixed feed size."""

    def __init__(self, dataset, hw):
        self.dataset, self.hw = dataset, hw

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, i):
        return resize_sample(self.dataset[i], self.hw)


def first_hw(dataset) -> tuple[int, int]:
    """The feed size of a dataset without one: its first readable frame's, cut to multiples of 32."""
    for i in range(min(len(dataset), 10)):
        try:
            h, w = dataset[i].hw
            return (h // 32 * 32, w // 32 * 32)
        except BadFrameError:
            continue
    raise UserError("no readable frame among the first 10 of the stream")
