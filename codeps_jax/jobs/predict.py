"""Inference on files: an image (with an optional next frame), a folder of images, or a video.

Per input frame it writes `<stem>.npz` (depth, semantic_logits, semantic, center, offset, panoptic
and, when the next frame is known, pose_next) plus a depth colour map and a panoptic overlay.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterator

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
    params, stats = variables["params"], variables["batch_stats"]
    run = jax.jit(lambda p, s, x: prediction.predict(net, p, s, x))
    pose = jax.jit(lambda p, s, a, b: prediction.predict_pose(net, p, s, a, b))

    def prepare(rgb):
        if size is not None:
            rgb = resize_image(rgb, size)
        return rgb, pad_to_multiple(rgb)

    items = list(_frames(image, folder, video)) if video is None else None
    stream = items if items is not None else _frames(image, folder, video)
    if image is not None and isinstance(items[0][1], BadFrameError):
        raise UserError(str(items[0][1]))
    if next_image is not None:
        nxt = read_rgb_or_user_error(Path(next_image))
        items.append((Path(next_image).stem, nxt))

    written = 0
    previous = None  # (stem, original rgb, padded) of the frame waiting for its successor
    def finish(prev, following):
        stem, rgb, padded = prev
        h, w = rgb.shape[:2]
        out_ = jax.device_get(run(params, stats, padded[None]))
        result = {
            "depth": out_["depth"][0, :h, :w].astype(np.float32),
            "semantic_logits": out_["semantic_logits"][0, :h, :w].astype(np.float32),
            "semantic": out_["semantic"][0, :h, :w].astype(np.uint8),
            "center": out_["center"][0, :h, :w].astype(np.float32),
            "offset": out_["offset"][0, :h, :w].astype(np.float32),
            "panoptic": out_["panoptic"][0, :h, :w].astype(np.int32),
        }
        if following is not None:
            if following[2].shape != padded.shape:
                log.warning("%s: next frame has another size; no pose_next", stem)
            else:
                result["pose_next"] = np.asarray(
                    jax.device_get(pose(params, stats, padded[None], following[2][None]))[0],
                    np.float32)
        if intrinsics is not None:
            result["intrinsics"] = np.asarray(intrinsics, np.float32)
        np.savez_compressed(out / f"{stem}.npz", **result)
        pictures.save_png(out / f"{stem}_depth.png", pictures.colorize_depth(result["depth"]))
        pictures.save_png(out / f"{stem}_panoptic.png", pictures.panoptic_overlay(rgb, result["panoptic"]))

    last_index = (len(items) - 1) if items is not None else None
    for index, (stem, rgb) in enumerate(stream):
        if isinstance(rgb, BadFrameError):
            log.warning("skipping %s", rgb)
            if previous is not None:
                finish(previous, None)
                written += 1
            previous = None
            continue
        rgb, padded = prepare(rgb)
        current = (stem, rgb, padded)
        if previous is not None:
            finish(previous, current)
            written += 1
        is_next_only = next_image is not None and index == last_index
        previous = None if is_next_only else current
    if previous is not None:
        finish(previous, None)
        written += 1
    return written


def read_rgb_or_user_error(path: Path) -> np.ndarray:
    try:
        return read_rgb(path)
    except BadFrameError as e:
        raise UserError(str(e)) from None
