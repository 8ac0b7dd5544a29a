"""Tests of codeps_jax.method.geometry: intrinsics, projection, the sampler (against torch) and view synthesis."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codeps_jax.method import geometry
from codeps_jax.method.geometry import Intrinsics

SETTINGS = settings(max_examples=25, deadline=None)


def _camera(batch=2):
    return Intrinsics.from_values(
        np.linspace(9.0, 11.0, batch), np.linspace(8.5, 10.5, batch), np.linspace(5.2, 5.8, batch),
        np.linspace(3.4, 3.7, batch),
    )


def _pose(rng, batch, angle=0.1, shift=0.2):
    """Random small rigid transforms [B, 4, 4] (Rodrigues)."""
    out = np.tile(np.eye(4, dtype=np.float32), (batch, 1, 1))
    for b in range(batch):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        theta = rng.uniform(-angle, angle)
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        out[b, :3, :3] = np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k
        out[b, :3, 3] = rng.uniform(-shift, shift, size=3)
    return out


# --------------------------------------------------------------------------- intrinsics


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(fx=0.0, fy=1.0, cx=0.0, cy=0.0), "fx"),
        (dict(fx=1.0, fy=-2.0, cx=0.0, cy=0.0), "fy"),
        (dict(fx=1.0, fy=1.0, cx=float("nan"), cy=0.0), "cx"),
        (dict(fx=1.0, fy=1.0, cx=0.0, cy=float("inf")), "cy"),
        (dict(fx=[1.0, float("nan")], fy=[1.0, 1.0], cx=[0.0, 0.0], cy=[0.0, 0.0]), "fx"),
        (dict(fx="a", fy=1.0, cx=0.0, cy=0.0), "fx"),
        (dict(fx=[1.0, 2.0], fy=1.0, cx=0.0, cy=0.0), "shape"),
        (dict(fx=[[1.0]], fy=1.0, cx=0.0, cy=0.0), "fx"),
    ],
)
def test_from_values_rejects_invalid_intrinsics(kwargs, name):
    with pytest.raises(ValueError, match=name):
        Intrinsics.from_values(**kwargs)


def test_matrix_and_inverse():
    K = _camera(3)
    m, inv = np.asarray(K.matrix()), np.asarray(K.inverse_matrix())
    assert m.shape == (3, 3, 3)
    np.testing.assert_allclose(m[1], [[K.fx[1], 0, K.cx[1]], [0, K.fy[1], K.cy[1]], [0, 0, 1]], rtol=1e-6)
    np.testing.assert_allclose(m @ inv, np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-6)
    scalar = Intrinsics.from_values(2.0, 3.0, 4.0, 5.0)
    assert scalar.matrix().shape == (3, 3)


@SETTINGS
@given(
    st.floats(1.0, 1e3), st.floats(1.0, 1e3), st.floats(-50, 500), st.floats(-50, 500),
    st.tuples(st.integers(1, 600), st.integers(1, 600)), st.tuples(st.integers(1, 600), st.integers(1, 600)),
)
def test_rescale_round_trip_and_flip_involution(fx, fy, cx, cy, old_hw, new_hw):
    K = Intrinsics.from_values(fx, fy, cx, cy)
    back = K.rescale(old_hw, new_hw).rescale(new_hw, old_hw)
    for a, b in zip(jax.tree.leaves(K), jax.tree.leaves(back)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)
    scaled = K.rescale(old_hw, new_hw)
    np.testing.assert_allclose(scaled.fx, fx * new_hw[1] / old_hw[1], rtol=1e-5)
    np.testing.assert_allclose(scaled.cy, cy * new_hw[0] / old_hw[0], rtol=1e-5, atol=1e-5)
    flipped = K.flip_horizontal(old_hw[1])
    np.testing.assert_allclose(flipped.cx, (old_hw[1] - 1) - cx, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(flipped.flip_horizontal(old_hw[1]).cx, cx, rtol=1e-5, atol=1e-4)


def test_intrinsics_is_a_pytree_through_jit_vmap_and_stack():
    cams = [Intrinsics.from_values(1.0 + i, 2.0, 3.0, 4.0) for i in range(3)]
    stacked = Intrinsics.stack(cams)
    assert stacked.fx.shape == (3,)
    mats = jax.jit(jax.vmap(lambda k: k.matrix()))(stacked)
    np.testing.assert_allclose(mats[2], np.asarray(cams[2].matrix()))
    first = jax.tree.map(lambda f: f[0], stacked)
    np.testing.assert_allclose(first.fx, 1.0)
    with pytest.raises(ValueError):
        Intrinsics.stack([])


# --------------------------------------------------------------------------- projection


def test_backproject_project_round_trip_and_transform():
    rng = np.random.default_rng(0)
    K = _camera(2)
    depth = rng.uniform(1.0, 5.0, size=(2, 6, 9, 1)).astype(np.float32)
    points = geometry.backproject(depth, K)
    np.testing.assert_allclose(points[..., 2:], depth, rtol=1e-6)
    coords = geometry.project(points, K)
    np.testing.assert_allclose(coords, np.broadcast_to(geometry.pixel_grid((6, 9)), (2, 6, 9, 2)), atol=1e-4)
    T = _pose(rng, 2)
    moved = geometry.transform_points(points, T)
    expected = np.einsum("bij,bhwj->bhwi", T[:, :3, :3], np.asarray(points)) + T[:, None, None, :3, 3]
    np.testing.assert_allclose(moved, expected, rtol=1e-5, atol=1e-5)


def test_projection_rejects_wrong_shapes():
    K = _camera(2)
    with pytest.raises(ValueError, match="backproject"):
        geometry.backproject(jnp.ones((2, 4, 4)), K)
    with pytest.raises(ValueError, match=r"\[\] or \[2\]"):
        geometry.backproject(jnp.ones((2, 4, 4, 1)), _camera(3))
    with pytest.raises(ValueError, match="transform_points"):
        geometry.transform_points(jnp.ones((2, 4, 4, 3)), jnp.ones((2, 3, 4)))
    with pytest.raises(ValueError, match="transform_points"):
        geometry.transform_points(jnp.ones((2, 4, 4, 3)), jnp.ones((3, 4, 4)))
    with pytest.raises(ValueError, match="project"):
        geometry.project(jnp.ones((2, 4, 4, 2)), K)


# --------------------------------------------------------------------------- sampler


def _torch_grid_sample(image, coords, mode, padding):
    torch = pytest.importorskip("torch")
    f = torch.nn.functional
    h, w = image.shape[1:3]
    grid = np.empty_like(coords)
    grid[..., 0] = 2.0 * coords[..., 0] / (w - 1) - 1.0
    grid[..., 1] = 2.0 * coords[..., 1] / (h - 1) - 1.0
    out = f.grid_sample(
        torch.from_numpy(image).permute(0, 3, 1, 2), torch.from_numpy(grid), mode=mode, padding_mode=padding,
        align_corners=True,
    )
    return out.permute(0, 2, 3, 1).numpy()


@pytest.mark.parametrize("mode", ["bilinear", "nearest"])
@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_sample_matches_torch_grid_sample(mode, padding):
    pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    image = rng.uniform(size=(2, 5, 7, 3)).astype(np.float32)
    # Coordinates inside, on and well outside the image.
    coords = np.stack(
        [rng.uniform(-3.0, 10.0, size=(2, 4, 6)), rng.uniform(-3.0, 8.0, size=(2, 4, 6))], axis=-1
    ).astype(np.float32)
    coords[0, 0, :3] = [[0.0, 0.0], [6.0, 4.0], [2.0, 3.0]]  # exact pixel centres and corners
    expected = _torch_grid_sample(image, coords, mode, padding)
    got = geometry.sample(image, coords, mode=mode, padding=padding)
    np.testing.assert_allclose(got, expected, atol=1e-5)
    got_jit = jax.jit(lambda i, c: geometry.sample(i, c, mode=mode, padding=padding))(image, coords)
    np.testing.assert_allclose(got_jit, got, atol=1e-6)


@pytest.mark.parametrize("padding", ["zeros", "border"])
def test_sample_gradient_matches_torch(padding):
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(2)
    image = rng.uniform(size=(1, 5, 6, 2)).astype(np.float32)
    coords = np.stack([rng.uniform(-1.5, 6.5, (1, 3, 4)), rng.uniform(-1.5, 5.5, (1, 3, 4))], -1).astype(np.float32)
    weights = rng.normal(size=(1, 3, 4, 2)).astype(np.float32)

    grad = jax.grad(lambda c: jnp.sum(geometry.sample(image, c, padding=padding) * weights))(coords)

    h, w = image.shape[1:3]
    scale = torch.tensor([(w - 1) / 2.0, (h - 1) / 2.0])
    grid = (torch.from_numpy(coords) / scale - 1.0).requires_grad_(True)
    out = torch.nn.functional.grid_sample(
        torch.from_numpy(image).permute(0, 3, 1, 2), grid, padding_mode=padding, align_corners=True
    )
    (out.permute(0, 2, 3, 1) * torch.from_numpy(weights)).sum().backward()
    np.testing.assert_allclose(grad, (grid.grad / scale).numpy(), atol=1e-4)


def test_sample_nearest_keeps_integer_dtype_and_rejects_bad_arguments():
    labels = jnp.arange(12, dtype=jnp.int32).reshape(1, 3, 4, 1)
    out = geometry.sample(labels, jnp.array([[[[1.2, 2.4], [3.0, 0.0], [9.0, 9.0]]]]), mode="nearest")
    assert out.dtype == jnp.int32
    np.testing.assert_array_equal(out[0, 0, :, 0], [9, 3, 0])
    with pytest.raises(ValueError, match="coords"):
        geometry.sample(jnp.ones((1, 3, 4, 1)), jnp.ones((1, 2, 2, 3)))
    with pytest.raises(ValueError, match="image"):
        geometry.sample(jnp.ones((3, 4, 1)), jnp.ones((1, 2, 2, 2)))
    with pytest.raises(ValueError, match="batch"):
        geometry.sample(jnp.ones((2, 3, 4, 1)), jnp.ones((1, 2, 2, 2)))
    with pytest.raises(ValueError, match="mode"):
        geometry.sample(jnp.ones((1, 3, 4, 1)), jnp.ones((1, 2, 2, 2)), mode="cubic")
    with pytest.raises(ValueError, match="padding"):
        geometry.sample(jnp.ones((1, 3, 4, 1)), jnp.ones((1, 2, 2, 2)), padding="reflection")


# --------------------------------------------------------------------------- view synthesis


_warp_jit = jax.jit(geometry.warp_frame)


def test_identity_warp_returns_the_image():
    rng = np.random.default_rng(3)
    image = rng.uniform(size=(2, 7, 11, 3)).astype(np.float32)
    depth = rng.uniform(0.5, 30.0, size=(2, 7, 11, 1)).astype(np.float32)
    T = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    warped, valid = _warp_jit(image, depth, _camera(2), T)
    np.testing.assert_allclose(warped, image, atol=1e-4)
    assert bool(np.all(valid))


def _numpy_warp(image, depth, K, T):
    """Brute-force per-pixel reprojection with border-clamped bilinear reads (float64)."""
    b, h, w, c = image.shape
    warped = np.zeros((b, h, w, c))
    valid = np.zeros((b, h, w, 1), bool)
    for n in range(b):
        Km = np.asarray(K.matrix(), np.float64)[n]
        for y in range(h):
            for x in range(w):
                p = depth[n, y, x, 0] * np.linalg.inv(Km) @ np.array([x, y, 1.0])
                q = T[n, :3, :3] @ p + T[n, :3, 3]
                u, v = (Km @ q)[:2] / q[2]
                valid[n, y, x, 0] = (0 <= u <= w - 1) and (0 <= v <= h - 1) and q[2] > 0
                u, v = np.clip(u, 0, w - 1), np.clip(v, 0, h - 1)
                x0, y0 = int(np.floor(u)), int(np.floor(v))
                x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
                a, bb = u - x0, v - y0
                warped[n, y, x] = (
                    image[n, y0, x0] * (1 - a) * (1 - bb) + image[n, y0, x1] * a * (1 - bb)
                    + image[n, y1, x0] * (1 - a) * bb + image[n, y1, x1] * a * bb
                )
    return warped, valid


def _warp_scene(seed):
    """A random neighbour image [2, 8, 12, 3], depth [2, 8, 12, 1], motion [2, 4, 4] and camera."""
    rng = np.random.default_rng(seed)
    image = rng.uniform(size=(2, 8, 12, 3)).astype(np.float32)
    depth = rng.uniform(2.0, 10.0, size=(2, 8, 12, 1)).astype(np.float32)
    return image, depth, _pose(rng, 2, angle=0.2, shift=1.0), _camera(2)


def test_warp_matches_brute_force_reprojection():
    image, depth, T, K = _warp_scene(4)
    expected, expected_valid = _numpy_warp(image, depth, K, T)
    warped, valid = _warp_jit(image, depth, K, T)
    np.testing.assert_allclose(warped, expected, atol=1e-4)
    assert 0 < expected_valid.mean() < 1  # the pose moves part of the view out of the image
    # Only pixels within the 1e-3 px tolerance of the border may disagree.
    assert np.mean(np.asarray(valid) != expected_valid) < 0.02
    eager = geometry.warp_frame(image, depth, K, T)
    np.testing.assert_allclose(eager[0], warped, atol=1e-5)
    np.testing.assert_array_equal(eager[1], valid)


def test_warp_marks_points_behind_the_camera_invalid():
    image = np.ones((1, 4, 5, 1), np.float32)
    depth = np.ones((1, 4, 5, 1), np.float32)
    T = np.eye(4, dtype=np.float32)[None].copy()
    T[0, 2, 3] = -2.0  # every point ends up at z = -1
    _, valid = _warp_jit(image, depth, Intrinsics.from_values(4.0, 4.0, 2.0, 1.5), T)
    assert not bool(np.any(valid))


def test_warp_rejects_mismatched_shapes():
    K = _camera(1)
    with pytest.raises(ValueError, match="warp_frame"):
        geometry.warp_frame(jnp.ones((1, 4, 5, 3)), jnp.ones((1, 4, 6, 1)), K, jnp.eye(4)[None])
    with pytest.raises(ValueError, match="depth"):
        geometry.warp_frame(jnp.ones((1, 4, 5, 3)), jnp.ones((1, 4, 5, 2)), K, jnp.eye(4)[None])


def test_mirrored_motion_warps_the_mirrored_frame_like_the_mirror_of_the_warp():
    image, depth, T, K = _warp_scene(7)
    warped, valid = geometry.warp_frame(image, depth, K, T)
    m_warped, m_valid = geometry.warp_frame(image[:, :, ::-1], depth[:, :, ::-1],
                                            K.flip_horizontal(12), geometry.mirror_motion(T))
    np.testing.assert_allclose(m_warped, np.asarray(warped)[:, :, ::-1], atol=1e-4)
    assert np.mean(np.asarray(m_valid) != np.asarray(valid)[:, :, ::-1]) < 0.02
    # a rigid motion stays one, and mirroring twice is the identity
    M = np.asarray(geometry.mirror_motion(T))
    np.testing.assert_allclose(M[:, :3, :3] @ M[:, :3, :3].transpose(0, 2, 1),
                               np.tile(np.eye(3), (2, 1, 1)), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(M[:, :3, :3]), 1.0, atol=1e-5)
    np.testing.assert_allclose(geometry.mirror_motion(M), T, atol=0)
    # an identity-rotation mirror would be wrong: the test tells F T F from T
    assert not np.allclose(M, T, atol=1e-3)
