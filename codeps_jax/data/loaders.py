"""Random-access loaders for Cityscapes, KITTI-360 and SemKITTI-DVPS that yield frame triplets.

Every dataset here has ``__len__``, ``__getitem__(i) -> Sample`` (item i is a frame t that has
both neighbours), ``name`` and ``class_pixel_counts()``. A problem with one frame raises
`BadFrameError` naming the file; a problem with the whole dataset (missing root, no frames,
malformed calibration) raises `UserError` at construction.

Resizing to ``hw`` (the release's rules): images with Pillow's Lanczos filter, labels, instance
ids and depth with cv2.INTER_NEAREST (unknown depth stays 0), intrinsics fx' = fx * W'/W,
cx' = cx * W'/W (the `geometry.Intrinsics.rescale` rule); the whole frame is resized, never
cropped. KITTI-360 LiDAR is projected at the native image size and then resized like a label map.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import re

import cv2
import numpy as np

from codeps_jax.classes import NUM_CLASSES, THING_IDS
from codeps_jax.data.labels import map_cityscapes, map_instances, map_kitti360, map_semkitti
from codeps_jax.data.sample import Sample, rescale_intrinsics, resize_image, resize_labels
from codeps_jax.errors import BadFrameError, UserError

__all__ = [
    "CityscapesDataset", "Kitti360Stream", "SemKittiDvpsDataset", "read_image", "read_png16",
    "resize_image", "resize_labels", "rescale_intrinsics", "class_pixel_counts", "check_hw",
]

_PNG_END = b"IEND\xaeB`\x82"


# ----------------------------------------------------------------------------------------------
# Reading and resizing (shared with streams.py)

def _read_bytes(path: str) -> bytes:
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise BadFrameError(f"{path}: file does not exist") from None
    except OSError as err:
        raise BadFrameError(f"{path}: cannot read file ({err.strerror})") from None
    if not data:
        raise BadFrameError(f"{path}: file is empty (0 bytes)")
    # cv2 decodes truncated PNG/JPEG files into partly grey images without an error; catch them.
    if data[:8] == b"\x89PNG\r\n\x1a\n" and not data.rstrip(b"\x00").endswith(_PNG_END):
        raise BadFrameError(f"{path}: truncated PNG (no IEND chunk)")
    if data[:2] == b"\xff\xd8" and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise BadFrameError(f"{path}: truncated JPEG (no end-of-image marker)")
    return data


def read_image(path: str) -> np.ndarray:
    """Reads a colour image as uint8 RGB [H, W, 3]; BadFrameError naming the path otherwise."""
    data = _read_bytes(path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise BadFrameError(f"{path}: not a readable image (corrupt or unsupported format)")
    if img.dtype != np.uint8:
        img = (img / 257).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
    return np.ascontiguousarray(img[..., ::-1])


def read_png16(path: str, *, dtypes=(np.uint8, np.uint16)) -> np.ndarray:
    """Reads a single-channel label/depth/disparity PNG unchanged (8 or 16 bit) as [H, W]."""
    data = _read_bytes(path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise BadFrameError(f"{path}: not a readable image (corrupt or unsupported format)")
    if img.ndim != 2:
        raise BadFrameError(f"{path}: expected a single-channel image, got shape {img.shape}")
    if img.dtype not in dtypes:
        raise BadFrameError(f"{path}: expected {[np.dtype(d).name for d in dtypes]}, "
                            f"got {img.dtype}")
    return img


def check_hw(hw):
    """`hw` as a (H, W) pair of positive ints (None stays None); a UserError on anything else."""
    if hw is None:
        return None
    try:
        h, w = (int(v) for v in hw)
    except (TypeError, ValueError):
        raise UserError(f"image size must be (H, W), got {hw!r}") from None
    if h <= 0 or w <= 0:
        raise UserError(f"image size must be positive, got {hw!r}")
    return h, w


def _require_dir(path: str, what: str) -> str:
    if not os.path.isdir(path):
        raise UserError(f"{path}: {what} does not exist")
    return path


def _triplet(paths: list[str], hw) -> tuple[np.ndarray, tuple[int, int]]:
    imgs = [read_image(p) for p in paths]
    size = imgs[1].shape[:2]
    for p, img in zip(paths, imgs):
        if img.shape[:2] != size:
            raise BadFrameError(f"{p}: image size {img.shape[:2]} differs from frame t's {size}")
    return np.stack([resize_image(im, hw) for im in imgs]), size


def _check_label(path: str, label: np.ndarray, size) -> None:
    if label.shape[:2] != tuple(size):
        raise BadFrameError(f"{path}: label map has size {label.shape[:2]}, image has {tuple(size)}")


# ----------------------------------------------------------------------------------------------
# Class statistics (rare class sampling)

def class_pixel_counts(dataset, cache_dir: str | None = None) -> np.ndarray:
    """int64 [len(dataset), 14]: pixels per class of every item's labels, computed in one pass.

    Uses ``dataset.semantic(i)`` (the label map of item i at the feed size, None if unlabeled or
    unreadable -> a row of zeros). With ``cache_dir`` the result is stored in
    ``class_counts-<hash>.npz`` keyed by ``dataset.identity()`` and reused.
    """
    path = None
    if cache_dir is not None:
        key = hashlib.sha1(dataset.identity().encode()).hexdigest()[:20]
        path = os.path.join(cache_dir, f"class_counts-{key}.npz")
        if os.path.exists(path):
            with np.load(path) as z:
                if str(z["identity"]) == dataset.identity():
                    return z["counts"]
    counts = np.zeros((len(dataset), NUM_CLASSES), np.int64)
    for i in range(len(dataset)):
        try:
            sem = dataset.semantic(i)
        except BadFrameError:
            sem = None
        if sem is not None:
            counts[i] = np.bincount(sem.ravel(), minlength=256)[:NUM_CLASSES]
    if path is not None:
        os.makedirs(cache_dir, exist_ok=True)
        tmp = path + ".tmp.npz"
        np.savez(tmp, counts=counts, identity=np.array(dataset.identity()))
        os.replace(tmp, path)
    return counts


class _Labelled:
    """Shared `class_pixel_counts` plumbing; subclasses define semantic(i) and identity()."""

    cache_dir: str | None = None
    _files: list = []

    def class_pixel_counts(self) -> np.ndarray:
        """int64 [len, 14] pixels per class of every item (cached in cache_dir when given)."""
        if getattr(self, "_counts", None) is None:
            self._counts = class_pixel_counts(self, self.cache_dir)
        return self._counts

    def identity(self) -> str:
        digest = hashlib.sha1("\n".join(map(str, self._files)).encode()).hexdigest()[:16]
        return f"{self.name}|{self.hw}|{digest}"


# ----------------------------------------------------------------------------------------------
# Cityscapes

_CS_NAME = re.compile(r"^(?P<city>.+)_(?P<seq>\d{6})_(?P<frame>\d{6})_gtFine_labelIds\.png$")


class CityscapesDataset(_Labelled):
    """Cityscapes labelled frames with their sequence neighbours (the published layout).

    Item i is the i-th labelled frame (``gtFine/{split}/*/*_gtFine_labelIds.png``, sorted); its
    triplet comes from ``leftImg8bit_sequence`` (frame numbers +-1; a missing neighbour raises
    BadFrameError), intrinsics from ``camera/{split}/{city}/*_camera.json`` (fx, fy, u0, v0),
    depth = baseline * fx / d from ``disparity_sequence`` (or ``disparity``), d = (p - 1) / 256 for
    p > 1, 0 where unknown; None when there is no disparity file.
    """

    def __init__(self, root: str, split: str = "train", hw=None, *, cache_dir: str | None = None):
        self.root, self.split, self.hw = root, split, check_hw(hw)
        self.cache_dir = cache_dir
        _require_dir(root, "Cityscapes root")
        gt = _require_dir(os.path.join(root, "gtFine", split), "Cityscapes gtFine split folder")
        self._files = sorted(glob.glob(os.path.join(gt, "*", "*_gtFine_labelIds.png")))
        if not self._files:
            raise UserError(f"{gt}: no *_gtFine_labelIds.png files")
        self._keys = []
        for p in self._files:
            m = _CS_NAME.match(os.path.basename(p))
            if m is None:
                raise UserError(f"{p}: not a Cityscapes name (city_seq_frame_gtFine_labelIds.png)")
            self._keys.append((m["city"], m["seq"], int(m["frame"])))
        self.name = f"cityscapes-{split}"
        self.domain = "cityscapes"

    def __len__(self) -> int:
        return len(self._files)

    def _path(self, folder: str, city: str, seq: str, frame: int, suffix: str) -> str:
        return os.path.join(self.root, folder, self.split, city,
                            f"{city}_{seq}_{frame:06d}_{suffix}")

    def _item(self, i: int):
        if not -len(self) <= i < len(self):
            raise IndexError(f"item {i} out of range for {self.name} ({len(self)} items)")
        return self._keys[i % len(self)]

    def _camera(self, city, seq, frame) -> tuple[float, float, float, float, float]:
        path = self._path("camera", city, seq, frame, "camera.json")
        try:
            with open(path) as f:
                cam = json.load(f)
            intr = cam["intrinsic"]
            fx, fy, cx, cy = (float(intr[k]) for k in ("fx", "fy", "u0", "v0"))
            baseline = float(cam.get("extrinsic", {}).get("baseline", 0.0))
        except FileNotFoundError:
            raise BadFrameError(f"{path}: camera file does not exist") from None
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise BadFrameError(f"{path}: malformed camera file ({err!r}); expected "
                                "intrinsic.fx, fy, u0, v0 and extrinsic.baseline") from None
        if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
            raise BadFrameError(f"{path}: invalid intrinsics fx={fx}, fy={fy}, u0={cx}, v0={cy}")
        return fx, fy, cx, cy, baseline

    def semantic(self, i: int) -> np.ndarray:
        city, seq, frame = self._item(i)
        path = self._files[i % len(self)]
        return resize_labels(map_cityscapes(read_png16(path, dtypes=(np.uint8,))), self.hw)

    def __getitem__(self, i: int) -> Sample:
        city, seq, frame = self._item(i)
        lbl_path = self._files[i % len(self)]
        paths = [self._path("leftImg8bit_sequence", city, seq, f, "leftImg8bit.png")
                 for f in (frame - 1, frame, frame + 1)]
        for p in paths:
            if not os.path.exists(p):
                raise BadFrameError(f"{p}: missing frame of the triplet of {lbl_path}")
        frames, size = _triplet(paths, self.hw)
        fx, fy, cx, cy, baseline = self._camera(city, seq, frame)
        label_ids = read_png16(lbl_path, dtypes=(np.uint8,))
        _check_label(lbl_path, label_ids, size)
        semantic = map_cityscapes(label_ids)
        inst_path = self._path("gtFine", city, seq, frame, "gtFine_instanceIds.png")
        instance = None
        if os.path.exists(inst_path):
            raw = read_png16(inst_path).astype(np.int64)
            _check_label(inst_path, raw, size)
            instance = map_instances(semantic, raw, np.where(raw >= 1000, raw % 1000, -1))
        depth = None
        for folder in ("disparity_sequence", "disparity"):
            disp_path = self._path(folder, city, seq, frame, "disparity.png")
            if os.path.exists(disp_path):
                p = read_png16(disp_path, dtypes=(np.uint16,)).astype(np.float64)
                _check_label(disp_path, p, size)
                d = (p - 1.0) / 256.0
                valid = (p > 1) & (baseline > 0)
                with np.errstate(divide="ignore"):
                    depth = np.where(valid, baseline * fx / np.where(valid, d, 1.0), 0.0)
                depth = depth.astype(np.float32)
                break
        hw = self.hw or size
        return Sample(
            frames=frames, intrinsics=rescale_intrinsics((fx, fy, cx, cy), size, hw),
            semantic=resize_labels(semantic, self.hw),
            instance=None if instance is None else resize_labels(instance, self.hw),
            depth=None if depth is None else resize_labels(depth, self.hw),
            name=f"{city}_{seq}_{frame:06d}", domain=self.domain)


# ----------------------------------------------------------------------------------------------
# KITTI-360

def _parse_calib(path: str, keys: dict[str, int], *, required: tuple[str, ...]) -> dict:
    """'KEY: n numbers' lines -> {KEY: float64 array}; UserError naming the file and the key."""
    try:
        with open(path) as f:
            lines = f.read().splitlines()
    except FileNotFoundError:
        raise UserError(f"{path}: calibration file does not exist") from None
    except OSError as err:
        raise UserError(f"{path}: cannot read calibration ({err.strerror})") from None
    out = {}
    for line in lines:
        if ":" not in line:
            continue
        key, _, rest = line.partition(":")
        key = key.strip()
        if key not in keys:
            continue
        try:
            vals = np.array([float(v) for v in rest.split()], np.float64)
        except ValueError:
            raise UserError(f"{path}: {key} is not a list of numbers") from None
        if vals.size != keys[key] or not np.isfinite(vals).all():
            raise UserError(f"{path}: {key} must have {keys[key]} finite numbers, got {vals.size}")
        out[key] = vals
    for key in required:
        if key not in out:
            raise UserError(f"{path}: missing {key} ({keys[key]} numbers)")
    return out


class Kitti360Stream(_Labelled):
    """Every frame of one KITTI-360 drive as a stream of triplets.

    Item i is the (i+1)-th image of ``data_2d_raw/{drive}/image_00/data_rect`` (sorted frame
    numbers; the neighbours must be frames f-1 and f+1, else BadFrameError); semantics and
    instances from ``data_2d_semantics/train/{drive}/image_00/{semantic,instance}`` where they
    exist (None elsewhere), depth by projecting ``data_3d_raw/{drive}/velodyne_points/data``
    with ``calib_cam_to_velo.txt``, ``R_rect_00`` and K = ``P_rect_00[:, :3]`` into the native
    image (points with 0 < z < 80 m; where several points hit one pixel the last of the scan
    wins), then resized nearest to the feed size; None when there is no scan. Intrinsics:
    fx = P[0,0], fy = P[1,1], cx = P[0,2], cy = P[1,2].

    The labels are evaluation labels (the release's ``semantic_eval``): a thing segment -- the
    pixels of one of our thing classes with one KITTI-360 instance index, measured at the feed
    size -- smaller than 0.1 x ``small_instance_area`` x (h / H) x (w / W) pixels (H, W the
    native image size) is voided: semantic 255 and instance 0 there.

    Args:
      small_instance_area: the small-instance area at the native image size (the release's
        ``small_instance_area_full_res``, 4096); 0 keeps every instance.
    """

    def __init__(self, root: str, drive: str, hw=None, *, cache_dir: str | None = None,
                 small_instance_area: float = 4096):
        self.root, self.drive, self.hw = root, drive, check_hw(hw)
        self.cache_dir = cache_dir
        self.small_instance_area = float(small_instance_area)
        _require_dir(root, "KITTI-360 root")
        img_dir = _require_dir(os.path.join(root, "data_2d_raw", drive, "image_00", "data_rect"),
                               f"image folder of drive {drive!r}")
        self._files = sorted(glob.glob(os.path.join(img_dir, "*.png")))
        try:
            self._frames = [int(os.path.splitext(os.path.basename(p))[0]) for p in self._files]
        except ValueError:
            raise UserError(f"{img_dir}: image names must be frame numbers (0000000000.png)") from None
        if len(self._files) < 3:
            raise UserError(f"{img_dir}: a stream needs at least 3 frames, found {len(self._files)}")
        persp = os.path.join(root, "calibration", "perspective.txt")
        cal = _parse_calib(persp, {"P_rect_00": 12, "R_rect_00": 9}, required=("P_rect_00",))
        self.p_rect = cal["P_rect_00"].reshape(3, 4)
        self.r_rect = cal.get("R_rect_00", np.eye(3).ravel()).reshape(3, 3)
        fx, fy, cx, cy = self.p_rect[0, 0], self.p_rect[1, 1], self.p_rect[0, 2], self.p_rect[1, 2]
        if not (fx > 0 and fy > 0):
            raise UserError(f"{persp}: P_rect_00 has non-positive focal lengths fx={fx}, fy={fy}")
        self._k = (float(fx), float(fy), float(cx), float(cy))
        self._velo_dir = os.path.join(root, "data_3d_raw", drive, "velodyne_points", "data")
        self._velo_to_cam = None
        if os.path.isdir(self._velo_dir):
            c2v_path = os.path.join(root, "calibration", "calib_cam_to_velo.txt")
            try:
                with open(c2v_path) as f:
                    vals = np.array(f.read().split(), np.float64)
            except FileNotFoundError:
                raise UserError(f"{c2v_path}: calibration file does not exist") from None
            except ValueError:
                raise UserError(f"{c2v_path}: expected 12 numbers (3x4 camera->velodyne)") from None
            if vals.size != 12 or not np.isfinite(vals).all():
                raise UserError(f"{c2v_path}: expected 12 numbers (3x4 camera->velodyne), "
                                f"got {vals.size}")
            c2v = np.vstack([vals.reshape(3, 4), [0, 0, 0, 1]])
            self._velo_to_cam = np.linalg.inv(c2v)
        self._sem_dir = os.path.join(root, "data_2d_semantics", "train", drive, "image_00")
        self.name = f"kitti360-{drive}"
        self.domain = "kitti360"

    def __len__(self) -> int:
        return len(self._files) - 2

    def _index(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"item {i} out of range for {self.name} ({len(self)} items)")
        return i % len(self) + 1

    @property
    def frame_numbers(self) -> list[int]:
        """The KITTI-360 frame number of every item."""
        return self._frames[1:-1]

    def _label_paths(self, frame: int) -> tuple[str, str]:
        name = f"{frame:010d}.png"
        return (os.path.join(self._sem_dir, "semantic", name),
                os.path.join(self._sem_dir, "instance", name))

    def is_labelled(self, i: int) -> bool:
        """Whether item i has a semantic label file."""
        return os.path.exists(self._label_paths(self._frames[self._index(i)])[0])

    def semantic(self, i: int) -> np.ndarray | None:
        return self._labels(self._frames[self._index(i)], None)[0]

    def identity(self) -> str:
        return f"{super().identity()}|void<{0.1 * self.small_instance_area:g}"

    def _labels(self, frame: int, size) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The evaluation labels of a frame at the feed size: (semantic, instance or None).

        ``size``: the native image size the label files must have (None: theirs).
        """
        sem_path, inst_path = self._label_paths(frame)
        if not os.path.exists(sem_path):
            return None, None
        label_ids = read_png16(sem_path, dtypes=(np.uint8,))
        size = label_ids.shape if size is None else tuple(size)
        _check_label(sem_path, label_ids, size)
        raw = None
        if os.path.exists(inst_path):
            raw = read_png16(inst_path).astype(np.int64)
            _check_label(inst_path, raw, size)
            raw = resize_labels(raw, self.hw)
        # Resized first, then mapped (the release's order; nearest resizing commutes with maps).
        label_ids = resize_labels(label_ids, self.hw)
        semantic = map_kitti360(label_ids)
        if raw is None:
            return semantic, None
        instance = map_instances(semantic, raw, np.where(raw >= 1000, raw % 1000, -1))
        if self.small_instance_area > 0:
            h, w = semantic.shape
            area = self.small_instance_area * (h / size[0]) * (w / size[1])
            void = _small_segments(semantic, label_ids, raw, 0.1 * area)
            semantic = np.where(void, np.uint8(255), semantic)
            instance = np.where(void, 0, instance).astype(np.int32)
        return semantic, instance

    def _lidar_depth(self, frame: int, size, hw) -> np.ndarray | None:
        if self._velo_to_cam is None:
            return None
        path = os.path.join(self._velo_dir, f"{frame:010d}.bin")
        if not os.path.exists(path):
            return None
        size_bytes = os.path.getsize(path)
        if size_bytes % 16:
            raise BadFrameError(f"{path}: size {size_bytes} bytes is not a multiple of 16 "
                                "(float32 x, y, z, r)")
        raw = np.fromfile(path, np.float32)
        pts = raw.reshape(-1, 4)[:, :3].astype(np.float64)
        cam = pts @ self._velo_to_cam[:3, :3].T + self._velo_to_cam[:3, 3]
        rect = cam @ self.r_rect.T
        proj = rect @ self.p_rect[:, :3].T
        z = proj[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(proj[:, 0] / np.abs(z))
            v = np.round(proj[:, 1] / np.abs(z))
        ok = (z > 0) & (z < _LIDAR_MAX_DEPTH)
        ok &= (u >= 0) & (u < size[1]) & (v >= 0) & (v < size[0])
        depth = np.zeros(size, np.float32)
        depth[v[ok].astype(np.int64), u[ok].astype(np.int64)] = z[ok]   # scan order: last wins
        return resize_labels(depth, hw)

    def __getitem__(self, i: int) -> Sample:
        j = self._index(i)
        frame = self._frames[j]
        for nb in (j - 1, j + 1):
            want = frame + (nb - j)
            if self._frames[nb] != want:
                missing = os.path.join(os.path.dirname(self._files[j]), f"{want:010d}.png")
                raise BadFrameError(f"{missing}: missing neighbour of frame {self._files[j]}")
        frames, size = _triplet(self._files[j - 1:j + 2], self.hw)
        hw = self.hw or size
        semantic, instance = self._labels(frame, size)
        return Sample(frames=frames, intrinsics=rescale_intrinsics(self._k, size, hw),
                      semantic=semantic, instance=instance,
                      depth=self._lidar_depth(frame, size, self.hw),
                      name=f"{self.drive}/{frame:010d}", domain=self.domain)


_LIDAR_MAX_DEPTH = 80.0  # metres; farther LiDAR points are left out of the KITTI-360 depth


def _small_segments(semantic: np.ndarray, label_ids: np.ndarray, raw_instance: np.ndarray,
                   min_area: float) -> np.ndarray:
    """bool [H, W]: the pixels of KITTI-360 thing segments with fewer than ``min_area`` pixels.

    A segment is the set of pixels of one of our thing classes (``semantic``) with one KITTI-360
    instance index ``raw_instance - label_ids * 1000`` -- so motorcycle and bicycle instances of
    the same index form one two-wheeler segment, and the thing pixels without an instance
    (``raw_instance < 1000``) one segment per KITTI-360 label, as in the release.

    Args:
      semantic: uint8 [H, W], our classes; label_ids: [H, W] KITTI-360 (Cityscapes) label ids;
      raw_instance: [H, W] the instance PNG's values; all at the size the area is measured at.
    """
    things = np.isin(semantic, THING_IDS)
    out = np.zeros(semantic.shape, bool)
    if not things.any():
        return out
    index = raw_instance[things].astype(np.int64) - label_ids[things].astype(np.int64) * 1000
    key = semantic[things].astype(np.int64) * (1 << 32) + index
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    out[things] = (counts < min_area)[inverse.ravel()]
    return out


# ----------------------------------------------------------------------------------------------
# SemKITTI-DVPS

_VIP_NAME = re.compile(r"^(?P<seq>\d{6})_(?P<frame>\d{6})_(?P<kind>leftImg8bit|gtFine_class|"
                       r"gtFine_instance|depth_(?P<focal>[0-9.eE+-]+))\.png$")
_REL_NAME = re.compile(r"^(?P<frame>\d{6})_(?P<kind>class|instance|(?P<focal>[0-9.eE+-]+))\.png$")


def _semkitti_files(root: str, split: str, want: int | None) -> tuple[str, dict, dict]:
    """(layout, files, calibration) of a SemKITTI-DVPS root: "vip" (`video_sequence/{split}`) or
    "release" (`data_2d_raw`), `_vip_files` / `_release_files`; UserError when neither exists."""
    vip = os.path.join(root, "video_sequence", split)
    if os.path.isdir(vip):
        return "vip", _vip_files(vip), {}
    if os.path.isdir(os.path.join(root, "data_2d_raw")):
        return ("release", *_release_files(root, split, want))
    raise UserError(f"{root}: neither video_sequence/{split} (ViP-DeepLab layout) nor "
                    "data_2d_raw (release layout) exists")


def _vip_files(folder: str) -> dict[tuple[int, int], dict]:
    """The ViP-DeepLab layout's files in `folder`: {(sequence, frame): {"image", "class",
    "instance", "depth": path, "focal": the depth file's focal length}}, those that exist."""
    entries: dict[tuple[int, int], dict] = {}
    for name in sorted(os.listdir(folder)):
        m = _VIP_NAME.match(name)
        if m is None:
            continue
        key = (int(m["seq"]), int(m["frame"]))
        kind = "depth" if m["focal"] else {"leftImg8bit": "image", "gtFine_class": "class",
                                           "gtFine_instance": "instance"}[m["kind"]]
        e = entries.setdefault(key, {})
        e[kind] = os.path.join(folder, name)
        if m["focal"]:
            e["focal"] = float(m["focal"])
    return entries


def _release_files(root: str, split: str, want: int | None) -> tuple[dict, dict]:
    """The release layout's files, as `_vip_files` gives them, and {sequence: (fx, fy, cx, cy)}
    from the P2 of each sequence's calib.txt that exists. Split "val" is sequence 08, "train"
    every other; with a sequence `want`ed, every sequence (the caller keeps `want`'s)."""
    entries: dict[tuple[int, int], dict] = {}
    calib: dict[int, tuple] = {}
    for sdir in sorted(glob.glob(os.path.join(root, "data_2d_raw", "*"))):
        seq_name = os.path.basename(sdir)
        if not seq_name.isdigit():
            continue
        s = int(seq_name)
        if (split == "val") != (s == 8) and want is None:
            continue
        _add_release_sequence(entries, root, sdir, s)
        path = os.path.join(sdir, "calib.txt")
        if os.path.exists(path):
            p2 = _parse_calib(path, {"P2": 12}, required=("P2",))["P2"].reshape(3, 4)
            calib[s] = (p2[0, 0], p2[1, 1], p2[0, 2], p2[1, 2])
    return entries, calib


def _add_release_sequence(entries: dict, root: str, sdir: str, s: int) -> None:
    """Adds the images (`sdir/image_2`), labels (`data_2d_semantics`) and depth files
    (`data_2d_depth`, the focal length in the name) of release-layout sequence `s` to `entries`."""
    seq_name = os.path.basename(sdir)
    for p in sorted(glob.glob(os.path.join(sdir, "image_2", "*.png"))):
        stem = os.path.splitext(os.path.basename(p))[0]
        if stem.isdigit():
            entries.setdefault((s, int(stem)), {})["image"] = p
    for folder in ("data_2d_semantics", "data_2d_depth"):
        for p in glob.glob(os.path.join(root, folder, seq_name, "*.png")):
            m = _REL_NAME.match(os.path.basename(p))
            if m is None:
                continue
            e = entries.setdefault((s, int(m["frame"])), {})
            if m["focal"]:
                e["depth"], e["focal"] = p, float(m["focal"])
            else:
                e[m["kind"]] = p


def _inner_frames(keys: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """The (sequence, frame) `keys` (sorted) inside their sequence: all but each sequence's first
    and last frame, which have no neighbour on one side."""
    seqs: dict[int, list[int]] = {}
    for s, f in keys:
        seqs.setdefault(s, []).append(f)
    return [(s, f) for s, fs in seqs.items() for f in fs[1:-1]]


class SemKittiDvpsDataset(_Labelled):
    """SemKITTI-DVPS triplets, from the ViP-DeepLab layout or the CoDEPS release's re-layout.

    ViP layout (``root/video_sequence/{split}``): intrinsics fx = fy = the focal length in the
    depth file's name, principal point at the image centre ((W-1)/2, (H-1)/2) -- the layout stores
    nothing else; pass ``intrinsics`` to override. Release layout (``root/data_2d_raw/{seq}``):
    P2 from ``calib.txt``; split "val" is sequence 08, "train" every other sequence.
    Item i: the i-th frame (sorted by sequence, frame) that has both neighbours in its sequence.
    Labels: class PNG (SemKITTI 0..18, 255) -> ours; instance PNG = per-class index k (0 none) or
    ``class * 1000 + k``; depth PNG uint16 depth * 256 (0 unknown).

    Args:
      sequence: restrict to one sequence number (int or "08").
    """

    def __init__(self, root: str, split: str = "train", hw=None, *, sequence=None,
                 intrinsics=None, cache_dir: str | None = None):
        self.root, self.split, self.hw = root, split, check_hw(hw)
        self.cache_dir = cache_dir
        self._override = None if intrinsics is None else tuple(float(v) for v in intrinsics)
        _require_dir(root, "SemKITTI-DVPS root")
        want = None if sequence is None else int(sequence)
        self.layout, entries, self._calib = _semkitti_files(root, split, want)
        if want is not None:
            entries = {k: v for k, v in entries.items() if k[0] == want}
        self._entries: dict[tuple[int, int], dict] = {
            k: v for k, v in entries.items() if "image" in v}
        keys = sorted(self._entries)
        if not keys:
            raise UserError(f"{root}: no SemKITTI-DVPS images for split {split!r}"
                            + ("" if want is None else f", sequence {want:02d}"))
        self._items = _inner_frames(keys)
        self._keyset = set(keys)
        self._files = [self._entries[k]["image"] for k in keys]
        if not self._items:
            raise UserError(f"{root}: no frame of split {split!r} has both neighbours")
        self.name = f"semkitti_dvps-{split}" + ("" if want is None else f"-{want:02d}")
        self.domain = "semkitti_dvps"

    def __len__(self) -> int:
        return len(self._items)

    def _key(self, i: int) -> tuple[int, int]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"item {i} out of range for {self.name} ({len(self)} items)")
        return self._items[i % len(self)]

    def semantic(self, i: int) -> np.ndarray | None:
        e = self._entries[self._key(i)]
        if "class" not in e:
            return None
        return resize_labels(map_semkitti(read_png16(e["class"], dtypes=(np.uint8, np.uint16))
                                          .clip(0, 255)), self.hw)

    def _intrinsics(self, key, size) -> tuple[float, float, float, float]:
        if self._override is not None:
            return self._override
        if key[0] in self._calib:
            return tuple(float(v) for v in self._calib[key[0]])
        focal = self._entries[key].get("focal")
        if focal is None:
            focal = next((e["focal"] for k, e in self._entries.items()
                          if k[0] == key[0] and "focal" in e), None)
        if focal is None:
            raise BadFrameError(f"{self._entries[key]['image']}: no depth file with the focal "
                                "length in its name and no calib.txt; pass intrinsics")
        h, w = size
        return float(focal), float(focal), (w - 1) / 2.0, (h - 1) / 2.0

    def __getitem__(self, i: int) -> Sample:
        s, f = key = self._key(i)
        paths = []
        for nb in (f - 1, f, f + 1):
            if (s, nb) not in self._keyset:
                e = self._entries[key]["image"]
                raise BadFrameError(f"{e}: missing neighbour frame {nb:06d} of sequence {s:02d}")
            paths.append(self._entries[(s, nb)]["image"])
        frames, size = _triplet(paths, self.hw)
        e = self._entries[key]
        semantic = instance = depth = None
        if "class" in e:
            cls_ids = read_png16(e["class"], dtypes=(np.uint8, np.uint16))
            _check_label(e["class"], cls_ids, size)
            semantic = map_semkitti(cls_ids.clip(0, 255))
            if "instance" in e:
                raw = read_png16(e["instance"]).astype(np.int64)
                _check_label(e["instance"], raw, size)
                k = np.where(raw > 0, raw % 1000, -1)
                instance = resize_labels(
                    map_instances(semantic, cls_ids.astype(np.int64) * 1000 + k, k), self.hw)
            semantic = resize_labels(semantic, self.hw)
        if "depth" in e:
            raw = read_png16(e["depth"], dtypes=(np.uint16,))
            _check_label(e["depth"], raw, size)
            depth = resize_labels((raw.astype(np.float32) / 256.0), self.hw)
        hw = self.hw or size
        return Sample(frames=frames,
                      intrinsics=rescale_intrinsics(self._intrinsics(key, size), size, hw),
                      semantic=semantic, instance=instance, depth=depth,
                      name=f"{s:02d}/{f:06d}", domain=self.domain)
