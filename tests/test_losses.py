"""Tests of codeps_jax.method.losses against Monodepth2 / Panoptic-DeepLab formulations written in torch and numpy."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codeps_jax.method import losses
from codeps_jax.method.geometry import Intrinsics

SETTINGS = settings(max_examples=25, deadline=None)
B, H, W = 2, 16, 32


def _camera():
    return Intrinsics.from_values([20.0, 24.0], [19.0, 22.0], [15.3, 16.1], [7.4, 7.9])


def _random_poses(rng):
    """[B, 2, 4, 4]: small random rotations about y and translations."""
    T = np.tile(np.eye(4, dtype=np.float32), (B, 2, 1, 1))
    for b in range(B):
        for j in range(2):
            a = rng.uniform(-0.05, 0.05)
            T[b, j, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
            T[b, j, :3, 3] = rng.uniform(-0.3, 0.3, size=3)
    return T


def _smooth_images(rng, shape):
    """Smooth random images (so that warps change them gradually)."""
    yy, xx = np.meshgrid(np.linspace(0, 1, shape[-3]), np.linspace(0, 1, shape[-2]), indexing="ij")
    out = np.zeros(shape, np.float32)
    for idx in np.ndindex(*shape[:-3], shape[-1]):
        f = rng.uniform(1, 6, size=2)
        ph = rng.uniform(0, 6, size=2)
        out[idx[:-1] + (..., idx[-1])] = 0.5 + 0.25 * np.sin(f[0] * 6 * xx + ph[0]) * np.cos(f[1] * 4 * yy + ph[1])
    return out + rng.uniform(0, 0.05, size=shape).astype(np.float32)


_photometric = jax.jit(losses.photometric_loss, static_argnames=("num_scales", "downscale"))


# --------------------------------------------------------------------------- torch references


def _torch():
    return pytest.importorskip("torch")


def _torch_ssim(x, y):
    """Monodepth2 layers.SSIM, verbatim in torch (NCHW)."""
    torch = _torch()
    nn = torch.nn
    pool = nn.AvgPool2d(3, 1)
    refl = nn.ReflectionPad2d(1)
    c1, c2 = 0.01**2, 0.03**2
    x, y = refl(x), refl(y)
    mu_x, mu_y = pool(x), pool(y)
    sigma_x = pool(x**2) - mu_x**2
    sigma_y = pool(y**2) - mu_y**2
    sigma_xy = pool(x * y) - mu_x * mu_y
    n = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    d = (mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def _torch_reprojection(pred, target):
    """Monodepth2 compute_reprojection_loss (NCHW)."""
    l1 = (target - pred).abs().mean(1, True)
    return 0.85 * _torch_ssim(pred, target).mean(1, True) + 0.15 * l1


def _torch_downscale(x, hw, mode):
    """The release's pyramid level: F.interpolate straight from full resolution (NCHW)."""
    f = _torch().nn.functional
    if mode == "bilinear":
        return f.interpolate(x, size=hw, mode="bilinear", align_corners=False, antialias=False)
    return f.interpolate(x, size=hw, mode="area")


