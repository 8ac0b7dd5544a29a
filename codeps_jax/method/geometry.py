"""Pinhole cameras, backprojection/projection, the project's one image sampler, and view synthesis."""

from __future__ import annotations

from collections.abc import Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

# Smallest |z| used when dividing by depth in `project`; Monodepth2 adds 1e-7 to z.
_Z_EPS = 1e-7


@flax.struct.dataclass
class Intrinsics:
    """Pinhole intrinsics in pixels; pixel centres at integer coordinates 0 .. W-1.

    Every field is a float32 array of shape [] (one camera) or [B] (one camera per sample), so an
    `Intrinsics` passes through `jit`, `vmap` and `jax.tree.map` like any other pytree.

    Attributes:
      fx: focal length along x (width), pixels.
      fy: focal length along y (height), pixels.
      cx: principal point x, pixels.
      cy: principal point y, pixels.
    """

    fx: jax.Array
    fy: jax.Array
    cx: jax.Array
    cy: jax.Array

    @classmethod
    def from_values(cls, fx, fy, cx, cy) -> Intrinsics:
        """Builds intrinsics on the host from floats or sequences of floats, validating them.

        Args:
          fx, fy, cx, cy: floats or 1-D sequences of equal length B.

        Returns:
          `Intrinsics` with float32 fields of shape [] or [B].

        Raises:
          ValueError: naming the value if any value is not finite, fx or fy is not > 0, or the
            fields disagree in shape / are not scalars or 1-D.
        """
        values = {}
        for name, value in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
            try:
                arr = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError) as err:
                raise ValueError(f"intrinsics {name}={value!r} is not a number") from err
            if arr.ndim > 1:
                raise ValueError(f"intrinsics {name} must be a scalar or 1-D, got shape {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"intrinsics {name}={value!r} is not finite")
            if name in ("fx", "fy") and not np.all(arr > 0):
                raise ValueError(f"intrinsics {name}={value!r} must be > 0")
            values[name] = arr
        shapes = {v.shape for v in values.values()}
        if len(shapes) != 1:
            raise ValueError(
                "intrinsics fields must have one shape, got "
                + ", ".join(f"{k}{v.shape}" for k, v in values.items())
            )
        return cls(**{k: jnp.asarray(v, jnp.float32) for k, v in values.items()})

    @classmethod
    def stack(cls, cameras: Sequence[Intrinsics]) -> Intrinsics:
        """Stacks scalar cameras into one batched camera (fields [B])."""
        if not cameras:
            raise ValueError("Intrinsics.stack needs at least one camera")
        return jax.tree.map(lambda *xs: jnp.stack(xs), *cameras)

    def rescale(self, old_hw: tuple[int, int], new_hw: tuple[int, int]) -> Intrinsics:
        """Intrinsics of the same camera after resizing the image from `old_hw` to `new_hw`.

        fx' = fx * W'/W, cx' = cx * W'/W, fy' = fy * H'/H, cy' = cy * H'/H (Monodepth2's
        convention of scaling the whole first two rows of K).
        """
        (h, w), (nh, nw) = old_hw, new_hw
        if min(h, w, nh, nw) <= 0:
            raise ValueError(f"rescale needs positive sizes, got {old_hw} -> {new_hw}")
        sx, sy = nw / w, nh / h
        return Intrinsics(fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy)

    def flip_horizontal(self, width: int) -> Intrinsics:
        """Intrinsics of the horizontally mirrored image: cx' = (W - 1) - cx."""
        return self.replace(cx=(width - 1.0) - self.cx)

    def matrix(self) -> jax.Array:
        """K as [..., 3, 3] float32 (leading dims those of the fields)."""
        zero, one = jnp.zeros_like(self.fx), jnp.ones_like(self.fx)
        rows = [[self.fx, zero, self.cx], [zero, self.fy, self.cy], [zero, zero, one]]
        return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)

    def inverse_matrix(self) -> jax.Array:
        """K^-1 as [..., 3, 3] float32, in closed form."""
        zero, one = jnp.zeros_like(self.fx), jnp.ones_like(self.fx)
        rows = [
            [1.0 / self.fx, zero, -self.cx / self.fx],
            [zero, 1.0 / self.fy, -self.cy / self.fy],
            [zero, zero, one],
        ]
        return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def mirror_motion(T: jax.Array) -> jax.Array:
    """Relative camera motion [..., 4, 4] of the left-right mirrored world: F T F, F = diag(-1, 1, 1, 1).

    Pairs with `Intrinsics.flip_horizontal` and flipped images: a point X of the mirrored camera
    is F X of the original one, so the mirrored motion maps F X to F T X.
    """
    f = jnp.asarray([-1.0, 1.0, 1.0, 1.0], T.dtype)
    return T * f[:, None] * f[None, :]


def _per_sample(field: jax.Array, batch: int, what: str) -> jax.Array:
    """Reshapes an intrinsics field of shape [] or [B] to broadcast against [B, H, W]."""
    field = jnp.asarray(field)
    if field.ndim == 0:
        return field
    if field.ndim == 1 and field.shape[0] in (1, batch):
        return field[:, None, None]
    raise ValueError(f"{what}: intrinsics fields must have shape [] or [{batch}], got {field.shape}")


