"""Image operations of the adaptation batch: histogram matching, intrinsics warp, colour jitter, flips, mix masks."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from codeps_jax.classes import IGNORE_LABEL
from codeps_jax.config import ColorJitterConfig
from codeps_jax.method.geometry import Intrinsics, in_view, pixel_grid, sample

_GRAY = (0.2989, 0.587, 0.114)  # torchvision rgb_to_grayscale weights


# --------------------------------------------------------------------------- histogram matching


def _match_channel(src: jax.Array, ref: jax.Array) -> jax.Array:
    """skimage `_match_cumulative_cdf` for one uint8 channel; src [P], ref [Q] -> uint8 [P]."""
    src = src.astype(jnp.int32)
    ref = ref.astype(jnp.int32)
    src_cdf = jnp.cumsum(jnp.bincount(src, length=256)).astype(jnp.float32) / src.shape[0]
    ref_counts = jnp.bincount(ref, length=256)
    ref_cdf = jnp.cumsum(ref_counts).astype(jnp.float32) / ref.shape[0]
    levels = jnp.arange(256, dtype=jnp.int32)
    # np.interp(src_q, ref_q[present], levels[present]) with the absent reference levels dropped:
    # the right end j is the first level whose CDF reaches q (necessarily a present level), the
    # left end the last present level below j, whose CDF equals ref_cdf[j - 1].
    j = jnp.clip(jnp.searchsorted(ref_cdf, src_cdf, side="left"), 0, 255)
    last_present = jax.lax.cummax(jnp.where(ref_counts > 0, levels, -1))
    i = jnp.where(j > 0, last_present[jnp.maximum(j - 1, 0)], -1)
    x0 = jnp.where(i >= 0, ref_cdf[jnp.maximum(i, 0)], 0.0)
    x1 = ref_cdf[j]
    frac = jnp.where(x1 > x0, (src_cdf - x0) / jnp.where(x1 > x0, x1 - x0, 1.0), 1.0)
    lut = jnp.where(i >= 0, i + frac * (j - i), j.astype(jnp.float32))
    # Exact hits of a reference quantile give exactly level j; XLA may compute frac = a / a as
    # a * (1 / a) < 1 inside a fusion, which truncation would turn into j - 1.
    lut = jnp.where(src_cdf >= x1, j.astype(jnp.float32), lut)
    # skimage writes the float result into a uint8 array: truncation.
    lut = jnp.clip(jnp.floor(lut), 0, 255).astype(jnp.uint8)
    return lut[src]


def match_histograms(image: jax.Array, reference: jax.Array) -> jax.Array:
    """Matches each RGB channel's histogram of `image` to `reference` (256-bin CDF matching).

    Equals `skimage.exposure.match_histograms(image, reference, channel_axis=-1)` per image up to
    float32 rounding: at most 1 grey level apart, and equal for almost all pixels (skimage uses
    float64). Matching an image to itself returns it unchanged. Jit-able.

    Args:
      image: uint8 [..., H, W, 3].
      reference: uint8 [..., Hr, Wr, 3], the same leading dims as `image`.

    Returns:
      uint8 [..., H, W, 3].
    """
    if image.ndim < 3 or image.shape[-1] != 3 or reference.ndim != image.ndim or reference.shape[-1] != 3:
        raise ValueError(
            f"match_histograms: expected image [..., H, W, 3] and reference [..., Hr, Wr, 3] of the same rank, "
            f"got {tuple(image.shape)} and {tuple(reference.shape)}"
        )
    if image.shape[:-3] != reference.shape[:-3]:
        raise ValueError(
            f"match_histograms: leading dims differ, {tuple(image.shape[:-3])} vs {tuple(reference.shape[:-3])}"
        )
    if image.dtype != jnp.uint8 or reference.dtype != jnp.uint8:
        raise ValueError(f"match_histograms: expected uint8 images, got {image.dtype} and {reference.dtype}")
    lead = image.shape[:-3]
    h, w = image.shape[-3:-1]
    src = jnp.asarray(image).reshape((-1, h * w, 3))
    ref = jnp.asarray(reference).reshape((src.shape[0], -1, 3))
    per_channel = jax.vmap(_match_channel, in_axes=(1, 1), out_axes=1)  # over channels
    out = jax.vmap(per_channel)(src, ref)  # over images
    return out.reshape(lead + (h, w, 3))


# --------------------------------------------------------------------------- intrinsics warp


def warp_to_camera(
    image: jax.Array,
    labels: jax.Array | None,
    K_target: Intrinsics,
    K_source: Intrinsics,
    source_hw: tuple[int, int],
    ignore_out_of_view: bool = True,
    fill: tuple[float, ...] | None = None,
) -> tuple[jax.Array, jax.Array | None]:
    """Renders a target-camera image as the source camera would see it (paper Eq. 7).

    I'(p_s) = I<K_T K_S^-1 p_s> for every pixel p_s of the source image size (constant depth).
    Images are sampled bilinearly, labels by nearest neighbour. With `ignore_out_of_view`, pixels
    whose sampling position lies outside the target image (`geometry.in_view`: [0, W-1] x [0, H-1]
    widened by 1e-3 px) get 0 (image) and 255 (labels); without it they are what the release's
    `grid_sample` gives: the image zero-padded (bilinear weights blend towards 0 within a pixel
    of the border), the labels border-padded (the nearest edge pixel's label).

    Args:
      image: [B, Ht, Wt, C] float.
      labels: [B, Ht, Wt] int, or None.
      K_target: intrinsics of `image`, fields [] or [B].
      K_source: intrinsics of the source camera at `source_hw`, fields [] or [B].
      source_hw: (Hs, Ws), static.
      ignore_out_of_view: static; False reproduces the release's padding.
      fill: without the view mask, the colour [C] that the zero padding blends towards (None:
        black). The release warps ImageNet-normalised images, whose zeros are the ImageNet mean
        colour: `fill=IMAGENET_MEAN` on [0, 1] images is that padding.

    Returns:
      image' [B, Hs, Ws, C] float32 and labels' [B, Hs, Ws] (labels' dtype) or None.
    """
    if image.ndim != 4:
        raise ValueError(f"warp_to_camera: image must be [B, H, W, C], got {tuple(image.shape)}")
    if labels is not None and labels.shape != image.shape[:3]:
        raise ValueError(f"warp_to_camera: labels must be {tuple(image.shape[:3])}, got {tuple(labels.shape)}")
    b, ht, wt, _ = image.shape
    hs, ws = source_hw
    grid = pixel_grid((hs, ws))

    def per_sample(field):
        field = jnp.asarray(field, jnp.float32)
        if field.ndim == 0:
            return field
        if field.shape not in ((b,), (1,)):
            raise ValueError(f"warp_to_camera: intrinsics fields must be [] or [{b}], got {field.shape}")
        return field[:, None, None]

    x = per_sample(K_target.fx) * (grid[None, ..., 0] - per_sample(K_source.cx)) / per_sample(K_source.fx)
    y = per_sample(K_target.fy) * (grid[None, ..., 1] - per_sample(K_source.cy)) / per_sample(K_source.fy)
    coords = jnp.stack([x + per_sample(K_target.cx), y + per_sample(K_target.cy)], axis=-1)
    coords = jnp.broadcast_to(coords, (b, hs, ws, 2))
    inside = in_view(coords, (ht, wt)) if ignore_out_of_view else True
    if fill is None:
        warped = jnp.where(inside, sample(image, coords, mode="bilinear", padding="zeros"), 0.0)
    else:  # zero padding of image - fill: what the release's normalised warp is, unnormalised
        base = jnp.asarray(fill, jnp.float32)
        warped = jnp.where(inside, sample(image - base, coords, mode="bilinear", padding="zeros")
                           + base, 0.0)
    if labels is None:
        return warped, None
    lab = sample(labels[..., None], coords, mode="nearest", padding="border")
    lab = jnp.where(inside, lab, jnp.asarray(IGNORE_LABEL, lab.dtype))[..., 0]
    return warped, lab


# --------------------------------------------------------------------------- colour jitter


def _grayscale(img: jax.Array) -> jax.Array:
    return (_GRAY[0] * img[..., 0] + _GRAY[1] * img[..., 1] + _GRAY[2] * img[..., 2])[..., None]


def _blend(img: jax.Array, other: jax.Array, ratio: jax.Array) -> jax.Array:
    return jnp.clip(ratio * img + (1.0 - ratio) * other, 0.0, 1.0)


def adjust_brightness(img: jax.Array, factor: jax.Array) -> jax.Array:
    """torchvision `adjust_brightness` on float [..., H, W, 3] in [0, 1]."""
    return _blend(img, jnp.zeros_like(img), factor)


def adjust_contrast(img: jax.Array, factor: jax.Array) -> jax.Array:
    """torchvision `adjust_contrast`: blend with the mean grey level of each image [H, W]."""
    mean = jnp.mean(_grayscale(img), axis=(-3, -2, -1), keepdims=True)
    return _blend(img, mean, factor)


def adjust_saturation(img: jax.Array, factor: jax.Array) -> jax.Array:
    """torchvision `adjust_saturation`: blend with the per-pixel grey level."""
    return _blend(img, _grayscale(img), factor)


def _rgb_to_hsv(img: jax.Array) -> jax.Array:
    # torchvision.transforms._functional_tensor._rgb2hsv, channel-last.
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    maxc = jnp.max(img, axis=-1)
    minc = jnp.min(img, axis=-1)
    eqc = maxc == minc
    cr = maxc - minc
    ones = jnp.ones_like(maxc)
    s = cr / jnp.where(eqc, ones, maxc)
    cr_divisor = jnp.where(eqc, ones, cr)
    rc = (maxc - r) / cr_divisor
    gc = (maxc - g) / cr_divisor
    bc = (maxc - b) / cr_divisor
    hr = (maxc == r) * (bc - gc)
    hg = ((maxc == g) & (maxc != r)) * (2.0 + rc - bc)
    hb = ((maxc != g) & (maxc != r)) * (4.0 + gc - rc)
    h = jnp.fmod((hr + hg + hb) / 6.0 + 1.0, 1.0)
    return jnp.stack([h, s, maxc], axis=-1)


def _hsv_to_rgb(img: jax.Array) -> jax.Array:
    # torchvision.transforms._functional_tensor._hsv2rgb, channel-last.
    h, s, v = img[..., 0], img[..., 1], img[..., 2]
    i = jnp.floor(h * 6.0)
    f = h * 6.0 - i
    i = i.astype(jnp.int32) % 6
    p = jnp.clip(v * (1.0 - s), 0.0, 1.0)
    q = jnp.clip(v * (1.0 - s * f), 0.0, 1.0)
    t = jnp.clip(v * (1.0 - s * (1.0 - f)), 0.0, 1.0)
    table = (
        (v, q, p, p, t, v),
        (t, v, v, q, p, p),
        (p, p, t, v, v, q),
    )
    return jnp.stack([jnp.select([i == k for k in range(6)], list(row)) for row in table], axis=-1)


def adjust_hue(img: jax.Array, factor: jax.Array) -> jax.Array:
    """torchvision `adjust_hue` (tensor implementation): h' = (h + factor) mod 1 in HSV."""
    hsv = _rgb_to_hsv(img)
    hsv = hsv.at[..., 0].set(jnp.mod(hsv[..., 0] + factor, 1.0))
    return _hsv_to_rgb(hsv)


class JitterParams(NamedTuple):
    """Parameters of one `color_jitter` draw per sample; each field [B] (order [B, 4])."""

    order: jax.Array
    brightness: jax.Array
    contrast: jax.Array
    saturation: jax.Array
    hue: jax.Array


def color_jitter_params(
    key: jax.Array, batch: int, *, brightness: float = 0.2, contrast: float = 0.2, saturation: float = 0.2,
    hue: float = 0.1,
) -> JitterParams:
    """Draws torchvision `ColorJitter.get_params` for `batch` samples.

    order: a random permutation of (brightness, contrast, saturation, hue) = (0, 1, 2, 3);
    brightness/contrast/saturation factors uniform in [max(0, 1 - v), 1 + v]; hue shift uniform in
    [-hue, hue].
    """
    for name, value in (("brightness", brightness), ("contrast", contrast), ("saturation", saturation)):
        if value < 0:
            raise ValueError(f"color_jitter: {name}={value} must be >= 0")
    if not 0 <= hue <= 0.5:
        raise ValueError(f"color_jitter: hue={hue} must be in [0, 0.5]")
    k_order, k_b, k_c, k_s, k_h = jax.random.split(key, 5)

    def uniform(k, lo, hi):
        return jax.random.uniform(k, (batch,), minval=lo, maxval=hi)

    order = jax.vmap(lambda k: jax.random.permutation(k, 4))(jax.random.split(k_order, batch))
    return JitterParams(
        order=order,
        brightness=uniform(k_b, max(0.0, 1 - brightness), 1 + brightness),
        contrast=uniform(k_c, max(0.0, 1 - contrast), 1 + contrast),
        saturation=uniform(k_s, max(0.0, 1 - saturation), 1 + saturation),
        hue=uniform(k_h, -hue, hue),
    )


def apply_color_jitter(
    images: jax.Array, params: JitterParams, *, enabled: tuple[bool, bool, bool, bool] = (True,) * 4
) -> jax.Array:
    """Applies drawn jitter parameters: the ops of sample b in the order `params.order[b]`.

    Args:
      images: float [B, ..., H, W, 3] in [0, 1]; all frames of a sample share its parameters
        (contrast uses the mean grey level of each frame, as torchvision on each frame).
      params: from `color_jitter_params`.
      enabled: static switch per op (brightness, contrast, saturation, hue); a disabled op is
        skipped like torchvision's `None` parameters.

    Returns:
      float32 images of the same shape, in [0, 1].
    """
    if images.ndim < 4 or images.shape[-1] != 3:
        raise ValueError(f"color_jitter: images must be [B, ..., H, W, 3], got {tuple(images.shape)}")
    ops = (adjust_brightness, adjust_contrast, adjust_saturation, adjust_hue)

    def one(img, order, factors):
        branches = [(lambda x, k=k: ops[k](x, factors[k])) if enabled[k] else (lambda x: x) for k in range(4)]
        # A loop (not 4 unrolled switches) so that the four ops are compiled once, not four times.
        return jax.lax.fori_loop(0, 4, lambda position, x: jax.lax.switch(order[position], branches, x), img)

    factors = jnp.stack([params.brightness, params.contrast, params.saturation, params.hue], axis=-1)
    return jax.vmap(one)(images.astype(jnp.float32), params.order, factors)


def color_jitter(
    key: jax.Array,
    images: jax.Array,
    *,
    brightness: float = 0.2,
    contrast: float = 0.2,
    saturation: float = 0.2,
    hue: float = 0.1,
) -> jax.Array:
    """torchvision `ColorJitter` with one random draw per sample, shared by all its frames.

    Args:
      key: PRNG key (all randomness).
      images: float [B, ..., H, W, 3] in [0, 1] (e.g. [B, 3 frames, H, W, 3]).
      brightness, contrast, saturation: factor ranges [max(0, 1 - v), 1 + v]; 0 disables the op.
      hue: shift range [-hue, hue], 0 <= hue <= 0.5; 0 disables the op.

    Returns:
      float32 [B, ..., H, W, 3] in [0, 1].
    """
    if images.ndim < 4 or images.shape[-1] != 3:
        raise ValueError(f"color_jitter: images must be [B, ..., H, W, 3], got {tuple(images.shape)}")
    params = color_jitter_params(
        key, images.shape[0], brightness=brightness, contrast=contrast, saturation=saturation, hue=hue
    )
    enabled = (brightness > 0, contrast > 0, saturation > 0, hue > 0)
    return apply_color_jitter(images, params, enabled=enabled)


# --------------------------------------------------------------------------- flips


class Flipped(NamedTuple):
    """Result of `flip_horizontal`; fields that were not given are None / ()."""

    images: jax.Array
    maps: tuple[jax.Array, ...]
    labels: tuple[jax.Array, ...]
    offsets: jax.Array | None
    intrinsics: Intrinsics | None


def flip_horizontal(
    images: jax.Array,
    *,
    maps: tuple[jax.Array, ...] = (),
    labels: tuple[jax.Array, ...] = (),
    offsets: jax.Array | None = None,
    intrinsics: Intrinsics | None = None,
) -> Flipped:
    """Mirrors a sample left-right, keeping its annotations and camera consistent.

    The width W is that of `images`. Deterministic: choose per sample with `jnp.where` / `lax.cond`.

    Args:
      images: [..., H, W, C] (frames, any dtype).
      maps: channel-last maps [..., H, W, C'] (depth, centre heatmaps), flipped like images.
      labels: maps without a channel axis [..., H, W] (semantic, instance ids, pixel weights).
      offsets: [..., H, W, 2] (y, x) offsets to the instance centre; flipped and x negated.
      intrinsics: camera of `images`; cx' = (W - 1) - cx.

    Returns:
      `Flipped` with the same shapes and dtypes.
    """
    if images.ndim < 3:
        raise ValueError(f"flip_horizontal: images must be [..., H, W, C], got {tuple(images.shape)}")
    h, w = images.shape[-3:-1]
    for m in maps:
        if m.ndim < 3 or m.shape[-3:-1] != (h, w):
            raise ValueError(f"flip_horizontal: maps must be [..., {h}, {w}, C], got {tuple(m.shape)}")
    for lab in labels:
        if lab.ndim < 2 or lab.shape[-2:] != (h, w):
            raise ValueError(f"flip_horizontal: labels must be [..., {h}, {w}], got {tuple(lab.shape)}")
    if offsets is not None and (offsets.ndim < 3 or offsets.shape[-3:] != (h, w, 2)):
        raise ValueError(f"flip_horizontal: offsets must be [..., {h}, {w}, 2], got {tuple(offsets.shape)}")
    flipped_offsets = None
    if offsets is not None:
        flipped_offsets = jnp.flip(offsets, axis=-2) * jnp.asarray([1, -1], offsets.dtype)
    return Flipped(
        images=jnp.flip(images, axis=-2),
        maps=tuple(jnp.flip(m, axis=-2) for m in maps),
        labels=tuple(jnp.flip(lab, axis=-1) for lab in labels),
        offsets=flipped_offsets,
        intrinsics=None if intrinsics is None else intrinsics.flip_horizontal(w),
    )


# --------------------------------------------------------------------------- mix masks


def cutmix_mask(key: jax.Array, hw: tuple[int, int], *, rows: int = 2, cols: int = 4,
                num_cells: int = 2, exact_cells: bool = True) -> jax.Array:
    """Grid cut-mix mask: `num_cells` distinct cells of a rows x cols grid, chosen from `key`.

    With `exact_cells`, row r covers the pixel rows y with floor(y * rows / H) == r (likewise
    columns), so the cells tile the image exactly for any H >= rows, W >= cols. Without it, the
    release's cells: with ch = H // rows, row r covers r*ch <= y < (r+1)*ch - 1 (an exclusive
    bound used as an inclusive one: one pixel short at the bottom and the right of every cell, and
    the H % rows last rows never pasted); likewise columns.

    Returns:
      bool [H, W], True on the chosen cells.
    """
    h, w = hw
    if rows < 1 or cols < 1 or h < rows or w < cols:
        raise ValueError(f"cutmix_mask: a {rows}x{cols} grid does not fit an image of {h}x{w}")
    if not 1 <= num_cells <= rows * cols:
        raise ValueError(f"cutmix_mask: num_cells={num_cells} must be in [1, {rows * cols}]")
    if exact_cells:
        row, col = np.arange(h) * rows // h, np.arange(w) * cols // w
    else:
        row, col = _release_cells(h, rows), _release_cells(w, cols)
    cell = np.where((row[:, None] < 0) | (col[None, :] < 0), -1, row[:, None] * cols + col[None, :])
    chosen = jax.random.choice(key, rows * cols, (num_cells,), replace=False)
    return jnp.any(jnp.asarray(cell)[..., None] == chosen, axis=-1)


def _release_cells(n: int, parts: int) -> np.ndarray:
    """int [n]: the release's cell index of each pixel along one axis, -1 where no cell covers it."""
    size = n // parts
    index = np.arange(n) // size
    return np.where((np.arange(n) % size < size - 1) & (index < parts), index, -1)


def classmix_mask(key: jax.Array, labels: jax.Array, *, num_classes: int = 14) -> jax.Array:
    """DACS class-mix mask: the pixels of ceil(n / 2) of the n classes present in `labels`.

    Classes are chosen uniformly without replacement from `key`; void pixels (255 or any id outside
    [0, num_classes)) are never selected and do not count as a class.

    Args:
      labels: int [H, W].

    Returns:
      bool [H, W].
    """
    if labels.ndim != 2:
        raise ValueError(f"classmix_mask: labels must be [H, W], got {tuple(labels.shape)}")
    labels = labels.astype(jnp.int32)
    valid = (labels >= 0) & (labels < num_classes)
    safe = jnp.where(valid, labels, num_classes)
    present = jnp.bincount(safe.reshape(-1), length=num_classes + 1)[:num_classes] > 0
    n = jnp.sum(present)
    scores = jnp.where(present, jax.random.uniform(key, (num_classes,)), 2.0)
    rank = jnp.argsort(jnp.argsort(scores))
    chosen = present & (rank < (n + 1) // 2)
    return jnp.append(chosen, False)[safe]


def to_float(images: jax.Array) -> jax.Array:
    """uint8 -> float32 in [0, 1] (floats pass through)."""
    if images.dtype == jnp.uint8:
        return images.astype(jnp.float32) / 255.0
    return images.astype(jnp.float32)


def to_uint8(images: jax.Array) -> jax.Array:
    return jnp.clip(jnp.round(images * 255.0), 0, 255).astype(jnp.uint8)


def jitter_triplets(key: jax.Array, triplets: jax.Array, s: ColorJitterConfig) -> jax.Array:
    """float [B, 3, H, W, 3] -> same; one set of factors per sample, shared by its frames."""
    return color_jitter(key, triplets, brightness=s.brightness, contrast=s.contrast,
                                  saturation=s.saturation, hue=s.hue)


def match_triplets(triplets: jax.Array, references: jax.Array, jointly: bool = False) -> jax.Array:
    """Histogram-matches each uint8 triplet [B, 3, H, W, 3] to a reference image [B, Hr, Wr, 3].

    Each frame is matched to the reference on its own (the release: skimage's match_histograms
    per frame). With `jointly` the three frames are matched as one image (stacked along the
    height), so that they all receive the same intensity mapping.
    """
    b, f, h, w, c = triplets.shape
    if jointly:
        stacked = triplets.reshape(b, f * h, w, c)
        return match_histograms(stacked, references).reshape(b, f, h, w, c)
    return match_histograms(
        triplets, jnp.broadcast_to(references[:, None], (b, f) + references.shape[1:]))

