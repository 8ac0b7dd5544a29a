"""The jitted adaptation and pretraining steps: one compile per stream, frozen modules untouched,
EMA in closed form, the motion gate, the NaN guard, and data-parallel pretraining == one device.

The adaptation tests of the actual network share one compiled step (conftest's adapt_step_tiny:
the test-only network, target 32x96, source 32x64); tests of other options use a stand-in network
(helpers.FixedNet), and the ones that need another program of the actual network are marked slow.
"""

import functools
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from codeps_jax.method import adaptation, image_ops, losses, pretraining
from codeps_jax.config import (AdaptConfig, ColorJitterConfig, EmaConfig, EvalConfig, LossesConfig,
                               MixingConfig, PhotometricConfig, PretrainConfig, PretrainWeights)
from codeps_jax.method.state import create_train_state, ema_update, make_optimizer, update_if
from codeps_jax.models.codeps import CoDEPSNet
from codeps_jax.models.resnet import TEST_DEPTH
from helpers import (HS, HT, K_S, WS, WT, BatchStatNet, FixedNet, fixed_state, make_batch,
                     panning_frames)

ALPHA = 0.9
ADAPT = AdaptConfig(ema=EmaConfig(alpha=ALPHA))
STATIC = {"adapt": ADAPT, "loss": LossesConfig(), "post": EvalConfig(top_k=16)}  # adapt_step's
TRACES = []  # [the shared step's trace list] (conftest's adapt_step_tiny)
NO_JITTER = ColorJitterConfig(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0)


@pytest.fixture(scope="module")
def setup(adapt_step_tiny):
    """(net, variables, step, fresh) of conftest's shared compiled adaptation step."""
    s = adapt_step_tiny
    assert s.static == STATIC and s.variables["params"].keys() == set(POSE) | {
        "encoder", "depth_head", "semantic_head", "instance_head"}
    TRACES[:] = []
    TRACES.append(s.traces)
    return s.net, s.variables, s.step, s.fresh


