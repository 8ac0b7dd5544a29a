"""Tests of codeps_jax.models (ResNet, heads, CoDEPSNet) and codeps_jax.files.checkpoint (no torch)."""

from __future__ import annotations

import functools
import json
import math
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from codeps_jax.files.checkpoint import (architecture_of, check_variables, load_model,
                                   net_from_architecture, save_model)
from codeps_jax.errors import CheckpointError
from codeps_jax.models.codeps import (MODULES, CoDEPSNet, axis_angle_to_matrix, pooled_features,
                                      transformation_from_parameters)
from codeps_jax.models.heads import (resize_bilinear_align_corners, resize_bilinear_half_pixel,
                                     upsample_nearest_2x)
from codeps_jax.models.resnet import TEST_DEPTH, feature_channels, running_stats_in_turn

POSE = ("pose_encoder", "pose_head")


def _forward(net, variables, prev, cur, nxt, train=False):
    p, s = variables["params"], variables["batch_stats"]
    feats, enc_stats = net.encode(p["encoder"], s["encoder"], cur, train=train)
    disp, depth = net.depth(p["depth_head"], feats)
    inst, inst_stats = net.instances(p["instance_head"], s["instance_head"], feats, train=train)
    poses, pose_stats = net.poses({k: p[k] for k in POSE}, {k: s[k] for k in POSE},
                                  prev, cur, nxt, train=train)
    out = {"features": feats, "disp": disp, "depth": depth, "poses": poses,
           "logits": net.semantics(p["semantic_head"], feats), "pooled": pooled_features(feats),
           **inst}
    return out, {"encoder": enc_stats, "instance_head": inst_stats, **pose_stats}


@pytest.fixture(scope="module")
def small():
    net = CoDEPSNet(encoder_depth=18, num_classes=5, thing_mask=True)
    return net, net.init(jax.random.key(0))


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    return [jnp.asarray(rng.uniform(size=(2, 64, 128, 3)), jnp.float32) for _ in range(3)]


@pytest.fixture(scope="module")
def train_forward(small, frames):
    # One compiled forward of every function in training mode (BN on batch statistics) serves
    # the shape tests and the statistics test: XLA:CPU compilation dominates this file's time.
    net, variables = small
    return jax.jit(lambda v, a, b, c: _forward(net, v, a, b, c, train=True))(variables, *frames)


def test_variables_tree(small):
    net, variables = small
    assert set(variables) == {"params", "batch_stats"}
    assert tuple(variables["params"]) == MODULES and tuple(variables["batch_stats"]) == MODULES
    for m in ("depth_head", "semantic_head", "pose_head"):
        assert variables["batch_stats"][m] == {}
    enc = variables["params"]["encoder"]
    assert enc["conv1"]["kernel"].shape == (7, 7, 3, 64)
    assert variables["params"]["pose_encoder"]["conv1"]["kernel"].shape == (7, 7, 6, 64)
    assert "downsample_conv" in enc["layer2_0"] and "downsample_conv" not in enc["layer1_0"]
    assert variables["params"]["depth_head"]["dispconvs_3"]["kernel"].shape == (3, 3, 128, 1)
    dw = variables["params"]["instance_head"]["decoder"]["fuse_0"]["depthwise"]["kernel"]
    assert dw.shape == (5, 5, 1, 256 + 64)
    assert variables["params"]["pose_head"]["net_3"]["kernel"].shape == (1, 1, 256, 12)
    leaves = jax.tree.leaves(variables)
    assert all(x.dtype == jnp.float32 for x in leaves)
    # BN starts at scale 1, bias 0, mean 0, var 1; ResNet kernels are kaiming fan-out normal.
    assert float(variables["batch_stats"]["encoder"]["bn1"]["var"].min()) == 1.0
    kernel = enc["layer3_0"]["conv2"]["kernel"]
    assert kernel.std() == pytest.approx(math.sqrt(2 / (9 * 256)), rel=0.05)
    # Deterministic in the key, different across keys.
    again = net.init(jax.random.key(0))
    np.testing.assert_array_equal(again["params"]["semantic_head"]["semconv_guda"]["kernel"],
                                  variables["params"]["semantic_head"]["semconv_guda"]["kernel"])
    other = net.init(jax.random.key(1))
    assert not np.array_equal(other["params"]["encoder"]["conv1"]["kernel"], enc["conv1"]["kernel"])


