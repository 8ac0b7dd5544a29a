"""Inference on files: an image (with an optional next frame), a folder of images, or a video.

Per input frame it writes `<stem>.npz` (depth, semantic_logits, semantic, center, offset, panoptic
and, when the next frame is known, pose_next) plus a depth colour map and a panoptic overlay.
"""

from __future__ import annotations

import logging
from pathlib import Path
from collections.abc import Iterable, Iterator
from typing import Any, NamedTuple

import cv2
import jax
import numpy as np

from codeps_jax.data.sample import resize_image
from codeps_jax.errors import BadFrameError, UserError
from codeps_jax.files.checkpoint import load_model
from codeps_jax.method import prediction
from codeps_jax.report import pictures

log = logging.getLogger("codeps_jax")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")


def read_rgb(path: Path) -> np.ndarray:
    """uint8 [H, W, 3] RGB, or BadFrameError naming the file."""
    if not path.is_file():
        raise BadFrameError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise BadFrameError(f"{path}: empty file")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise BadFrameError(f"{path}: not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def pad_to_multiple(image: np.ndarray, multiple: int = 32) -> np.ndarray:
    """Edge-pads [H, W, 3] at the bottom/right to multiples of `multiple` (outputs are cropped back)."""
    h, w = image.shape[:2]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph == 0 and pw == 0:
        return image
    return np.pad(image, ((0, ph), (0, pw), (0, 0)), mode="edge")


def _frames(image, folder, video) -> Iterator[tuple[str, np.ndarray | BadFrameError]]:
    if image is not None:
        yield Path(image).stem, _try(read_rgb, Path(image))
    elif folder is not None:
        root = Path(folder)
        if not root.is_dir():
            raise UserError(f"folder {folder!r} does not exist")
        files = sorted(p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise UserError(f"folder {folder!r} holds no images ({', '.join(IMAGE_SUFFIXES)})")
        for p in files:
            yield p.stem, _try(read_rgb, p)
    else:
        if not Path(video).is_file():
            raise UserError(f"video {video!r} does not exist")
        cap = cv2.VideoCapture(str(video))
        if not cap.isOpened():
            raise UserError(f"video {video!r} cannot be opened")
        i = 0
        try:
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                yield f"{Path(video).stem}_{i:06d}", cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
                i += 1
        finally:
            cap.release()
        if i == 0:
            raise UserError(f"video {video!r} has no decodable frame")


def _try(fn, arg):
    try:
        return fn(arg)
    except BadFrameError as e:
        return e


def predict_files(checkpoint: Path, out: Path, *, image=None, folder=None, video=None,
                  next_image=None, size=None, intrinsics=None) -> int:
    """Runs the model on the inputs and writes the outputs; returns the number of frames written."""
    net, variables = load_model(checkpoint)
    predictor = _Predictor(net, variables)
    stream, next_only = _inputs(image, folder, video, next_image)
    written = 0
    for frame, following in _with_successors(stream, size, next_only):
        _save_outputs(out, frame, predictor(frame, following), intrinsics)
        written += 1
    return written


def _inputs(image, folder, video, next_image) -> tuple[Iterable[tuple[str, Any]], int | None]:
    """The frames to predict, as (stem, uint8 [H, W, 3] RGB or the BadFrameError that stands for
    an unreadable one), and the index of the `next_image` frame appended to them (None without
    one). An image or a folder is read up front (an unreadable single image or next image is a
    UserError), a video frame by frame as the frames are taken."""
    items = list(_frames(image, folder, video)) if video is None else None
    stream = items if items is not None else _frames(image, folder, video)
    if image is not None and isinstance(items[0][1], BadFrameError):
        raise UserError(str(items[0][1]))
    if next_image is None:
        return stream, None
    nxt = read_rgb_or_user_error(Path(next_image))
    items.append((Path(next_image).stem, nxt))
    return stream, len(items) - 1


class _Frame(NamedTuple):
    """An input frame as the model sees it."""

    stem: str  # the output files' name
    rgb: np.ndarray  # uint8 [H, W, 3], at the requested size when one is given
    padded: np.ndarray  # uint8 [H', W', 3]: `rgb` edge-padded to multiples of 32


def _prepare(stem: str, rgb: np.ndarray, size) -> _Frame:
    """The frame `rgb` (uint8 [H, W, 3]) resized to `size` (H, W) when given, and padded."""
    if size is not None:
        rgb = resize_image(rgb, size)
    return _Frame(stem, rgb, pad_to_multiple(rgb))


def _with_successors(stream, size, next_only: int | None) -> Iterator[tuple[_Frame, _Frame | None]]:
    """Each readable frame of `stream` (`_inputs`) with the frame that follows it, or None. An
    unreadable frame is logged and skipped, and the frame before it has no successor; the frame
    at index `next_only` is only a successor, never predicted itself."""
    previous = None  # the frame waiting for its successor
    for index, (stem, rgb) in enumerate(stream):
        if isinstance(rgb, BadFrameError):
            log.warning("skipping %s", rgb)
            if previous is not None:
                yield previous, None
            previous = None
            continue
        current = _prepare(stem, rgb, size)
        if previous is not None:
            yield previous, current
        previous = None if index == next_only else current
    if previous is not None:
        yield previous, None


class _Predictor:
    """The model's outputs for a frame, cropped back to its size: jitted prediction and, with the
    next frame of the same size, the relative pose."""

    def __init__(self, net, variables: dict):
        self.params, self.stats = variables["params"], variables["batch_stats"]
        self._run = jax.jit(lambda p, s, x: prediction.predict(net, p, s, x))
        self._pose = jax.jit(lambda p, s, a, b: prediction.predict_pose(net, p, s, a, b))

    def __call__(self, frame: _Frame, following: _Frame | None) -> dict[str, np.ndarray]:
        """{depth, semantic_logits, semantic, center, offset, panoptic: [H, W, ...] of the frame,
        pose_next when `following` is given and has the frame's padded size}."""
        stem, rgb, padded = frame
        h, w = rgb.shape[:2]
        out_ = jax.device_get(self._run(self.params, self.stats, padded[None]))
        result = {
            "depth": out_["depth"][0, :h, :w].astype(np.float32),
            "semantic_logits": out_["semantic_logits"][0, :h, :w].astype(np.float32),
            "semantic": out_["semantic"][0, :h, :w].astype(np.uint8),
            "center": out_["center"][0, :h, :w].astype(np.float32),
            "offset": out_["offset"][0, :h, :w].astype(np.float32),
            "panoptic": out_["panoptic"][0, :h, :w].astype(np.int32),
        }
        if following is not None:
            if following.padded.shape != padded.shape:
                log.warning("%s: next frame has another size; no pose_next", stem)
            else:
                result["pose_next"] = np.asarray(jax.device_get(
                    self._pose(self.params, self.stats, padded[None], following.padded[None]))[0],
                    np.float32)
        return result


def _save_outputs(out: Path, frame: _Frame, result: dict[str, np.ndarray], intrinsics) -> None:
    """Writes `<stem>.npz` (`result`, plus the given intrinsics), the depth colour map and the
    panoptic overlay of a frame."""
    stem, rgb, _ = frame
    if intrinsics is not None:
        result["intrinsics"] = np.asarray(intrinsics, np.float32)
    np.savez_compressed(out / f"{stem}.npz", **result)
    pictures.save_png(out / f"{stem}_depth.png", pictures.colorize_depth(result["depth"]))
    pictures.save_png(out / f"{stem}_panoptic.png",
                      pictures.panoptic_overlay(rgb, result["panoptic"]))


def read_rgb_or_user_error(path: Path) -> np.ndarray:
    try:
        return read_rgb(path)
    except BadFrameError as e:
        raise UserError(str(e)) from None
