"""Tests of codeps_jax.method.image_ops against skimage, torchvision's own colour ops, torch and brute force."""

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codeps_jax.method import image_ops
from codeps_jax.method.geometry import Intrinsics

SETTINGS = settings(max_examples=25, deadline=None)

_match = jax.jit(image_ops.match_histograms)


# --------------------------------------------------------------------------- histogram matching


def _test_images(rng, n, h, w):
    """uint8 images with varied histograms: gaps, clipped ranges, saturated and constant channels."""
    base = rng.uniform(size=(n, h, w, 3))
    out = np.empty((n, h, w, 3), np.uint8)
    for i in range(n):
        gamma = rng.uniform(0.3, 3.0, size=3)
        lo, hi = rng.uniform(0, 80), rng.uniform(150, 300)
        img = lo + (hi - lo) * base[i] ** gamma
        if i % 3 == 1:
            img = np.round(img / 16) * 16  # sparse histogram with gaps
        if i % 4 == 2:
            img[..., 2] = 77  # a constant channel
        out[i] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def test_match_histograms_of_an_image_with_itself_is_the_identity():
    images = _test_images(np.random.default_rng(0), 6, 24, 31)  # the shapes of the skimage test (one compile)
    np.testing.assert_array_equal(_match(images, images), images)


def test_match_histograms_agrees_with_skimage():
    exposure = pytest.importorskip("skimage.exposure")
    rng = np.random.default_rng(1)
    src = _test_images(rng, 6, 24, 31)
    ref = _test_images(rng, 6, 24, 31)[::-1].copy()
    ref_small = _test_images(rng, 6, 9, 13)  # a reference of another size
    got = np.asarray(_match(src, ref)).astype(int)
    got_small = np.asarray(_match(src, ref_small)).astype(int)
    expected = np.stack([exposure.match_histograms(s, r, channel_axis=-1) for s, r in zip(src, ref)]).astype(int)
    expected_small = np.stack(
        [exposure.match_histograms(s, r, channel_axis=-1) for s, r in zip(src, ref_small)]
    ).astype(int)
    for g, e in ((got, expected), (got_small, expected_small)):
        # float32 CDFs against skimage's float64: never more than one grey level apart, and equal
        # for (nearly) all pixels.
        assert np.abs(g - e).max() <= 1
        assert np.mean(g == e) >= 0.999
    # Batched over any leading dims, and the same under jit and eagerly.
    batched = _match(src.reshape(2, 3, 24, 31, 3), ref.reshape(2, 3, 24, 31, 3))
    np.testing.assert_array_equal(np.asarray(batched).reshape(got.shape), got)
    np.testing.assert_array_equal(image_ops.match_histograms(src, ref), got)


def test_match_histograms_makes_histograms_match():
    rng = np.random.default_rng(2)
    src = rng.integers(0, 256, size=(1, 64, 64, 3)).astype(np.uint8)
    ref = (rng.uniform(size=(1, 64, 64, 3)) ** 3 * 255).astype(np.uint8)
    out = np.asarray(_match(src, ref))
    for c in range(3):
        # quantiles of the result follow the reference, not the source
        q = np.linspace(0.05, 0.95, 10)
        np.testing.assert_allclose(np.quantile(out[..., c], q), np.quantile(ref[..., c], q), atol=3)


def test_match_histograms_rejects_bad_inputs():
    img = np.zeros((2, 4, 4, 3), np.uint8)
    with pytest.raises(ValueError, match="uint8"):
        image_ops.match_histograms(img.astype(np.float32), img)
    with pytest.raises(ValueError, match="leading dims"):
        image_ops.match_histograms(img, img[:1])
    with pytest.raises(ValueError, match="same rank"):
        image_ops.match_histograms(img, img[0])
    with pytest.raises(ValueError, match=r"\[\.\.\., H, W, 3\]"):
        image_ops.match_histograms(img[..., :1], img[..., :1])


# --------------------------------------------------------------------------- intrinsics warp


def test_warp_to_camera_with_the_same_camera_is_the_identity():
    rng = np.random.default_rng(3)
    image = rng.uniform(size=(2, 6, 10, 3)).astype(np.float32)
    labels = rng.integers(0, 14, size=(2, 6, 10)).astype(np.uint8)
    K = Intrinsics.from_values([8.0, 9.0], [8.0, 9.5], [4.5, 5.0], [2.5, 3.0])
    out, out_labels = jax.jit(image_ops.warp_to_camera, static_argnums=4)(image, labels, K, K, (6, 10))
    np.testing.assert_allclose(out, image, atol=1e-5)
    np.testing.assert_array_equal(out_labels, labels)
    assert out_labels.dtype == np.uint8