def test_output_shapes_resnet18(small, train_forward):
    out, _ = train_forward
    channels = feature_channels(18)
    assert channels == (64, 64, 128, 256, 512)
    for i, (f, c) in enumerate(zip(out["features"], channels)):
        assert f.shape == (2, 64 // 2 ** (i + 1), 128 // 2 ** (i + 1), c)
    assert out["disp"].shape == out["depth"].shape == (2, 64, 128, 1)
    assert out["logits"].shape == (2, 64, 128, 5)
    assert out["center"].shape == (2, 64, 128, 1)
    assert out["offset"].shape == (2, 64, 128, 2)
    assert out["thing_mask"].shape == (2, 64, 128, 2)
    assert out["pooled"].shape == (2, 512)
    assert out["poses"][0].shape == out["poses"][1].shape == (2, 4, 4)
    disp, depth = np.asarray(out["disp"]), np.asarray(out["depth"])
    assert ((disp > 0) & (disp < 1)).all()
    assert ((depth >= 0.1) & (depth <= 100)).all()
    np.testing.assert_allclose(depth, 1 / (0.01 + (10 - 0.01) * disp), rtol=1e-5)
    np.testing.assert_allclose(out["pooled"], out["features"][-1].mean(axis=(1, 2)), rtol=1e-5)
    for leaf in jax.tree.leaves(out):
        assert np.isfinite(np.asarray(leaf)).all()


def test_resnet50_encoder_shapes():
    net = CoDEPSNet(encoder_depth=50)
    variables = net.abstract_variables((64, 96))
    x = jax.ShapeDtypeStruct((1, 64, 96, 3), jnp.float32)
    feats, stats = jax.eval_shape(
        lambda p, s, a: net.encode(p, s, a, train=True),
        variables["params"]["encoder"], variables["batch_stats"]["encoder"], x)
    assert [f.shape[-1] for f in feats] == list(feature_channels(50))
    assert feats[-1].shape == (1, 2, 3, 2048)
    assert jax.tree.structure(stats) == jax.tree.structure(variables["batch_stats"]["encoder"])
    assert len([k for k in variables["params"]["encoder"] if k.startswith("layer3_")]) == 6


@pytest.mark.parametrize("depth", [101])
def test_output_shapes_deep_encoders(depth):
    net = CoDEPSNet(encoder_depth=depth)
    variables = net.abstract_variables((64, 96))
    x = jax.ShapeDtypeStruct((1, 64, 96, 3), jnp.float32)
    out, stats = jax.eval_shape(lambda v, a: _forward(net, v, a, a, a, train=True), variables, x)
    assert feature_channels(depth) == (64, 256, 512, 1024, 2048)
    assert [f.shape for f in out["features"]] == [
        (1, 32, 48, 64), (1, 16, 24, 256), (1, 8, 12, 512), (1, 4, 6, 1024), (1, 2, 3, 2048)]
    assert out["logits"].shape == (1, 64, 96, 14) and out["disp"].shape == (1, 64, 96, 1)
    assert out["center"].shape == (1, 64, 96, 1) and "thing_mask" not in out
    assert out["poses"][0].shape == (1, 4, 4) and out["pooled"].shape == (1, 2048)
    assert jax.tree.structure(stats["encoder"]) == jax.tree.structure(
        variables["batch_stats"]["encoder"])
    blocks = [k for k in variables["params"]["encoder"] if k.startswith("layer3_")]
    assert len(blocks) == (6 if depth == 50 else 23)
    assert "conv3" in variables["params"]["encoder"]["layer1_0"]
    assert variables["params"]["depth_head"]["upconvs_0_4"]["kernel"].shape == (3, 3, 2048, 256)


def _numpy_resize_align_corners(x, out_hw):
    """Bilinear resize with align_corners=True, pixel by pixel: src = dst * (in - 1) / (out - 1)."""
    b, h, w, c = x.shape
    oh, ow = out_hw
    out = np.zeros((b, oh, ow, c), np.float64)
    for i in range(oh):
        for j in range(ow):
            y, xx = i * (h - 1) / (oh - 1), j * (w - 1) / (ow - 1)
            y0, x0 = int(np.floor(y)), int(np.floor(xx))
            y1, x1 = min(y0 + 1, h - 1), min(x0 + 1, w - 1)
            dy, dx = y - y0, xx - x0
            out[:, i, j] = ((1 - dy) * (1 - dx) * x[:, y0, x0] + (1 - dy) * dx * x[:, y0, x1]
                            + dy * (1 - dx) * x[:, y1, x0] + dy * dx * x[:, y1, x1])
    return out


def _numpy_pose_matrix(axisangle, translation):
    """[R | t] from a rotation vector (Rodrigues: cos θ I + sin θ [k]x + (1 - cos θ) k kᵀ)."""
    theta = np.linalg.norm(axisangle)
    k = axisangle / theta
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    m = np.eye(4)
    m[:3, :3] = np.cos(theta) * np.eye(3) + np.sin(theta) * cross + (1 - np.cos(theta)) * np.outer(k, k)
    m[:3, 3] = translation
    return m


def test_index_arithmetic_matches_independent_numpy_under_jit():
    # The pieces with index arithmetic (gathers for align_corners, Rodrigues), jitted as the
    # networks run them, against pixel-by-pixel and matrix-inverse references in numpy.
    rng = np.random.default_rng(1)
    x = rng.normal(size=(2, 5, 7, 3)).astype(np.float32)
    aa, t = (rng.normal(size=(3, 3)).astype(np.float32) for _ in range(2))
    resized = jax.jit(lambda x: resize_bilinear_align_corners(x, (9, 13)))(x)
    np.testing.assert_allclose(resized, _numpy_resize_align_corners(x, (9, 13)), atol=1e-5)
    to_next = jax.jit(transformation_from_parameters)(aa, t)
    to_prev = jax.jit(lambda a, b: transformation_from_parameters(a, b, invert=True))(aa, t)
    for i in range(3):
        expected = _numpy_pose_matrix(aa[i].astype(np.float64), t[i].astype(np.float64))
        np.testing.assert_allclose(to_next[i], expected, atol=1e-5)
        np.testing.assert_allclose(to_prev[i], np.linalg.inv(expected), atol=1e-5)


def test_the_test_only_resnet_is_resnet18_with_one_block_per_stage_and_unreachable():
    """TEST_DEPTH: ResNet-18's channels, names and shapes with one block per stage; no config and
    no checkpoint can ask for it."""
    from codeps_jax.config import from_dict
    from codeps_jax.errors import ConfigError

    tiny = CoDEPSNet(encoder_depth=TEST_DEPTH, pose_encoder_depth=TEST_DEPTH).abstract_variables()
    full = CoDEPSNet(encoder_depth=18, pose_encoder_depth=18).abstract_variables()
    for module in ("encoder", "pose_encoder"):
        blocks = {k for k in tiny["params"][module] if k.startswith("layer")}
        assert blocks == {f"layer{i}_0" for i in range(1, 5)}
        for name, sub in tiny["params"][module].items():
            assert jax.tree.map(jnp.shape, sub) == jax.tree.map(jnp.shape, full["params"][module][name])
    for module in ("depth_head", "semantic_head", "instance_head", "pose_head"):
        assert jax.tree.map(jnp.shape, tiny["params"][module]) == jax.tree.map(
            jnp.shape, full["params"][module])
    assert feature_channels(TEST_DEPTH) == feature_channels(18)
    with pytest.raises(ConfigError, match="model.encoder_depth"):
        from_dict({"model": {"encoder_depth": TEST_DEPTH}})
    arch = {**architecture_of(CoDEPSNet(encoder_depth=18)), "encoder_depth": TEST_DEPTH}
    with pytest.raises(CheckpointError, match="encoder_depth"):
        net_from_architecture(arch)


def test_pose_identity_ordering_and_eval_stats(small, frames):
    net, variables = small
    params = {k: variables["params"][k] for k in POSE}
    stats = {k: variables["batch_stats"][k] for k in POSE}
    poses = jax.jit(lambda p, s, a, b, c: net.poses(p, s, a, b, c, train=False))

    def with_last_layer(bias):
        head = {**params["pose_head"], "net_3": {
            "kernel": jnp.zeros_like(params["pose_head"]["net_3"]["kernel"]),
            "bias": jnp.asarray(bias, jnp.float32)}}
        return {**params, "pose_head": head}

    # Zero last layer: identity for identical frames (and for any frames).
    x = frames[0]
    (to_prev, to_next), new_stats = poses(with_last_layer(np.zeros(12)), stats, x, x, x)
    np.testing.assert_array_equal(to_prev, np.broadcast_to(np.eye(4), (2, 4, 4)))
    np.testing.assert_array_equal(to_next, np.broadcast_to(np.eye(4), (2, 4, 4)))
    # Eval mode: statistics unchanged.
    for a, b in zip(jax.tree.leaves(new_stats), jax.tree.leaves(stats)):
        np.testing.assert_array_equal(a, b)
    assert jax.tree.structure(new_stats) == jax.tree.structure(stats)
    # A constant prediction v: t->t+1 is T(v) = T(t) R; t->t-1 is its inverse (release
    # inversion); only the first 6-vector of 12 is used, scaled by 0.01.
    bias = np.concatenate([[10.0, -20.0, 30.0, 1.0, 2.0, 3.0], np.full(6, 50.0)])
    (to_prev, to_next), _ = poses(with_last_layer(bias), stats, *frames)
    expected = transformation_from_parameters(jnp.asarray([[0.1, -0.2, 0.3]]),
                                              jnp.asarray([[0.01, 0.02, 0.03]]))
    np.testing.assert_allclose(to_next, np.broadcast_to(expected, (2, 4, 4)), atol=1e-6)
    np.testing.assert_allclose(to_prev @ to_next, np.broadcast_to(np.eye(4), (2, 4, 4)), atol=1e-6)


def test_rodrigues_known_answers():
    quarter = transformation_from_parameters(jnp.array([[0.0, 0.0, math.pi / 2]]),
                                             jnp.array([[1.0, 2.0, 3.0]]))
    expected = np.array([[0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], np.float32)
    np.testing.assert_allclose(quarter[0], expected, atol=1e-6)
    rng = np.random.default_rng(0)
    aa, t = (jnp.asarray(rng.normal(size=(4, 3)), jnp.float32) for _ in range(2))
    fwd = transformation_from_parameters(aa, t)
    inv = transformation_from_parameters(aa, t, invert=True)
    np.testing.assert_allclose(inv @ fwd, np.broadcast_to(np.eye(4), (4, 4, 4)), atol=1e-5)
    rot = np.asarray(axis_angle_to_matrix(aa))[:, :3, :3]
    np.testing.assert_allclose(rot @ rot.transpose(0, 2, 1), np.broadcast_to(np.eye(3), (4, 3, 3)),
                               atol=1e-5)
    np.testing.assert_array_equal(axis_angle_to_matrix(jnp.zeros((1, 3)))[0], np.eye(4))


def test_bad_sizes_raise(small):
    net, variables = small
    p, s = variables["params"], variables["batch_stats"]
    with pytest.raises(ValueError, match=r"multiples of 32.*\(1, 48, 64, 3\)"):
        net.encode(p["encoder"], s["encoder"], jnp.zeros((1, 48, 64, 3)), train=False)
    with pytest.raises(ValueError, match=r"\[B, H, W, 3\].*\(64, 64, 3\)"):
        net.encode(p["encoder"], s["encoder"], jnp.zeros((64, 64, 3)), train=False)
    with pytest.raises(ValueError, match="multiples of 32"):
        net.init(jax.random.key(0), (40, 64))
    with pytest.raises(ValueError, match="multiples of 32"):  # also at trace time under jit
        jax.jit(lambda x: net.encode(p["encoder"], s["encoder"], x, train=False))(
            jnp.zeros((1, 64, 100, 3)))
    x, y = jnp.zeros((1, 64, 64, 3)), jnp.zeros((1, 64, 96, 3))
    with pytest.raises(ValueError, match="shapes differ"):
        net.poses({k: p[k] for k in POSE}, {k: s[k] for k in POSE}, x, x, y, train=False)


def test_batchnorm_train_updates_stats(small, frames, train_forward):
    net, variables = small
    _, new_stats = train_forward
    old = variables["batch_stats"]
    for module in ("encoder", "pose_encoder", "instance_head"):
        assert jax.tree.structure(new_stats[module]) == jax.tree.structure(old[module])
        changed = [not np.allclose(a, b) for a, b in
                   zip(jax.tree.leaves(new_stats[module]), jax.tree.leaves(old[module]))]
        assert all(changed), module
    # Momentum 0.9 (torch 0.1): new mean = 0.9 * 0 + 0.1 * batch mean of conv1's output.
    p = variables["params"]["encoder"]
    x = (frames[1] - jnp.array([0.485, 0.456, 0.406])) / jnp.array([0.229, 0.224, 0.225])
    conv = jax.lax.conv_general_dilated(x, p["conv1"]["kernel"], (2, 2), ((3, 3), (3, 3)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))
    np.testing.assert_allclose(new_stats["encoder"]["bn1"]["mean"], 0.1 * conv.mean((0, 1, 2)),
                               rtol=1e-4, atol=1e-6)
    # The pose encoder ran on two pairs: its statistics were updated twice, in sequence.
    first_pair = jnp.concatenate([frames[0], frames[1]], -1)
    second_pair = jnp.concatenate([frames[1], frames[2]], -1)
    pose_kernel = variables["params"]["pose_encoder"]["conv1"]["kernel"]
    norm = lambda y: (y - jnp.tile(jnp.array([0.485, 0.456, 0.406]), 2)) / jnp.tile(  # noqa: E731
        jnp.array([0.229, 0.224, 0.225]), 2)
    means = [jax.lax.conv_general_dilated(norm(pair), pose_kernel, (2, 2), ((3, 3), (3, 3)),
                                          dimension_numbers=("NHWC", "HWIO", "NHWC")
                                          ).mean((0, 1, 2)) for pair in (first_pair, second_pair)]
    np.testing.assert_allclose(new_stats["pose_encoder"]["bn1"]["mean"],
                               0.9 * 0.1 * means[0] + 0.1 * means[1], rtol=1e-4, atol=1e-6)
    assert new_stats["pose_head"] == {}


def test_resize_helpers_known_answers():
    ramp = jnp.arange(4, dtype=jnp.float32).reshape(1, 1, 4, 1) * jnp.ones((1, 3, 1, 1))
    up = resize_bilinear_align_corners(ramp, (3, 7))
    np.testing.assert_allclose(up[0, 0, :, 0], np.linspace(0, 3, 7), atol=1e-6)  # corners kept
    half = resize_bilinear_half_pixel(ramp, (3, 8))
    # torch align_corners=False: src = (dst + 0.5) / 2 - 0.5, clamped at the borders.
    src = np.clip((np.arange(8) + 0.5) / 2 - 0.5, 0, 3)
    np.testing.assert_allclose(half[0, 0, :, 0], src, atol=1e-6)
    near = upsample_nearest_2x(jnp.arange(4.0).reshape(1, 2, 2, 1))
    np.testing.assert_array_equal(near[0, :, :, 0], [[0, 0, 1, 1], [0, 0, 1, 1], [2, 2, 3, 3],
                                                     [2, 2, 3, 3]])


# ------------------------------------------------------------------ checkpoint


def test_save_load_round_trip(small, tmp_path):
    net, variables = small
    arch = architecture_of(net)
    assert arch == {"encoder_depth": 18, "pose_encoder_depth": 18, "num_classes": 5,
                    "thing_mask": True, "format_version": 1}
    assert net_from_architecture(arch) == net
    save_model(tmp_path / "m", variables, arch)
    assert json.loads((tmp_path / "m" / "architecture.json").read_text()) == arch
    loaded_net, loaded = load_model(tmp_path / "m")
    assert loaded_net == net
    assert jax.tree.structure(loaded) == jax.tree.structure(variables)
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(variables)):
        assert isinstance(a, jax.Array) and a.dtype == jnp.float32
        np.testing.assert_array_equal(a, b)
    save_model(tmp_path / "m", variables, arch)  # overwriting an existing model works


def test_checkpoint_errors(small, tmp_path):
    net, variables = small
    arch = architecture_of(net)
    with pytest.raises(CheckpointError, match="absent"):
        load_model(tmp_path / "absent")
    # Variables that do not fit the architecture are refused on save.
    with pytest.raises(CheckpointError, match="encoder/layer1_2"):
        save_model(tmp_path / "x", variables, {**arch, "encoder_depth": 34})
    bad = jax.tree.map(lambda x: x, variables)
    bad["params"]["semantic_head"] = {**bad["params"]["semantic_head"],
                                      "semconv_guda": {"kernel": jnp.zeros((3, 3, 240, 9)),
                                                       "bias": jnp.zeros((9,))}}
    with pytest.raises(CheckpointError, match="semantic_head/semconv_guda/bias"):
        check_variables(net, bad)
    with pytest.raises(CheckpointError, match="unknown keys"):
        net_from_architecture({**arch, "extra": 1})

    save_model(tmp_path / "m", variables, arch)
    arch_file = tmp_path / "m" / "architecture.json"
    # architecture.json that names another network -> the stored tree does not fit.
    arch_file.write_text(json.dumps({**arch, "thing_mask": False}))
    with pytest.raises(CheckpointError, match="thing_mask_head"):
        load_model(tmp_path / "m")
    arch_file.write_text("{not json")
    with pytest.raises(CheckpointError, match="architecture.json"):
        load_model(tmp_path / "m")
    arch_file.write_text(json.dumps({**arch, "format_version": 99}))
    with pytest.raises(CheckpointError, match="format_version"):
        load_model(tmp_path / "m")
    arch_file.write_text(json.dumps(arch))
    # A damaged weights directory.
    shutil.rmtree(tmp_path / "m" / "model" / "d", ignore_errors=True)
    for f in (tmp_path / "m" / "model").iterdir():
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="model"):
        load_model(tmp_path / "m")
    shutil.rmtree(tmp_path / "m" / "model")
    with pytest.raises(CheckpointError, match="model: not found"):
        load_model(tmp_path / "m")