def _torch_photometric(target, neighbours, depth, K, T, num_scales, mode):
    """Monodepth2's BackprojectDepth / Project3D / grid_sample(border) loss with downscaled depth,
    the pyramid made by `_torch_downscale(..., mode)`."""
    torch = _torch()
    f = torch.nn.functional
    nchw = lambda a: torch.from_numpy(np.ascontiguousarray(a)).permute(0, 3, 1, 2).double()  # noqa: E731
    tgt_full, dep_full = nchw(target), nchw(depth)
    nbs_full = [nchw(neighbours[:, j]) for j in range(2)]
    Kfull = torch.from_numpy(np.asarray(K.matrix(), np.float64))
    total = torch.zeros(B, dtype=torch.float64)
    for s in range(num_scales):
        h, w = H >> s, W >> s
        tgt = _torch_downscale(tgt_full, (h, w), mode)
        dep = _torch_downscale(dep_full, (h, w), mode)
        Ks = Kfull.clone()
        Ks[:, 0, :] *= w / W
        Ks[:, 1, :] *= h / H
        Ks[:, 2, :] = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        ys, xs = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
        pix = torch.stack([xs.flatten(), ys.flatten(), torch.ones(h * w, dtype=torch.long)]).double()
        cam = torch.linalg.inv(Ks) @ pix * dep.view(B, 1, -1)
        errors = []
        for j in range(2):
            nb = _torch_downscale(nbs_full[j], (h, w), mode)
            Tj = torch.from_numpy(T[:, j].astype(np.float64))
            p = Ks @ (Tj[:, :3, :3] @ cam + Tj[:, :3, 3:])
            uv = p[:, :2] / (p[:, 2:3] + 1e-7)
            grid = torch.stack([uv[:, 0] / (w - 1) * 2 - 1, uv[:, 1] / (h - 1) * 2 - 1], -1).view(B, h, w, 2)
            warped = f.grid_sample(nb, grid, padding_mode="border", align_corners=True)
            errors.append(_torch_reprojection(warped, tgt))
            errors.append(_torch_reprojection(nb, tgt))
        per_pixel = torch.cat(errors, 1).min(1).values
        total += per_pixel.mean((1, 2)) / 2**s
    return (total / num_scales).numpy()


# --------------------------------------------------------------------------- SSIM / reconstruction


def test_ssim_of_an_image_with_itself_is_zero():
    x = np.random.default_rng(0).uniform(size=(2, 6, 7, 3)).astype(np.float32)
    np.testing.assert_allclose(losses.ssim(x, x), 0.0, atol=1e-7)
    assert float(jnp.max(losses.ssim(x, 1.0 - x))) > 0.1


def test_ssim_and_reconstruction_error_match_monodepth2():
    torch = _torch()
    rng = np.random.default_rng(1)
    x, y = rng.uniform(size=(2, 2, 6, 9, 3)).astype(np.float32)
    tx, ty = (torch.from_numpy(a).permute(0, 3, 1, 2) for a in (x, y))
    np.testing.assert_allclose(losses.ssim(x, y), _torch_ssim(tx, ty).permute(0, 2, 3, 1).numpy(), atol=1e-5)
    expected = _torch_reprojection(tx, ty).permute(0, 2, 3, 1).numpy()
    np.testing.assert_allclose(losses.reconstruction_error(x, y), expected, atol=1e-5)
    np.testing.assert_allclose(jax.jit(losses.reconstruction_error)(x, y), expected, atol=1e-5)


@pytest.mark.parametrize("hw", [(8, 16), (4, 4), (5, 7), (16, 32)])
def test_resize_area_matches_torch_area_interpolation(hw):
    torch = _torch()
    x = np.random.default_rng(2).uniform(size=(2, 16, 32, 3)).astype(np.float32)
    expected = torch.nn.functional.interpolate(torch.from_numpy(x).permute(0, 3, 1, 2), size=hw, mode="area")
    np.testing.assert_allclose(losses.resize_area(x, hw), expected.permute(0, 2, 3, 1).numpy(), atol=1e-6)


@pytest.mark.parametrize("full", [(16, 32), (24, 40), (17, 33), (100, 70)])
@pytest.mark.parametrize("scale", [1, 2, 3, 4])
def test_resize_bilinear_matches_torch_bilinear_interpolation(full, scale):
    torch = _torch()
    hw = (full[0] >> scale, full[1] >> scale)
    x = np.random.default_rng(scale).uniform(size=(2, *full, 3)).astype(np.float32)
    expected = _torch_downscale(torch.from_numpy(x).permute(0, 3, 1, 2), hw, "bilinear").permute(0, 2, 3, 1).numpy()
    got = losses.resize_bilinear(x, hw)
    assert got.shape == (2, *hw, 3)
    np.testing.assert_allclose(got, expected, atol=1e-6)
    np.testing.assert_allclose(jax.jit(losses.resize_bilinear, static_argnums=1)(x, hw), expected, atol=1e-6)
    # For an exact factor 2 the half-pixel sample is the mean of a 2x2 block, i.e. area averaging;
    # from factor 4 on it averages only the middle 2x2 of each block, and the rules disagree.
    gap = float(jnp.max(jnp.abs(got - losses.resize_area(x, hw))))
    if scale == 1 and full[0] % 2 == 0 and full[1] % 2 == 0:
        assert gap < 1e-6
    else:
        assert gap > 1e-2


