"""Shading of the synthetic world's ray hits: labels, normals, textured albedo, sun, ambient and
haze, the sky, and the camera's tone curve."""

from __future__ import annotations

import numpy as np

from codeps_jax.classes import CLASS_NAMES, SKY
from codeps_jax.data.synthetic.materials import (ALBEDO, CLASS_ID, FACADE, FENCE, LEAVES,
                                                 NOISE_AMP, NOISE_FREQ, PERSON, VEHICLE)
from codeps_jax.data.synthetic.noise import value_noise
from codeps_jax.data.synthetic.styles import DomainStyle
from codeps_jax.data.synthetic.world import World


def shade(world: World, style: DomainStyle, d, zbuf, prim, axis, centre, shift, nb: int,
          seed: int) -> dict:
    """Colours the hit points (flat float32 arrays over all pixels; np.where, not masks).

    Args:
      d: world ray directions float64 [H, W, 3] with z-depth as the ray parameter; zbuf, prim,
        axis: [H, W] nearest hit's z-depth, what it hit (-2 sky, -1 ground, >= 0 primitive) and
        the normal axis of a box face; centre: camera centre [3]; shift: [P, 3] the primitives'
        displacement at this frame; nb: number of boxes; seed: the texture noise's seed.
    Returns the frame's dict with rgb float32 [H, W, 3] in [0, 1] (after the tone curve, before
    quantisation: `Scene.render` averages the rays of a supersampled pixel first).
    """
    h, w = prim.shape
    f32 = np.float32
    prim = prim.ravel()
    d = d.reshape(-1, 3)
    zb = zbuf.ravel()
    sky = prim == -2
    hitm = ~sky
    isp = prim >= 0
    pid = np.where(isp, prim, 0)
    depth = np.where(hitm, zb, 0.0)
    p = centre + d * depth[:, None]                   # world hit points (float64 geometry)
    semantic, instance, moving, pat, param, colour, offset = _surface(world, style, p, prim, isp,
                                                                      pid, shift)
    cls_m = semantic.astype(np.int64)
    normal = _normals(world, d, axis, p, prim, isp, shift, nb)
    # Texture coordinates fixed to the world, or to the object for moving things.
    ptex = (p - offset).astype(f32)
    albedo = _albedo(style, ptex, normal, cls_m, prim, isp, pat, param, colour, seed)
    # The sun's direction and the rays' lengths, for the light and the sky.
    el, az = np.deg2rad(style.sun_elevation), np.deg2rad(style.sun_azimuth)
    sun_dir = np.array([np.cos(el) * np.sin(az), -np.sin(el), np.cos(el) * np.cos(az)], f32)
    d32 = d.astype(f32)
    ray_len = np.sqrt((d32 * d32).sum(-1))
    img = _lighting(style, albedo, normal, depth, ray_len, sun_dir)
    if sky.any():
        img[sky] = _sky_colour(style, d32[sky] / ray_len[sky][:, None], sun_dir)
    img = _tone_curve(style, img)
    return dict(rgb=img.reshape(h, w, 3), depth=depth.astype(np.float32).reshape(h, w),
                semantic=semantic.reshape(h, w), instance=instance.reshape(h, w),
                moving=moving.reshape(h, w))


