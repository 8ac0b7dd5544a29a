"""Training losses: photometric reconstruction (SSIM + L1, auto-masked), smoothness, bootstrapped CE,
center/offset, and the warm start's optional supervised depth and pose terms (not in the paper).

Reduction policy: the depth losses (`photometric_loss`, `smoothness_loss`) return one value per
sample, shape [B], so that the caller can weight batch slots (zero-weight slots, per-triplet
averaging); the segmentation losses (`bootstrapped_cross_entropy`, `center_loss`, `offset_loss`)
and the supervised terms (`supervised_depth_loss`, `supervised_pose_loss`) return scalars reduced
over the whole batch exactly as documented on each function. Images are float32 in [0, 1]
(SSIM's constants assume that range).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from codeps_jax.config import PhotometricConfig
from codeps_jax.method.geometry import Intrinsics, intrinsics, warp_frame
from codeps_jax.models.codeps import normalize_imagenet

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
SSIM_WEIGHT = 0.85
# Scale of the Gaussian tie-break noise added to the identity (unwarped) errors (Monodepth2).
IDENTITY_NOISE = 1e-5


def _check(x: jax.Array, ndim: int, last: int | None, what: str) -> None:
    if x.ndim != ndim or (last is not None and x.shape[-1] != last):
        want = f"rank {ndim}" + (f" with last dim {last}" if last is not None else "")
        raise ValueError(f"{what}: expected {want}, got shape {tuple(x.shape)}")


def _avg_pool3(x: jax.Array) -> jax.Array:
    """3x3 mean with reflection padding 1 over axes (1, 2) of [B, H, W, C]; same size out."""
    p = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")
    total = jax.lax.reduce_window(p, 0.0, jax.lax.add, (1, 3, 3, 1), (1, 1, 1, 1), "VALID")
    return total / 9.0


def ssim(x: jax.Array, y: jax.Array) -> jax.Array:
    """Per-pixel structural dissimilarity, exactly Monodepth2's `SSIM` module.

    Reflection pad 1, 3x3 average pooling, C1 = 0.01^2, C2 = 0.03^2; returns
    clamp((1 - SSIM) / 2, 0, 1).

    Args:
      x, y: [B, H, W, C] float in [0, 1], H, W >= 2 (reflection padding).

    Returns:
      [B, H, W, C] float32 in [0, 1]; 0 where x == y. No reduction.
    """
    _check(x, 4, None, "ssim x")
    if x.shape != y.shape:
        raise ValueError(f"ssim: shapes differ, {tuple(x.shape)} vs {tuple(y.shape)}")
    if min(x.shape[1:3]) < 2:
        raise ValueError(f"ssim: needs H, W >= 2 for reflection padding, got {tuple(x.shape)}")
    x, y = x.astype(jnp.float32), y.astype(jnp.float32)
    mu_x, mu_y = _avg_pool3(x), _avg_pool3(y)
    sigma_x = _avg_pool3(x * x) - mu_x**2
    sigma_y = _avg_pool3(y * y) - mu_y**2
    sigma_xy = _avg_pool3(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return jnp.clip((1 - num / den) / 2, 0.0, 1.0)


def reconstruction_error(pred: jax.Array, target: jax.Array) -> jax.Array:
    """Monodepth2's photometric error 0.85 * mean_c SSIM + 0.15 * mean_c |pred - target|.

    Args:
      pred, target: [B, H, W, C] float in [0, 1].

    Returns:
      [B, H, W, 1] float32 >= 0. No reduction over pixels.
    """
    _check(pred, 4, None, "reconstruction_error pred")
    if pred.shape != target.shape:
        raise ValueError(f"reconstruction_error: shapes differ, {tuple(pred.shape)} vs {tuple(target.shape)}")
    l1 = jnp.mean(jnp.abs(pred.astype(jnp.float32) - target.astype(jnp.float32)), axis=-1, keepdims=True)
    dssim = jnp.mean(ssim(pred, target), axis=-1, keepdims=True)
    return SSIM_WEIGHT * dssim + (1.0 - SSIM_WEIGHT) * l1


def _area_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] averaging weights of torch's adaptive average pooling (mode="area")."""
    m = np.zeros((n_out, n_in), np.float32)
    for i in range(n_out):
        start, end = (i * n_in) // n_out, -((-(i + 1) * n_in) // n_out)
        m[i, start:end] = 1.0 / (end - start)
    return m