def test_resize_bilinear_keeps_the_size_and_only_downsizes():
    x = np.random.default_rng(0).uniform(size=(1, 4, 6, 2)).astype(np.float32)
    np.testing.assert_array_equal(losses.resize_bilinear(x, (4, 6)), x)
    with pytest.raises(ValueError, match="only downsizes"):
        losses.resize_bilinear(x, (8, 6))


# --------------------------------------------------------------------------- photometric


@pytest.mark.parametrize("downscale", ["bilinear", "area"])
def test_photometric_loss_is_zero_for_identical_frames_and_identity_pose(downscale):
    rng = np.random.default_rng(3)
    target = rng.uniform(size=(B, H, W, 3)).astype(np.float32)
    neighbours = np.stack([target, target], axis=1)
    depth = np.full((B, H, W, 1), 7.0, np.float32)
    T = np.tile(np.eye(4, dtype=np.float32), (B, 2, 1, 1))
    loss = _photometric(target, neighbours, depth, _camera(), T, jax.random.PRNGKey(0), num_scales=3,
                        downscale=downscale)
    assert loss.shape == (B,)
    np.testing.assert_allclose(loss, 0.0, atol=1e-4)
    # ... and clearly positive for unrelated neighbours.
    other = rng.uniform(size=(B, 2, H, W, 3)).astype(np.float32)
    loss = _photometric(target, other, depth, _camera(), T, jax.random.PRNGKey(0), num_scales=3, downscale=downscale)
    assert float(jnp.min(loss)) > 0.1


@pytest.mark.parametrize("downscale", ["bilinear", "area"])
@pytest.mark.parametrize("num_scales", [1, 3, 4])
def test_photometric_loss_matches_a_monodepth2_reference(num_scales, downscale):
    rng = np.random.default_rng(4)
    target = _smooth_images(rng, (B, H, W, 3))
    neighbours = _smooth_images(rng, (B, 2, H, W, 3))
    depth = rng.uniform(2.0, 20.0, size=(B, H, W, 1)).astype(np.float32)
    T = _random_poses(rng)
    expected = _torch_photometric(target, neighbours, depth, _camera(), T, num_scales, downscale)
    got = _photometric(target, neighbours, depth, _camera(), T, jax.random.PRNGKey(1), num_scales=num_scales,
                       downscale=downscale)
    # The reference has no tie-break noise; ours adds 1e-5 * N(0, 1) to the identity errors.
    np.testing.assert_allclose(got, expected, atol=2e-4)
    if num_scales > 1:  # the pyramid rule matters: the other rule's reference is well outside the tolerance
        other = _torch_photometric(target, neighbours, depth, _camera(), T, num_scales,
                                   "area" if downscale == "bilinear" else "bilinear")
        assert float(np.max(np.abs(other - expected))) > 1e-3


def _warp_inputs(seed):
    """(target, neighbours, depth, T): smooth random frames, depths in [2, 20] m, random poses."""
    rng = np.random.default_rng(seed)
    target = _smooth_images(rng, (B, H, W, 3))
    neighbours = _smooth_images(rng, (B, 2, H, W, 3))
    depth = rng.uniform(2.0, 20.0, size=(B, H, W, 1)).astype(np.float32)
    return target, neighbours, depth, _random_poses(rng)


def test_photometric_loss_defaults_to_the_bilinear_pyramid_and_rejects_other_rules():
    target, neighbours, depth, T = _warp_inputs(7)
    key = jax.random.PRNGKey(3)
    default = _photometric(target, neighbours, depth, _camera(), T, key, num_scales=3)
    np.testing.assert_array_equal(default, _photometric(target, neighbours, depth, _camera(), T, key, num_scales=3,
                                                        downscale="bilinear"))
    with pytest.raises(ValueError, match="downscale"):
        losses.photometric_loss(target, neighbours, depth, _camera(), T, key, num_scales=3, downscale="nearest")


