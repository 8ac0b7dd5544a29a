"""The synthetic world's domains: their styles, the built-in ones, and domain expressions."""

from __future__ import annotations

import dataclasses

import numpy as np

from codeps_jax.errors import UserError

DOMAINS: tuple[str, ...] = ("source", "target", "dusk", "midway")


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
