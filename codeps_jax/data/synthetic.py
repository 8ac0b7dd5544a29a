"""The embedded synthetic driving world: procedural scenes ray-cast in numpy, four domains
(source, target, dusk, and midway halfway between source and target), and any domain derived from
them by a domain expression (`domain_style`: "source~target:0.25", "source+target.camera").

World frame: X right, Y down (the ground is the plane Y = 0, things stand at Y < 0), Z along the
road. Camera frame: OpenCV (x right, y down, z forward); poses are camera-to-world 4x4 matrices.
Rays of one frame share the camera centre, so each box is only tested against the pixels inside
its projected screen rectangle; that keeps a frame at 128x256 near 10 ms on one core.

One ray per pixel by default; ``supersample`` averages S x S rays over each pixel's area
(anti-aliasing; labels stay the centre ray's). Textures are solid noise and stripes keyed by
world position (by object-local position for the moving things), lighting is Lambertian with a
fixed sun plus ambient and distance haze; nothing is view dependent except the sky, so static
surfaces keep their colour from frame to frame and the photometric warping assumption holds
exactly up to resampling.

Ground truth per frame: RGB uint8, z-depth float32 metres (**0 on sky**, the "invalid" value of
`Sample.depth`), semantics in our 14 classes, instances ``class * 1000 + k`` (k >= 1 is a track id
that is stable across frames), and a boolean ``moving`` mask (pixels of things that move).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import zlib
from collections import OrderedDict
from collections.abc import Sequence

import numpy as np

from codeps_jax.classes import CLASS_NAMES, LABEL_DIVISOR, NUM_CLASSES, SKY
from codeps_jax.data.sample import Sample
from codeps_jax.errors import UserError

__all__ = [
    "DOMAINS", "DomainStyle", "STYLES", "STYLE_GROUPS", "domain_style", "default_hw",
    "domain_intrinsics", "render_sequence", "true_geometry", "SyntheticSequence",
]

DOMAINS: tuple[str, ...] = ("source", "target", "dusk", "midway")
_CLS = {name: i for i, name in enumerate(CLASS_NAMES)}
_FAR = 120.0        # metres of z-depth; beyond it the world is sky (haze hides the seam)
_NEAR = 0.05
_RENDER_VERSION = 1  # part of cache keys; bump when the renderer's output changes


@dataclasses.dataclass(frozen=True)
class DomainStyle:
    """Everything that makes one domain look and feel different.

    Attributes:
      aspect: image width / height of the domain's camera.
      default_hw: (H, W) used when no size is given (multiples of 32).
      fx_over_w, cx_frac, cy_frac: focal length and principal point as fractions of W and H
        (square pixels, fy = fx).
      cam_height, pitch_deg: camera height above the road (m) and downward pitch (degrees).
      speed: mean forward motion in metres per frame; stop_rate: stops per 100 frames.
      road_half_width, sidewalk_width, lane_x: road layout; the camera drives at X = lane_x.
      building_*: facade setback from the kerb, probability of a building in a slot, heights.
      tree_rate, hedge_rate, fence_rate: per-metre densities of vegetation and fences.
      parked_rate, moving_rate, person_rate, cyclist_rate: per-metre densities of things.
      truck_fraction: share of moving vehicles that are trucks.
      sun_elevation, sun_azimuth: sun direction in degrees; sun, ambient: RGB radiance.
      sky_horizon, sky_zenith, haze: RGB colours; fog_distance: metres of haze e-folding.
      exposure, gamma, saturation: the camera's tone curve.
      texture_gain, texture_scale: multipliers of per-class noise amplitude and frequency.
      palette_shift: RGB multiplier on all albedos (the domain's "colour grading").
    """

    aspect: float
    default_hw: tuple[int, int]
    fx_over_w: float
    cx_frac: float
    cy_frac: float
    cam_height: float
    pitch_deg: float
    speed: float
    stop_rate: float
    road_half_width: float
    sidewalk_width: float
    lane_x: float
    building_setback: tuple[float, float]
    building_prob: float
    building_height: tuple[float, float]
    tree_rate: float
    hedge_rate: float
    fence_rate: float
    parked_rate: float
    moving_rate: float
    person_rate: float
    cyclist_rate: float
    truck_fraction: float
    sun_elevation: float
    sun_azimuth: float
    sun: tuple[float, float, float]
    ambient: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    sky_zenith: tuple[float, float, float]
    haze: tuple[float, float, float]
    fog_distance: float
    exposure: float
    gamma: float
    saturation: float
    texture_gain: float
    texture_scale: float
    palette_shift: tuple[float, float, float]


STYLES: dict[str, DomainStyle] = {
    # Cityscapes-like: 2:1, narrow field of view, neutral daylight, dense street canyon.
    "source": DomainStyle(
        aspect=2.0, default_hw=(128, 256), fx_over_w=1.1, cx_frac=0.5, cy_frac=0.5,
        cam_height=1.25, pitch_deg=1.0, speed=0.8, stop_rate=1.5,
        road_half_width=5.5, sidewalk_width=3.0, lane_x=1.75,
        building_setback=(0.0, 0.5), building_prob=0.93, building_height=(9.0, 24.0),
        tree_rate=0.03, hedge_rate=0.005, fence_rate=0.01,
        parked_rate=0.13, moving_rate=0.035, person_rate=0.09, cyclist_rate=0.012,
        truck_fraction=0.15,
        sun_elevation=45.0, sun_azimuth=30.0, sun=(0.75, 0.75, 0.73), ambient=(0.42, 0.43, 0.46),
        sky_horizon=(0.78, 0.82, 0.86), sky_zenith=(0.42, 0.58, 0.80), haze=(0.72, 0.75, 0.79),
        fog_distance=220.0, exposure=1.0, gamma=1.0, saturation=0.85,
        texture_gain=0.8, texture_scale=1.0, palette_shift=(1.0, 1.0, 1.0)),
    # KITTI-360-like: 3.7:1, wide field of view, warm light, suburban greenery.
    "target": DomainStyle(
        aspect=3.7, default_hw=(96, 352), fx_over_w=0.39, cx_frac=0.485, cy_frac=0.635,
        cam_height=1.55, pitch_deg=0.0, speed=1.0, stop_rate=1.0,
        road_half_width=5.5, sidewalk_width=1.5, lane_x=1.8,
        building_setback=(7.0, 16.0), building_prob=0.45, building_height=(5.0, 11.0),
        tree_rate=0.16, hedge_rate=0.05, fence_rate=0.04,
        parked_rate=0.06, moving_rate=0.02, person_rate=0.025, cyclist_rate=0.012,
        truck_fraction=0.1,
        sun_elevation=30.0, sun_azimuth=-50.0, sun=(0.95, 0.80, 0.58), ambient=(0.40, 0.37, 0.32),
        sky_horizon=(0.90, 0.86, 0.78), sky_zenith=(0.50, 0.64, 0.85), haze=(0.85, 0.80, 0.70),
        fog_distance=160.0, exposure=1.08, gamma=0.9, saturation=1.2,
        texture_gain=1.5, texture_scale=1.8, palette_shift=(1.08, 1.0, 0.86)),
    # A second target: dusk -- dark, bluish, low sun, mixed suburb, more traffic.
    "dusk": DomainStyle(
        aspect=3.33, default_hw=(96, 320), fx_over_w=0.58, cx_frac=0.5, cy_frac=0.5,
        cam_height=1.65, pitch_deg=0.5, speed=0.9, stop_rate=2.0,
        road_half_width=5.3, sidewalk_width=2.0, lane_x=1.8,
        building_setback=(2.0, 7.0), building_prob=0.7, building_height=(6.0, 16.0),
        tree_rate=0.08, hedge_rate=0.02, fence_rate=0.03,
        parked_rate=0.09, moving_rate=0.05, person_rate=0.04, cyclist_rate=0.02,
        truck_fraction=0.25,
        sun_elevation=6.0, sun_azimuth=75.0, sun=(0.55, 0.30, 0.18), ambient=(0.12, 0.15, 0.26),
        sky_horizon=(0.55, 0.36, 0.36), sky_zenith=(0.08, 0.12, 0.30), haze=(0.22, 0.20, 0.30),
        fog_distance=110.0, exposure=1.35, gamma=1.2, saturation=0.7,
        texture_gain=1.0, texture_scale=0.7, palette_shift=(0.85, 0.92, 1.15)),
}


def interpolate_styles(a: DomainStyle, b: DomainStyle, t: float) -> DomainStyle:
    """The domain a fraction ``t`` of the way from ``a`` (t = 0) to ``b`` (t = 1).

    Every number (and every element of a tuple) is interpolated linearly, except the focal length,
    which is interpolated relative to the image *height* (fx / H = fx_over_w * aspect, the vertical
    field of view) so that the pixel size of things moves evenly; ``default_hw`` keeps H = 96 and
    rounds W = 96 * aspect to a multiple of 32.
    """
    if not 0.0 <= t <= 1.0:
        raise ValueError(f"interpolate_styles: t must be in [0, 1], got {t}")

    def lerp(x, y):
        if isinstance(x, tuple):
            return tuple(lerp(u, v) for u, v in zip(x, y))
        return (1.0 - t) * x + t * y

    fields = {f.name: lerp(getattr(a, f.name), getattr(b, f.name))
              for f in dataclasses.fields(DomainStyle) if f.name != "default_hw"}
    fx_over_h = lerp(a.fx_over_w * a.aspect, b.fx_over_w * b.aspect)
    fields["fx_over_w"] = fx_over_h / fields["aspect"]
    fields["default_hw"] = (96, 32 * max(1, round(96 * fields["aspect"] / 32)))
    return DomainStyle(**fields)


# Halfway between the source and the target in every respect (camera, light, layout, content):
# a domain gap closer to the paper's Cityscapes -> KITTI-360 for our from-scratch network (see the
# README's demo section).
STYLES["midway"] = interpolate_styles(STYLES["source"], STYLES["target"], 0.5)

# Per-class albedo (linear RGB in [0, 1]), noise amplitude and noise frequency (1/m).
_ALBEDO = {
    "road": (0.33, 0.33, 0.34), "sidewalk": (0.62, 0.58, 0.56), "building": (0.6, 0.55, 0.5),
    "fence": (0.52, 0.47, 0.40), "pole": (0.50, 0.52, 0.54), "traffic_sign": (0.8, 0.2, 0.15),
    "vegetation": (0.20, 0.38, 0.12), "terrain": (0.45, 0.55, 0.25), "sky": (0.0, 0.0, 0.0),
    "person": (0.5, 0.3, 0.3), "rider": (0.3, 0.3, 0.5), "car": (0.5, 0.5, 0.5),
    "truck": (0.7, 0.7, 0.7), "two_wheeler": (0.15, 0.15, 0.18),
}
_NOISE_AMP = np.array([0.25, 0.18, 0.20, 0.20, 0.10, 0.08, 0.55, 0.45, 0.0,
                       0.10, 0.10, 0.06, 0.08, 0.10], np.float32)
_NOISE_FREQ = np.array([3.0, 2.0, 0.8, 4.0, 3.0, 2.0, 2.5, 2.2, 1.0,
                        4.0, 4.0, 1.5, 1.0, 4.0], np.float32)
_BUILDING_COLOURS = np.array([
    (0.72, 0.66, 0.56), (0.55, 0.55, 0.56), (0.60, 0.36, 0.28), (0.82, 0.80, 0.76),
    (0.45, 0.42, 0.40), (0.70, 0.58, 0.42), (0.62, 0.66, 0.68)], np.float32)
_CAR_COLOURS = np.array([
    (0.08, 0.08, 0.09), (0.85, 0.85, 0.86), (0.55, 0.56, 0.58), (0.50, 0.06, 0.06),
    (0.06, 0.16, 0.45), (0.30, 0.32, 0.34), (0.75, 0.72, 0.62), (0.10, 0.30, 0.15)], np.float32)
_SIGN_COLOURS = np.array([(0.80, 0.10, 0.08), (0.05, 0.20, 0.65), (0.90, 0.75, 0.10)], np.float32)
_CLOTHES = np.array([(0.10, 0.10, 0.12), (0.60, 0.10, 0.12), (0.15, 0.25, 0.50), (0.70, 0.68, 0.60),
                     (0.30, 0.35, 0.20), (0.45, 0.30, 0.20)], np.float32)

# Surface patterns (per primitive).
_PLAIN, _FACADE, _VEHICLE, _PERSON, _FENCE, _LEAVES = range(6)

_BOX_EDGES = np.array([(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7),
                       (0, 4), (1, 5), (2, 6), (3, 7)])


def default_hw(domain: str) -> tuple[int, int]:
    """The default (H, W) of a domain's camera."""
    return domain_style(domain).default_hw


def domain_intrinsics(domain: str, hw: tuple[int, int]) -> np.ndarray:
    """(fx, fy, cx, cy) float32 [4] in pixels of an image of size ``hw`` for a domain's camera."""
    style = domain_style(domain)
    h, w = hw
    fx = style.fx_over_w * w
    return np.array([fx, fx, style.cx_frac * (w - 1), style.cy_frac * (h - 1)], np.float32)


# The settings a derived domain can take from another one as a group ("source+target.camera").
STYLE_GROUPS: dict[str, tuple[str, ...]] = {
    # the camera (intrinsics, aspect, mounting) and how the vehicle carrying it moves
    "camera": ("aspect", "default_hw", "fx_over_w", "cx_frac", "cy_frac", "cam_height",
               "pitch_deg", "speed", "stop_rate"),
    # what the streets hold: road layout, buildings, vegetation, fences and things
    "layout": ("road_half_width", "sidewalk_width", "lane_x", "building_setback", "building_prob",
               "building_height", "tree_rate", "hedge_rate", "fence_rate", "parked_rate",
               "moving_rate", "person_rate", "cyclist_rate", "truck_fraction"),
    # sun, sky, haze and the camera's tone curve and colour grading
    "light": ("sun_elevation", "sun_azimuth", "sun", "ambient", "sky_horizon", "sky_zenith",
              "haze", "fog_distance", "exposure", "gamma", "saturation", "palette_shift"),
    # the per-class surface noise's amplitude and frequency
    "texture": ("texture_gain", "texture_scale"),
}

_EXPRESSION_HELP = ("a domain is one of {names}, A~B:T (the domain a fraction T in [0, 1] of the "
                    "way from A to B) or X+B.GROUP (X with B's GROUP settings; GROUP one of "
                    "{groups}; may repeat: X+B.camera+C.light)")


def domain_style(domain: str) -> DomainStyle:
    """The style of a built-in domain or of a domain expression.

    Expressions (A, B built-in domain names):
      ``A~B:T``          `interpolate_styles(A, B, T)`, e.g. "source~target:0.25";
      ``X+B.GROUP``      X (a name or an ``A~B:T``) with the fields of ``STYLE_GROUPS[GROUP]`` taken
                         from B, e.g. "source+target.camera"; several may follow one another.
    Raises:
      UserError: naming the expression and the expected form.
    """
    def bad(why: str) -> UserError:
        return UserError(f"bad synthetic domain {domain!r}: {why}; "
                         + _EXPRESSION_HELP.format(names=", ".join(STYLES),
                                                   groups=", ".join(STYLE_GROUPS)))

    def base(name: str) -> DomainStyle:
        if name not in STYLES:
            raise bad(f"unknown domain {name!r}")
        return STYLES[name]

    head, *swaps = str(domain).split("+")
    if "~" in head:
        a, _, rest = head.partition("~")
        b, colon, t = rest.partition(":")
        try:
            frac = float(t) if colon else float("nan")
        except ValueError:
            frac = float("nan")
        if not 0.0 <= frac <= 1.0:
            raise bad(f"{head!r} needs a fraction T in [0, 1] after ':'")
        style = interpolate_styles(base(a), base(b), frac)
    else:
        style = base(head)
    for swap in swaps:
        other, dot, group = swap.partition(".")
        if not dot or group not in STYLE_GROUPS:
            raise bad(f"{swap!r} is not B.GROUP")
        donor = base(other)
        style = dataclasses.replace(style, **{f: getattr(donor, f) for f in STYLE_GROUPS[group]})
    return style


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


# ----------------------------------------------------------------------------------------------
# Noise

def _lattice_hash(hx, hy, hz, seed: int) -> np.ndarray:
    """uint32 avalanche hash of pre-multiplied lattice coordinates -> float32 in [0, 1)."""
    h = hx + hy + hz + np.uint32(seed & 0xFFFFFFFF)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0x5BD1E995)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