def test_running_stats_in_turn_equals_passes_one_after_another():
    """K side-by-side passes from the same statistics, folded: the statistics the K passes leave
    when they run in turn (m = 0.9: r_k = 0.9 r_{k-1} + 0.1 u_k)."""
    rng = np.random.default_rng(3)
    old = {"bn": {"mean": rng.normal(size=5), "var": rng.uniform(0.5, 2.0, size=5)}}
    moments = [{"bn": {"mean": rng.normal(size=5), "var": rng.uniform(0.5, 2, size=5)}}
               for _ in range(3)]
    side_by_side = jax.tree.map(lambda o, *u: np.stack([0.9 * o + 0.1 * x for x in u]),
                                old, *moments)
    expected = old
    for u in moments:
        expected = jax.tree.map(lambda r, x: 0.9 * r + 0.1 * x, expected, u)
    folded = running_stats_in_turn(old, side_by_side)
    for a, b in zip(jax.tree.leaves(folded), jax.tree.leaves(expected)):
        np.testing.assert_allclose(a, b, rtol=1e-12)


def test_train_mode_poses_equal_the_two_passes_in_turn(small, frames):
    """Training mode: each pair normalised by its own batch statistics, running statistics updated
    by (t-1, t) and then (t, t+1), as two plain calls of the flax modules one after the other."""
    net, variables = small
    params = {k: variables["params"][k] for k in POSE}
    rng = np.random.default_rng(4)
    stats = {"pose_encoder": jax.tree.map(  # away from the initial 0 / 1, so the order shows
        lambda s: jnp.asarray(rng.uniform(0.5, 1.5, s.shape), jnp.float32),
        variables["batch_stats"]["pose_encoder"]), "pose_head": {}}
    frames = [frames[0], frames[1], 0.2 * frames[2]]  # pairs of unlike moments: the order shows
    x = [(f - jnp.array([0.485, 0.456, 0.406])) / jnp.array([0.229, 0.224, 0.225]) for f in frames]

    def in_turn(p, s, a, b, c, order=(0, 1)):
        pairs = (jnp.concatenate([a, b], -1), jnp.concatenate([b, c], -1))
        out, st = [None, None], s["pose_encoder"]
        for i in order:
            feats, upd = net.pose_encoder_module.apply(
                {"params": p["pose_encoder"], "batch_stats": st}, pairs[i], train=True,
                mutable=["batch_stats"])
            st = upd["batch_stats"]
            out[i] = net.pose_module.apply({"params": p["pose_head"]}, feats)
        return (transformation_from_parameters(*out[0], invert=True),
                transformation_from_parameters(*out[1])), st

    (to_prev, to_next), new = jax.jit(lambda p, s, a, b, c: net.poses(p, s, a, b, c, train=True))(
        params, stats, *frames)
    (ref_prev, ref_next), ref = jax.jit(in_turn)(params, stats, *x)
    np.testing.assert_allclose(to_prev, ref_prev, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(to_next, ref_next, rtol=1e-4, atol=1e-6)
    assert jax.tree.structure(new["pose_encoder"]) == jax.tree.structure(ref)
    for a, b in zip(jax.tree.leaves(new["pose_encoder"]), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # (t, t+1) first would leave other running statistics
    _, reversed_order = jax.jit(functools.partial(in_turn, order=(1, 0)))(params, stats, *x)
    assert not np.allclose(reversed_order["bn1"]["mean"], new["pose_encoder"]["bn1"]["mean"],
                           rtol=1e-3, atol=1e-4)