def _surface(world, style, p, prim, isp, pid, shift):
    """Semantics, instances, the moving mask and the hit primitive's pattern, pattern parameters,
    colour and displacement (flat over the pixels)."""
    f32 = np.float32
    rw = style.road_half_width
    ax_abs = np.abs(p[:, 0])
    ground_cls = np.where(ax_abs < rw, CLASS_ID["road"],
                          np.where(ax_abs < rw + style.sidewalk_width, CLASS_ID["sidewalk"],
                                   CLASS_ID["terrain"]))
    if len(world.cls):
        semantic = np.where(isp, world.cls[pid], np.where(prim == -1, ground_cls, SKY))
        instance = np.where(isp, world.inst[pid], 0).astype(np.int32)
        speed = np.abs(world.vel).sum(-1)
        moving = isp & (speed[pid] > 0)
        pat = np.where(isp, world.pattern[pid], -1)
        param = world.param[pid]
        colour = world.colour[pid]
        offset = shift[pid] * isp[:, None]
    else:
        semantic = np.where(prim == -1, ground_cls, SKY)
        instance = np.zeros(prim.shape, np.int32)
        moving = np.zeros(prim.shape, bool)
        pat = np.full(prim.shape, -1)
        param = np.zeros((prim.size, 2), f32)
        colour = np.zeros((prim.size, 3), f32)
        offset = 0.0
    semantic = semantic.astype(np.uint8)
    return semantic, instance, moving, pat, param, colour, offset


def _normals(world, d, axis, p, prim, isp, shift, nb):
    """float32 [M, 3]: boxes from the slab axis, spheres radial, ground up."""
    f32 = np.float32
    ax = axis.ravel().astype(np.int64)
    d_ax = np.take_along_axis(d, ax[:, None], 1)[:, 0]
    normal = np.zeros((prim.size, 3), f32)
    normal[np.arange(prim.size), ax] = -np.sign(d_ax)
    issph = isp & (prim >= nb)
    if issph.any():
        j = prim[issph] - nb
        c = world.sph_c[j] + shift[nb:][j]
        normal[issph] = (p[issph] - c) / world.sph_r[j][:, None]
    return normal


def _albedo(style, ptex, normal, cls_m, prim, isp, pat, param, colour, seed):
    """float32 [M, 3] in [0, 1]: class or primitive colour, noise texture, painted details."""
    f32 = np.float32
    rw = style.road_half_width
    base = np.asarray([ALBEDO[nm] for nm in CLASS_NAMES], f32)
    albedo = np.where(isp[:, None], colour, base[cls_m])
    freq = NOISE_FREQ[cls_m] * f32(style.texture_scale)
    amp = NOISE_AMP[cls_m] * f32(style.texture_gain)
    # Two octaves far apart: fine grain at the class frequency, large patches at ~7 m.
    patch = value_noise(ptex * f32(0.15 * style.texture_scale), seed + 7)
    noise = (value_noise(ptex * freq[:, None] + (cls_m[:, None] * 31.7).astype(f32), seed) *
             f32(0.8) + patch * f32(0.2)) - f32(0.5)
    albedo = albedo * (1.0 + 2.0 * amp * noise)[:, None]
    x, y, z = ptex[:, 0], ptex[:, 1], ptex[:, 2]
    height = -y
    vertical = np.abs(normal[:, 1]) < 0.5
    # Low-frequency dry/green patches of terrain and vegetation; leafy speckle.
    green = (cls_m == CLASS_ID["terrain"]) | (cls_m == CLASS_ID["vegetation"])
    tint = np.stack([1.0 + 0.5 * patch, 1.0 + 0.1 * patch, 1.0 - 0.3 * patch], -1)
    albedo = np.where(green[:, None], albedo * tint, albedo)
    leaves = pat == LEAVES
    albedo = np.where(leaves[:, None], albedo * (1.0 + noise)[:, None], albedo)
    # Ground markings: dashed centre line, solid edge lines, sidewalk tiles, kerb.
    gnd = prim == -1
    axx = np.abs(x)
    mark = gnd & (cls_m == CLASS_ID["road"]) & (((axx < 0.08) & (np.mod(z, 9.0) < 3.0)) |
                                            ((axx > rw - 0.35) & (axx < rw - 0.2)))
    side = gnd & (cls_m == CLASS_ID["sidewalk"])
    tiles = side & ((np.mod(x, 0.6) < 0.04) | (np.mod(z, 0.6) < 0.04))
    albedo = np.where(tiles[:, None], albedo * 0.7, albedo)
    albedo = np.where((side & (axx < rw + 0.25))[:, None], f32(0.7), albedo)
    albedo = np.where(mark[:, None], f32(0.85), albedo)
    # Facades: a window grid on vertical faces, a darker shop-front band at street level.
    fac = pat == FACADE
    u = np.where(np.abs(normal[:, 0]) > 0.5, z, x)
    pitch, floor = np.maximum(param[:, 0], 1e-3), np.maximum(param[:, 1], 1e-3)
    fu, fv = np.mod(u, pitch) / pitch, np.mod(height, floor)
    win = fac & vertical & (fu > 0.3) & (fu < 0.75) & (fv > 0.9) & (fv < 2.3) & (height > 2.5)
    glass = np.array((0.12, 0.15, 0.2), f32) * (0.7 + 0.6 * patch)[:, None]
    albedo = np.where(win[:, None], glass, albedo)
    shop = fac & vertical & (height < 2.5) & (height > 0.3) & (np.mod(u, 6.0) < 4.0)
    albedo = np.where(shop[:, None], albedo * 0.45, albedo)
    # Vehicles: glass on the cabin's vertical faces, dark under-body and tyres.
    veh = pat == VEHICLE
    albedo = np.where((veh & vertical & (param[:, 0] > 0.5))[:, None],
                      np.array((0.1, 0.12, 0.15), f32), albedo)
    albedo = np.where((veh & vertical & (height < 0.45))[:, None], albedo * 0.35, albedo)
    # People and riders: trousers below ~47 % of the height, a skin-coloured head.
    per = pat == PERSON
    tall = np.maximum(param[:, 0], 1.0)
    albedo = np.where((per & (height < 0.47 * tall))[:, None], np.array((0.15, 0.16, 0.22), f32),
                      albedo)
    albedo = np.where((per & (height > 0.87 * tall))[:, None], np.array((0.75, 0.55, 0.45), f32),
                      albedo)
    # Fences: vertical slats.
    albedo = np.where(((pat == FENCE) & (np.mod(z, 0.18) < 0.07))[:, None], albedo * 0.55, albedo)
    albedo = np.clip(albedo * np.asarray(style.palette_shift, f32), 0.0, 1.0)
    return albedo


