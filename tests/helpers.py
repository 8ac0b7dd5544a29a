"""Test data shared by several test files (imported by them; tests never import each other):
random labelled source buffers and the fixed-shape batches of the adaptation step."""

import numpy as np

from codeps_jax.online.batches import source_spec
from codeps_jax.online.buffers import SourceBuffer

# The shared step's sizes (conftest's adapt_step_tiny): target and source frames.
HT, WT, HS, WS = 32, 96, 32, 64
K_T = np.array([37.0, 37.0, 47.5, 20.0], np.float32)
K_S = np.array([70.0, 70.0, 31.5, 15.5], np.float32)


def random_source(rng, hw=(32, 64), n=3):
    """A source buffer of `n` random labelled triplets."""
    buf = SourceBuffer(source_spec(hw), n, seed=0)
    for _ in range(n):
        buf.add({"frames": rng.integers(0, 256, (3, *hw, 3), dtype=np.uint8),
                 "intrinsics": np.array([70, 70, 32, 16], np.float32),
                 "semantic": rng.integers(0, 14, hw).astype(np.uint8),
                 "semantic_weights": np.ones(hw, np.float32)})
    return buf


def panning_frames(rng, n, h, w):
    """uint8 [n, 3, h, w, 3]: random triplets of a camera panning sideways by a pixel a frame."""
    base = rng.integers(0, 256, (n, 1, h, w, 3), dtype=np.uint8)
    shift = np.roll(base, 1, axis=3), base, np.roll(base, -1, axis=3)
    return np.concatenate(shift, axis=1)


def make_batch(rng, *, valid=(1.0, 0.0)):
    """One adaptation batch at the shared step's sizes: the online triplet, two target-replay
    slots (`valid` their weights) and two labelled source-replay triplets."""
    return {
        "online": panning_frames(rng, 1, HT, WT)[0], "online_k": K_T,
        "target": panning_frames(rng, 2, HT, WT), "target_k": np.stack([K_T, K_T]),
        "target_valid": np.array(valid, np.float32),
        "source": panning_frames(rng, 2, HS, WS), "source_k": np.stack([K_S, K_S]),
        "source_semantic": rng.integers(0, 14, (2, HS, WS)).astype(np.uint8),
        "source_weights": np.ones((2, HS, WS), np.float32),
    }