def test_photometric_loss_jit_matches_eager_and_samples_are_independent():
    target, neighbours, depth, T = _warp_inputs(5)
    key = jax.random.PRNGKey(2)
    # One scale keeps the op-by-op (eager) run short; the jitted shapes are shared with the test above.
    eager = losses.photometric_loss(target, neighbours, depth, _camera(), T, key, num_scales=1)
    jitted = _photometric(target, neighbours, depth, _camera(), T, key, num_scales=1)
    np.testing.assert_allclose(eager, jitted, atol=1e-6)
    # Changing sample 1 leaves sample 0's loss unchanged (its noise is drawn jointly, so it stays too).
    neighbours2 = neighbours.copy()
    neighbours2[1] = 1.0 - neighbours2[1]
    changed = _photometric(target, neighbours2, depth, _camera(), T, key, num_scales=1)
    np.testing.assert_allclose(changed[0], jitted[0], atol=1e-6)
    assert abs(float(changed[1] - jitted[1])) > 1e-3


def test_photometric_loss_has_gradients_for_depth_and_pose():
    rng = np.random.default_rng(6)
    target = _smooth_images(rng, (B, H, W, 3))
    neighbours = _smooth_images(rng, (B, 2, H, W, 3))
    depth = rng.uniform(2.0, 20.0, size=(B, H, W, 1)).astype(np.float32)
    T = _random_poses(rng)

    def total(d, t):
        per_sample = losses.photometric_loss(target, neighbours, d, _camera(), t, jax.random.PRNGKey(0), num_scales=1)
        return jnp.sum(per_sample)

    gd, gt = jax.jit(jax.grad(total, argnums=(0, 1)))(depth, T)
    assert np.all(np.isfinite(gd)) and np.all(np.isfinite(gt))
    assert float(jnp.abs(gd).max()) > 0 and float(jnp.abs(gt[:, :, :3, 3]).max()) > 0


def test_photometric_loss_rejects_bad_shapes():
    t = jnp.zeros((B, H, W, 3))
    nb = jnp.zeros((B, 2, H, W, 3))
    d = jnp.ones((B, H, W, 1))
    T = jnp.zeros((B, 2, 4, 4))
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="neighbours"):
        losses.photometric_loss(t, nb[:, :1], d, _camera(), T, key)
    with pytest.raises(ValueError, match="depth"):
        losses.photometric_loss(t, nb, d[..., 0], _camera(), T, key)
    with pytest.raises(ValueError, match="photometric_loss T"):
        losses.photometric_loss(t, nb, d, _camera(), T[:, 0], key)
    with pytest.raises(ValueError, match="too small"):
        losses.photometric_loss(t, nb, d, _camera(), T, key, num_scales=5)  # 16 >> 4 = 1
    with pytest.raises(ValueError, match="num_scales"):
        losses.photometric_loss(t, nb, d, _camera(), T, key, num_scales=0)
    with pytest.raises(ValueError, match="target"):
        losses.photometric_loss(t[..., :1], nb, d, _camera(), T, key)
    with pytest.raises(ValueError, match="ssim"):
        losses.ssim(jnp.zeros((1, 4, 4, 3)), jnp.zeros((1, 4, 5, 3)))


@pytest.mark.parametrize("downscale", ["bilinear", "area"])
def test_photometric_and_smoothness_passes_the_downscale_setting(downscale):
    from codeps_jax.method import losses  # the training step's wrapper around photometric_loss
    from codeps_jax.config import PhotometricConfig

    rng = np.random.default_rng(8)
    frames = _smooth_images(rng, (B, 3, H, W, 3))
    depth = rng.uniform(2.0, 20.0, size=(B, H, W, 1)).astype(np.float32)
    k = np.array([[20.0, 19.0, 15.3, 7.4], [24.0, 22.0, 16.1, 7.9]], np.float32)
    T = _random_poses(rng)
    key = jax.random.PRNGKey(4)
    photometric = PhotometricConfig(num_scales=3, downscale=downscale)
    pe, _ = jax.jit(losses.photometric_and_smoothness, static_argnums=6)(frames, depth, 1.0 / depth, k, T, key,
                                                                         photometric)
    direct = _photometric(frames[:, 1], frames[:, [0, 2]], depth, _camera(), T, key, num_scales=3,
                          downscale=downscale)
    np.testing.assert_allclose(pe, direct, atol=1e-6)


