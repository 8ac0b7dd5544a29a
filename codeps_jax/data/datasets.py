"""One entry point that builds any dataset or stream by kind (what the CLI and configs call)."""

from __future__ import annotations

import os

from codeps_jax.data.loaders import CityscapesDataset, Kitti360Stream, SemKittiDvpsDataset
from codeps_jax.data.streams import FolderStream, VideoStream
from codeps_jax.data.synthetic import SyntheticSequence, domain_style
from codeps_jax.errors import UserError

__all__ = ["KINDS", "open_dataset"]

KINDS: tuple[str, ...] = ("synthetic", "cityscapes", "kitti360", "semkitti_dvps", "folder", "video")


def _need_root(kind: str, root) -> str:
    if root is None:
        raise UserError(f"dataset kind {kind!r} needs a root path")
    return str(root)


def open_dataset(kind: str, *, root=None, split: str = "train", hw=None, domain=None,
                 num_frames=None, seed: int = 0, intrinsics=None, sequence=None,
                 supersample: int = 1, cache_dir=None):
    """Builds a dataset or stream; every result has __len__, __getitem__ -> Sample and name.

    Labelled kinds (synthetic, cityscapes, kitti360, semkitti_dvps) also have
    ``class_pixel_counts() -> int64 [len, 14]``, cached in ``cache_dir`` when given.

    Args:
      kind: one of KINDS.
      root: dataset root, image folder or video file (all kinds but synthetic).
      split: train/val (synthetic: a different world per split; cityscapes and semkitti_dvps).
      hw: feed size (H, W); None for the native size.
      domain: synthetic domain ("source", "target", "dusk", "midway" or an expression such as
        "source~target:0.25"; see `synthetic.domain_style`; default "source").
      num_frames: synthetic sequence length (default 100).
      seed: synthetic world seed.
      supersample: synthetic anti-aliasing, odd s >= 1 (s x s rays averaged per pixel; 1: none).
      intrinsics: (fx, fy, cx, cy) in pixels of the original images (folder, video; optional
        override for semkitti_dvps).
      sequence: KITTI-360 drive name (optional if the root holds exactly one drive) or the
        SemKITTI-DVPS sequence number.
      cache_dir: where rendered frames and class statistics are cached.
    Raises:
      UserError: unknown kind, or the dataset cannot be opened (the message says why).
    """
    if kind == "synthetic":
        domain = "source" if domain is None else domain
        domain_style(domain)  # a UserError naming the domain and the accepted forms
        return SyntheticSequence(domain, 100 if num_frames is None else int(num_frames), hw,
                                 seed, split, supersample=supersample, cache_dir=cache_dir)
    if supersample != 1:
        raise UserError(f"supersample={supersample!r} applies to synthetic data only, not to "
                        f"kind {kind!r}")
    if kind == "cityscapes":
        return CityscapesDataset(_need_root(kind, root), split, hw, cache_dir=cache_dir)
    if kind == "kitti360":
        root = _need_root(kind, root)
        drive = sequence
        if drive is None:
            raw = os.path.join(root, "data_2d_raw")
            drives = sorted(os.listdir(raw)) if os.path.isdir(raw) else []
            if len(drives) != 1:
                raise UserError(f"{raw}: pass sequence=<drive>; drives found: {drives or 'none'}")
            drive = drives[0]
        return Kitti360Stream(root, str(drive), hw, cache_dir=cache_dir)
    if kind == "semkitti_dvps":
        return SemKittiDvpsDataset(_need_root(kind, root), split, hw, sequence=sequence,
                                   intrinsics=intrinsics, cache_dir=cache_dir)
    if kind in ("folder", "video"):
        if intrinsics is None:
            raise UserError(f"dataset kind {kind!r} needs intrinsics (fx, fy, cx, cy) in pixels "
                            "of the original images")
        cls = FolderStream if kind == "folder" else VideoStream
        return cls(_need_root(kind, root), intrinsics, hw)
    raise UserError(f"unknown dataset kind {kind!r}; expected one of {', '.join(KINDS)}")
