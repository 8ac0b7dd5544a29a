"""What the runs feed on: frame checks."""

import dataclasses

import numpy as np
import pytest

from codeps_jax.data.feed import checked_sample
from codeps_jax.data.sample import Sample
from codeps_jax.errors import BadFrameError


def _sample(rng, hw=(32, 96), k=(40.0, 40.0, 48.0, 16.0)):
    return Sample(frames=rng.integers(0, 256, (3, *hw, 3), dtype=np.uint8), intrinsics=k)


def test_frame_checks():
    rng = np.random.default_rng(2)
    good = _sample(rng)
    assert checked_sample(good, 0) is good
    bad = dataclasses.replace(good, depth=np.full(good.hw, np.nan, np.float32))
    with pytest.raises(BadFrameError, match="depth"):
        checked_sample(bad, 3)
