"""experiments/ground_truth_mixing.py, the diagnostic outside the package's main path: its batches
carry the labels of the frames the mixes paste, the step pastes them, and the method knows
nothing of it."""

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from codeps_jax.config import ConfigError, from_dict, load_config
from codeps_jax.data.sample import Sample
from codeps_jax.errors import UserError
from codeps_jax.online.batches import assemble_batch, make_target_buffer
from helpers import HT, WT, make_batch, random_source

ROOT = Path(__file__).resolve().parent.parent
_SPEC = importlib.util.spec_from_file_location("ground_truth_mixing",
                                               ROOT / "experiments" / "ground_truth_mixing.py")
gtm = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(gtm)
GT = gtm.GroundTruthMixing


def _labelled(rng, hw=(32, 96), k=(40.0, 40.0, 48.0, 16.0)):
    return Sample(frames=rng.integers(0, 256, (3, *hw, 3), dtype=np.uint8), intrinsics=k,
                  semantic=rng.integers(0, 14, hw).astype(np.uint8), name="f")


def test_batches_carry_the_labels_of_the_frames_the_mixes_paste():
    """The batch holds the online frame's labels and those of target-replay slot 0 (the two images
    the mixes cut from), drawn as the method draws; the buffer keeps labels, fitted to another
    stage's size by nearest neighbour; an unlabelled frame is a UserError naming it."""
    rng = np.random.default_rng(3)
    config = from_dict({"replay_buffer": {"target_size": 1}})
    target = GT.make_target_buffer(config, (32, 96), feature_dim=4)
    assert "semantic" in target.spec
    first = _labelled(rng)
    source = random_source(rng)
    batch = GT.assemble_batch(first, target, source, config)  # empty buffer: the online frame twice
    labels = batch.pop("mix_target_labels")
    assert labels.shape == (2, 32, 96) and labels.dtype == np.uint8
    np.testing.assert_array_equal(labels, np.stack([first.semantic] * 2))
    target.maybe_add(GT.target_item(first, (32, 96), config), np.ones(4))
    np.testing.assert_array_equal(target.get(np.array([0]))["semantic"][0], first.semantic)
    second = _labelled(rng)
    batch = GT.assemble_batch(second, target, source, config)
    np.testing.assert_array_equal(batch["mix_target_labels"],
                                  np.stack([second.semantic, first.semantic]))
    bigger = _labelled(rng, (64, 192), k=(80.0, 80.0, 96.0, 32.0))  # a later stage, twice the size
    batch = GT.assemble_batch(bigger, target, source, config)
    np.testing.assert_array_equal(batch["mix_target_labels"][1],
                                  first.semantic.repeat(2, axis=0).repeat(2, axis=1))
    with pytest.raises(UserError, match="labelled target frames.*'f'"):
        GT.assemble_batch(dataclasses.replace(second, semantic=None), target, source, config)
    with pytest.raises(UserError, match="labelled target frames.*'f'"):
        GT.target_item(dataclasses.replace(second, semantic=None), (32, 96), config)
    # without target replay only the online frame's labels
    no_replay = from_dict({"adapt": {"batch": {"target_replay": 0}}})
    batch = GT.assemble_batch(second, target, source, no_replay)
    np.testing.assert_array_equal(batch["mix_target_labels"], second.semantic[None])


@pytest.mark.parametrize("target_replay", [2, 0])
def test_the_batch_spec_is_what_the_batches_are(target_replay):
    """The shapes the online loop compiles the step from ahead of the first batch: the
    diagnostic's batches, with the target buffer empty and filled, key for key."""
    config = from_dict({"replay_buffer": {"target_size": 3},
                        "adapt": {"batch": {"target_replay": target_replay}}})
    rng = np.random.default_rng(6)
    target, source = GT.make_target_buffer(config, (32, 96), 4), random_source(rng)
    spec = {k: (tuple(shape), np.dtype(dtype))
            for k, (shape, dtype) in GT.batch_spec(config, (32, 96), (32, 64)).items()}
    for _ in range(3):
        sample = _labelled(rng)
        batch = GT.assemble_batch(sample, target, source, config)
        assert {k: (v.shape, v.dtype) for k, v in batch.items()} == spec
        target.maybe_add(GT.target_item(sample, (32, 96), config), rng.normal(size=4))


