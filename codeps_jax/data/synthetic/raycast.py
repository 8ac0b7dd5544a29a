"""Ray casting of the synthetic world: camera rays, each primitive tested only against the pixels
of its projected screen rectangle, nearest hit per pixel; `shading.shade` colours the hits."""

from __future__ import annotations

import numpy as np

from codeps_jax.data.synthetic.shading import shade
from codeps_jax.data.synthetic.styles import DomainStyle
from codeps_jax.data.synthetic.world import World

FAR = 120.0        # metres of z-depth; beyond it the world is sky (haze hides the seam)
_NEAR = 0.05

_BOX_EDGES = np.array([(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7),
                       (0, 4), (1, 5), (2, 6), (3, 7)])


def _screen_rects(lo, hi, rot, centre, k, hw):
    """Projected screen rectangles of boxes [N, 3] (clipped at the near plane).

    Returns (u0, u1, v0, v1, zmin) int arrays and nearest z per box; boxes with u0 > u1 are
    off-screen.
    """
    h, w = hw
    fx, fy, cx, cy = k
    idx = np.arange(8)
    bits = ((idx[:, None] >> np.arange(3)) & 1).astype(bool)          # corner i: bit a -> hi on a
    corners = np.where(bits[None], hi[:, None, :], lo[:, None, :])   # [N, 8, 3]
    cam = (corners - centre) @ rot                   # world -> camera (R^T (p - c)), row form
    z = cam[..., 2]
    a, bb = cam[:, _BOX_EDGES[:, 0]], cam[:, _BOX_EDGES[:, 1]]          # [N, 12, 3]
    za, zb = a[..., 2], bb[..., 2]
    crosses = (za - _NEAR) * (zb - _NEAR) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(crosses, (_NEAR - za) / (zb - za), 0.0)
    inter = a + s[..., None] * (bb - a)
    pts = np.concatenate([cam, inter], axis=1)                            # [N, 20, 3]
    ok = np.concatenate([z >= _NEAR, crosses], axis=1)
    pz = np.where(ok, np.maximum(pts[..., 2], _NEAR), 1.0)
    u = fx * pts[..., 0] / pz + cx
    v = fy * pts[..., 1] / pz + cy
    big = 1e9
    u0 = np.where(ok, u, big).min(1)
    u1 = np.where(ok, u, -big).max(1)
    v0 = np.where(ok, v, big).min(1)
    v1 = np.where(ok, v, -big).max(1)
    zmin = np.where(ok, pts[..., 2], big).min(1)
    visible = ok.any(1) & (zmin < FAR) & (u1 >= -0.5) & (u0 <= w - 0.5) & (v1 >= -0.5) & \
        (v0 <= h - 0.5)
    u0 = np.clip(np.floor(u0), 0, w - 1).astype(np.int64)
    u1 = np.clip(np.ceil(u1), 0, w - 1).astype(np.int64)
    v0 = np.clip(np.floor(v0), 0, h - 1).astype(np.int64)
    v1 = np.clip(np.ceil(v1), 0, h - 1).astype(np.int64)
    u1 = np.where(visible, u1, -1)
    return u0, u1, v0, v1, zmin


