"""Solid value noise keyed by 3-D position: the synthetic world's textures."""

from __future__ import annotations

import numpy as np


def _lattice_hash(hx, hy, hz, seed: int) -> np.ndarray:
    """uint32 avalanche hash of pre-multiplied lattice coordinates -> float32 in [0, 1)."""
    h = hx + hy + hz + np.uint32(seed & 0xFFFFFFFF)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0x5BD1E995)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


_PRIMES = (np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F))


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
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