_PRIMES = (np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F))


def _value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Trilinear value noise in [0, 1) at points p [M, 3] float32 (lattice spacing 1)."""
    fl = np.floor(p)
    f = p - fl
    w = f * f * (np.float32(3.0) - np.float32(2.0) * f)
    i = fl.astype(np.int32).view(np.uint32)
    terms = []
    for a in range(3):
        h0 = i[:, a] * _PRIMES[a]
        terms.append((h0, h0 + _PRIMES[a]))
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    out = np.zeros(len(p), np.float32)
    for dx in (0, 1):
        ax = wx if dx else 1.0 - wx
        for dy in (0, 1):
            axy = ax * (wy if dy else 1.0 - wy)
            hxy = terms[0][dx] + terms[1][dy]
            for dz in (0, 1):
                out += axy * (wz if dz else 1.0 - wz) * _lattice_hash(hxy, terms[2][dz], 0, seed)
    return out


def _fbm(p: np.ndarray, seed: int) -> np.ndarray:
    """Two octaves of value noise, roughly in [0, 1], mean 0.5."""
    return (_value_noise(p, seed) * np.float32(0.67) +
            _value_noise(p * np.float32(2.03) + np.float32(17.0), seed + 1) * np.float32(0.33))


# ----------------------------------------------------------------------------------------------
# World generation

@dataclasses.dataclass
class _World:
    """All primitives of one sequence (boxes, then spheres), with per-primitive attributes."""

    box_lo: np.ndarray       # [Nb, 3] at frame 0
    box_hi: np.ndarray
    sph_c: np.ndarray        # [Ns, 3]
    sph_r: np.ndarray        # [Ns]
    cls: np.ndarray          # [P] uint8 (P = Nb + Ns)
    inst: np.ndarray         # [P] int32
    vel: np.ndarray          # [P, 3] metres per frame
    colour: np.ndarray       # [P, 3]
    pattern: np.ndarray      # [P] int
    param: np.ndarray        # [P, 2] pattern parameters (e.g. window pitch, floor height)


class _Builder:
    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.boxes: list[tuple] = []
        self.spheres: list[tuple] = []
        self.counters = {c: 0 for c in range(NUM_CLASSES)}

    def new_instance(self, cls_name: str) -> int:
        c = _CLS[cls_name]
        self.counters[c] += 1
        k = (self.counters[c] - 1) % (LABEL_DIVISOR - 1) + 1   # 1..999, reused far apart
        return c * LABEL_DIVISOR + k

    def box(self, cls_name, lo, hi, colour, *, inst=0, vel=(0, 0, 0), pattern=_PLAIN,
            param=(0.0, 0.0)):
        self.boxes.append((np.array(lo, np.float32), np.array(hi, np.float32), _CLS[cls_name],
                           inst, np.array(vel, np.float32), np.array(colour, np.float32),
                           pattern, np.array(param, np.float32)))

    def sphere(self, cls_name, centre, radius, colour, pattern=_LEAVES):
        self.spheres.append((np.array(centre, np.float32), float(radius), _CLS[cls_name], 0,
                             np.zeros(3, np.float32), np.array(colour, np.float32), pattern,
                             np.zeros(2, np.float32)))

    def build(self) -> _World:
        nb = len(self.boxes)
        items = self.boxes + self.spheres

        def col(j, shape, dtype):
            if not items:
                return np.zeros(shape, dtype)
            return np.array([it[j] for it in items], dtype).reshape(shape)

        return _World(
            box_lo=np.array([b[0] for b in self.boxes], np.float32).reshape(nb, 3),
            box_hi=np.array([b[1] for b in self.boxes], np.float32).reshape(nb, 3),
            sph_c=np.array([s[0] for s in self.spheres], np.float32).reshape(-1, 3),
            sph_r=np.array([s[1] for s in self.spheres], np.float32),
            cls=col(2, (-1,), np.uint8), inst=col(3, (-1,), np.int32),
            vel=col(4, (-1, 3), np.float32), colour=col(5, (-1, 3), np.float32),
            pattern=col(6, (-1,), np.int32), param=col(7, (-1, 2), np.float32))


def _vary(rng, colour, amount=0.08):
    return np.clip(np.asarray(colour) * (1.0 + rng.uniform(-amount, amount, 3)), 0.0, 1.0)


def _add_car(b: _Builder, x: float, z: float, heading: int, speed: float, truck: bool):
    """A vehicle centred at (x, z) on the road; heading +1 drives along +Z, -1 along -Z."""
    rng = b.rng
    inst = b.new_instance("truck" if truck else "car")
    cls_name = "truck" if truck else "car"
    vel = (0.0, 0.0, heading * speed)
    colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))] if not truck else _vary(
        rng, (0.75, 0.74, 0.70), 0.15)
    if truck:
        length, width = rng.uniform(6.5, 9.0), rng.uniform(2.3, 2.5)
        cab_len, height = 2.0, rng.uniform(2.9, 3.5)
        front = z + heading * length / 2
        # cargo box and a lower cab in front of it
        zc0, zc1 = sorted((front - heading * cab_len, front))
        zb0, zb1 = sorted((front - heading * (cab_len + 0.2), z - heading * length / 2))
        b.box(cls_name, (x - width / 2, -height, zb0), (x + width / 2, -0.35, zb1), colour,
              inst=inst, vel=vel, pattern=_VEHICLE, param=(0.0, 0.0))
        b.box(cls_name, (x - width / 2, -2.6, zc0), (x + width / 2, -0.3, zc1),
              _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))], inst=inst, vel=vel,
              pattern=_VEHICLE, param=(1.0, 0.0))
        return
    length, width = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9)
    body_h, cabin_h = rng.uniform(0.75, 0.9), rng.uniform(0.55, 0.7)
    cabin_len = length * rng.uniform(0.5, 0.6)
    b.box(cls_name, (x - width / 2, -body_h - 0.15, z - length / 2),
          (x + width / 2, -0.15, z + length / 2), colour, inst=inst, vel=vel, pattern=_VEHICLE,
          param=(0.0, 0.0))
    zc = z - heading * length * 0.05
    b.box(cls_name, (x - width / 2 + 0.08, -body_h - 0.15 - cabin_h, zc - cabin_len / 2),
          (x + width / 2 - 0.08, -body_h - 0.15, zc + cabin_len / 2), colour, inst=inst, vel=vel,
          pattern=_VEHICLE, param=(1.0, 0.0))


def _add_person(b: _Builder, x: float, z: float, speed: float):
    rng = b.rng
    inst = b.new_instance("person")
    h = rng.uniform(1.55, 1.9)
    top = _CLOTHES[rng.integers(len(_CLOTHES))]
    b.box("person", (x - 0.25, -h, z - 0.17), (x + 0.25, 0.0, z + 0.17), top,
          inst=inst, vel=(0.0, 0.0, speed), pattern=_PERSON, param=(h, 0.0))


def _add_cyclist(b: _Builder, x: float, z: float, speed: float, with_rider: bool):
    rng = b.rng
    bike = b.new_instance("two_wheeler")
    vel = (0.0, 0.0, speed)
    b.box("two_wheeler", (x - 0.25, -1.0, z - 0.85), (x + 0.25, 0.0, z + 0.85),
          _vary(rng, (0.15, 0.15, 0.18), 0.5), inst=bike, vel=vel)
    if with_rider:
        rider = b.new_instance("rider")
        b.box("rider", (x - 0.26, -1.75, z - 0.3), (x + 0.26, -1.0, z + 0.3),
              _CLOTHES[rng.integers(len(_CLOTHES))], inst=rider, vel=vel, pattern=_PERSON,
              param=(1.75, 0.0))


def _add_tree(b: _Builder, x: float, z: float, scale: float = 1.0):
    rng = b.rng
    r = rng.uniform(1.4, 2.6) * scale
    trunk_h = rng.uniform(2.0, 3.2) * scale
    leaves = _vary(rng, _ALBEDO["vegetation"], 0.25)
    b.box("vegetation", (x - 0.15, -trunk_h - r * 0.5, z - 0.15), (x + 0.15, 0.0, z + 0.15),
          (0.30, 0.22, 0.15))
    b.sphere("vegetation", (x, -trunk_h - r * 0.8, z), r, leaves)
    if rng.random() < 0.5:
        b.sphere("vegetation", (x + rng.uniform(-0.8, 0.8), -trunk_h - r * 1.4,
                                z + rng.uniform(-0.8, 0.8)), r * 0.7, _vary(rng, leaves, 0.1))


def _spaced(zs: np.ndarray, gap: float) -> np.ndarray:
    """Drops sorted positions closer than ``gap`` to the previous kept one."""
    kept: list[float] = []
    for z in zs.tolist():
        if not kept or z - kept[-1] >= gap:
            kept.append(z)
    return np.asarray(kept)


def _generate_world(style: DomainStyle, z0: float, z1: float, rng: np.random.Generator) -> _World:
    """Places everything along the road between z0 and z1 (metres)."""
    b = _Builder(rng)
    rw, sw = style.road_half_width, style.sidewalk_width
    kerb = rw + sw
    open_land = style.building_setback[0]      # metres of verge between the kerb and the facades
    for side in (-1.0, 1.0):
        # Facades: consecutive slots, each a building or a gap with greenery behind.
        z = z0
        while z < z1:
            width = rng.uniform(7.0, 22.0)
            if rng.random() < style.building_prob:
                setback = rng.uniform(*style.building_setback)
                depth = rng.uniform(8.0, 16.0)
                height = rng.uniform(*style.building_height)
                near = kerb + setback
                x0, x1 = sorted((side * near, side * (near + depth)))
                colour = _vary(rng, _BUILDING_COLOURS[rng.integers(len(_BUILDING_COLOURS))])
                pitch = rng.uniform(2.2, 3.4)
                floor = rng.uniform(2.8, 3.5)
                b.box("building", (x0, -height, z), (x1, 0.0, z + width), colour,
                      pattern=_FACADE, param=(pitch, floor))
            z += width + (rng.uniform(2.0, 6.0) if rng.random() < 0.25 else rng.uniform(0, 0.3))
        # Street furniture and greenery, placed per metre by Poisson rates.
        for kind, rate in (("pole", 0.045), ("tree", style.tree_rate),
                           ("hedge", style.hedge_rate), ("fence", style.fence_rate),
                           ("person", style.person_rate), ("bike", style.cyclist_rate * 0.5),
                           ("parked", style.parked_rate)):
            count = rng.poisson(rate * (z1 - z0))
            zs = np.sort(rng.uniform(z0, z1, count))
            if kind in ("parked", "bike", "person"):
                zs = _spaced(zs, {"parked": 5.6, "bike": 2.0, "person": 0.8}[kind])
            for zz in zs:
                if kind == "pole":
                    x = side * (rw + 0.4)
                    h = rng.uniform(3.5, 6.0)
                    b.box("pole", (x - 0.08, -h, zz - 0.08), (x + 0.08, 0.0, zz + 0.08),
                          _vary(rng, _ALBEDO["pole"]))
                    if rng.random() < 0.8:
                        s = rng.uniform(0.5, 0.8)
                        y = -rng.uniform(2.1, min(h, 3.0))
                        b.box("traffic_sign", (x - s / 2, y - s, zz - 0.13),
                              (x + s / 2, y, zz - 0.09),
                              _SIGN_COLOURS[rng.integers(len(_SIGN_COLOURS))])
                elif kind == "tree":
                    if open_land > 2.0:       # suburb: trees on the verge between kerb and houses
                        x = side * (kerb + rng.uniform(0.8, open_land - 0.5))
                    else:                     # city: street trees on the sidewalk
                        x = side * (rw + sw * 0.65)
                    _add_tree(b, x, zz, 1.0 if open_land > 2.0 else 0.8)
                elif kind == "hedge":
                    if open_land < 2.5:
                        continue
                    x = side * (kerb + rng.uniform(0.5, min(5.0, open_land - 1.5)))
                    length, h = rng.uniform(3.0, 12.0), rng.uniform(0.8, 2.2)
                    x0, x1 = sorted((x, x + side * rng.uniform(0.8, 1.6)))
                    b.box("vegetation", (x0, -h, zz), (x1, 0.0, zz + length),
                          _vary(rng, _ALBEDO["vegetation"], 0.3), pattern=_LEAVES)
                elif kind == "fence":
                    x = side * (kerb + 0.3)
                    length = rng.uniform(5.0, 25.0)
                    x0, x1 = sorted((x, x + side * 0.06))
                    b.box("fence", (x0, -rng.uniform(1.0, 1.6), zz), (x1, 0.0, zz + length),
                          _vary(rng, _ALBEDO["fence"], 0.2), pattern=_FENCE)
                elif kind == "person":
                    x = side * (rw + rng.uniform(0.7, max(sw - 0.3, 0.8)))
                    speed = rng.choice([0.0, rng.uniform(0.08, 0.16)]) * rng.choice([-1, 1])
                    _add_person(b, x, zz, float(speed))
                elif kind == "bike":
                    x = side * (rw + rng.uniform(0.5, max(sw - 0.3, 0.6)))
                    _add_cyclist(b, x, zz, 0.0, with_rider=False)
                elif kind == "parked":
                    x = side * (rw - 1.05)
                    _add_car(b, x, zz, heading=int(side), speed=0.0,
                             truck=rng.random() < style.truck_fraction * 0.3)
    # Moving traffic, one speed per lane so that vehicles never drive through each other:
    # the oncoming lane (-Z), lead traffic in our lane that starts ahead of the camera and is
    # faster than it (+Z), and cyclists between the oncoming lane and the parked cars.
    span = z1 - z0 + 150.0
    oncoming = rng.uniform(0.7, 1.4)
    for zz in _spaced(np.sort(rng.uniform(z0, z1 + 150.0, rng.poisson(style.moving_rate * span))),
                      10.5):
        _add_car(b, -style.lane_x, zz, heading=-1, speed=oncoming,
                 truck=rng.random() < style.truck_fraction)
    lead = rng.uniform(1.45, 1.7)
    for zz in _spaced(np.sort(rng.uniform(14.0, z1, rng.poisson(style.moving_rate * 0.3 * z1))),
                      10.5):
        _add_car(b, style.lane_x, zz, heading=1, speed=lead, truck=False)
    bikes = rng.uniform(0.3, 0.6)
    for zz in _spaced(np.sort(rng.uniform(z0, z1, rng.poisson(style.cyclist_rate * (z1 - z0)))),
                      3.0):
        _add_cyclist(b, -(rw - 2.3), zz, -bikes, with_rider=True)
    return b.build()


# ----------------------------------------------------------------------------------------------
# Camera trajectory

def _trajectory(style: DomainStyle, num_frames: int, rng: np.random.Generator) -> np.ndarray:
    """Camera-to-world poses [N, 4, 4]: forward driving with sway, yaw and complete stops."""
    speeds = np.empty(num_frames, np.float64)
    phase = rng.uniform(0, 2 * np.pi)
    stop_left, ramp = 0, 0.0
    for f in range(num_frames):
        if stop_left == 0 and f > 2 and rng.random() < style.stop_rate / 100.0:
            stop_left = int(rng.integers(4, 11))
        base = style.speed * (1.0 + 0.25 * np.sin(2 * np.pi * f / 60.0 + phase))
        if stop_left > 0:
            stop_left -= 1
            ramp = 0.0
            speeds[f] = 0.0          # exactly zero motion while stopped
        else:
            ramp = min(1.0, ramp + 0.34)
            speeds[f] = base * ramp
    speeds[0] = 0.0
    dist = np.cumsum(speeds)        # travelled distance per frame
    yaw_amp, yaw_len = np.deg2rad(rng.uniform(1.0, 3.0)), rng.uniform(50.0, 90.0)
    sway_amp, sway_len = rng.uniform(0.15, 0.4), rng.uniform(35.0, 70.0)
    p1, p2 = rng.uniform(0, 2 * np.pi, 2)
    poses = np.zeros((num_frames, 4, 4), np.float64)
    pitch = np.deg2rad(style.pitch_deg)
    # Pitch about the camera x axis: positive pitch_deg tilts the optical axis down (+Y world):
    # rx @ (0, 0, 1) = (0, sin, cos).
    rx = np.array([[1, 0, 0], [0, np.cos(pitch), np.sin(pitch)], [0, -np.sin(pitch), np.cos(pitch)]])
    for f, s in enumerate(dist):
        yaw = yaw_amp * np.sin(2 * np.pi * s / yaw_len + p1)
        ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        poses[f, :3, :3] = ry @ rx
        poses[f, :3, 3] = (style.lane_x + sway_amp * np.sin(2 * np.pi * s / sway_len + p2),
                           -style.cam_height, s)
        poses[f, 3, 3] = 1.0
    return poses


# ----------------------------------------------------------------------------------------------
# Rendering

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
    visible = ok.any(1) & (zmin < _FAR) & (u1 >= -0.5) & (u0 <= w - 0.5) & (v1 >= -0.5) & \
        (v0 <= h - 0.5)
    u0 = np.clip(np.floor(u0), 0, w - 1).astype(np.int64)
    u1 = np.clip(np.ceil(u1), 0, w - 1).astype(np.int64)
    v0 = np.clip(np.floor(v0), 0, h - 1).astype(np.int64)
    v1 = np.clip(np.ceil(v1), 0, h - 1).astype(np.int64)
    u1 = np.where(visible, u1, -1)
    return u0, u1, v0, v1, zmin


def _camera_rays(k: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """K^-1 [u, v, 1] for every pixel centre, float64 [H, W, 3] (z = 1: t is the z-depth)."""
    h, w = hw
    fx, fy, cx, cy = (float(v) for v in k)
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([(uu - cx) / fx, (vv - cy) / fy, np.ones_like(uu)], -1)


def _render_frame(world: _World, style: DomainStyle, k: np.ndarray, hw: tuple[int, int],
                  pose: np.ndarray, frame: int, seed: int, d_cam: np.ndarray | None = None) -> dict:
    h, w = hw
    fx, fy, cx, cy = (float(v) for v in k)
    rot = pose[:3, :3].astype(np.float64)
    centre = pose[:3, 3].astype(np.float64)
    if d_cam is None:
        d_cam = _camera_rays(k, hw)
    d = d_cam @ rot.T                                   # world directions, z-depth parameter
    d_safe = np.where(np.abs(d) < 1e-12, 1e-12, d)
    inv_d = (1.0 / d_safe).astype(np.float32)          # float32 halves the slab tests' traffic

    zbuf = np.full((h, w), np.inf)
    prim = np.full((h, w), -2, np.int64)                # -2 sky, -1 ground, >= 0 primitive
    axis = np.zeros((h, w), np.int8)

    # Ground plane Y = 0.
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = -centre[1] / d[..., 1]
    ground = (d[..., 1] > 1e-9) & (tg < _FAR)
    zbuf[ground] = tg[ground]
    prim[ground] = -1
    axis[ground] = 1

    nb = len(world.box_lo)
    shift = world.vel * frame                           # [P, 3]
    if nb:
        lo = world.box_lo + shift[:nb]
        hi = world.box_hi + shift[:nb]
        near = (hi[:, 2] > centre[2] - 40.0) & (lo[:, 2] < centre[2] + _FAR + 10.0)
        ids = np.nonzero(near)[0]
        u0, u1, v0, v1, zmin = _screen_rects(lo[ids], hi[ids], rot, centre, (fx, fy, cx, cy), hw)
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

    ns = len(world.sph_r)
    if ns:
        c = world.sph_c + shift[nb:]
        r = world.sph_r
        near = (c[:, 2] + r > centre[2] - 40.0) & (c[:, 2] - r < centre[2] + _FAR + 10.0)
        ids = np.nonzero(near)[0]
        rr = r[ids][:, None]
        u0, u1, v0, v1, zmin = _screen_rects(c[ids] - rr, c[ids] + rr, rot, centre,
                                             (fx, fy, cx, cy), hw)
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

    return _shade(world, style, d, zbuf, prim, axis, centre, shift, nb, seed)


def _shade(world, style, d, zbuf, prim, axis, centre, shift, nb, seed):
    """Colours the hit points (flat float32 arrays over all pixels; np.where, not masks).

    Returns the frame's dict with rgb float32 [H, W, 3] in [0, 1] (after the tone curve, before
    quantisation: `_Scene.render` averages the rays of a supersampled pixel first).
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
    rw = style.road_half_width
    depth = np.where(hitm, zb, 0.0)
    p = centre + d * depth[:, None]                   # world hit points (float64 geometry)

    # Semantics and instances.
    ax_abs = np.abs(p[:, 0])
    ground_cls = np.where(ax_abs < rw, _CLS["road"],
                          np.where(ax_abs < rw + style.sidewalk_width, _CLS["sidewalk"],
                                   _CLS["terrain"]))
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
    cls_m = semantic.astype(np.int64)

    # Normals: boxes from the slab axis, spheres radial, ground up.
    ax = axis.ravel().astype(np.int64)
    d_ax = np.take_along_axis(d, ax[:, None], 1)[:, 0]
    normal = np.zeros((prim.size, 3), f32)
    normal[np.arange(prim.size), ax] = -np.sign(d_ax)
    issph = isp & (prim >= nb)
    if issph.any():
        j = prim[issph] - nb
        c = world.sph_c[j] + shift[nb:][j]
        normal[issph] = (p[issph] - c) / world.sph_r[j][:, None]

    # Texture coordinates fixed to the world, or to the object for moving things.
    ptex = (p - offset).astype(f32)
    base = np.asarray([_ALBEDO[nm] for nm in CLASS_NAMES], f32)
    albedo = np.where(isp[:, None], colour, base[cls_m])
    freq = _NOISE_FREQ[cls_m] * f32(style.texture_scale)
    amp = _NOISE_AMP[cls_m] * f32(style.texture_gain)
    # Two octaves far apart: fine grain at the class frequency, large patches at ~7 m.
    patch = _value_noise(ptex * f32(0.15 * style.texture_scale), seed + 7)
    noise = (_value_noise(ptex * freq[:, None] + (cls_m[:, None] * 31.7).astype(f32), seed) *
             f32(0.8) + patch * f32(0.2)) - f32(0.5)
    albedo = albedo * (1.0 + 2.0 * amp * noise)[:, None]
    x, y, z = ptex[:, 0], ptex[:, 1], ptex[:, 2]
    height = -y
    vertical = np.abs(normal[:, 1]) < 0.5
    # Low-frequency dry/green patches of terrain and vegetation; leafy speckle.
    green = (cls_m == _CLS["terrain"]) | (cls_m == _CLS["vegetation"])
    tint = np.stack([1.0 + 0.5 * patch, 1.0 + 0.1 * patch, 1.0 - 0.3 * patch], -1)
    albedo = np.where(green[:, None], albedo * tint, albedo)
    leaves = pat == _LEAVES
    albedo = np.where(leaves[:, None], albedo * (1.0 + noise)[:, None], albedo)
    # Ground markings: dashed centre line, solid edge lines, sidewalk tiles, kerb.
    gnd = prim == -1
    axx = np.abs(x)
    mark = gnd & (cls_m == _CLS["road"]) & (((axx < 0.08) & (np.mod(z, 9.0) < 3.0)) |
                                            ((axx > rw - 0.35) & (axx < rw - 0.2)))
    side = gnd & (cls_m == _CLS["sidewalk"])
    tiles = side & ((np.mod(x, 0.6) < 0.04) | (np.mod(z, 0.6) < 0.04))
    albedo = np.where(tiles[:, None], albedo * 0.7, albedo)
    albedo = np.where((side & (axx < rw + 0.25))[:, None], f32(0.7), albedo)
    albedo = np.where(mark[:, None], f32(0.85), albedo)
    # Facades: a window grid on vertical faces, a darker shop-front band at street level.
    fac = pat == _FACADE
    u = np.where(np.abs(normal[:, 0]) > 0.5, z, x)
    pitch, floor = np.maximum(param[:, 0], 1e-3), np.maximum(param[:, 1], 1e-3)
    fu, fv = np.mod(u, pitch) / pitch, np.mod(height, floor)
    win = fac & vertical & (fu > 0.3) & (fu < 0.75) & (fv > 0.9) & (fv < 2.3) & (height > 2.5)
    glass = np.array((0.12, 0.15, 0.2), f32) * (0.7 + 0.6 * patch)[:, None]
    albedo = np.where(win[:, None], glass, albedo)
    shop = fac & vertical & (height < 2.5) & (height > 0.3) & (np.mod(u, 6.0) < 4.0)
    albedo = np.where(shop[:, None], albedo * 0.45, albedo)
    # Vehicles: glass on the cabin's vertical faces, dark under-body and tyres.
    veh = pat == _VEHICLE
    albedo = np.where((veh & vertical & (param[:, 0] > 0.5))[:, None],
                      np.array((0.1, 0.12, 0.15), f32), albedo)
    albedo = np.where((veh & vertical & (height < 0.45))[:, None], albedo * 0.35, albedo)
    # People and riders: trousers below ~47 % of the height, a skin-coloured head.
    per = pat == _PERSON
    tall = np.maximum(param[:, 0], 1.0)
    albedo = np.where((per & (height < 0.47 * tall))[:, None], np.array((0.15, 0.16, 0.22), f32),
                      albedo)
    albedo = np.where((per & (height > 0.87 * tall))[:, None], np.array((0.75, 0.55, 0.45), f32),
                      albedo)
    # Fences: vertical slats.
    albedo = np.where(((pat == _FENCE) & (np.mod(z, 0.18) < 0.07))[:, None], albedo * 0.55, albedo)
    albedo = np.clip(albedo * np.asarray(style.palette_shift, f32), 0.0, 1.0)

    # Lambertian sun + hemisphere ambient, then distance haze.
    el, az = np.deg2rad(style.sun_elevation), np.deg2rad(style.sun_azimuth)
    sun_dir = np.array([np.cos(el) * np.sin(az), -np.sin(el), np.cos(el) * np.cos(az)], f32)
    lam = np.clip(normal @ sun_dir, 0.0, None)[:, None]
    up = np.clip(-normal[:, 1], -1.0, 1.0)[:, None]
    ambient = np.asarray(style.ambient, f32) * (0.75 + 0.25 * up)
    radiance = albedo * (ambient + np.asarray(style.sun, f32) * lam)
    d32 = d.astype(f32)
    ray_len = np.sqrt((d32 * d32).sum(-1))
    fog = np.exp(-(depth.astype(f32) * ray_len) / f32(style.fog_distance))[:, None]
    radiance = radiance * fog + np.asarray(style.haze, f32) * (1.0 - fog)

    # Sky: a gradient in world elevation of the ray (+ sun glow), the same in every frame.
    img = radiance
    if sky.any():
        dn = d32[sky] / ray_len[sky][:, None]
        tsky = np.clip(np.clip(-dn[:, 1], 0.0, 1.0) * 2.5, 0.0, 1.0)[:, None] ** 0.7
        sky_rgb = (np.asarray(style.sky_horizon, f32) * (1 - tsky) +
                   np.asarray(style.sky_zenith, f32) * tsky)
        glow = np.clip(dn @ sun_dir, 0.0, 1.0) ** 16
        img[sky] = sky_rgb + np.asarray(style.sun, f32) * (glow[:, None] * 0.6)

    # Tone curve: exposure, saturation, gamma.
    img = img * f32(style.exposure)
    grey = img.mean(-1, keepdims=True)
    img = grey + (img - grey) * f32(style.saturation)
    img = np.clip(img, 0.0, 1.0) ** f32(style.gamma)
    return dict(rgb=img.reshape(h, w, 3), depth=depth.astype(np.float32).reshape(h, w),
                semantic=semantic.reshape(h, w), instance=instance.reshape(h, w),
                moving=moving.reshape(h, w))


