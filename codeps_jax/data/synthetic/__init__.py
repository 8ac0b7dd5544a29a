"""The embedded synthetic driving world: procedural scenes ray-cast in numpy, four domains
(source, target, dusk, and midway halfway between source and target), and any domain derived from
them by a domain expression (`domain_style`: "source~target:0.25", "source+target.camera").

World frame: X right, Y down (the ground is the plane Y = 0, things stand at Y < 0), Z along the
road. Camera frame: OpenCV (x right, y down, z forward); poses are camera-to-world 4x4 matrices.
Rays of one frame share the camera centre, so each box is only tested against the pixels inside
its projected screen rectangle, so a frame costs in proportion to the boxes' screen area, not
boxes x pixels (measured by benchmarks/render.py; current numbers in benchmarks/README.md).

One ray per pixel by default; ``supersample`` averages S x S rays over each pixel's area
(anti-aliasing; labels stay the centre ray's). Textures are solid noise and stripes keyed by
world position (by object-local position for the moving things), lighting is Lambertian with a
fixed sun plus ambient and distance haze; nothing is view dependent except the sky, so static
surfaces keep their colour from frame to frame and the photometric warping assumption holds
exactly up to resampling.

Ground truth per frame: RGB uint8, z-depth float32 metres (**0 on sky**, the "invalid" value of
`Sample.depth`), semantics in our 14 classes, instances ``class * 1000 + k`` (k >= 1 is a track id
that is stable across frames), and a boolean ``moving`` mask (pixels of things that move).

Modules: `styles` (the domains and domain expressions), `materials` (per-class albedo, texture
noise, surface patterns), `noise` (solid value noise), `world` (the procedural street),
`trajectory` (the camera's path), `raycast` (rays and hits), `shading` (colours of the hits),
`sequence` (scenes, whole sequences, true geometry, the frame-triplet dataset and its caches).
"""

from __future__ import annotations

from codeps_jax.data.synthetic.materials import CLASS_ID
from codeps_jax.data.synthetic.raycast import render_frame
from codeps_jax.data.synthetic.sequence import (Scene, SyntheticSequence, check_supersample,
                                                relative_motion, render_sequence, true_geometry)
from codeps_jax.data.synthetic.styles import (DOMAINS, STYLE_GROUPS, STYLES, DomainStyle,
                                              default_hw, domain_intrinsics, domain_style,
                                              interpolate_styles)

__all__ = [
    "DOMAINS", "DomainStyle", "STYLES", "STYLE_GROUPS", "domain_style", "default_hw",
    "domain_intrinsics", "interpolate_styles", "check_supersample", "render_sequence",
    "relative_motion", "true_geometry", "SyntheticSequence", "Scene", "render_frame", "CLASS_ID",
]
