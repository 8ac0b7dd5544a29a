"""Synthetic sequences: the deterministic scene of one (domain, seed, split), whole rendered
sequences, their true geometry, and the frame-triplet dataset with its caches."""

from __future__ import annotations

import os
import zlib
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np

from codeps_jax.classes import NUM_CLASSES
from codeps_jax.data.sample import Sample
from codeps_jax.data.synthetic.raycast import FAR, camera_rays, render_frame
from codeps_jax.data.synthetic.styles import DOMAINS, domain_intrinsics, domain_style
from codeps_jax.data.synthetic.trajectory import camera_trajectory
from codeps_jax.data.synthetic.world import generate_world
from codeps_jax.errors import UserError

_RENDER_VERSION = 1  # part of cache keys; bump when the renderer's output changes


def check_supersample(value) -> int:
    """The anti-aliasing factor of a synthetic render (rays per pixel side): an odd int >= 1."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1 \
            or value % 2 == 0:
        raise UserError(f"supersample must be an odd integer >= 1 (1: one ray per pixel, 3: 3x3 "
                        f"rays averaged), got {value!r}")
    return int(value)


def _check_hw(hw) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in hw)
    except (TypeError, ValueError):
        raise UserError(f"image size must be (H, W), got {hw!r}") from None
    if h < 8 or w < 8:
        raise UserError(f"image size must be at least 8x8, got {hw!r}")
    return h, w


def _seeds(domain: str, seed: int, split: str) -> tuple[np.random.Generator, np.random.Generator,
                                                         int]:
    # Built-in domains keep their index; a derived one gets a stable index from its name (never one
    # of the built-in ones', so it never re-renders their worlds).
    domain_index = (DOMAINS.index(domain) if domain in DOMAINS
                    else 1000 + zlib.crc32(domain.encode()) % 1_000_000)
    split_index = {"train": 0, "val": 1, "test": 2}.get(split)
    if split_index is None:
        raise UserError(f"unknown split {split!r} for the synthetic world; expected train/val/test")
    ss = np.random.SeedSequence([int(seed), domain_index, split_index])
    traj_ss, world_ss, noise_ss = ss.spawn(3)
    noise_seed = int(noise_ss.generate_state(1)[0] & 0x7FFFFFFF)
    return np.random.default_rng(traj_ss), np.random.default_rng(world_ss), noise_seed


class Scene:
    """The deterministic world + trajectory of one (domain, num_frames, hw, seed, split).

    With ``supersample`` = s > 1 a pixel's colour is the mean over s x s rays spread evenly over
    its area (a box filter, as a sensor integrates light over the pixel): textures finer than a
    pixel blur instead of aliasing into noise that changes from frame to frame (at 32x64 this
    halves the photometric loss of the true geometry). s is odd, so one ray passes through the
    pixel centre: depth, semantics, instances and the moving mask are that ray's, the same as
    with s = 1 (one ray per pixel, the default).
    """

    def __init__(self, domain: str, num_frames: int, hw, seed: int, split: str,
                 supersample: int = 1):
        self.style = domain_style(domain)
        if int(num_frames) < 1:
            raise UserError(f"num_frames must be >= 1, got {num_frames}")
        self.domain, self.num_frames, self.seed, self.split = domain, int(num_frames), int(seed), split
        self.hw = _check_hw(hw if hw is not None else self.style.default_hw)
        traj_rng, world_rng, self.noise_seed = _seeds(domain, seed, split)
        self.poses = camera_trajectory(self.style, self.num_frames, traj_rng)
        z_end = float(self.poses[-1, 2, 3])
        self.world = generate_world(self.style, -40.0, z_end + FAR + 20.0, world_rng)
        self.intrinsics = domain_intrinsics(domain, self.hw)
        self.supersample = s = check_supersample(supersample)
        # Sub-pixel u' = s u + i (i = 0..s-1) is the ray through u + (i - s // 2) / s.
        fx, fy, cx, cy = (float(v) for v in self.intrinsics)
        self._k_fine = np.array([s * fx, s * fy, s * cx + s // 2, s * cy + s // 2])
        self._hw_fine = (s * self.hw[0], s * self.hw[1])
        self._rays = camera_rays(self._k_fine, self._hw_fine)

    def render(self, t: int) -> dict:
        """Frame t: rgb uint8 [H, W, 3], depth float32, semantic uint8, instance int32 and
        moving bool [H, W] (as one frame of `render_sequence`)."""
        fine = render_frame(self.world, self.style, self._k_fine, self._hw_fine, self.poses[t],
                            t, self.noise_seed, self._rays)
        (h, w), s, c = self.hw, self.supersample, self.supersample // 2
        rgb = fine.pop("rgb").reshape(h, s, w, s, 3).mean((1, 3))
        out = {k: v[c::s, c::s].copy() for k, v in fine.items()}
        out["rgb"] = np.round(rgb * 255.0).astype(np.uint8)
        return out


def render_sequence(domain: str, num_frames: int, hw: tuple[int, int] | None = None,
                    seed: int = 0, split: str = "train", supersample: int = 1) -> dict:
    """Renders a synthetic driving sequence.

    Args:
      domain: "source" (Cityscapes-like), "target" (KITTI-360-like), "dusk", "midway" or a
        domain expression (`domain_style`).
      num_frames: N >= 1.
      hw: (H, W); None for the domain's default size.
      seed: the world, trajectory and textures are a pure function of (domain, seed, split).
      split: "train", "val" or "test" (different worlds of the same domain).
      supersample: odd s >= 1; each pixel's colour averages s x s rays over its area (`Scene`).
    Returns:
      dict with rgb uint8 [N, H, W, 3], depth float32 [N, H, W] (z-depth in metres, 0 on sky),
      semantic uint8 [N, H, W] (our 14 classes), instance int32 [N, H, W] (class*1000 + k on
      things, 0 elsewhere), moving bool [N, H, W] (pixels of moving things), intrinsics float32
      [4] (fx, fy, cx, cy) in pixels, poses float32 [N, 4, 4] camera-to-world.
    """
    scene = Scene(domain, num_frames, hw, seed, split, supersample)
    frames = [scene.render(t) for t in range(scene.num_frames)]
    out = {key: np.stack([f[key] for f in frames]) for key in frames[0]}
    out["intrinsics"] = scene.intrinsics.copy()
    out["poses"] = scene.poses.astype(np.float32)
    return out


def relative_motion(poses: np.ndarray, t: int) -> np.ndarray:
    """float32 [2, 4, 4]: transforms from camera t to cameras t-1 and t+1, of camera-to-world
    `poses` [N, 4, 4] (`losses.photometric_loss`'s T; `Sample.motion`)."""
    p = np.asarray(poses, np.float64)
    return np.stack([np.linalg.inv(p[t - 1]) @ p[t], np.linalg.inv(p[t + 1]) @ p[t]]).astype(np.float32)


def true_geometry(seq: dict, ts: Sequence[int],
                  sky_depth: float = 100.0) -> tuple[np.ndarray, np.ndarray]:
    """The renderer's geometry of frames ts in the form the photometric loss takes.

    Args:
      seq: as `render_sequence` returns; ts: frame indices with 0 < t < N - 1.
      sky_depth: depth given to sky pixels (depth 0 in `seq`), the network's maximum by default.
    Returns:
      depth float32 [len(ts), H, W, 1] clipped to [0.1, sky_depth], and transforms float32
      [len(ts), 2, 4, 4] from camera t to cameras t-1 and t+1 (`losses.photometric_loss`'s T).
    """
    depth = np.stack([seq["depth"][t] for t in ts])
    depth = np.where(depth > 0, depth, sky_depth).clip(0.1, sky_depth)[..., None].astype(np.float32)
    return depth, np.stack([relative_motion(seq["poses"], t) for t in ts])


class SyntheticSequence:
    """A random-access dataset of frame triplets from one synthetic sequence.

    Item i is frame t = i + 1 with its neighbours t-1 and t+1 (the first and last frames have no
    neighbour and are not items), so ``len == num_frames - 2``. Frames render lazily on first
    use and stay in a small in-memory LRU cache; with ``cache_dir`` the whole sequence is
    rendered once and kept in an uncompressed ``.npz`` named after the dataset's identity.

    Attributes:
      name: identity string ``synthetic-<domain>-<split>-s<seed>-n<N>-<H>x<W>`` (then
        ``-aa<s>`` when supersampled).
      domain, split, seed, num_frames, hw: as given.
      intrinsics: (fx, fy, cx, cy) floats at ``hw``.
      poses: float32 [N, 4, 4] camera-to-world.
    """

    def __init__(self, domain: str, num_frames: int, hw: tuple[int, int] | None = None,
                 seed: int = 0, split: str = "train", *, supersample: int = 1,
                 cache_dir: str | None = None, cache_frames: int = 32):
        if int(num_frames) < 3:
            raise UserError(f"a synthetic sequence needs at least 3 frames, got {num_frames}")
        self._scene = Scene(domain, num_frames, hw, seed, split, supersample)
        self.domain, self.split, self.seed = domain, split, int(seed)
        self.num_frames, self.hw = self._scene.num_frames, self._scene.hw
        self.name = (f"synthetic-{domain}-{split}-s{self.seed}-n{self.num_frames}-"
                     f"{self.hw[0]}x{self.hw[1]}"
                     + (f"-aa{supersample}" if supersample != 1 else ""))
        self.intrinsics = tuple(float(v) for v in self._scene.intrinsics)
        self.poses = self._scene.poses.astype(np.float32)
        self.cache_dir = cache_dir
        self._lru: OrderedDict[int, dict] = OrderedDict()
        self._cache_frames = max(3, int(cache_frames))
        self._all: dict | None = None
        self._counts: np.ndarray | None = None

    def __len__(self) -> int:
        return self.num_frames - 2

    def _cache_path(self, what: str) -> str:
        return os.path.join(self.cache_dir, f"{self.name}-v{_RENDER_VERSION}.{what}")

    def _load_all(self) -> dict:
        if self._all is None:
            path = self._cache_path("npz")
            if os.path.exists(path):
                with np.load(path) as z:
                    self._all = {k: z[k] for k in z.files}
            else:
                os.makedirs(self.cache_dir, exist_ok=True)
                frames = [self._scene.render(t) for t in range(self.num_frames)]
                self._all = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
                tmp = path + ".tmp.npz"
                np.savez(tmp, **self._all)
                os.replace(tmp, path)
        return self._all

    def frame(self, t: int) -> dict:
        """Frame t as a dict (rgb, depth, semantic, instance, moving), rendered on demand."""
        if not 0 <= t < self.num_frames:
            raise IndexError(f"frame {t} out of range 0..{self.num_frames - 1}")
        if self.cache_dir is not None:
            return {k: v[t] for k, v in self._load_all().items()}
        if t in self._lru:
            self._lru.move_to_end(t)
            return self._lru[t]
        out = self._scene.render(t)
        self._lru[t] = out
        if len(self._lru) > self._cache_frames:
            self._lru.popitem(last=False)
        return out

    def __getitem__(self, i: int) -> Sample:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"item {i} out of range for {self.name} ({n} items)")
        t = i % n + 1
        prev, cur, nxt = self.frame(t - 1), self.frame(t), self.frame(t + 1)
        motion = relative_motion(self._scene.poses, t)
        return Sample(frames=np.stack([prev["rgb"], cur["rgb"], nxt["rgb"]]),
                      intrinsics=self.intrinsics, semantic=cur["semantic"],
                      instance=cur["instance"], depth=cur["depth"], motion=motion,
                      name=f"{self.name}/{t:06d}", domain=self.domain)

    def class_pixel_counts(self) -> np.ndarray:
        """int64 [len, 14]: pixels of each class in the labelled frame t of every item (cached)."""
        if self._counts is not None:
            return self._counts
        if self.cache_dir is not None and os.path.exists(self._cache_path("counts.npy")):
            self._counts = np.load(self._cache_path("counts.npy"))
            return self._counts
        counts = np.stack([
            np.bincount(self.frame(t)["semantic"].ravel(), minlength=256)[:NUM_CLASSES]
            for t in range(1, self.num_frames - 1)]).astype(np.int64)
        if self.cache_dir is not None:
            os.makedirs(self.cache_dir, exist_ok=True)
            np.save(self._cache_path("counts.npy"), counts)
        self._counts = counts
        return counts