# ----------------------------------------------------------------------------------------------
# Public API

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


class _Scene:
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
        self.poses = _trajectory(self.style, self.num_frames, traj_rng)
        z_end = float(self.poses[-1, 2, 3])
        self.world = _generate_world(self.style, -40.0, z_end + _FAR + 20.0, world_rng)
        self.intrinsics = domain_intrinsics(domain, self.hw)
        self.supersample = s = check_supersample(supersample)
        # Sub-pixel u' = s u + i (i = 0..s-1) is the ray through u + (i - s // 2) / s.
        fx, fy, cx, cy = (float(v) for v in self.intrinsics)
        self._k_fine = np.array([s * fx, s * fy, s * cx + s // 2, s * cy + s // 2])
        self._hw_fine = (s * self.hw[0], s * self.hw[1])
        self._rays = _camera_rays(self._k_fine, self._hw_fine)

    def render(self, t: int) -> dict:
        fine = _render_frame(self.world, self.style, self._k_fine, self._hw_fine, self.poses[t],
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
      supersample: odd s >= 1; each pixel's colour averages s x s rays over its area (`_Scene`).
    Returns:
      dict with rgb uint8 [N, H, W, 3], depth float32 [N, H, W] (z-depth in metres, 0 on sky),
      semantic uint8 [N, H, W] (our 14 classes), instance int32 [N, H, W] (class*1000 + k on
      things, 0 elsewhere), moving bool [N, H, W] (pixels of moving things), intrinsics float32
      [4] (fx, fy, cx, cy) in pixels, poses float32 [N, 4, 4] camera-to-world.
    """
    scene = _Scene(domain, num_frames, hw, seed, split, supersample)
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
        self._scene = _Scene(domain, num_frames, hw, seed, split, supersample)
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