def test_warp_to_camera_matches_brute_force():
    rng = np.random.default_rng(4)
    ht, wt, hs, ws = 8, 12, 7, 9
    image = rng.uniform(size=(1, ht, wt, 2)).astype(np.float32)
    labels = rng.integers(0, 14, size=(1, ht, wt)).astype(np.int32)
    K_t = Intrinsics.from_values(10.0, 11.0, 5.3, 3.5)  # no sampling position at a rounding tie
    K_s = Intrinsics.from_values(6.0, 6.5, 4.4, 3.2)  # wider field of view: the border falls outside
    out, out_labels = image_ops.warp_to_camera(image, labels, K_t, K_s, (hs, ws))
    assert out.shape == (1, hs, ws, 2) and out_labels.shape == (1, hs, ws)
    out_count = 0
    for y in range(hs):
        for x in range(ws):
            u = 10.0 * (x - 4.4) / 6.0 + 5.3
            v = 11.0 * (y - 3.2) / 6.5 + 3.5
            if not (0 <= u <= wt - 1 and 0 <= v <= ht - 1):
                out_count += 1
                assert out_labels[0, y, x] == 255
                np.testing.assert_array_equal(out[0, y, x], 0.0)
                continue
            x0, y0 = int(np.floor(u)), int(np.floor(v))
            x1, y1 = min(x0 + 1, wt - 1), min(y0 + 1, ht - 1)
            a, b = u - x0, v - y0
            expected = (
                image[0, y0, x0] * (1 - a) * (1 - b) + image[0, y0, x1] * a * (1 - b)
                + image[0, y1, x0] * (1 - a) * b + image[0, y1, x1] * a * b
            )
            np.testing.assert_allclose(out[0, y, x], expected, atol=1e-5)
            assert out_labels[0, y, x] == labels[0, int(np.round(v)), int(np.round(u))]
    assert out_count > 0
    image_only, none = image_ops.warp_to_camera(image, None, K_t, K_s, (hs, ws))
    assert none is None
    np.testing.assert_allclose(image_only, out)
    with pytest.raises(ValueError, match="labels"):
        image_ops.warp_to_camera(image, labels[:, :3], K_t, K_s, (hs, ws))