def resize_area(x: jax.Array, hw: tuple[int, int]) -> jax.Array:
    """Downsizes [B, H, W, C] to [B, h, w, C] like torch `F.interpolate(mode="area")`.

    Each output pixel is the mean of its input window [floor(i H/h), ceil((i+1) H/h)) (same for
    x); for integer factors that is plain block averaging.
    """
    _check(x, 4, None, "resize_area x")
    b, h, w, c = x.shape
    nh, nw = hw
    if (nh, nw) == (h, w):
        return x.astype(jnp.float32)
    x = x.astype(jnp.float32)
    if h % nh == 0 and w % nw == 0:
        return x.reshape(b, nh, h // nh, nw, w // nw, c).mean(axis=(2, 4))
    return jnp.einsum("ih,bhwc,jw->bijc", _area_matrix(h, nh), x, _area_matrix(w, nw))


def resize_bilinear(x: jax.Array, hw: tuple[int, int]) -> jax.Array:
    """Downsizes [B, H, W, C] to [B, h, w, C] like torch `F.interpolate(mode="bilinear",
    align_corners=False)` without antialiasing.

    Output pixel i samples the input at the half-pixel position (i + 0.5) H/h - 0.5 (same for x)
    with linear interpolation between its two nearest input pixels; for h <= H those positions
    lie inside the image, so no edge clamping is involved. For an exact factor 2 this is 2x2 block
    averaging (`resize_area`); for factor 2^s, s >= 2, it averages only the middle 2x2 pixels of
    each 2^s x 2^s block. `jax.image.resize(method="linear", antialias=False)` implements exactly
    this rule.
    """
    _check(x, 4, None, "resize_bilinear x")
    b, h, w, c = x.shape
    x = x.astype(jnp.float32)
    if tuple(hw) == (h, w):
        return x
    if hw[0] > h or hw[1] > w:
        raise ValueError(f"resize_bilinear: only downsizes, got {(h, w)} -> {tuple(hw)}")
    return jax.image.resize(x, (b, *hw, c), method="linear", antialias=False)


_DOWNSCALERS = {"bilinear": resize_bilinear, "area": resize_area}


def photometric_loss(
    target: jax.Array,
    neighbours: jax.Array,
    depth: jax.Array,
    K: Intrinsics,
    T: jax.Array,
    key: jax.Array,
    *,
    num_scales: int = 5,
    downscale: str = "bilinear",
) -> jax.Array:
    """Multi-scale auto-masked minimum reprojection loss (Monodepth2), per sample.

    For each scale s = 0 .. num_scales-1, at size (H_s, W_s) = (H // 2^s, W // 2^s):
      depth_s, target_s, neighbours_s = the full-resolution inputs downsized to (H_s, W_s) by
        `resize_bilinear` (downscale="bilinear", the release) or `resize_area` ("area");
      K_s = K.rescale((H, W), (H_s, W_s));
      e_j = reconstruction_error(warp_frame(neighbour_j, depth_s, K_s, T_j), target_s), j = 0, 1;
      i_j = reconstruction_error(neighbour_j, target_s) + 1e-5 * N(0, 1) (noise from `key`);
      l_s = mean over pixels of min(e_0, e_1, i_0, i_1)                            -> [B].
    loss = sum_s l_s / 2^s / num_scales                                             -> [B].

    Args:
      target: [B, H, W, 3] float in [0, 1], frame t.
      neighbours: [B, 2, H, W, 3] float in [0, 1], frames (t-1, t+1).
      depth: [B, H, W, 1] float > 0, full-resolution depth of frame t.
      K: intrinsics at (H, W), fields [] or [B].
      T: [B, 2, 4, 4], transforms from frame t to each neighbour (same order as `neighbours`).
      key: PRNG key for the tie-break noise.
      num_scales: number of scales; H // 2^(num_scales-1) and W // ... must be >= 2.
      downscale: "bilinear" (torch bilinear, align_corners=False, no antialiasing, as the release)
        or "area" (block averaging); static.

    Returns:
      [B] float32 >= 0 (up to the 1e-5 noise), differentiable in depth and T.
    """
    _check(target, 4, 3, "photometric_loss target")
    _check(neighbours, 5, 3, "photometric_loss neighbours")
    _check(depth, 4, 1, "photometric_loss depth")
    _check(T, 4, None, "photometric_loss T")
    b, h, w, _ = target.shape
    if neighbours.shape != (b, 2, h, w, 3):
        raise ValueError(f"photometric_loss: neighbours must be {(b, 2, h, w, 3)}, got {tuple(neighbours.shape)}")
    if depth.shape != (b, h, w, 1):
        raise ValueError(f"photometric_loss: depth must be {(b, h, w, 1)}, got {tuple(depth.shape)}")
    if T.shape != (b, 2, 4, 4):
        raise ValueError(f"photometric_loss: T must be {(b, 2, 4, 4)}, got {tuple(T.shape)}")
    if num_scales < 1:
        raise ValueError(f"photometric_loss: num_scales must be >= 1, got {num_scales}")
    if min(h, w) >> (num_scales - 1) < 2:
        raise ValueError(f"photometric_loss: image {h}x{w} too small for {num_scales} scales (coarsest side < 2)")
    if downscale not in _DOWNSCALERS:
        raise ValueError(f"photometric_loss: downscale must be one of {sorted(_DOWNSCALERS)}, got {downscale!r}")
    resize = _DOWNSCALERS[downscale]

    def repeat_per_neighbour(field):  # [] or [B] -> [] or [B*2], sample-major like the reshape below
        field = jnp.asarray(field)
        return jnp.repeat(field, 2, axis=0) if field.ndim == 1 else field

    # Both neighbours go through one warp and one error computation (batch B*2, sample-major),
    # which keeps the traced graph small: 5 scales x 1 warp instead of 5 x 2.
    K2 = jax.tree.map(repeat_per_neighbour, K)
    T2 = T.reshape(b * 2, 4, 4)
    sizes = [(h >> s, w >> s) for s in range(num_scales)]
    # One draw for all scales: each jax.random call is a threefry kernel that is slow to compile.
    noise_all = IDENTITY_NOISE * jax.random.normal(key, (b * 2 * sum(hs * ws for hs, ws in sizes),))
    offset = 0
    total = jnp.zeros((b,), jnp.float32)
    for s, hw in enumerate(sizes):
        tgt = resize(target, hw)
        dep = resize(depth, hw)
        nbs = resize(neighbours.reshape((b * 2, h, w, 3)), hw)
        warped, _ = warp_frame(nbs, jnp.repeat(dep, 2, axis=0), K2.rescale((h, w), hw), T2)
        preds = jnp.concatenate([warped, nbs], axis=0)  # [2 (warped, identity) * B * 2, h, w, 3]
        errors = reconstruction_error(preds, jnp.tile(jnp.repeat(tgt, 2, axis=0), (2, 1, 1, 1)))
        errors = errors.reshape(2, b, 2, *hw)
        size = b * 2 * hw[0] * hw[1]
        errors = errors.at[1].add(noise_all[offset : offset + size].reshape(errors.shape[1:]))
        offset += size
        per_pixel = jnp.min(errors, axis=(0, 2))  # over {2 warped, 2 identity}
        total = total + jnp.mean(per_pixel, axis=(1, 2)) / (2.0**s)
    return total / num_scales


def smoothness_loss(disp: jax.Array, image: jax.Array) -> jax.Array:
    """Edge-aware smoothness of mean-normalised disparity (Monodepth2 `get_smooth_loss`), per sample.

    d = disp / (mean_hw(disp) + 1e-7); loss = mean |dx d| e^{-mean_c |dx I|} + mean |dy d| e^{-mean_c |dy I|},
    means over the pixels of each sample.

    Args:
      disp: [B, H, W, 1] float (disparity), H, W >= 2.
      image: [B, H, W, 3] float in [0, 1].

    Returns:
      [B] float32 >= 0.
    """
    _check(disp, 4, 1, "smoothness_loss disp")
    _check(image, 4, 3, "smoothness_loss image")
    if disp.shape[:3] != image.shape[:3]:
        raise ValueError(f"smoothness_loss: disp {tuple(disp.shape)} and image {tuple(image.shape)} differ in B, H, W")
    disp = disp.astype(jnp.float32)
    image = image.astype(jnp.float32)
    d = disp / (jnp.mean(disp, axis=(1, 2), keepdims=True) + 1e-7)
    gdx = jnp.abs(d[:, :, :-1] - d[:, :, 1:])
    gdy = jnp.abs(d[:, :-1] - d[:, 1:])
    gix = jnp.mean(jnp.abs(image[:, :, :-1] - image[:, :, 1:]), axis=-1, keepdims=True)
    giy = jnp.mean(jnp.abs(image[:, :-1] - image[:, 1:]), axis=-1, keepdims=True)
    return jnp.mean(gdx * jnp.exp(-gix), axis=(1, 2, 3)) + jnp.mean(gdy * jnp.exp(-giy), axis=(1, 2, 3))


def bootstrapped_cross_entropy(
    logits: jax.Array,
    labels: jax.Array,
    pixel_weights: jax.Array,
    *,
    top_k_fraction: float = 0.2,
    on_probabilities: bool = False,
) -> jax.Array:
    """Cross-entropy with hard pixel mining (Panoptic-DeepLab `DeepLabCE`).

    l = pixel_weight * CE(logits, label) per pixel, 0 where the label is void (255, or any value
    outside [0, C)); the result is the mean of the k = int(top_k_fraction * B*H*W) largest l over
    the whole batch (void pixels count in B*H*W, as in the release).

    Args:
      logits: [B, H, W, C] float.
      labels: [B, H, W] int, class ids in [0, C) or 255 (ignored).
      pixel_weights: [B, H, W] float >= 0.
      top_k_fraction: fraction in (0, 1] of pixels kept; static.
      on_probabilities: apply CE to softmax(logits) (the release's double softmax).

    Returns:
      scalar float32 >= 0.

    Raises:
      ValueError: wrong ranks/shapes, or k < 1 or k > B*H*W.
    """
    _check(logits, 4, None, "bootstrapped_cross_entropy logits")
    _check(labels, 3, None, "bootstrapped_cross_entropy labels")
    if labels.shape != logits.shape[:3] or pixel_weights.shape != logits.shape[:3]:
        raise ValueError(
            "bootstrapped_cross_entropy: labels and pixel_weights must be "
            f"{tuple(logits.shape[:3])}, got {tuple(labels.shape)} and {tuple(pixel_weights.shape)}"
        )
    if not jnp.issubdtype(labels.dtype, jnp.integer):
        raise ValueError(f"bootstrapped_cross_entropy: labels must be integer, got {labels.dtype}")
    num_pixels = int(np.prod(labels.shape))
    k = int(top_k_fraction * num_pixels)
    if k < 1 or k > num_pixels:
        raise ValueError(
            f"bootstrapped_cross_entropy: top_k_fraction={top_k_fraction} keeps k={k} of {num_pixels} pixels; "
            "need 1 <= k <= B*H*W"
        )
    num_classes = logits.shape[-1]
    x = logits.astype(jnp.float32)
    if on_probabilities:
        x = jax.nn.softmax(x, axis=-1)
    log_probs = jax.nn.log_softmax(x, axis=-1)
    labels = labels.astype(jnp.int32)
    valid = (labels >= 0) & (labels < num_classes)
    safe = jnp.where(valid, labels, 0)
    ce = -jnp.take_along_axis(log_probs, safe[..., None], axis=-1)[..., 0]
    losses = jnp.where(valid, ce * pixel_weights.astype(jnp.float32), 0.0)
    if k == num_pixels:
        return jnp.mean(losses)
    top, _ = jax.lax.top_k(losses.reshape(-1), k)
    return jnp.mean(top)


def _weighted_mean(per_pixel: jax.Array, weights: jax.Array, weighted: bool) -> jax.Array:
    """per_pixel [B, H, W, C], weights [B, H, W] -> scalar (see center_loss / offset_loss)."""
    if not weighted:
        return jnp.mean(per_pixel)
    w = weights.astype(jnp.float32)
    total_w = jnp.sum(w)
    # Panoptic-DeepLab: loss.sum() / weights.sum(), and 0 when no pixel has weight.
    return jnp.sum(per_pixel * w[..., None]) / jnp.where(total_w > 0, total_w, 1.0)


def center_loss(pred: jax.Array, target: jax.Array, weights: jax.Array, *, weighted: bool = True) -> jax.Array:
    """MSE of the instance-centre heatmap.

    weighted=True: sum(w (pred - target)^2) / sum(w) (0 if sum(w) == 0), Panoptic-DeepLab;
    weighted=False: mean((pred - target)^2) over all B*H*W pixels (the release).

    Args:
      pred, target: [B, H, W, 1] float.
      weights: [B, H, W] float >= 0.

    Returns:
      scalar float32 >= 0.
    """
    _check(pred, 4, 1, "center_loss pred")
    if target.shape != pred.shape or weights.shape != pred.shape[:3]:
        raise ValueError(
            f"center_loss: target must be {tuple(pred.shape)} and weights {tuple(pred.shape[:3])}, "
            f"got {tuple(target.shape)} and {tuple(weights.shape)}"
        )
    per_pixel = jnp.square(pred.astype(jnp.float32) - target.astype(jnp.float32))
    return _weighted_mean(per_pixel, weights, weighted)


def offset_loss(pred: jax.Array, target: jax.Array, weights: jax.Array, *, weighted: bool = True) -> jax.Array:
    """L1 of the (y, x) offsets to the instance centre.

    weighted=True: sum over pixels and both channels of w |pred - target|, divided by sum(w) over
    pixels (0 if sum(w) == 0), Panoptic-DeepLab; weighted=False: mean |pred - target| over all
    B*H*W*2 elements (the release).

    Args:
      pred, target: [B, H, W, 2] float.
      weights: [B, H, W] float >= 0.

    Returns:
      scalar float32 >= 0.
    """
    _check(pred, 4, 2, "offset_loss pred")
    if target.shape != pred.shape or weights.shape != pred.shape[:3]:
        raise ValueError(
            f"offset_loss: target must be {tuple(pred.shape)} and weights {tuple(pred.shape[:3])}, "
            f"got {tuple(target.shape)} and {tuple(weights.shape)}"
        )
    per_pixel = jnp.abs(pred.astype(jnp.float32) - target.astype(jnp.float32))
    return _weighted_mean(per_pixel, weights, weighted)


def supervised_depth_loss(pred: jax.Array, target: jax.Array, *, min_depth: float = 0.1,
                          max_depth: float = 100.0) -> jax.Array:
    """Mean |log pred - log target| over the pixels with known depth (not in the paper).

    An optional pretraining term for sources that carry true depth (the synthetic world): it gives
    a network from random weights metric depth in the few hundred steps a CPU demo can afford,
    where the photometric loss alone needs thousands (docs/notes/synthetic_study.md). The target is
    clipped to the network's range [min_depth, max_depth].

    Args:
      pred: [B, H, W, 1] predicted depth, metres (> 0).
      target: [B, H, W] true depth, metres; 0 where unknown (sky).

    Returns:
      scalar float32 >= 0 (0 when no pixel has depth).
    """
    _check(pred, 4, 1, "supervised_depth_loss pred")
    if target.shape != pred.shape[:3]:
        raise ValueError(f"supervised_depth_loss: target must be {tuple(pred.shape[:3])}, "
                         f"got {tuple(target.shape)}")
    valid = (target > 0).astype(jnp.float32)
    gt = jnp.clip(target.astype(jnp.float32), min_depth, max_depth)
    err = jnp.abs(jnp.log(pred[..., 0].astype(jnp.float32)) - jnp.log(gt))
    n = jnp.sum(valid)
    return jnp.sum(err * valid) / jnp.where(n > 0, n, 1.0)


def supervised_pose_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
    """Mean |pred - target| over the rotation and translation entries of relative poses (not in
    the paper; the pose counterpart of `supervised_depth_loss`, for sources whose camera motion is
    known).

    Args:
      pred, target: [B, 2, 4, 4] transforms from camera t to cameras t-1 and t+1 (translation in
        metres).

    Returns:
      scalar float32 >= 0.
    """
    if pred.ndim != 4 or pred.shape[-2:] != (4, 4) or target.shape != pred.shape:
        raise ValueError(f"supervised_pose_loss: pred and target must both be [B, 2, 4, 4], got "
                         f"{tuple(pred.shape)} and {tuple(target.shape)}")
    d = pred[..., :3, :].astype(jnp.float32) - target[..., :3, :].astype(jnp.float32)
    return jnp.mean(jnp.abs(d))


def photometric_and_smoothness(frames: jax.Array, depth: jax.Array, disp: jax.Array,
                               k: jax.Array, poses: jax.Array, key: jax.Array,
                               s: PhotometricConfig) -> tuple[jax.Array, jax.Array]:
    """Per-sample photometric and smoothness losses of triplets.

    Args:
      frames: float [B, 3, H, W, 3] in [0, 1], order (t-1, t, t+1): the images the losses
        compare (the colour-jittered network inputs or the plain frames, as the caller chooses;
        `PhotometricConfig.jittered_targets`).
      depth, disp: float [B, H, W, 1] predicted for frame t.
      k: float [B, 4] intrinsics; poses: float [B, 2, 4, 4] (t->t-1, t->t+1).
    Returns:
      (photometric [B], smoothness [B]).
    """
    if s.on_normalized:  # the release feeds ImageNet-normalised images to the loss
        frames = normalize_imagenet(frames)
    target = frames[:, 1]
    neighbours = jnp.stack([frames[:, 0], frames[:, 2]], axis=1)
    pe = photometric_loss(target, neighbours, depth, intrinsics(k), poses, key,
                                 num_scales=s.num_scales, downscale=s.downscale)
    sm = smoothness_loss(disp, target)
    return pe, sm

