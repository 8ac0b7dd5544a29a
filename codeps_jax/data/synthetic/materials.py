"""What the synthetic world's surfaces are made of: per-class albedo and texture noise, and the
surface patterns a primitive can carry (facade windows, vehicle glass, clothes, fence slats,
leaves)."""

from __future__ import annotations

import numpy as np

from codeps_jax.classes import CLASS_NAMES

# Class name -> its label value (index in CLASS_NAMES).
CLASS_ID = {name: i for i, name in enumerate(CLASS_NAMES)}

# Per-class albedo (linear RGB in [0, 1]), noise amplitude and noise frequency (1/m).
ALBEDO = {
    "road": (0.33, 0.33, 0.34), "sidewalk": (0.62, 0.58, 0.56), "building": (0.6, 0.55, 0.5),
    "fence": (0.52, 0.47, 0.40), "pole": (0.50, 0.52, 0.54), "traffic_sign": (0.8, 0.2, 0.15),
    "vegetation": (0.20, 0.38, 0.12), "terrain": (0.45, 0.55, 0.25), "sky": (0.0, 0.0, 0.0),
    "person": (0.5, 0.3, 0.3), "rider": (0.3, 0.3, 0.5), "car": (0.5, 0.5, 0.5),
    "truck": (0.7, 0.7, 0.7), "two_wheeler": (0.15, 0.15, 0.18),
}
NOISE_AMP = np.array([0.25, 0.18, 0.20, 0.20, 0.10, 0.08, 0.55, 0.45, 0.0,
                      0.10, 0.10, 0.06, 0.08, 0.10], np.float32)
NOISE_FREQ = np.array([3.0, 2.0, 0.8, 4.0, 3.0, 2.0, 2.5, 2.2, 1.0,
                       4.0, 4.0, 1.5, 1.0, 4.0], np.float32)

# Surface patterns (per primitive).
PLAIN, FACADE, VEHICLE, PERSON, FENCE, LEAVES = range(6)