# --------------------------------------------------------------------------- smoothness


def test_smoothness_matches_monodepth2_per_sample():
    torch = _torch()
    rng = np.random.default_rng(7)
    disp = rng.uniform(0.01, 1.0, size=(B, 6, 9, 1)).astype(np.float32)
    img = rng.uniform(size=(B, 6, 9, 3)).astype(np.float32)
    expected = []
    for b in range(B):  # Monodepth2 get_smooth_loss on disp / mean(disp), one sample at a time
        d = torch.from_numpy(disp[b : b + 1]).permute(0, 3, 1, 2)
        i = torch.from_numpy(img[b : b + 1]).permute(0, 3, 1, 2)
        d = d / (d.mean(2, True).mean(3, True) + 1e-7)
        gdx = (d[:, :, :, :-1] - d[:, :, :, 1:]).abs()
        gdy = (d[:, :, :-1, :] - d[:, :, 1:, :]).abs()
        gix = (i[:, :, :, :-1] - i[:, :, :, 1:]).abs().mean(1, True)
        giy = (i[:, :, :-1, :] - i[:, :, 1:, :]).abs().mean(1, True)
        expected.append(float((gdx * torch.exp(-gix)).mean() + (gdy * torch.exp(-giy)).mean()))
    np.testing.assert_allclose(losses.smoothness_loss(disp, img), expected, rtol=1e-5)
    np.testing.assert_allclose(jax.jit(losses.smoothness_loss)(disp, img), expected, rtol=1e-5)
    np.testing.assert_allclose(losses.smoothness_loss(np.full_like(disp, 0.3), img), 0.0, atol=1e-7)
    with pytest.raises(ValueError, match="smoothness_loss"):
        losses.smoothness_loss(disp, img[:, :5])


# --------------------------------------------------------------------------- bootstrapped CE


def _torch_deeplab_ce(logits, labels, weights, top_k_fraction, on_probabilities):
    """Panoptic-DeepLab DeepLabCE (ignore 255, weights, top-k over the flattened batch)."""
    torch = _torch()
    x = torch.from_numpy(logits).permute(0, 3, 1, 2)
    if on_probabilities:
        x = torch.softmax(x, 1)
    pixel = torch.nn.functional.cross_entropy(x, torch.from_numpy(labels).long(), ignore_index=255, reduction="none")
    pixel = (pixel * torch.from_numpy(weights)).reshape(-1)
    k = int(top_k_fraction * pixel.numel())
    return float(torch.topk(pixel, k)[0].mean())


_bce = jax.jit(losses.bootstrapped_cross_entropy, static_argnames=("top_k_fraction", "on_probabilities"))


@pytest.mark.parametrize("on_probabilities", [False, True])
@pytest.mark.parametrize("fraction", [0.2, 1.0, 0.05])
def test_bootstrapped_ce_matches_deeplab_ce(on_probabilities, fraction):
    rng = np.random.default_rng(8)
    logits = rng.normal(size=(2, 5, 6, 4)).astype(np.float32) * 3
    labels = rng.integers(0, 4, size=(2, 5, 6)).astype(np.int32)
    labels[0, :2] = 255
    weights = rng.uniform(0, 3, size=(2, 5, 6)).astype(np.float32)
    expected = _torch_deeplab_ce(logits, labels, weights, fraction, on_probabilities)
    kw = dict(top_k_fraction=fraction, on_probabilities=on_probabilities)
    np.testing.assert_allclose(_bce(logits, labels, weights, **kw), expected, rtol=1e-5)
    np.testing.assert_allclose(losses.bootstrapped_cross_entropy(logits, labels, weights, **kw), expected, rtol=1e-5)


