"""Writes a rendered synthetic sequence in the Cityscapes, KITTI-360 and SemKITTI-DVPS layouts.

The loaders are tested on these files, so each writer follows the real dataset's file names,
encodings and calibration formats. Images are written with cv2, which expects BGR.
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np

from codeps_jax.classes import LABEL_DIVISOR, THING_IDS
from codeps_jax.data.labels import to_cityscapes_ids, to_semkitti_ids

__all__ = [
    "CITYSCAPES_BASELINE", "KITTI360_R_RECT", "KITTI360_CAM_TO_VELO", "write_cityscapes",
    "write_kitti360", "write_semkitti_dvps",
]

CITYSCAPES_BASELINE = 0.209313      # metres, the value in Cityscapes' camera files
# A small rectifying rotation and a realistic camera->velodyne transform (velodyne: x forward,
# y left, z up; camera: x right, y down, z forward), so that the loader's calibration chain is
# exercised with non-trivial matrices.
_a = np.deg2rad(0.4)
KITTI360_R_RECT = np.array([[np.cos(_a), 0.0, np.sin(_a)], [0.0, 1.0, 0.0],
                            [-np.sin(_a), 0.0, np.cos(_a)]])
KITTI360_CAM_TO_VELO = np.array([[0.0, 0.0, 1.0, 0.81], [-1.0, 0.0, 0.0, 0.32],
                                 [0.0, -1.0, 0.0, -0.10]])


def _imwrite(path: str, image: np.ndarray) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    if image.ndim == 3:
        image = image[..., ::-1]                       # RGB -> BGR for cv2
    if not cv2.imwrite(path, np.ascontiguousarray(image)):
        raise OSError(f"cv2 could not write {path}")


def _thing_mask(semantic: np.ndarray) -> np.ndarray:
    return np.isin(semantic, THING_IDS)


def _label_frames(n: int, label_frames, default) -> list[int]:
    frames = default if label_frames is None else list(label_frames)
    return sorted(int(t) for t in frames if 0 <= int(t) < n)


def write_cityscapes(seq: dict, root: str, *, split: str = "train", city: str = "synthcity",
                     sequence: int = 0, first_frame: int = 0, baseline: float = CITYSCAPES_BASELINE,
                     label_frames=None) -> list[str]:
    """Writes ``leftImg8bit_sequence``, ``gtFine``, ``camera`` and ``disparity_sequence``.

    Frame t is named ``{city}_{sequence:06d}_{first_frame + t:06d}``. Label ids are the
    Cityscapes ids of our classes (two-wheeler -> bicycle 33, void -> 0); instanceIds hold
    ``label_id * 1000 + k`` on things and the label id elsewhere. Disparity is
    ``p = round(256 * baseline * fx / depth) + 1`` (uint16), 0 where the depth is unknown (sky).

    Args:
      seq: the dict of `render_sequence`.
      root: dataset root (created).
      label_frames: frames that get gtFine labels and a camera file; default all but the first
        and the last (which have no neighbours).
    Returns:
      the written frame stems (``city_seq_frame``) of the labelled frames.
    """
    n = len(seq["rgb"])
    fx, fy, cx, cy = (float(v) for v in seq["intrinsics"])
    stems = []
    for t in range(n):
        stem = f"{city}_{int(sequence):06d}_{int(first_frame) + t:06d}"
        _imwrite(os.path.join(root, "leftImg8bit_sequence", split, city,
                              f"{stem}_leftImg8bit.png"), seq["rgb"][t])
        depth = seq["depth"][t].astype(np.float64)
        with np.errstate(divide="ignore"):
            disp = np.where(depth > 0, baseline * fx / np.maximum(depth, 1e-9), 0.0)
        png = np.where(depth > 0, np.clip(np.round(disp * 256.0), 1, 65534) + 1, 0)
        _imwrite(os.path.join(root, "disparity_sequence", split, city, f"{stem}_disparity.png"),
                 png.astype(np.uint16))
    for t in _label_frames(n, label_frames, range(1, n - 1)):
        stem = f"{city}_{int(sequence):06d}_{int(first_frame) + t:06d}"
        sem = seq["semantic"][t]
        label_ids = to_cityscapes_ids(sem)
        inst = seq["instance"][t].astype(np.int64)
        things = _thing_mask(sem) & (inst > 0)
        inst_png = np.where(things, label_ids.astype(np.int64) * LABEL_DIVISOR + inst % LABEL_DIVISOR,
                            label_ids)
        gt = os.path.join(root, "gtFine", split, city)
        _imwrite(os.path.join(gt, f"{stem}_gtFine_labelIds.png"), label_ids)
        _imwrite(os.path.join(gt, f"{stem}_gtFine_instanceIds.png"), inst_png.astype(np.uint16))
        _imwrite(os.path.join(root, "leftImg8bit", split, city, f"{stem}_leftImg8bit.png"),
                 seq["rgb"][t])
        camera = {"extrinsic": {"baseline": baseline, "pitch": 0.0, "roll": 0.0, "yaw": 0.0,
                                "x": 1.7, "y": 0.0, "z": 1.2},
                  "intrinsic": {"fx": fx, "fy": fy, "u0": cx, "v0": cy}}
        path = os.path.join(root, "camera", split, city, f"{stem}_camera.json")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "w") as f:
            json.dump(camera, f, indent=2)
        stems.append(stem)
    return stems


def write_kitti360(seq: dict, root: str, *, drive: str = "2013_05_28_drive_0000_sync",
                   first_frame: int = 0, label_frames=None, lidar_stride: int = 3,
                   r_rect: np.ndarray = KITTI360_R_RECT,
                   cam_to_velo: np.ndarray = KITTI360_CAM_TO_VELO) -> list[int]:
    """Writes images, 2D semantics (a subset of frames), calibration and velodyne scans.

    Layout: ``data_2d_raw/{drive}/image_00/data_rect/{frame:010d}.png``,
    ``data_2d_semantics/train/{drive}/image_00/{semantic,instance}/{frame:010d}.png`` (Cityscapes
    label ids; instance ``label_id * 1000 + k`` on things, the label id elsewhere) and
    ``data_2d_semantics/train/2013_05_28_drive_train_frames.txt`` listing the labelled frames,
    ``calibration/perspective.txt`` (``P_rect_00``, ``R_rect_00``, ``S_rect_00``),
    ``calibration/calib_cam_to_velo.txt`` (3x4, unrectified camera 0 -> velodyne) and
    ``data_3d_raw/{drive}/velodyne_points/data/{frame:010d}.bin`` (float32 x, y, z, reflectance):
    every ``lidar_stride``-th pixel (both axes) with known depth, backprojected from the rendered
    (rectified) camera, un-rectified with ``R_rect^T`` and moved into the velodyne frame.

    Returns:
      the frame numbers that got labels (default: every frame).
    """
    n, h, w = seq["rgb"].shape[:3]
    fx, fy, cx, cy = (float(v) for v in seq["intrinsics"])
    labelled = _label_frames(n, label_frames, range(n))
    rect_rot = np.asarray(r_rect, np.float64)
    c2v = np.vstack([np.asarray(cam_to_velo, np.float64), [0, 0, 0, 1]])
    vv, uu = np.mgrid[0:h:lidar_stride, 0:w:lidar_stride]
    lines = []
    for t in range(n):
        frame = int(first_frame) + t
        name = f"{frame:010d}.png"
        _imwrite(os.path.join(root, "data_2d_raw", drive, "image_00", "data_rect", name),
                 seq["rgb"][t])
        depth = seq["depth"][t][vv, uu].astype(np.float64)
        ok = depth > 0
        z = depth[ok]
        rect = np.stack([(uu[ok] - cx) / fx * z, (vv[ok] - cy) / fy * z, z], -1)
        cam = rect @ rect_rot                          # R_rect^T x, row form
        velo = cam @ c2v[:3, :3].T + c2v[:3, 3]
        refl = np.full((len(velo), 1), 0.5)
        path = os.path.join(root, "data_3d_raw", drive, "velodyne_points", "data",
                            f"{frame:010d}.bin")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        np.concatenate([velo, refl], 1).astype(np.float32).tofile(path)
        if t in labelled:
            sem = seq["semantic"][t]
            label_ids = to_cityscapes_ids(sem)
            inst = seq["instance"][t].astype(np.int64)
            things = _thing_mask(sem) & (inst > 0)
            inst_png = np.where(things, label_ids.astype(np.int64) * LABEL_DIVISOR +
                                inst % LABEL_DIVISOR, label_ids)
            base = os.path.join(root, "data_2d_semantics", "train", drive, "image_00")
            _imwrite(os.path.join(base, "semantic", name), label_ids)
            _imwrite(os.path.join(base, "instance", name), inst_png.astype(np.uint16))
            lines.append(f"data_2d_raw/{drive}/image_00/data_rect/{name} "
                         f"data_2d_semantics/train/{drive}/image_00/semantic/{name}")
    listing = os.path.join(root, "data_2d_semantics", "train", "2013_05_28_drive_train_frames.txt")
    os.makedirs(os.path.dirname(listing), exist_ok=True)
    with open(listing, "a") as f:
        f.writelines(line + "\n" for line in lines)
    calib = os.path.join(root, "calibration")
    os.makedirs(calib, exist_ok=True)
    p_rect = np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0]], np.float64)
    fmt = lambda a: " ".join(f"{v:.12e}" for v in np.asarray(a).ravel())   # noqa: E731
    with open(os.path.join(calib, "perspective.txt"), "w") as f:
        f.write(f"S_rect_00: {fmt([w, h])}\n")
        f.write(f"R_rect_00: {fmt(rect_rot)}\n")
        f.write(f"P_rect_00: {fmt(p_rect)}\n")
    with open(os.path.join(calib, "calib_cam_to_velo.txt"), "w") as f:
        f.write(fmt(c2v[:3]) + "\n")
    return [int(first_frame) + t for t in labelled]


def write_semkitti_dvps(seq: dict, root: str, *, split: str = "train", sequence: int = 0,
                        layout: str = "vip", label_frames=None) -> list[int]:
    """Writes a sequence in SemKITTI-DVPS form.

    ``layout="vip"`` (as published with ViP-DeepLab): ``video_sequence/{split}/
    {seq:06d}_{frame:06d}_leftImg8bit.png``, ``..._depth_{fx}.png`` (uint16, depth * 256, 0 =
    unknown; the focal length in pixels in the name), ``..._gtFine_class.png`` (SemanticKITTI's
    19 classes as 0..18, 255 unlabeled; our sky becomes 255) and ``..._gtFine_instance.png``.
    The instance PNG holds the per-class instance index k (uint16, 0 = none); the panoptic id is
    ``class * 1000 + k`` -- our choice, the loader also accepts PNGs that already hold
    ``class * 1000 + k``. The ViP layout stores only fx: the loader assumes the principal point at
    the image centre ((W-1)/2, (H-1)/2).

    ``layout="release"`` (the CoDEPS release's re-layout): ``data_2d_raw/{seq:02d}/image_2/
    {frame:06d}.png`` + ``data_2d_raw/{seq:02d}/calib.txt`` (``P2:``), ``data_2d_semantics/
    {seq:02d}/{frame:06d}_class.png`` / ``_instance.png``, ``data_2d_depth/{seq:02d}/
    {frame:06d}_{fx}.png``.

    Returns:
      the frame numbers that got labels (default: every frame).
    """
    if layout not in ("vip", "release"):
        raise ValueError(f"layout must be 'vip' or 'release', got {layout!r}")
    n = len(seq["rgb"])
    fx, fy, cx, cy = (float(v) for v in seq["intrinsics"])
    focal = repr(float(np.float32(fx)))
    labelled = _label_frames(n, label_frames, range(n))
    for t in range(n):
        if layout == "vip":
            base = os.path.join(root, "video_sequence", split, f"{int(sequence):06d}_{t:06d}")
            img, dep = base + "_leftImg8bit.png", f"{base}_depth_{focal}.png"
            cls_p, ins_p = base + "_gtFine_class.png", base + "_gtFine_instance.png"
        else:
            s2 = f"{int(sequence):02d}"
            img = os.path.join(root, "data_2d_raw", s2, "image_2", f"{t:06d}.png")
            dep = os.path.join(root, "data_2d_depth", s2, f"{t:06d}_{focal}.png")
            cls_p = os.path.join(root, "data_2d_semantics", s2, f"{t:06d}_class.png")
            ins_p = os.path.join(root, "data_2d_semantics", s2, f"{t:06d}_instance.png")
        _imwrite(img, seq["rgb"][t])
        depth = seq["depth"][t].astype(np.float64)
        _imwrite(dep, np.clip(np.round(depth * 256.0), 0, 65535).astype(np.uint16))
        if t in labelled:
            sem = seq["semantic"][t]
            inst = seq["instance"][t].astype(np.int64)
            k = np.where(_thing_mask(sem) & (inst > 0), inst % LABEL_DIVISOR, 0)
            _imwrite(cls_p, to_semkitti_ids(sem))
            _imwrite(ins_p, k.astype(np.uint16))
    if layout == "release":
        p2 = np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0]], np.float64)
        path = os.path.join(root, "data_2d_raw", f"{int(sequence):02d}", "calib.txt")
        with open(path, "w") as f:
            f.write("P2: " + " ".join(f"{v:.12e}" for v in p2.ravel()) + "\n")
    return labelled
