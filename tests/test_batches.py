"""The host side of the training batches: fixed-shape batches with zero-weight slots, storage bounds."""

import numpy as np
import pytest

from codeps_jax.online.batches import (abstract_batch, assemble_batch, batch_spec, make_target_buffer,
                                target_spec)
from codeps_jax.config import from_dict
from codeps_jax.data.sample import Sample
from codeps_jax.errors import UserError
from codeps_jax.online.buffers import item_nbytes
from helpers import random_source


def _sample(rng, hw=(32, 96), k=(40.0, 40.0, 48.0, 16.0)):
    return Sample(frames=rng.integers(0, 256, (3, *hw, 3), dtype=np.uint8), intrinsics=k)


def test_batch_has_fixed_shapes_and_zero_weight_slots_while_the_buffer_fills():
    rng = np.random.default_rng(0)
    config = from_dict({"replay_buffer": {"target_size": 4}})
    target = make_target_buffer(config, (32, 96), feature_dim=8)
    source = random_source(rng)
    shapes = None
    for i in range(4):
        sample = _sample(rng)
        batch = assemble_batch(sample, target, source, config)
        got = {k: (v.shape, v.dtype) for k, v in batch.items()}
        assert shapes is None or got == shapes  # the same shapes at every frame: no recompile
        shapes = got
        valid = batch["target_valid"]
        assert valid.tolist() == ([1.0, 1.0] if i else [0.0, 0.0])  # one item fills both slots
        for slot in np.flatnonzero(valid == 0):  # empty slots are copies of the online frame
            np.testing.assert_array_equal(batch["target"][slot], sample.frames)
        target.maybe_add({"frames": sample.frames, "intrinsics": np.asarray(sample.intrinsics, np.float32)},
                         rng.normal(size=8))
    assert batch["source"].shape == (2, 3, 32, 64, 3) and batch["source_weights"].dtype == np.float32


@pytest.mark.parametrize("replay", [{}, {"target_replay": 0}, {"source_replay": 0, "mixed": 0},
                                    {"target_replay": 3, "source_replay": 1, "mixed": 1}])
def test_batch_spec_is_what_assemble_batch_gives(replay):
    """The shapes the step compiles from ahead of the first batch: every key, shape and dtype of
    the batches, with the target buffer empty and filled."""
    rng = np.random.default_rng(5)
    config = from_dict({"replay_buffer": {"target_size": 4}, "adapt": {"batch": replay}})
    target = make_target_buffer(config, (32, 96), feature_dim=8)
    source = random_source(rng)
    spec = {k: (s.shape, s.dtype)
            for k, s in abstract_batch(batch_spec(config, (32, 96), (32, 64))).items()}
    for _ in range(3):
        sample = _sample(rng)
        batch = assemble_batch(sample, target, source, config)
        assert {k: (v.shape, v.dtype) for k, v in batch.items()} == spec
        target.maybe_add({"frames": sample.frames, "intrinsics": np.asarray(sample.intrinsics, np.float32)},
                         rng.normal(size=8))


def test_one_stored_target_frame_fills_both_replay_slots():
    rng = np.random.default_rng(3)
    config = from_dict({})
    target = make_target_buffer(config, (32, 96), feature_dim=4)
    source = random_source(rng)
    empty = assemble_batch(_sample(rng), target, source, config)
    assert empty["target_valid"].tolist() == [0.0, 0.0]
    stored = _sample(rng, k=(41.0, 42.0, 47.0, 15.0))
    target.maybe_add({"frames": stored.frames, "intrinsics": np.asarray(stored.intrinsics, np.float32)},
                     np.ones(4))
    for _ in range(3):
        batch = assemble_batch(_sample(rng), target, source, config)
        assert batch["target_valid"].tolist() == [1.0, 1.0]
        for slot in range(2):
            np.testing.assert_array_equal(batch["target"][slot], stored.frames)
            np.testing.assert_array_equal(batch["target_k"][slot], [41, 42, 47, 15])
    second = _sample(rng)
    target.maybe_add({"frames": second.frames, "intrinsics": np.asarray(second.intrinsics, np.float32)},
                     np.array([1.0, -1.0, 0.0, 0.0]))
    for _ in range(5):  # two stored frames: two distinct ones, without replacement
        batch = assemble_batch(_sample(rng), target, source, config)
        assert batch["target_valid"].tolist() == [1.0, 1.0]
        assert not np.array_equal(batch["target"][0], batch["target"][1])


def test_replay_frames_of_another_size_are_fitted_to_the_online_frame():
    rng = np.random.default_rng(1)
    config = from_dict({})
    target = make_target_buffer(config, (32, 96), feature_dim=4)
    target.maybe_add({"frames": _sample(rng).frames, "intrinsics": np.array([40, 40, 48, 16], np.float32)},
                     np.ones(4))
    sample = _sample(rng, hw=(64, 192), k=(80.0, 80.0, 96.0, 32.0))
    batch = assemble_batch(sample, target, random_source(rng), config)
    assert batch["target"].shape == (2, 3, 64, 192, 3)
    np.testing.assert_allclose(batch["target_k"][0], [80, 80, 96, 32])


def test_max_bytes_bounds_the_target_buffer():
    spec = target_spec((32, 96))
    per_item = item_nbytes(spec)
    config = from_dict({"replay_buffer": {"target_size": 300, "max_bytes": 5 * per_item + 10}})
    assert make_target_buffer(config, (32, 96), 8).capacity == 5
    config = from_dict({"replay_buffer": {"target_size": 3, "max_bytes": 5 * per_item}})
    assert make_target_buffer(config, (32, 96), 8).capacity == 3  # the smaller bound wins
    with pytest.raises(UserError, match="max_bytes"):
        make_target_buffer(from_dict({"replay_buffer": {"max_bytes": 10}}), (32, 96), 8)