@SETTINGS
@given(st.integers(0, 2**31 - 1), st.sampled_from([0.05, 0.2, 0.5, 1.0]))
def test_bootstrapped_ce_lies_between_mean_and_max_of_pixel_losses(seed, fraction):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(2, 4, 5, 3)).astype(np.float32) * rng.uniform(0.1, 5)
    labels = np.where(rng.uniform(size=(2, 4, 5)) < 0.2, 255, rng.integers(0, 3, size=(2, 4, 5))).astype(np.int32)
    weights = rng.uniform(0, 2, size=(2, 4, 5)).astype(np.float32)
    logp = jax.nn.log_softmax(logits, -1)
    safe = np.where(labels == 255, 0, labels)
    pixel = np.where(labels == 255, 0.0, -np.take_along_axis(np.asarray(logp), safe[..., None], -1)[..., 0] * weights)
    loss = float(_bce(logits, labels, weights, top_k_fraction=fraction))
    assert loss >= 0
    assert pixel.mean() - 1e-5 <= loss <= pixel.max() + 1e-5


def test_bootstrapped_ce_ignores_void_and_validates_k():
    logits = jnp.asarray(np.random.default_rng(9).normal(size=(1, 4, 4, 3)), jnp.float32)
    void = jnp.full((1, 4, 4), 255, jnp.int32)
    ones = jnp.ones((1, 4, 4))
    assert float(_bce(logits, void, ones)) == 0.0
    # Labels outside [0, C) other than 255 are void as well (and are not indexed).
    assert float(_bce(logits, jnp.full((1, 4, 4), 7, jnp.int32), ones)) == 0.0
    with pytest.raises(ValueError, match="k=0"):
        losses.bootstrapped_cross_entropy(logits, void, ones, top_k_fraction=0.01)
    with pytest.raises(ValueError, match="k=32"):
        losses.bootstrapped_cross_entropy(logits, void, ones, top_k_fraction=2.0)
    with pytest.raises(ValueError, match="labels"):
        losses.bootstrapped_cross_entropy(logits, void[0], ones)
    with pytest.raises(ValueError, match="integer"):
        losses.bootstrapped_cross_entropy(logits, void.astype(jnp.float32), ones)
    with pytest.raises(ValueError, match="logits"):
        losses.bootstrapped_cross_entropy(logits[0], void, ones)


# --------------------------------------------------------------------------- center / offset


def test_center_and_offset_losses_weighted_and_unweighted():
    pred_c = np.zeros((1, 2, 2, 1), np.float32)
    tgt_c = np.array([1.0, 2.0, 3.0, 4.0], np.float32).reshape(1, 2, 2, 1)
    w = np.array([1.0, 0.0, 0.0, 3.0], np.float32).reshape(1, 2, 2)
    np.testing.assert_allclose(losses.center_loss(pred_c, tgt_c, w), (1 * 1 + 3 * 16) / 4)
    np.testing.assert_allclose(losses.center_loss(pred_c, tgt_c, w, weighted=False), (1 + 4 + 9 + 16) / 4)
    pred_o = np.zeros((1, 2, 2, 2), np.float32)
    tgt_o = np.stack([tgt_c[..., 0], -2 * tgt_c[..., 0]], -1)
    # Panoptic-DeepLab: sum over pixels and both channels of w * |d|, over the sum of pixel weights.
    np.testing.assert_allclose(losses.offset_loss(pred_o, tgt_o, w), (1 * 3 + 3 * 12) / 4)
    np.testing.assert_allclose(losses.offset_loss(pred_o, tgt_o, w, weighted=False), np.abs(tgt_o).mean())
    zero = np.zeros_like(w)
    assert float(losses.center_loss(pred_c, tgt_c, zero)) == 0.0
    assert float(jax.jit(losses.offset_loss)(pred_o, tgt_o, zero)) == 0.0
    with pytest.raises(ValueError, match="center_loss"):
        losses.center_loss(pred_c, tgt_c, w[0])
    with pytest.raises(ValueError, match="offset_loss"):
        losses.offset_loss(pred_c, tgt_c, w)


# --------------------------------------------------------------------------- invariants


@functools.lru_cache(maxsize=None)
def _all_losses():
    @jax.jit
    def run(x, y, disp, pred, target, weights):
        return (
            jnp.min(losses.ssim(x, y)), jnp.max(losses.ssim(x, y)), jnp.min(losses.reconstruction_error(x, y)),
            jnp.min(losses.smoothness_loss(disp, x)), losses.center_loss(pred[..., :1], target[..., :1], weights),
            losses.offset_loss(pred, target, weights),
            losses.offset_loss(pred, target, weights, weighted=False),
        )

    return run