def _check_rank(x: jax.Array, ndim: int, last: int | None, what: str) -> None:
    if x.ndim != ndim or (last is not None and x.shape[-1] != last):
        want = f"rank {ndim}" + (f" with last dim {last}" if last is not None else "")
        raise ValueError(f"{what}: expected {want}, got shape {tuple(x.shape)}")


def pixel_grid(hw: tuple[int, int]) -> jax.Array:
    """Pixel centres (x, y) of an H x W image as float32 [H, W, 2]."""
    h, w = hw
    ys, xs = jnp.meshgrid(jnp.arange(h, dtype=jnp.float32), jnp.arange(w, dtype=jnp.float32), indexing="ij")
    return jnp.stack([xs, ys], axis=-1)


def backproject(depth: jax.Array, K: Intrinsics) -> jax.Array:
    """Lifts every pixel to a 3-D point in the camera frame: D(p) K^-1 (x, y, 1).

    Args:
      depth: [B, H, W, 1] float, z-depth (any unit).
      K: intrinsics with fields [] or [B].

    Returns:
      points [B, H, W, 3] float32 (X right, Y down, Z forward).
    """
    _check_rank(depth, 4, 1, "backproject depth")
    b, h, w, _ = depth.shape
    grid = pixel_grid((h, w))
    fx, fy = _per_sample(K.fx, b, "backproject"), _per_sample(K.fy, b, "backproject")
    cx, cy = _per_sample(K.cx, b, "backproject"), _per_sample(K.cy, b, "backproject")
    z = depth[..., 0]
    x = (grid[None, ..., 0] - cx) / fx * z
    y = (grid[None, ..., 1] - cy) / fy * z
    return jnp.stack([x, y, z], axis=-1)


def transform_points(points: jax.Array, T: jax.Array) -> jax.Array:
    """Applies rigid transforms: R p + t.

    Args:
      points: [B, H, W, 3] float.
      T: [B, 4, 4] float homogeneous transforms (only the top 3 rows are used).

    Returns:
      [B, H, W, 3] float32.
    """
    _check_rank(points, 4, 3, "transform_points points")
    _check_rank(T, 3, None, "transform_points T")
    if T.shape[1:] != (4, 4) or T.shape[0] != points.shape[0]:
        raise ValueError(f"transform_points: T must be [{points.shape[0]}, 4, 4], got {tuple(T.shape)}")
    rot, trans = T[:, :3, :3], T[:, :3, 3]
    return jnp.einsum("bij,bhwj->bhwi", rot, points) + trans[:, None, None, :]


def project(points: jax.Array, K: Intrinsics) -> jax.Array:
    """Projects camera-frame points to pixel coordinates (x, y) = (fx X/Z + cx, fy Y/Z + cy).

    |Z| is clamped to >= 1e-7 (keeping its sign) so points on the camera plane do not divide by 0.

    Args:
      points: [B, H, W, 3] float.
      K: intrinsics with fields [] or [B].

    Returns:
      [B, H, W, 2] float32 pixel coordinates (x, y).
    """
    _check_rank(points, 4, 3, "project points")
    b = points.shape[0]
    fx, fy = _per_sample(K.fx, b, "project"), _per_sample(K.fy, b, "project")
    cx, cy = _per_sample(K.cx, b, "project"), _per_sample(K.cy, b, "project")
    z = points[..., 2]
    z = jnp.where(z >= 0, jnp.maximum(z, _Z_EPS), jnp.minimum(z, -_Z_EPS))
    return jnp.stack([fx * points[..., 0] / z + cx, fy * points[..., 1] / z + cy], axis=-1)