def test_stream_compiles_once_frozen_bitwise_ema_closed_form(setup):
    net, variables, step, fresh = setup
    rng = np.random.default_rng(0)
    state = fresh()
    frozen0 = jax.device_get({m: state.params[m] for m in ("encoder", "instance_head")})
    stats0 = jax.device_get({m: state.batch_stats[m] for m in ("encoder", "instance_head")})
    ema = jax.device_get(state.ema_params["semantic_head"])
    students = []
    for i in range(4):  # the target slots fill up along the stream: shapes stay the same
        state, out = step(state, make_batch(rng, valid=(float(i > 0), float(i > 1))))
        assert bool(out["accepted"])
        students.append(jax.device_get(state.params["semantic_head"]))
    assert len(TRACES[0]) == 1, "the adaptation step was traced more than once for one stream"
    # frozen modules (and their BatchNorm statistics) are bitwise unchanged, the EMA model's too
    for m in frozen0:
        for a, b, e in zip(jax.tree.leaves(frozen0[m]), jax.tree.leaves(state.params[m]),
                           jax.tree.leaves(state.ema_params[m])):
            np.testing.assert_array_equal(a, np.asarray(b))
            np.testing.assert_array_equal(a, np.asarray(e))
        for a, b in zip(jax.tree.leaves(stats0[m]), jax.tree.leaves(state.batch_stats[m])):
            np.testing.assert_array_equal(a, np.asarray(b))
    # trained modules did change; the trained pose encoder's BN statistics too
    moved = jax.tree.leaves(jax.tree.map(lambda a, b: np.abs(np.asarray(a) - b).max(),
                                         state.params["depth_head"],
                                         jax.device_get(variables["params"]["depth_head"])))
    assert max(moved) > 0
    # EMA closed form: e_n = a^n e_0 + sum_k (1 - a) a^(n-k) p_k
    expected = jax.tree.map(lambda e: ALPHA ** len(students) * e, ema)
    for k, p in enumerate(students, start=1):
        expected = jax.tree.map(lambda acc, x: acc + (1 - ALPHA) * ALPHA ** (len(students) - k) * x,
                                expected, p)
    for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(state.ema_params["semantic_head"])):
        np.testing.assert_allclose(a, np.asarray(b), rtol=1e-5, atol=1e-6)
    # modules not under EMA copy the student
    for a, b in zip(jax.tree.leaves(state.params["depth_head"]),
                    jax.tree.leaves(state.ema_params["depth_head"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(state.step) == 4 and int(state.rejected) == 0
    assert out["features"].shape == (512,) and out["panoptic"].shape == (HT, WT)
    assert out["depth"].shape == (HT, WT) and np.all(np.asarray(out["depth"]) >= 0.1)


def test_nan_batch_is_rejected_and_counted(setup):
    _, _, step, fresh = setup
    rng = np.random.default_rng(1)
    state = fresh()
    state, _ = step(state, make_batch(rng))
    before = jax.device_get(state)
    batch = make_batch(rng)
    batch["online_k"] = np.array([np.nan, 37.0, 47.5, 20.0], np.float32)
    state, out = step(state, batch)
    assert not bool(out["accepted"])
    assert int(state.rejected) == 1 and int(state.step) == int(before.step) + 1
    for name in ("params", "ema_params", "batch_stats", "opt_state"):
        for a, b in zip(jax.tree.leaves(getattr(before, name)), jax.tree.leaves(getattr(state, name))):
            np.testing.assert_array_equal(a, np.asarray(b))
    np.testing.assert_array_equal(before.motion_window, np.asarray(state.motion_window))
    # and the run goes on: the next clean frame is accepted
    state, out = step(state, make_batch(rng))
    assert bool(out["accepted"]) and int(state.rejected) == 1


def test_motion_gate_drops_a_stopped_camera(setup):
    _, _, step, fresh = setup
    rng = np.random.default_rng(2)
    state = fresh()
    # A full window of typical magnitudes far above what the (barely trained) net predicts:
    # the current frame looks stopped, so it is dropped and not added to the window.
    state = state.replace(motion_window=jnp.full((4,), 100.0, jnp.float32),
                          motion_count=jnp.array(4, jnp.int32))
    state, out = step(state, make_batch(rng))
    assert bool(out["gated"]) and bool(out["accepted"])
    assert len(TRACES[0]) == 1, "changing the window's values must not recompile the step"
    np.testing.assert_array_equal(np.asarray(state.motion_window), np.full((4,), 100.0))
    assert int(state.motion_count) == 4
    # A window that is not full yet never gates; the magnitude is added.
    state = fresh()
    state, out = step(state, make_batch(rng))
    assert not bool(out["gated"])
    assert int(state.motion_count) == 1
    np.testing.assert_allclose(float(state.motion_window[0]), float(out["motion"]), rtol=1e-6)


def test_ema_update_closed_form_per_module():
    params = {"semantic_head": {"w": jnp.ones(3)}, "depth_head": {"w": jnp.full(3, 2.0)}}
    ema = {"semantic_head": {"w": jnp.zeros(3)}, "depth_head": {"w": jnp.zeros(3)}}
    out = ema_update(ema, params, alpha=0.75, modules=("semantic_head",))
    np.testing.assert_allclose(out["semantic_head"]["w"], 0.25)
    np.testing.assert_allclose(out["depth_head"]["w"], 2.0)


@pytest.mark.parametrize("accepted", [True, False])
def test_update_if_is_the_update_or_the_kept_tree(accepted):
    """The step's guard: the whole new tree when accepted, the kept one bit for bit when not,
    under jit with the kept tree donated (as the steps donate their state)."""
    rng = np.random.default_rng(3)
    kept = {"w": jnp.asarray(rng.normal(size=(4, 5)), jnp.float32),
            "count": jnp.asarray(7, jnp.int32)}
    grads = {"w": jnp.asarray(rng.normal(size=(4, 5)), jnp.float32)}
    expect_new = {"w": np.asarray(kept["w"]) - 0.5 * np.asarray(grads["w"]), "count": 8}
    expect_kept = jax.tree.map(np.asarray, kept)
    guarded = jax.jit(lambda acc, tree, g: update_if(
        acc, lambda: {"w": tree["w"] - 0.5 * g["w"], "count": tree["count"] + 1}, tree),
        donate_argnums=1)
    out = guarded(jnp.asarray(accepted), kept, grads)
    if accepted:
        np.testing.assert_allclose(np.asarray(out["w"]), expect_new["w"], rtol=1e-6)
    else:
        np.testing.assert_array_equal(np.asarray(out["w"]), expect_kept["w"])
    expect = expect_new if accepted else expect_kept
    assert int(out["count"]) == int(expect["count"]) and out["count"].dtype == jnp.int32


def test_pseudo_labels_void_exactly_the_unconfident_pixels():
    rng = np.random.default_rng(0)
    logits = jnp.asarray(rng.normal(scale=3.0, size=(2, 5, 7, 14)), jnp.float32)
    plain = np.asarray(adaptation.pseudo_labels(logits))
    np.testing.assert_array_equal(plain, np.argmax(np.asarray(logits), axis=-1))
    p = np.exp(np.asarray(logits, np.float64))
    confidence = (p / p.sum(-1, keepdims=True)).max(-1)
    threshold = float(np.median(confidence))
    out = np.asarray(jax.jit(adaptation.pseudo_labels, static_argnums=1)(logits, threshold))
    np.testing.assert_array_equal(out == 255, confidence < threshold)
    np.testing.assert_array_equal(out[confidence >= threshold], plain[confidence >= threshold])
    assert 0 < np.mean(out == 255) < 1


@pytest.mark.parametrize("histogram_matching", [True, False])
def test_mixed_images_paste_target_cells_onto_the_styled_source(histogram_matching):
    """Cut-mix (paper Fig. 3): 2 of 2x4 cells of the target seen through the source camera, with
    the teacher's labels, on the source image (histogram-matched, skimage, to the reference: the
    un-jittered target, here a darker image than the pasted one) with its own labels. Jitter off;
    the target camera sees the source's view shifted by 8 whole pixels."""
    from skimage.exposure import match_histograms

    rng = np.random.default_rng(5)
    m, hs, ws, wt = 2, 16, 32, 48
    source = rng.integers(0, 128, (m, hs, ws, 3), dtype=np.uint8)
    source_sem = rng.integers(0, 7, (m, hs, ws)).astype(np.uint8)        # classes 0-6
    target = rng.integers(128, 256, (m, hs, wt, 3), dtype=np.uint8)
    reference = (target // 2 + rng.integers(0, 40, target.shape)).astype(np.uint8)
    pseudo = rng.integers(7, 14, (m, hs, wt)).astype(np.int32)             # classes 7-13
    k_s = np.tile([20.0, 20.0, 15.5, 7.5], (m, 1)).astype(np.float32)
    k_t = np.tile([20.0, 20.0, 23.5, 7.5], (m, 1)).astype(np.float32)
    mixing = MixingConfig(histogram_matching=histogram_matching)
    images, labels = jax.jit(functools.partial(adaptation.mixed_images, mixing=mixing,
                                               jitter=NO_JITTER))(
        jax.random.PRNGKey(2), source_t=source, source_sem=source_sem, source_k=k_s,
        mix_targets=jnp.asarray(target, jnp.float32) / 255, mix_target_labels=pseudo, target_k=k_t,
        mix_references=reference)
    images, labels = np.asarray(images), np.asarray(labels)
    for i in range(m):
        styled = (match_histograms(source[i], reference[i], channel_axis=-1) if histogram_matching
                  else source[i]).astype(np.float32) / 255
        seen = target[i, :, 8:8 + ws].astype(np.float32) / 255
        pasted = labels[i] >= 7
        cells = pasted.reshape(2, 8, 4, 8).transpose(0, 2, 1, 3).reshape(8, 64)
        assert sorted(cells.mean(1)) == [0.0] * 6 + [1.0] * 2  # exactly 2 whole cells
        np.testing.assert_array_equal(labels[i][pasted], pseudo[i, :, 8:8 + ws][pasted])
        np.testing.assert_array_equal(labels[i][~pasted], source_sem[i][~pasted])
        np.testing.assert_allclose(images[i][pasted], seen[pasted], atol=1e-5)
        np.testing.assert_allclose(images[i][~pasted], styled[~pasted], atol=1.01 / 255)


def test_mixed_images_with_the_releases_cells_and_padding():
    """exact_cells=False pastes the release's cells (each (8-1) x (8-1) on 16x32 / 2x4);
    ignore_out_of_view=False pastes border-padded labels where the target camera sees nothing."""
    rng = np.random.default_rng(6)
    m, hs, ws, wt = 2, 16, 32, 24
    source = rng.integers(0, 128, (m, hs, ws, 3), dtype=np.uint8)
    source_sem = rng.integers(0, 7, (m, hs, ws)).astype(np.uint8)
    target = rng.integers(128, 256, (m, hs, wt, 3), dtype=np.uint8)
    pseudo = rng.integers(7, 14, (m, hs, wt)).astype(np.int32)
    k = np.tile([20.0, 20.0, 15.5, 7.5], (m, 1)).astype(np.float32)  # the target sees less
    k_t = np.tile([20.0, 20.0, 11.5, 7.5], (m, 1)).astype(np.float32)
    for exact, ignore in ((True, True), (False, False)):
        mixing = MixingConfig(exact_cells=exact, ignore_out_of_view=ignore)
        _, labels = jax.jit(functools.partial(adaptation.mixed_images, mixing=mixing,
                                              jitter=ColorJitterConfig()))(
            jax.random.PRNGKey(3), source_t=source, source_sem=source_sem, source_k=k,
            mix_targets=jnp.asarray(target, jnp.float32) / 255, mix_target_labels=pseudo,
            target_k=k_t)
        labels = np.asarray(labels)
        pasted = (labels >= 7) | (labels == 255)
        assert pasted.sum() == m * 2 * (64 if exact else 49)
        assert (labels == 255).any() == ignore


POSE = ("pose_encoder", "pose_head")


def _float(images):
    return jnp.asarray(images, jnp.float32) / 255


def _network_inputs(state, batch, jitter=ADAPT.color_jitter):
    """The step's network inputs, rebuilt with its keys: (online [1, 3, ...] as is, target replay
    and source replay colour-jittered; the source first matched frame by frame to online frame t)."""
    _, k_jit_t, k_jit_s, _, _ = jax.random.split(jax.random.fold_in(state.key, state.step), 5)
    refs = np.broadcast_to(batch["online"][1], (len(batch["source"]),) + batch["online"].shape[1:])
    source = _float(jax.jit(image_ops.match_triplets)(batch["source"], refs))
    return (_float(batch["online"])[None], image_ops.jitter_triplets(k_jit_t, _float(batch["target"]), jitter),
            image_ops.jitter_triplets(k_jit_s, source, jitter))


def _pose_bn1_moments(kernel, triplets):
    """float64 (mean, biased variance) [64] of the pose encoder's first convolution over a batch
    of triplets, for the pairs (t-1, t) then (t, t+1): what its first BatchNorm normalises with."""
    mean = np.tile([0.485, 0.456, 0.406], 2)
    std = np.tile([0.229, 0.224, 0.225], 2)
    out = []
    for a, b in ((0, 1), (1, 2)):
        pair = (jnp.concatenate([triplets[:, a], triplets[:, b]], -1) - mean) / std
        y = np.asarray(jax.lax.conv_general_dilated(
            pair.astype(jnp.float32), kernel, (2, 2), ((3, 3), (3, 3)),
            dimension_numbers=("NHWC", "HWIO", "NHWC")), np.float64)
        out.append((y.mean((0, 1, 2)), y.var((0, 1, 2))))
    return out


@pytest.mark.slow  # traces and compiles the step's pose passes on their own
def test_pose_network_runs_each_group_in_its_own_pass(setup):
    """Online triplet, target replay and source replay go through the train-mode pose network in
    separate passes (the release): the online pose is that of the online triplet alone, whatever
    the target slots hold, and the running statistics take each pass's batch moments in turn
    (momentum 0.1, torch's convention): source, online, target replay; none from an empty buffer."""
    net, _, step, fresh = setup
    rng = np.random.default_rng(8)
    batch = make_batch(rng, valid=(1.0, 1.0))
    state = fresh()
    online, replay, source = _network_inputs(state, batch)
    new_state, out = step(state, batch)
    pv, sv = ({k: tree[k] for k in POSE} for tree in (state.params, state.batch_stats))

    def online_motion(triplets):  # the online sample is triplets[0]
        (to_prev, to_next), _ = net.poses(pv, sv, triplets[:, 0], triplets[:, 1], triplets[:, 2],
                                          train=True)
        return np.mean([np.linalg.norm(np.asarray(x)[0, :3, 3]) for x in (to_prev, to_next)])

    alone = online_motion(online)
    np.testing.assert_allclose(float(out["motion"]), alone, rtol=1e-4)  # eager vs jit rounding
    pooled = online_motion(jnp.concatenate([online, replay]))  # one pass with the target slots
    assert abs(pooled - alone) > 1e-2 * alone
    _, other = step(fresh(), dict(batch, target=255 - batch["target"]))
    np.testing.assert_allclose(float(other["motion"]), float(out["motion"]), rtol=1e-6)
    assert len(TRACES[0]) == 1

    kernel = state.params["pose_encoder"]["conv1"]["kernel"]

    def running(groups):
        mean, var = np.zeros(64), np.ones(64)
        for group in groups:
            for m, v in _pose_bn1_moments(kernel, group):
                mean, var = 0.9 * mean + 0.1 * m, 0.9 * var + 0.1 * v
        return mean, var

    def check(stats, groups):
        mean, var = running(groups)
        np.testing.assert_allclose(np.asarray(stats["bn1"]["mean"]), mean, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(np.asarray(stats["bn1"]["var"]), var, rtol=1e-4, atol=1e-6)

    check(new_state.batch_stats["pose_encoder"], (source, online, replay))
    empty = make_batch(rng, valid=(0.0, 0.0))  # filler slots only: no target-replay pass
    online, _, source = _network_inputs(fresh(), empty)
    state, _ = step(fresh(), empty)
    check(state.batch_stats["pose_encoder"], (source, online))


def _reference_terms(net, params, groups, ks, keys, photometric=PhotometricConfig()):
    """Per-sample (photometric, smoothness) of each group of triplets, concatenated, from the
    fixed net's depth and motion: the loss functions called on their own."""
    terms = jax.jit(losses.photometric_and_smoothness, static_argnums=6)  # eager dispatches per op
    pes, sms = [], []
    for frames, k, key in zip(groups, ks, keys):
        disp, depth = net.depth(params["depth_head"], (frames[:, 1],))
        (to_prev, to_next), _ = net.poses({m: params[m] for m in POSE}, {}, frames[:, 0],
                                          frames[:, 1], frames[:, 2], train=True)
        pe, sm = terms(frames, depth, disp, jnp.asarray(k), jnp.stack([to_prev, to_next], 1),
                       key, photometric)
        pes.append(pe)
        sms.append(sm)
    return np.concatenate(pes), np.concatenate(sms)


@pytest.mark.slow  # compiles a step of its own with recording losses
def test_adaptation_losses_and_mixes_see_the_images_the_release_uses(monkeypatch):
    """With a jitter that changes the images, the photometric and smoothness terms are those of
    the jittered network inputs (the online triplet itself is never jittered), not of the plain
    frames; each mix styles its source image like the *un-jittered* target frame t and pastes the
    jittered one (mix 1 targets target-replay slot 0)."""
    recorded = []
    mixed_images = adaptation.mixed_images

    def recording(key, **kw):
        jax.debug.callback(lambda r, t: recorded.append((np.asarray(r), np.asarray(t))),
                           kw["mix_references"], kw["mix_targets"])
        return mixed_images(key, **kw)

    monkeypatch.setattr(adaptation, "mixed_images", recording)
    net, tx = FixedNet(), make_optimizer(1e-3)
    state = fixed_state(tx, ADAPT.trainable.modules())
    batch = make_batch(np.random.default_rng(9), valid=(1.0, 0.0))
    online, replay, source = _network_inputs(state, batch)
    step = jax.jit(functools.partial(adaptation.adapt_step, net=net, tx=tx, **STATIC))
    _, out = step(state, batch)
    jax.effects_barrier()

    k_noise = jax.random.split(jax.random.fold_in(state.key, state.step), 5)[0]
    keys = jax.random.split(k_noise)
    ks = (np.concatenate([batch["online_k"][None], batch["target_k"]]), batch["source_k"])
    weights = np.array([1.0, 1.0, 0.0, 1.0, 1.0])  # online (not gated), target slots, source
    jittered = _reference_terms(net, state.params, (jnp.concatenate([online, replay]), source),
                                ks, keys)
    matched = _float(image_ops.match_triplets(batch["source"], np.broadcast_to(batch["online"][1],
                                                                           (2, HT, WT, 3))))
    plain = _reference_terms(net, state.params, (_float(np.concatenate([batch["online"][None],
                                                                        batch["target"]])),
                                                 matched), ks, keys)
    for i, name in enumerate(("photometric", "smoothness")):
        want = np.sum(jittered[i] * weights) / weights.sum()
        unjittered = np.sum(plain[i] * weights) / weights.sum()
        np.testing.assert_allclose(float(out[name]), want, rtol=1e-5, err_msg=name)
        assert abs(unjittered - want) > 1e-3 * abs(want), name

    (references, targets), = recorded
    np.testing.assert_array_equal(references, np.stack([batch["online"][1], batch["target"][0, 1]]))
    np.testing.assert_allclose(targets, np.stack([online[0, 1], replay[0, 1]]), atol=1e-6)
    assert np.abs(targets[1] - _float(batch["target"][0, 1])).max() > 0.05  # jitter did act


def test_pretraining_rejects_a_non_finite_update_and_keeps_the_state():
    """The pretraining step's guard (one cond, as the adaptation step's): a NaN in the batch
    leaves parameters, EMA copy, batch statistics and moments as they were, and is counted; a
    clean batch then updates them."""
    net, tx = BatchStatNet(), make_optimizer(1e-3)
    b = 2
    rng = np.random.default_rng(11)
    zeros = np.zeros((b, HS, WS), np.float32)
    batch = {"frames": panning_frames(rng, b, HS, WS), "k": np.tile(K_S, (b, 1)),
             "semantic": np.zeros((b, HS, WS), np.uint8), "semantic_weights": np.ones_like(zeros),
             "center": zeros[..., None], "center_weights": zeros,
             "offset": np.zeros((b, HS, WS, 2), np.float32), "offset_weights": zeros}
    step = jax.jit(functools.partial(pretraining.pretrain_step, net=net, tx=tx,
                                     pretrain=PretrainConfig(flip=False), loss=LossesConfig()))
    state = fixed_state(tx, BatchStatNet.STATS, batch_stat=True)
    state, _ = step(state, batch)
    before = jax.device_get(state)
    bad = dict(batch, k=np.full((b, 4), np.nan, np.float32))
    state, terms = step(state, bad)
    assert not bool(terms["accepted"])
    assert int(state.rejected) == 1 and int(state.step) == int(before.step) + 1
    for name in ("params", "ema_params", "batch_stats", "opt_state"):
        for x, y in zip(jax.tree.leaves(getattr(before, name)), jax.tree.leaves(getattr(state, name))):
            np.testing.assert_array_equal(x, np.asarray(y), err_msg=name)
    state, terms = step(state, batch)
    assert bool(terms["accepted"]) and int(state.rejected) == 1
    moved = [not np.array_equal(x, np.asarray(y)) for x, y in
             zip(jax.tree.leaves(before.params), jax.tree.leaves(state.params))]
    assert any(moved)


@pytest.mark.parametrize("jittered_targets", [True, pytest.param(False, marks=pytest.mark.slow)])
def test_pretraining_losses_compare_the_jittered_frames(jittered_targets):
    """The release trains depth on the jittered triplet the networks see; jittered_targets=false
    compares the plain frames (Monodepth2's convention)."""
    net, tx = FixedNet(), make_optimizer(1e-3)
    b = 2
    rng = np.random.default_rng(10)
    zeros = np.zeros((b, HS, WS), np.float32)
    batch = {"frames": panning_frames(rng, b, HS, WS), "k": np.tile(K_S, (b, 1)),
             "semantic": np.zeros((b, HS, WS), np.uint8), "semantic_weights": zeros,
             "center": zeros[..., None], "center_weights": zeros,
             "offset": np.zeros((b, HS, WS, 2), np.float32), "offset_weights": zeros}
    loss = LossesConfig(photometric=PhotometricConfig(jittered_targets=jittered_targets))
    pretrain = PretrainConfig(flip=False)
    state = fixed_state(tx, ("encoder", "pose_encoder", "depth_head", "pose_head",
                              "semantic_head", "instance_head"))
    _, terms = jax.jit(functools.partial(pretraining.pretrain_step, net=net, tx=tx, pretrain=pretrain,
                                         loss=loss))(state, batch)
    _, k_jit, k_noise = jax.random.split(jax.random.fold_in(state.key, state.step), 3)
    frames = _float(batch["frames"])
    jittered = image_ops.jitter_triplets(k_jit, frames, pretrain.color_jitter)
    assert float(jnp.abs(jittered - frames).max()) > 0.05
    want, other = ([np.mean(t) for t in _reference_terms(net, state.params, (x,), (batch["k"],),
                                                         (k_noise,))]
                   for x in ((jittered, frames) if jittered_targets else (frames, jittered)))
    for i, name in enumerate(("photometric", "smoothness")):
        np.testing.assert_allclose(float(terms[name]), want[i], rtol=1e-5, err_msg=name)
        assert abs(other[i] - want[i]) > 1e-3 * abs(want[i]), name


def test_source_replay_frames_are_matched_one_by_one_to_the_online_frame():
    """Each frame of a source triplet is histogram-matched to the online frame t on its own (the
    release, skimage per frame); `jointly` matches the stacked triplet with one mapping."""
    from skimage.exposure import match_histograms

    rng = np.random.default_rng(12)
    # the scene brightens along the triplet, so per-frame and joint matching differ
    triplets = np.stack([rng.integers(0, 90 + 80 * f, (2, 16, 24, 3)) for f in range(3)],
                        axis=1).astype(np.uint8)
    refs = rng.integers(60, 256, (2, 20, 28, 3)).astype(np.uint8)
    got = np.asarray(image_ops.match_triplets(triplets, refs)).astype(int)
    joint = np.asarray(image_ops.match_triplets(triplets, refs, True)).astype(int)
    for i in range(2):
        stacked = match_histograms(triplets[i].reshape(48, 24, 3), refs[i], channel_axis=-1)
        assert np.abs(joint[i] - stacked.reshape(3, 16, 24, 3).astype(int)).max() <= 1
        for f in range(3):
            diff = np.abs(got[i, f] - match_histograms(triplets[i, f], refs[i], channel_axis=-1))
            assert diff.max() <= 1 and np.mean(diff == 0) > 0.99
    assert np.abs(joint - got).mean() > 10


_PARALLEL = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np, optax
    from codeps_jax.config import LossesConfig, PretrainConfig
    from codeps_jax.method import adaptation, image_ops, losses, pretraining
    from codeps_jax.method.state import create_train_state, make_optimizer
    from codeps_jax.models.codeps import CoDEPSNet
    from codeps_jax.models.resnet import TEST_DEPTH
    assert jax.device_count() == 2, jax.devices()
    fixed = sys.argv[1] == "fixed"
    if fixed:  # the tests' stand-in network, with a batch statistic (tests/ is on sys.path)
        from helpers import BatchStatNet, fixed_state
        net = BatchStatNet()
    else:  # the test-only network: BatchNorm in every block, one block per stage
        net = CoDEPSNet(encoder_depth=TEST_DEPTH, pose_encoder_depth=TEST_DEPTH)
    h, w = 32, 64
    rng = np.random.default_rng(0)
    b = 2
    frames = rng.integers(0, 256, (b, 3, h, w, 3), dtype=np.uint8)
    sem = rng.integers(0, 14, (b, h, w)).astype(np.uint8)
    batch = {"frames": frames, "k": np.tile(np.array([70, 70, 31.5, 15.5], np.float32), (b, 1)),
             "semantic": sem, "semantic_weights": np.ones((b, h, w), np.float32),
             "center": rng.random((b, h, w, 1)).astype(np.float32),
             "center_weights": np.ones((b, h, w), np.float32),
             "offset": rng.normal(size=(b, h, w, 2)).astype(np.float32),
             "offset_weights": np.ones((b, h, w), np.float32)}
    pretrain = PretrainConfig(flip=True)
    results = []
    for devices in (jax.devices()[:1], jax.devices()):
        # plain SGD: Adam's first step is ~lr * sign(g), which turns reduction-order noise in
        # near-zero gradients into lr-sized differences and would hide real disagreement
        tx = optax.sgd(1e-3)
        if fixed:
            state = fixed_state(tx, BatchStatNet.STATS, batch_stat=True)
        else:
            variables = net.init(jax.random.PRNGKey(0), (h, w))
            state = create_train_state(variables, tx=tx, trainable=tuple(variables["params"]),
                                       key=jax.random.PRNGKey(3))
        p0 = jax.device_get(state.params)
        step = pretraining.make_pretrain_step(net, tx, pretrain, LossesConfig(), devices=devices)
        state = step.place_state(state)
        state, terms = step(state, step.shard_batch(batch))
        update = jax.tree.map(lambda a, b: np.asarray(a) - b, jax.device_get(state.params), p0)
        results.append((update, float(terms["loss"])))
    (u1, l1), (u2, l2) = results
    num = sum(float(np.sum((a - b) ** 2)) for a, b in zip(jax.tree.leaves(u1), jax.tree.leaves(u2)))
    den = sum(float(np.sum(a ** 2)) for a in jax.tree.leaves(u1))
    print(json.dumps({"loss_1": l1, "loss_2": l2, "relative_update_diff": (num / den) ** 0.5}))
""")


def _two_devices(network: str) -> dict:
    env = dict(os.environ, XLA_FLAGS=" ".join(filter(None, [os.environ.get("XLA_FLAGS"),  # conftest's
                                                     "--xla_force_host_platform_device_count=2"])),
               JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([os.path.dirname(__file__), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-c", _PARALLEL, network], env=env, capture_output=True,
                          text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_pretraining_two_host_devices_equals_one_on_the_fixed_net():
    """The sharding of the step (batch split, state replicated, gradients and batch statistics
    over the global batch) on a stand-in network whose features are normalised by their batch's
    mean, as BatchNorm does: per-device statistics or a missing all-reduce change the update."""
    result = _two_devices("fixed")
    assert np.isfinite(result["loss_1"])
    np.testing.assert_allclose(result["loss_1"], result["loss_2"], rtol=1e-6)
    assert result["relative_update_diff"] <= 1e-5


@pytest.mark.slow
def test_pretraining_two_host_devices_equals_one():
    result = _two_devices("resnet")
    assert np.isfinite(result["loss_1"])
    np.testing.assert_allclose(result["loss_1"], result["loss_2"], rtol=1e-5)
    # The update agrees up to reduction-order rounding, which BatchNorm's training-mode gradient
    # amplifies at this tiny batch (well inside the bound); a missing gradient all-reduce or
    # per-device BatchNorm statistics would differ by O(1).
    assert result["relative_update_diff"] <= 2e-2


@pytest.mark.slow
def test_supervised_depth_term_follows_the_flip_and_is_learned():
    """Left half near (2 m) and dark, right half far (50 m) and bright, in every sample.

    With the depth target mirrored together with the image, a few steps fit it (the loss falls
    well below its start); were the image flipped alone, half the flipped samples would ask for
    the opposite depth at each position and the loss could not fall below |log 25| / 2 = 1.61.
    """
    h, w, b = 32, 64, 4
    net = CoDEPSNet(encoder_depth=TEST_DEPTH, pose_encoder_depth=TEST_DEPTH)
    variables = net.init(jax.random.PRNGKey(0), (h, w))
    frames = np.full((b, 3, h, w, 3), 40, np.uint8)
    frames[..., w // 2:, :] = 220
    depth = np.full((b, h, w), 2.0, np.float32)
    depth[..., w // 2:] = 50.0
    depth[:, :4] = 0.0  # "sky": no depth, ignored
    zeros = np.zeros((b, h, w), np.float32)
    batch = {"frames": frames, "k": np.tile(K_S, (b, 1)), "semantic": np.zeros((b, h, w), np.uint8),
             "semantic_weights": zeros, "center": zeros[..., None], "center_weights": zeros,
             "offset": np.zeros((b, h, w, 2), np.float32), "offset_weights": zeros,
             "depth": depth}
    weights = PretrainWeights(depth_recon=0.0, depth_smooth=0.0, semantic=0.0, center=0.0,
                              offset=0.0, depth_supervised=1.0)
    pretrain = PretrainConfig(loss_weights=weights, flip=True, color_jitter=NO_JITTER)
    tx = make_optimizer(1e-3)
    state = create_train_state(variables, tx=tx, trainable=tuple(variables["params"]),
                               key=jax.random.PRNGKey(3))
    step = pretraining.make_pretrain_step(net, tx, pretrain, LossesConfig(), devices=jax.devices()[:1],
                                    warm_start=True)
    state = step.place_state(state)
    history = []
    for _ in range(30):
        state, terms = step(state, step.shard_batch(batch))
        history.append(float(terms["depth_supervised"]))
    assert np.isfinite(history).all()
    assert history[0] > 1.0  # the random init is far from both depths
    assert min(history[-5:]) < 0.6, history


def test_warm_start_step_is_the_papers_step_plus_the_supervised_terms():
    """Same state, batch and keys: the warm start's common terms are the paper's step's, its loss
    adds the weighted L1 of log depth and of the poses, computed here by the loss functions on the
    fixed net's depth and motion; the paper's step reads no true depth or motion."""
    net, tx = FixedNet(), make_optimizer(1e-3)
    b = 2
    rng = np.random.default_rng(11)
    zeros = np.zeros((b, HS, WS), np.float32)
    batch = {"frames": panning_frames(rng, b, HS, WS), "k": np.tile(K_S, (b, 1)),
             "semantic": rng.integers(0, 14, (b, HS, WS)).astype(np.uint8),
             "semantic_weights": np.ones((b, HS, WS), np.float32),
             "center": rng.random((b, HS, WS, 1)).astype(np.float32), "center_weights": zeros + 1,
             "offset": rng.normal(size=(b, HS, WS, 2)).astype(np.float32), "offset_weights": zeros + 1}
    truth = {"depth": rng.uniform(1.0, 30.0, (b, HS, WS)).astype(np.float32),
             "motion": np.broadcast_to(np.eye(4, dtype=np.float32), (b, 2, 4, 4)).copy()}
    truth["motion"][:, :, :3, 3] = rng.normal(scale=0.1, size=(b, 2, 3))
    pretrain = PretrainConfig(flip=False, loss_weights=PretrainWeights(depth_supervised=0.7,
                                                                       pose_supervised=0.3))
    state = fixed_state(tx, ("encoder", "pose_encoder", "depth_head", "pose_head",
                              "semantic_head", "instance_head"))
    bind = lambda fn: jax.jit(functools.partial(fn, net=net, tx=tx, pretrain=pretrain,
                                                loss=LossesConfig()))
    _, paper = bind(pretraining.pretrain_step)(state, batch)
    _, warm = bind(pretraining.warm_start_step)(state, {**batch, **truth})
    assert "depth_supervised" not in paper and "pose_supervised" not in paper
    for name in ("photometric", "smoothness", "ce", "center", "offset"):
        np.testing.assert_allclose(float(warm[name]), float(paper[name]), rtol=1e-6, err_msg=name)
    _, depth = net.depth(state.params["depth_head"], (_float(batch["frames"][:, 1]),))
    poses = jnp.stack(net.poses(state.params, {}, None, _float(batch["frames"][:, 1]), None,
                                train=True)[0], axis=1)
    sd = float(losses.supervised_depth_loss(depth, truth["depth"]))
    sp = float(losses.supervised_pose_loss(poses, truth["motion"]))
    assert sd > 0.1 and sp > 0.01
    np.testing.assert_allclose(float(warm["depth_supervised"]), sd, rtol=1e-5)
    np.testing.assert_allclose(float(warm["pose_supervised"]), sp, rtol=1e-5)
    np.testing.assert_allclose(float(warm["loss"]), float(paper["loss"]) + 0.7 * sd + 0.3 * sp,
                               rtol=1e-5)


def test_supervised_pretraining_needs_true_depth_and_motion():
    from codeps_jax.config import from_dict
    from codeps_jax.data.sample import Sample
    from codeps_jax.errors import UserError
    from codeps_jax.jobs.pretrain import training_example

    sample = Sample(frames=np.zeros((3, 8, 16, 3), np.uint8), intrinsics=(10.0, 10.0, 7.5, 3.5),
                    semantic=np.zeros((8, 16), np.uint8), instance=np.zeros((8, 16), np.int32),
                    name="city/0001")
    assert "depth" not in training_example(sample, from_dict({}), warm_start=True)
    for weight, what in (("depth_supervised", "true depth"), ("pose_supervised", "camera motion")):
        config = from_dict({"pretrain": {"loss_weights": {weight: 1.0}}})
        with pytest.raises(UserError, match=f"{weight}.*{what}.*city/0001"):
            training_example(sample, config, warm_start=True)
        # the paper's phase after the warm start reads neither
        assert set(training_example(sample, config)) == set(training_example(sample, from_dict({})))


@pytest.mark.parametrize("unmatched", [0, 1, 2])
def test_unmatched_source_replay_keeps_the_last_samples_in_their_own_colours(unmatched):
    """adapt.unmatched_source_replay = k: the first Ns - k source-replay triplets are the
    histogram-matched ones (frame by frame to online frame t), the last k the frames as stored;
    the target side is untouched. No jitter, so the network inputs are the frames themselves."""
    batch = make_batch(np.random.default_rng(4))
    adapt = AdaptConfig(color_jitter=NO_JITTER, unmatched_source_replay=unmatched)
    keys = jax.random.split(jax.random.PRNGKey(0))
    x = jax.jit(functools.partial(adaptation._adapt_inputs, adapt=adapt, loss=LossesConfig()))(
        batch, *keys)
    refs = np.broadcast_to(batch["online"][1], (2,) + batch["online"].shape[1:])
    matched = np.asarray(image_ops.match_triplets(batch["source"], refs))
    want = np.concatenate([matched[:2 - unmatched], batch["source"][2 - unmatched:]])
    np.testing.assert_allclose(np.asarray(x.group_s), want / 255.0, atol=1e-6)
    assert not np.array_equal(matched, batch["source"])  # the matching does change the frames
    np.testing.assert_allclose(np.asarray(x.group_t[0]), batch["online"] / 255.0, atol=1e-6)


def test_unmatched_source_replay_is_at_most_the_source_replay():
    from codeps_jax.config import ConfigError, load_config

    assert load_config(None, ["adapt.unmatched_source_replay=2"]).adapt.unmatched_source_replay == 2
    with pytest.raises(ConfigError, match="adapt.unmatched_source_replay"):
        load_config(None, ["adapt.unmatched_source_replay=3"])