def _lighting(style, albedo, normal, depth, ray_len, sun_dir):
    """Lambertian sun + hemisphere ambient, then distance haze."""
    f32 = np.float32
    lam = np.clip(normal @ sun_dir, 0.0, None)[:, None]
    up = np.clip(-normal[:, 1], -1.0, 1.0)[:, None]
    ambient = np.asarray(style.ambient, f32) * (0.75 + 0.25 * up)
    radiance = albedo * (ambient + np.asarray(style.sun, f32) * lam)
    fog = np.exp(-(depth.astype(f32) * ray_len) / f32(style.fog_distance))[:, None]
    radiance = radiance * fog + np.asarray(style.haze, f32) * (1.0 - fog)
    return radiance


def _sky_colour(style, dn, sun_dir):
    """A gradient in world elevation of the unit rays dn [M, 3] (+ sun glow), the same in every
    frame."""
    f32 = np.float32
    tsky = np.clip(np.clip(-dn[:, 1], 0.0, 1.0) * 2.5, 0.0, 1.0)[:, None] ** 0.7
    sky_rgb = (np.asarray(style.sky_horizon, f32) * (1 - tsky) +
               np.asarray(style.sky_zenith, f32) * tsky)
    glow = np.clip(dn @ sun_dir, 0.0, 1.0) ** 16
    return sky_rgb + np.asarray(style.sun, f32) * (glow[:, None] * 0.6)


def _tone_curve(style, img):
    """The camera's exposure, saturation and gamma."""
    f32 = np.float32
    img = img * f32(style.exposure)
    grey = img.mean(-1, keepdims=True)
    img = grey + (img - grey) * f32(style.saturation)
    img = np.clip(img, 0.0, 1.0) ** f32(style.gamma)
    return img