@SETTINGS
@given(st.integers(0, 2**31 - 1))
def test_losses_are_non_negative(seed):
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(size=(2, 2, 5, 6, 3)).astype(np.float32) ** rng.uniform(0.2, 5)
    disp = rng.uniform(1e-3, 1.0, size=(2, 5, 6, 1)).astype(np.float32)
    pred, target = rng.normal(size=(2, 2, 5, 6, 2)).astype(np.float32)
    weights = rng.uniform(0, 3, size=(2, 5, 6)).astype(np.float32) * (rng.uniform() < 0.8)
    ssim_min, ssim_max, recon_min, *rest = (float(v) for v in _all_losses()(x, y, disp, pred, target, weights))
    assert 0.0 <= ssim_min <= ssim_max <= 1.0
    assert recon_min >= 0.0
    assert all(v >= 0.0 for v in rest)


@SETTINGS
@given(st.integers(0, 2**31 - 1))
def test_photometric_loss_is_non_negative_and_bounded(seed):
    rng = np.random.default_rng(seed)
    target = rng.uniform(size=(B, H, W, 3)).astype(np.float32)
    neighbours = rng.uniform(size=(B, 2, H, W, 3)).astype(np.float32) ** rng.uniform(0.3, 3)
    depth = rng.uniform(0.1, 100.0, size=(B, H, W, 1)).astype(np.float32)
    T = _random_poses(rng)
    loss = np.asarray(_photometric(target, neighbours, depth, _camera(), T, jax.random.PRNGKey(seed), num_scales=3))
    # >= 0 up to the 1e-5 tie-break noise; each per-pixel error is <= 0.85 + 0.15 = 1, so the
    # scale-weighted average is <= mean(1, 1/2, 1/4).
    assert np.all(loss >= -1e-4) and np.all(loss <= (1 + 0.5 + 0.25) / 3 + 1e-4)


@SETTINGS
@given(st.integers(0, 2**31 - 1))
def test_supervised_depth_loss_is_the_mean_log_ratio_over_known_pixels(seed):
    rng = np.random.default_rng(seed)
    target = rng.uniform(0.5, 60.0, size=(B, H, W)).astype(np.float32)
    target[rng.uniform(size=target.shape) < 0.3] = 0.0  # sky: no depth
    target[0, 0, 0] = 7.0  # at least one known pixel
    pred = rng.uniform(0.1, 100.0, size=(B, H, W, 1)).astype(np.float32)
    known = target > 0
    expected = np.mean(np.abs(np.log(pred[..., 0][known]) - np.log(target[known])))
    loss = jax.jit(losses.supervised_depth_loss)(pred, target)
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)
    # a uniform scale factor s costs exactly |log s|, whatever the unknown pixels hold
    c = float(rng.uniform(-1.0, 1.0))
    scaled = np.where(known[..., None], np.exp(c) * target[..., None], pred)
    np.testing.assert_allclose(float(losses.supervised_depth_loss(scaled, target)), abs(c),
                               rtol=1e-4, atol=1e-5)


def test_supervised_depth_loss_without_known_pixels_is_zero_and_checks_shapes():
    pred = np.ones((B, H, W, 1), np.float32)
    assert float(losses.supervised_depth_loss(pred, np.zeros((B, H, W), np.float32))) == 0.0
    with pytest.raises(ValueError, match="target must be"):
        losses.supervised_depth_loss(pred, np.zeros((B, H, W, 1), np.float32))


def test_supervised_pose_loss_known_answer_and_shapes():
    rng = np.random.default_rng(0)
    T = _random_poses(rng)
    assert float(losses.supervised_pose_loss(T, T)) == 0.0
    shifted = T.copy()
    shifted[:, :, 0, 3] += 0.6  # 0.6 m sideways in every transform: 1 of 12 entries
    np.testing.assert_allclose(float(losses.supervised_pose_loss(shifted, T)), 0.6 / 12, rtol=1e-5)
    with pytest.raises(ValueError, match="supervised_pose_loss"):
        losses.supervised_pose_loss(T[:, 0], T[:, 0])