def test_the_rest_of_the_batch_is_the_methods_with_the_same_draws():
    """Apart from the labels, the diagnostic's batches are the method's, frame by frame (the same
    buffer draws from the same seeds); the method's batches carry no labels, its buffer keeps
    none, and its config has no such option."""
    config = from_dict({"replay_buffer": {"target_size": 3}})
    rng = np.random.default_rng(4)
    frames = [_labelled(rng) for _ in range(5)]
    ours, theirs = GT.make_target_buffer(config, (32, 96), 4), make_target_buffer(config, (32, 96), 4)
    assert "semantic" not in theirs.spec
    src_a, src_b = random_source(np.random.default_rng(5)), random_source(np.random.default_rng(5))
    for i, sample in enumerate(frames):
        a = GT.assemble_batch(sample, ours, src_a, config)
        b = assemble_batch(sample, theirs, src_b, config)
        assert "mix_target_labels" in a and "mix_target_labels" not in b
        assert a.keys() - {"mix_target_labels"} == b.keys()
        for key in b:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"frame {i}: {key}")
        feature = rng.normal(size=4)
        ours.maybe_add(GT.target_item(sample, (32, 96), config), feature)
        theirs.maybe_add({"frames": sample.frames,
                          "intrinsics": np.asarray(sample.intrinsics, np.float32)}, feature)
    with pytest.raises(ConfigError, match="adapt.mixing.target_labels"):
        from_dict({"adapt": {"mixing": {"target_labels": "ground_truth"}}})
    assert load_config(ROOT / "experiments" / "configs" / "ground_truth_mixing.yaml").method \
        == gtm.METHOD


@pytest.mark.slow
def test_the_step_pastes_the_given_labels_in_place_of_the_pseudo_labels(adapt_step_tiny):
    """On the real network, with the experiment's `mix_labels` rule: given the EMA model's own
    argmax of the online frame, the step is the pseudo-label step; other labels steer the
    semantic head and leave the other losses and the depth head alone. Empty target buffer, so
    both mixes cut from the (un-jittered) online frame. (The batches with labels go through a jit
    of its own: the shared step must trace once only.)"""
    import functools

    import jax
    import jax.numpy as jnp

    from codeps_jax.method import adaptation

    s = adapt_step_tiny
    net, fresh = s.net, s.fresh
    step = jax.jit(functools.partial(adaptation.adapt_step, net=net, tx=s.tx,
                                     mix_labels=gtm.GroundTruthMixing.mix_labels, **s.static))

    batch = make_batch(np.random.default_rng(11), valid=(0.0, 0.0))
    state = fresh()
    feats, _ = net.encode(state.params["encoder"], state.batch_stats["encoder"],
                          jnp.asarray(batch["online"][1:2], jnp.float32) / 255, train=False)
    own = np.asarray(adaptation.pseudo_labels(net.semantics(state.ema_params["semantic_head"], feats)))
    _, ref = s.step(fresh(), batch)  # the shared compiled step: the same batch shapes
    new_state, got = step(fresh(), {**batch, "mix_target_labels": np.concatenate([own, own])
                                    .astype(np.uint8)})
    for name in ("loss", "ce_mix", "ce_source", "photometric"):
        np.testing.assert_allclose(float(got[name]), float(ref[name]), rtol=1e-4, err_msg=name)
    road = np.zeros((2, HT, WT), np.uint8)  # everything pasted is "road"
    other_state, other = step(fresh(), {**batch, "mix_target_labels": road})
    for name in ("ce_source", "photometric"):
        np.testing.assert_allclose(float(other[name]), float(ref[name]), rtol=1e-5, err_msg=name)
    # The labels steer the semantic head (Adam's first step moves a weight by ~lr, so a flipped
    # gradient sign shows as ~2 lr) and nothing else: the depth head's update is the same.
    diff = lambda m: max(float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in zip(
        jax.tree.leaves(other_state.params[m]), jax.tree.leaves(new_state.params[m])))
    assert diff("semantic_head") > 1e-3 and diff("depth_head") < 1e-6
    assert int(new_state.step) == 1 and bool(got["accepted"])


@pytest.mark.slow
def test_the_experiment_runs_the_online_loop_end_to_end(tmp_path, untrained_checkpoint):
    """A few frames of the tiny synthetic config through `main` (the script's entry point)."""
    out = tmp_path / "gt"
    assert gtm.main(["--config", str(ROOT / "configs" / "synthetic_tiny.yaml"),
                     "--set", f"cache_dir={tmp_path / 'cache'}", "--checkpoint",
                     str(untrained_checkpoint), "--out", str(out), "--max-frames", "6"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["method"] == gtm.METHOD
    assert np.isfinite(metrics["protocol_1"]["miou"])