def camera_rays(k: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """K^-1 [u, v, 1] for every pixel centre, float64 [H, W, 3] (z = 1: t is the z-depth)."""
    h, w = hw
    fx, fy, cx, cy = (float(v) for v in k)
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([(uu - cx) / fx, (vv - cy) / fy, np.ones_like(uu)], -1)


def render_frame(world: World, style: DomainStyle, k: np.ndarray, hw: tuple[int, int],
                 pose: np.ndarray, frame: int, seed: int, d_cam: np.ndarray | None = None) -> dict:
    """Renders frame ``frame`` of ``world`` seen from camera-to-world ``pose`` [4, 4].

    Args:
      k: (fx, fy, cx, cy) in pixels of an image of size ``hw`` = (H, W).
      seed: the texture noise's seed.
      d_cam: `camera_rays(k, hw)` when the caller keeps them from frame to frame.
    Returns:
      `shading.shade`'s dict: rgb float32 [H, W, 3] in [0, 1], depth float32 [H, W] (0 on sky),
      semantic uint8, instance int32 and moving bool [H, W].
    """
    h, w = hw
    fx, fy, cx, cy = (float(v) for v in k)
    rot = pose[:3, :3].astype(np.float64)
    centre = pose[:3, 3].astype(np.float64)
    if d_cam is None:
        d_cam = camera_rays(k, hw)
    d = d_cam @ rot.T                                   # world directions, z-depth parameter

    zbuf = np.full((h, w), np.inf)
    prim = np.full((h, w), -2, np.int64)                # -2 sky, -1 ground, >= 0 primitive
    axis = np.zeros((h, w), np.int8)
    _hit_ground(d, centre, zbuf, prim, axis)
    nb = len(world.box_lo)
    shift = world.vel * frame                           # [P, 3]
    if nb:
        _hit_boxes(world, shift, d, rot, centre, (fx, fy, cx, cy), hw, zbuf, prim, axis)
    if len(world.sph_r):
        _hit_spheres(world, shift, d, rot, centre, (fx, fy, cx, cy), hw, zbuf, prim)
    return shade(world, style, d, zbuf, prim, axis, centre, shift, nb, seed)


# The _hit_* steps write the nearest hit so far into zbuf (z-depth), prim (what was hit) and axis
# (the box face's normal axis), all [H, W], in place.

def _hit_ground(d, centre, zbuf, prim, axis):
    """The ground plane Y = 0 (up to FAR)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -centre[1] / d[..., 1]
    ground = (d[..., 1] > 1e-9) & (tg < FAR)
    zbuf[ground] = tg[ground]
    prim[ground] = -1
    axis[ground] = 1


def _hit_boxes(world, shift, d, rot, centre, k, hw, zbuf, prim, axis):
    """The boxes near the camera, nearest first, by slab tests inside their screen rectangles."""
    d_safe = np.where(np.abs(d) < 1e-12, 1e-12, d)
    inv_d = (1.0 / d_safe).astype(np.float32)          # float32 halves the slab tests' traffic
    nb = len(world.box_lo)
    lo = world.box_lo + shift[:nb]
    hi = world.box_hi + shift[:nb]
    near = (hi[:, 2] > centre[2] - 40.0) & (lo[:, 2] < centre[2] + FAR + 10.0)
    ids = np.nonzero(near)[0]
    u0, u1, v0, v1, zmin = _screen_rects(lo[ids], hi[ids], rot, centre, k, hw)
    order = np.argsort(zmin)
    rel = np.stack([lo[ids] - centre, hi[ids] - centre], 1).astype(np.float32)  # [n, 2, 3]
    for j in order:
        if u1[j] < 0:
            continue
        sl = (slice(v0[j], v1[j] + 1), slice(u0[j], u1[j] + 1))
        zb = zbuf[sl]
        t = rel[j][:, None, None, :] * inv_d[sl][None]             # [2, h, w, 3]
        tn = np.minimum(t[0], t[1])
        tf = np.maximum(t[0], t[1])
        tmin = tn.max(-1)
        hit = (tf.min(-1) >= tmin) & (tmin > _NEAR) & (tmin < zb)
        if not hit.any():
            continue
        zb[hit] = tmin[hit]
        prim[sl][hit] = ids[j]
        axis[sl][hit] = tn.argmax(-1)[hit]


def _hit_spheres(world, shift, d, rot, centre, k, hw, zbuf, prim):
    """The spheres near the camera, nearest first, inside their bounding boxes' rectangles."""
    nb = len(world.box_lo)
    c = world.sph_c + shift[nb:]
    r = world.sph_r
    near = (c[:, 2] + r > centre[2] - 40.0) & (c[:, 2] - r < centre[2] + FAR + 10.0)
    ids = np.nonzero(near)[0]
    rr = r[ids][:, None]
    u0, u1, v0, v1, zmin = _screen_rects(c[ids] - rr, c[ids] + rr, rot, centre, k, hw)
    for j in np.argsort(zmin):
        if u1[j] < 0:
            continue
        sl = (slice(v0[j], v1[j] + 1), slice(u0[j], u1[j] + 1))
        dd = d[sl]
        oc = centre - c[ids[j]]
        a = (dd * dd).sum(-1)
        bq = dd @ oc
        disc = bq * bq - a * (oc @ oc - r[ids[j]] ** 2)
        with np.errstate(invalid="ignore"):
            t = (-bq - np.sqrt(disc)) / a
        zb = zbuf[sl]
        hit = (disc >= 0) & (t > _NEAR) & (t < zb)
        if not hit.any():
            continue
        zb[hit] = t[hit]
        prim[sl][hit] = nb + ids[j]