def test_warp_to_camera_without_the_view_mask_is_the_releases_grid_sample():
    """ignore_out_of_view=False: torch grid_sample (align_corners=True) with the release's padding:
    zeros for the image (bilinear), border for the labels (nearest)."""
    torch = pytest.importorskip("torch")
    F = torch.nn.functional
    rng = np.random.default_rng(5)
    ht, wt, hs, ws = 8, 12, 7, 9
    image = rng.uniform(size=(1, ht, wt, 3)).astype(np.float32)
    labels = rng.integers(0, 14, size=(1, ht, wt)).astype(np.int32)
    K_t = Intrinsics.from_values(10.0, 11.0, 5.3, 3.5)
    K_s = Intrinsics.from_values(6.0, 6.5, 4.4, 3.2)
    out, out_labels = image_ops.warp_to_camera(image, labels, K_t, K_s, (hs, ws),
                                               ignore_out_of_view=False)
    ys, xs = np.meshgrid(np.arange(hs), np.arange(ws), indexing="ij")
    u = 10.0 * (xs - 4.4) / 6.0 + 5.3
    v = 11.0 * (ys - 3.2) / 6.5 + 3.5
    grid = torch.tensor(np.stack([u / (wt - 1), v / (ht - 1)], -1)[None] * 2 - 1)
    ref = F.grid_sample(torch.tensor(image, dtype=torch.float64).permute(0, 3, 1, 2), grid,
                        mode="bilinear", padding_mode="zeros", align_corners=True)
    ref_labels = F.grid_sample(torch.tensor(labels[:, None], dtype=torch.float64), grid,
                               mode="nearest", padding_mode="border", align_corners=True)
    outside = (u < 0) | (u > wt - 1) | (v < 0) | (v > ht - 1)
    assert outside.sum() > 0
    np.testing.assert_allclose(out[0], ref[0].permute(1, 2, 0).numpy(), atol=1e-5)
    np.testing.assert_array_equal(out_labels[0], ref_labels[0, 0].numpy())
    assert not np.any(np.asarray(out_labels) == 255)
    # The release warps ImageNet-normalised tensors: its zero padding is the mean colour.
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    normalised = torch.tensor((image - mean) / std).permute(0, 3, 1, 2)
    ref = F.grid_sample(normalised, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    ref = ref[0].permute(1, 2, 0).numpy() * std + mean
    filled, _ = image_ops.warp_to_camera(image, labels, K_t, K_s, (hs, ws),
                                         ignore_out_of_view=False, fill=tuple(mean))
    np.testing.assert_allclose(filled[0], ref, atol=1e-5)
    far = (u <= -1) | (u >= wt) | (v <= -1) | (v >= ht)  # no bilinear tap inside the image
    assert far.sum() > 0
    np.testing.assert_allclose(np.asarray(filled)[0][far], np.broadcast_to(mean, (far.sum(), 3)),
                               atol=1e-6)


# --------------------------------------------------------------------------- colour jitter
# torchvision's own tensor implementation of the colour ops (what the release's ColorJitter calls on
# float tensors). `import torchvision` registers the C++ operators of a build that matches PyPI's
# torch; beside the CPU build of torch this project pins, that import fails ("operator
# torchvision::nms does not exist"), so the module, which needs only torch, is loaded by its path
# from the installed distribution.


def _torchvision_functional_tensor():
    import importlib.metadata
    import importlib.util

    pytest.importorskip("torch")
    try:
        files = importlib.metadata.files("torchvision")
    except importlib.metadata.PackageNotFoundError:
        pytest.fail("torchvision is not installed: pip install '.[torch]'")
    path, = (f for f in files if f.as_posix() == "torchvision/transforms/_functional_tensor.py")
    spec = importlib.util.spec_from_file_location("torchvision_functional_tensor", path.locate())
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def tv_ops():
    """torchvision's adjust_{brightness, contrast, saturation, hue} on numpy [..., 3, H, W]."""
    import torch

    F = _torchvision_functional_tensor()
    ops = (F.adjust_brightness, F.adjust_contrast, F.adjust_saturation, F.adjust_hue)
    return tuple(
        (lambda op: lambda img, f: op(torch.from_numpy(np.ascontiguousarray(img)), float(f)).numpy())(op)
        for op in ops)


_JAX_OPS = (image_ops.adjust_brightness, image_ops.adjust_contrast, image_ops.adjust_saturation, image_ops.adjust_hue)


def _chw(x):
    return np.moveaxis(x, -1, -3)


def _hwc(x):
    return np.moveaxis(x, -3, -1)


def _jitter_images(rng, shape):
    img = rng.uniform(size=shape).astype(np.float32)
    img[..., 0, 0, :] = [0.5, 0.5, 0.5]  # grey pixel (max == min)
    img[..., 0, 1, :] = [1.0, 0.2, 1.0]  # ties between max channels
    img[..., 0, 2, :] = [0.0, 0.0, 0.0]
    return img


@pytest.mark.parametrize("op", range(4))
def test_adjust_ops_match_torchvision(op, tv_ops):
    rng = np.random.default_rng(5 + op)
    img = _jitter_images(rng, (2, 5, 6, 3))
    for factor in ([0.8, 1.0, 1.3] if op < 3 else [-0.1, 0.0, 0.07, 0.5]):
        expected = _hwc(tv_ops[op](_chw(img), factor))
        np.testing.assert_allclose(_JAX_OPS[op](img, factor), expected, atol=2e-6)


def test_color_jitter_matches_torchvision_with_the_drawn_parameters(tv_ops):
    rng = np.random.default_rng(9)
    images = _jitter_images(rng, (4, 2, 5, 6, 3))  # [B, frames, H, W, 3]
    key = jax.random.PRNGKey(7)
    out = np.asarray(jax.jit(image_ops.color_jitter)(key, images))
    params = image_ops.color_jitter_params(key, 4)
    orders = np.asarray(params.order)
    assert {tuple(sorted(o)) for o in orders} == {(0, 1, 2, 3)}
    for b in range(4):
        factors = [float(params.brightness[b]), float(params.contrast[b]), float(params.saturation[b]),
                   float(params.hue[b])]
        assert 0.8 <= factors[0] <= 1.2 and 0.8 <= factors[1] <= 1.2 and 0.8 <= factors[2] <= 1.2
        assert -0.1 <= factors[3] <= 0.1
        for frame in range(2):  # torchvision applied to each frame with the sample's parameters
            x = _chw(images[b, frame]).astype(np.float32)
            for op in orders[b]:
                x = tv_ops[op](x, factors[op])
            np.testing.assert_allclose(out[b, frame], _hwc(x), atol=1e-5)
    assert out.min() >= 0.0 and out.max() <= 1.0


def test_color_jitter_shares_parameters_across_frames_and_varies_across_samples():
    img = _jitter_images(np.random.default_rng(10), (1, 5, 6, 3))[0]
    images = np.broadcast_to(img, (3, 2, 5, 6, 3))
    out = np.asarray(jax.jit(image_ops.color_jitter)(jax.random.PRNGKey(1), images))
    np.testing.assert_array_equal(out[:, 0], out[:, 1])
    assert np.abs(out[0] - out[1]).max() > 1e-3
    # all strengths 0: nothing happens
    same = image_ops.color_jitter(jax.random.PRNGKey(1), images, brightness=0, contrast=0, saturation=0, hue=0)
    np.testing.assert_array_equal(same, images)
    with pytest.raises(ValueError, match="hue"):
        image_ops.color_jitter(jax.random.PRNGKey(1), images, hue=0.7)
    with pytest.raises(ValueError, match="brightness"):
        image_ops.color_jitter(jax.random.PRNGKey(1), images, brightness=-1)
    with pytest.raises(ValueError, match="images"):
        image_ops.color_jitter(jax.random.PRNGKey(1), img)


# --------------------------------------------------------------------------- flips


def test_flip_horizontal_mirrors_everything_consistently():
    rng = np.random.default_rng(11)
    h, w = 4, 7
    images = rng.uniform(size=(2, 3, h, w, 3)).astype(np.float32)
    depth = rng.uniform(size=(2, h, w, 1)).astype(np.float32)
    semantic = rng.integers(0, 14, size=(2, h, w)).astype(np.uint8)
    offsets = rng.normal(size=(2, h, w, 2)).astype(np.float32)
    K = Intrinsics.from_values([5.0, 6.0], [5.0, 6.0], [2.0, 3.5], [1.5, 1.5])
    out = image_ops.flip_horizontal(images, maps=(depth,), labels=(semantic,), offsets=offsets, intrinsics=K)
    np.testing.assert_array_equal(out.images, images[..., ::-1, :])
    np.testing.assert_array_equal(out.maps[0], depth[:, :, ::-1])
    np.testing.assert_array_equal(out.labels[0], semantic[:, :, ::-1])
    np.testing.assert_array_equal(out.offsets[..., 0], offsets[:, :, ::-1, 0])
    np.testing.assert_array_equal(out.offsets[..., 1], -offsets[:, :, ::-1, 1])
    np.testing.assert_allclose(out.intrinsics.cx, [4.0, 2.5])
    # A pixel's centre target stays a pixel's centre target: p + offset maps to the mirrored centre.
    y, x = 2, 1
    centre_x = x + offsets[0, y, x, 1]
    mirrored = (w - 1 - x) + out.offsets[0, y, w - 1 - x, 1]
    np.testing.assert_allclose(mirrored, (w - 1) - centre_x, rtol=1e-6)
    twice = image_ops.flip_horizontal(out.images, offsets=out.offsets, intrinsics=out.intrinsics)
    np.testing.assert_array_equal(twice.images, images)
    np.testing.assert_array_equal(twice.offsets, offsets)
    np.testing.assert_allclose(twice.intrinsics.cx, K.cx)
    with pytest.raises(ValueError, match="labels"):
        image_ops.flip_horizontal(images, labels=(semantic[:, :, :3],))


# --------------------------------------------------------------------------- mix masks


@SETTINGS
@given(
    # Few distinct shapes (each compiles): divisible and non-divisible by the grid.
    st.integers(0, 2**31 - 1), st.sampled_from([3, 8, 13]), st.sampled_from([4, 9, 19]), st.integers(1, 3),
    st.integers(1, 4), st.integers(1, 12),
)
def test_cutmix_mask_selects_exactly_num_cells_whole_cells(seed, h, w, rows, cols, num_cells):
    num_cells = min(num_cells, rows * cols)
    key = jax.random.PRNGKey(seed)
    mask = np.asarray(image_ops.cutmix_mask(key, (h, w), rows=rows, cols=cols, num_cells=num_cells))
    assert mask.shape == (h, w) and mask.dtype == bool
    # Independent cell layout: boundaries at ceil(r * H / rows).
    y_edges = [-(-r * h // rows) for r in range(rows + 1)]
    x_edges = [-(-c * w // cols) for c in range(cols + 1)]
    chosen = 0
    for r in range(rows):
        for c in range(cols):
            cell = mask[y_edges[r] : y_edges[r + 1], x_edges[c] : x_edges[c + 1]]
            assert cell.size > 0
            assert cell.all() or not cell.any()
            chosen += bool(cell.all())
    assert chosen == num_cells


def test_cutmix_mask_is_random_and_validates():
    masks = {np.asarray(image_ops.cutmix_mask(jax.random.PRNGKey(i), (8, 16))).tobytes() for i in range(12)}
    assert len(masks) > 3
    jitted = jax.jit(image_ops.cutmix_mask, static_argnums=1)(jax.random.PRNGKey(0), (8, 16))
    np.testing.assert_array_equal(jitted, image_ops.cutmix_mask(jax.random.PRNGKey(0), (8, 16)))
    with pytest.raises(ValueError, match="num_cells"):
        image_ops.cutmix_mask(jax.random.PRNGKey(0), (8, 16), num_cells=9)
    with pytest.raises(ValueError, match="num_cells"):
        image_ops.cutmix_mask(jax.random.PRNGKey(0), (8, 16), num_cells=0)
    with pytest.raises(ValueError, match="grid"):
        image_ops.cutmix_mask(jax.random.PRNGKey(0), (1, 16))


@pytest.mark.parametrize("hw,rows,cols", [((8, 16), 2, 4), ((13, 19), 2, 4), ((9, 10), 3, 3)])
def test_cutmix_mask_release_cells_are_the_releases_slices(hw, rows, cols):
    """exact_cells=False: the release's mask, msk[y0:y1, x0:x1] = 1 with y0 = r * (H // rows) and
    y1 = (r + 1) * (H // rows) - 1 (likewise x), for the cells the exact mask chose with the key."""
    torch = pytest.importorskip("torch")
    h, w = hw
    for seed in range(5):
        key = jax.random.PRNGKey(seed)
        exact = np.asarray(image_ops.cutmix_mask(key, hw, rows=rows, cols=cols, num_cells=2))
        release = np.asarray(image_ops.cutmix_mask(key, hw, rows=rows, cols=cols, num_cells=2,
                                                   exact_cells=False))
        ch, cw = h // rows, w // cols
        expected = torch.zeros((h, w), dtype=torch.bool)
        for split_id in range(rows * cols):
            r, c = split_id // cols, split_id % cols
            y_edges = [-(-k * h // rows) for k in (r, r + 1)]
            x_edges = [-(-k * w // cols) for k in (c, c + 1)]
            if exact[y_edges[0]:y_edges[1], x_edges[0]:x_edges[1]].all():  # chosen by the key
                expected[r * ch:(r + 1) * ch - 1, c * cw:(c + 1) * cw - 1] = True
        np.testing.assert_array_equal(release, expected.numpy())
        assert release.sum() == 2 * (ch - 1) * (cw - 1)


_classmix = jax.jit(image_ops.classmix_mask, static_argnames="num_classes")


@SETTINGS
@given(st.integers(0, 2**31 - 1))
def test_classmix_mask_selects_half_of_the_present_classes(seed):
    rng = np.random.default_rng(seed)
    present = rng.choice(14, size=rng.integers(1, 15), replace=False)
    labels = rng.choice(np.append(present, 255), size=(9, 11)).astype(np.uint8)
    labels.flat[: len(present)] = present  # every drawn class really is present
    mask = np.asarray(_classmix(jax.random.PRNGKey(seed), labels))
    selected = set(np.unique(labels[mask]).tolist())
    assert 255 not in selected
    for c in selected:  # whole classes only
        assert mask[labels == c].all()
    assert len(selected) == (len(present) + 1) // 2


def test_classmix_mask_is_random_and_handles_void_images():
    labels = np.tile(np.arange(8, dtype=np.int32), (4, 1))
    picks = {tuple(np.asarray(_classmix(jax.random.PRNGKey(i), labels))[0]) for i in range(10)}
    assert len(picks) > 3
    assert not np.asarray(_classmix(jax.random.PRNGKey(0), np.full((4, 8), 255, np.uint8))).any()
    np.testing.assert_array_equal(image_ops.classmix_mask(jax.random.PRNGKey(3), labels),
                                  _classmix(jax.random.PRNGKey(3), labels))
    with pytest.raises(ValueError, match="labels"):
        image_ops.classmix_mask(jax.random.PRNGKey(0), labels[None])