def sample(
    image: jax.Array, coords: jax.Array, *, mode: str = "bilinear", padding: str = "zeros"
) -> jax.Array:
    """Samples `image` at pixel coordinates; the one sampler of the project.

    Numerically equal to `torch.nn.functional.grid_sample(..., align_corners=True)` with the grid
    normalised as x_n = 2 x / (W - 1) - 1 (likewise y). "zeros": taps outside the image read 0;
    "border": coordinates are clamped to [0, W-1] x [0, H-1] first. "nearest" rounds half to even,
    as torch does. Differentiable in `image` and (bilinear) in `coords`.

    Args:
      image: [B, H, W, C]; float for bilinear; any dtype for nearest (kept).
      coords: [B, Ho, Wo, 2] float pixel coordinates (x, y).
      mode: "bilinear" or "nearest".
      padding: "zeros" or "border".

    Returns:
      [B, Ho, Wo, C], float32 for bilinear, the image's dtype for nearest.
    """
    _check_rank(image, 4, None, "sample image")
    _check_rank(coords, 4, 2, "sample coords")
    if coords.shape[0] != image.shape[0]:
        raise ValueError(f"sample: batch of coords {coords.shape[0]} != batch of image {image.shape[0]}")
    if mode not in ("bilinear", "nearest"):
        raise ValueError(f"sample: mode must be 'bilinear' or 'nearest', got {mode!r}")
    if padding not in ("zeros", "border"):
        raise ValueError(f"sample: padding must be 'zeros' or 'border', got {padding!r}")
    b, h, w, c = image.shape
    _, ho, wo, _ = coords.shape
    flat = image.reshape(b, h * w, c)
    x = coords[..., 0].reshape(b, ho * wo).astype(jnp.float32)
    y = coords[..., 1].reshape(b, ho * wo).astype(jnp.float32)
    if padding == "border":
        x = jnp.clip(x, 0.0, w - 1.0)
        y = jnp.clip(y, 0.0, h - 1.0)
    else:
        # Far-away (or non-finite) coordinates read only zeros either way; clipping them to just
        # outside the image keeps the integer conversion below well defined.
        x = jnp.clip(jnp.nan_to_num(x, nan=-2.0), -2.0, w + 1.0)
        y = jnp.clip(jnp.nan_to_num(y, nan=-2.0), -2.0, h + 1.0)

    def taps(xs, ys):
        """Reads the image at integer (x, y) of shape [B, N, k] in one gather -> [B, N, k, C]."""
        inside = (xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1)
        idx = (jnp.clip(ys, 0, h - 1) * w + jnp.clip(xs, 0, w - 1)).reshape(b, -1)
        vals = jnp.take_along_axis(flat, idx[..., None], axis=1).reshape(xs.shape + (c,))
        return jnp.where(inside[..., None], vals, jnp.zeros((), vals.dtype))

    if mode == "nearest":
        out = taps(jnp.round(x).astype(jnp.int32)[..., None], jnp.round(y).astype(jnp.int32)[..., None])[:, :, 0]
    else:
        flat = flat.astype(jnp.float32)
        x0f, y0f = jnp.floor(x), jnp.floor(y)
        wx1, wy1 = x - x0f, y - y0f
        wx0, wy0 = 1.0 - wx1, 1.0 - wy1
        x0, y0 = x0f.astype(jnp.int32), y0f.astype(jnp.int32)
        # The four corners (x0, y0), (x1, y0), (x0, y1), (x1, y1).
        xs = jnp.stack([x0, x0 + 1, x0, x0 + 1], axis=-1)
        ys = jnp.stack([y0, y0, y0 + 1, y0 + 1], axis=-1)
        weights = jnp.stack([wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1], axis=-1)
        out = jnp.sum(taps(xs, ys) * weights[..., None], axis=2)
    return out.reshape(b, ho, wo, c)


def in_view(coords: jax.Array, hw: tuple[int, int], *, tolerance: float = 1e-3) -> jax.Array:
    """bool [..., 1]: coords (x, y) [..., 2] lie inside [0, W-1] x [0, H-1], widened by `tolerance`.

    The default tolerance of 1e-3 px keeps pixels that round-off pushes just past the border (an
    identity warp reprojects the last column to W - 1 + 1e-6) inside.
    """
    h, w = hw
    x, y = coords[..., 0], coords[..., 1]
    lo, hi_x, hi_y = -tolerance, w - 1 + tolerance, h - 1 + tolerance
    return ((x >= lo) & (x <= hi_x) & (y >= lo) & (y <= hi_y))[..., None]


def warp_frame(
    image: jax.Array, depth: jax.Array, K: Intrinsics, T: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Monodepth2 view synthesis: reconstructs frame t from a neighbouring frame.

    Pixel p of frame t is read from `image` at K T D(p) K^-1 p, bilinearly with border padding
    (Monodepth2's padding_mode="border").

    Args:
      image: [B, H, W, C] float, the neighbouring frame (t-1 or t+1).
      depth: [B, H, W, 1] float, depth of frame t.
      K: intrinsics of both frames at this resolution, fields [] or [B].
      T: [B, 4, 4] float, maps points of frame t into the neighbour's camera frame.

    Returns:
      warped [B, H, W, C] float32, and valid [B, H, W, 1] bool: the projection lies inside the
      image (`in_view`, within 1e-3 px) and in front of the neighbour camera (z > 0).
    """
    _check_rank(image, 4, None, "warp_frame image")
    _check_rank(depth, 4, 1, "warp_frame depth")
    if image.shape[:3] != depth.shape[:3]:
        raise ValueError(f"warp_frame: image {tuple(image.shape)} and depth {tuple(depth.shape)} differ in B, H, W")
    points = transform_points(backproject(depth, K), T)
    coords = project(points, K)
    warped = sample(image, coords, mode="bilinear", padding="border")
    valid = in_view(coords, image.shape[1:3]) & (points[..., 2:3] > 0)
    return warped, valid


def intrinsics(k: jax.Array) -> Intrinsics:
    """float [..., 4] (fx, fy, cx, cy) -> Intrinsics with fields of shape [...]."""
    return Intrinsics(fx=k[..., 0], fy=k[..., 1], cx=k[..., 2], cy=k[..., 3])

