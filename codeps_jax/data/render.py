"""`codeps-jax render`: a synthetic sequence written to disk in a real dataset's layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from codeps_jax.data import synthetic, writers
from codeps_jax.errors import UserError

LAYOUTS = ("cityscapes", "kitti360", "semkitti_dvps")


def render_to_layout(domain: str, num_frames: int, hw: tuple[int, int], seed: int, layout: str,
                     out: Path, *, split: str = "train", supersample: int = 1) -> dict:
    """Renders `num_frames` frames of `domain` (with a progress bar) and writes them as `layout`."""
    synthetic.domain_style(domain)  # a UserError naming the domain and the accepted forms
    if layout not in LAYOUTS:
        raise UserError(f"unknown layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    seq = synthetic.SyntheticSequence(domain, num_frames, hw, seed=seed, split=split,
                                      supersample=supersample)
    frames = [seq.frame(t) for t in tqdm(range(num_frames), desc=f"render {domain}",
                                         dynamic_ncols=True)]
    arrays = {k: np.stack([f[k] for f in frames])
              for k in ("rgb", "depth", "semantic", "instance")}
    arrays.update(intrinsics=seq.intrinsics, poses=seq.poses)
    write = {"cityscapes": lambda: writers.write_cityscapes(arrays, str(out), split=split),
             "kitti360": lambda: writers.write_kitti360(arrays, str(out)),
             "semkitti_dvps": lambda: writers.write_semkitti_dvps(arrays, str(out), split=split)}
    write[layout]()
    return arrays
