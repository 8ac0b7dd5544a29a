"""Unlabeled camera streams: a folder of image files or a video file, as random-access triplets.

Item i is frame t = i + 1 with its neighbours t-1 and t+1 (``len == num_frames - 2``). A frame
that cannot be read (missing, zero bytes, truncated, corrupt) raises `BadFrameError` naming the
file for every item that needs it; every other item still loads, so the online loop can report
the bad frame and go on.
"""

from __future__ import annotations

import os
from collections import OrderedDict

import cv2
import numpy as np

from codeps_jax.data.loaders import check_hw, read_image
from codeps_jax.data.sample import rescale_intrinsics, resize_image
from codeps_jax.data.sample import Sample
from codeps_jax.errors import BadFrameError, UserError

__all__ = ["FolderStream", "VideoStream", "IMAGE_EXTENSIONS"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp")


def _check_intrinsics(intrinsics, where: str) -> tuple[float, float, float, float]:
    try:
        fx, fy, cx, cy = (float(v) for v in intrinsics)
    except (TypeError, ValueError):
        raise UserError(f"{where}: intrinsics must be (fx, fy, cx, cy) in pixels, "
                        f"got {intrinsics!r}") from None
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise UserError(f"{where}: invalid intrinsics fx={fx}, fy={fy}, cx={cx}, cy={cy} "
                        "(finite, fx, fy > 0)")
    return fx, fy, cx, cy


class _TripletStream:
    """Shared item logic: a frame source `_frame(t) -> uint8 RGB` at the original size."""

    name: str
    domain: str
    hw: tuple[int, int] | None
    intrinsics: tuple[float, float, float, float]
    num_frames: int

    def __len__(self) -> int:
        return max(self.num_frames - 2, 0)

    def _frame(self, t: int) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _frame_name(self, t: int) -> str:  # pragma: no cover - abstract
        raise NotImplementedError

    def __getitem__(self, i: int) -> Sample:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"item {i} out of range for {self.name} ({n} items)")
        t = i % n + 1
        imgs = [self._frame(s) for s in (t - 1, t, t + 1)]
        sizes = [im.shape[:2] for im in imgs]
        # The stream's size is that of the first triplet (the majority of its frames); the frame
        # that differs from it is the one to blame.
        if self._original_hw is None:
            self._original_hw = max(set(sizes), key=sizes.count)
        for s, size in zip((t - 1, t, t + 1), sizes):
            if size != self._original_hw:
                raise BadFrameError(f"{self._frame_name(s)}: image size {size} differs from the "
                                    f"stream's {self._original_hw} (the intrinsics' size)")
        size = self._original_hw
        frames = np.stack([resize_image(im, self.hw) for im in imgs])
        return Sample(frames=frames,
                      intrinsics=rescale_intrinsics(self.intrinsics, size, self.hw or size),
                      name=self._frame_name(t), domain=self.domain)

    _original_hw: tuple[int, int] | None = None


class FolderStream(_TripletStream):
    """A folder of image files (sorted by name) as a stream of triplets.

    Args:
      path: the folder.
      intrinsics: (fx, fy, cx, cy) in pixels of the original images (all images the same size).
      hw: feed size (H, W) or None for the original size.
    """

    def __init__(self, path: str, intrinsics, hw=None, *, domain: str = "folder",
                 cache_frames: int = 4):
        if not os.path.isdir(path):
            raise UserError(f"{path}: image folder does not exist")
        self.path = path
        self.files = sorted(os.path.join(path, f) for f in os.listdir(path)
                            if f.lower().endswith(IMAGE_EXTENSIONS))
        if len(self.files) < 3:
            raise UserError(f"{path}: a stream needs at least 3 images "
                            f"({'/'.join(IMAGE_EXTENSIONS)}), found {len(self.files)}")
        self.num_frames = len(self.files)
        self.intrinsics = _check_intrinsics(intrinsics, path)
        self.hw = check_hw(hw)
        self.name = f"folder-{os.path.basename(os.path.normpath(path))}"
        self.domain = domain
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_frames = max(3, int(cache_frames))

    def _frame_name(self, t: int) -> str:
        return self.files[t]

    def _frame(self, t: int) -> np.ndarray:
        if t in self._cache:
            self._cache.move_to_end(t)
            return self._cache[t]
        img = read_image(self.files[t])          # BadFrameError names the file
        self._cache[t] = img
        if len(self._cache) > self._cache_frames:
            self._cache.popitem(last=False)
        return img


class VideoStream(_TripletStream):
    """A video file decoded sequentially with cv2.VideoCapture, as a stream of triplets.

    Frames are decoded in order and the last few are cached, so ``__getitem__`` in increasing
    order decodes every frame once; going backwards re-opens the file and decodes forward.
    The frame count is found by decoding the file once at construction (container frame counts
    are unreliable); a frame that fails to decode raises BadFrameError for the items that need it.

    Args:
      path: the video file.
      intrinsics: (fx, fy, cx, cy) in pixels of the original video frames.
      hw: feed size (H, W) or None for the original size.
    """

    def __init__(self, path: str, intrinsics, hw=None, *, domain: str = "video",
                 cache_frames: int = 8):
        if not os.path.isfile(path):
            raise UserError(f"{path}: video file does not exist")
        if os.path.getsize(path) == 0:
            raise UserError(f"{path}: video file is empty (0 bytes)")
        self.path = path
        self.intrinsics = _check_intrinsics(intrinsics, path)
        self.hw = check_hw(hw)
        self.name = f"video-{os.path.splitext(os.path.basename(path))[0]}"
        self.domain = domain
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_frames = max(3, int(cache_frames))
        self._cap = None
        self._pos = 0
        cap = self._open()
        count = 0
        while cap.grab():
            count += 1
        cap.release()
        if count < 3:
            raise UserError(f"{path}: a stream needs at least 3 decodable frames, found {count}")
        self.num_frames = count

    def _open(self):
        cap = cv2.VideoCapture(self.path)
        if not cap.isOpened():
            raise UserError(f"{self.path}: cv2.VideoCapture cannot open the file "
                            "(corrupt or unsupported codec)")
        return cap

    def _frame_name(self, t: int) -> str:
        return f"{self.path}#{t:06d}"

    def _frame(self, t: int) -> np.ndarray:
        if t in self._cache:
            self._cache.move_to_end(t)
            return self._cache[t]
        if self._cap is None or t < self._pos:
            if self._cap is not None:
                self._cap.release()
            try:
                self._cap = self._open()
            except UserError as err:
                raise BadFrameError(str(err)) from None
            self._pos = 0
        while self._pos <= t:
            if self._pos < t - self._cache_frames:
                ok, img = self._cap.grab(), None
            else:
                ok, img = self._cap.read()
            if not ok:
                pos = self._pos
                self._cap.release()
                self._cap = None
                raise BadFrameError(f"{self._frame_name(pos)}: frame cannot be decoded")
            if img is not None:
                self._cache[self._pos] = np.ascontiguousarray(img[..., ::-1])
                if len(self._cache) > self._cache_frames:
                    self._cache.popitem(last=False)
            self._pos += 1
        return self._cache[t]
