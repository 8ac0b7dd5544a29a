"""Tests of codeps_jax.files.convert: release weights -> JAX, compared against a PyTorch forward."""

from __future__ import annotations

import builtins
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="conversion tests need the optional torch extra")

sys.path.insert(0, str(Path(__file__).parent))
from torch_release_model import ReleaseModel  # noqa: E402

from codeps_jax.files import convert  # noqa: E402
from codeps_jax.files.checkpoint import load_model, net_from_architecture  # noqa: E402
from codeps_jax.errors import CheckpointError, UserError  # noqa: E402

# float32 parity: max |ours - torch| <= TOL * max(1, max |torch|). The scale factor matters only
# for the deep features (|x| up to ~50 with random weights), where summation order alone gives
# errors ~1e-6 relative.
TOL = 1e-4


def _randomize_batchnorm(model: ReleaseModel, hw: tuple[int, int], seed: int) -> None:
    """Non-trivial BN state whose activations stay O(1): calibrate on a batch, then perturb."""
    gen = torch.Generator().manual_seed(seed)
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for bn in bns:
        bn.momentum = 1.0  # running stats := this batch's stats
    model.train()
    with torch.no_grad():
        frames = [torch.rand(2, 3, *hw, generator=gen) for _ in range(3)]
        model(*frames)
        for bn in bns:
            c = bn.num_features
            bn.running_var.mul_(0.5 + torch.rand(c, generator=gen))
            bn.running_mean.add_(0.2 * torch.randn(c, generator=gen) * bn.running_var.sqrt())
            bn.weight.copy_(0.5 + torch.rand(c, generator=gen))
            bn.bias.copy_(0.1 * torch.randn(c, generator=gen))
            bn.momentum = 0.1
    model.eval()


def _release_file(tmp_path: Path, model: ReleaseModel) -> Path:
    path = tmp_path / "release.pth"
    torch.save({"config": "model:\n  make_depth: true\n", "state_dict": model.release_state_dict(),
                "training_meta": {"epoch": 1, "global_step": 10}}, path)
    return path


# The ResNet-101 parity and the second image size compile a network each: they run with the
# slow tests; the default run keeps ResNet-18 at one size.
@pytest.fixture(scope="module", params=[(18, True), pytest.param((101, False), marks=pytest.mark.slow)],
                ids=["resnet18", "resnet101"])
def converted(request, tmp_path_factory):
    depth, thing_mask = request.param
    torch.manual_seed(depth)
    model = ReleaseModel(encoder_depth=depth, num_classes=7 if depth == 18 else 14,
                         thing_mask=thing_mask)
    _randomize_batchnorm(model, (64, 64), seed=depth)
    if depth == 18:  # the whole path: torch.save file -> convert_checkpoint -> load_model
        tmp = tmp_path_factory.mktemp(f"convert{depth}")
        architecture = convert.convert_checkpoint(_release_file(tmp, model), tmp / "jax")
        net, variables = load_model(tmp / "jax")
    else:  # in memory, sparing ~0.3 GB of file I/O for the ResNet-101 weights
        architecture, variables = convert.convert_state_dict(model.release_state_dict())
        net = net_from_architecture(architecture)
    return model, architecture, net, variables


def _jax_forward(net, variables, prev, cur, nxt):
    p, s = variables["params"], variables["batch_stats"]
    feats, _ = net.encode(p["encoder"], s["encoder"], cur, train=False)
    disp, depth = net.depth(p["depth_head"], feats)
    inst, _ = net.instances(p["instance_head"], s["instance_head"], feats, train=False)
    pose_keys = ("pose_encoder", "pose_head")
    (to_prev, to_next), _ = net.poses({k: p[k] for k in pose_keys}, {k: s[k] for k in pose_keys},
                                      prev, cur, nxt, train=False)
    return {"features": feats, "disp": disp, "depth": depth,
            "semantic_logits": net.semantics(p["semantic_head"], feats),
            "pose_to_prev": to_prev, "pose_to_next": to_next, **inst}


def _nhwc(t):
    return np.asarray(t.detach().numpy()).transpose(0, 2, 3, 1)


def _assert_close(name, ours, ref, rel=False):
    ours, ref = np.asarray(ours), np.asarray(ref)
    assert ours.shape == ref.shape, (name, ours.shape, ref.shape)
    err = np.max(np.abs(ours - ref)) / max(1.0, float(np.abs(ref).max()))
    if rel:  # depth in metres reaches 100: compare relative to each value
        err = np.max(np.abs(ours - ref) / np.abs(ref))
    assert err <= TOL, f"{name}: max error {err:.3g} > {TOL} (|ref| up to {np.abs(ref).max():.3g})"


@pytest.mark.parametrize("size_index", [0, pytest.param(1, marks=pytest.mark.slow)])
def test_forward_matches_torch(converted, size_index):
    model, architecture, net, variables = converted
    hw = [(64, 128), (96, 160)][size_index] if net.encoder_depth == 18 else \
        [(64, 128), (96, 96)][size_index]
    gen = torch.Generator().manual_seed(size_index)
    frames = [torch.rand(2, 3, *hw, generator=gen) for _ in range(3)]
    with torch.no_grad():
        ref = model(*frames)
    ours = jax.jit(lambda v, a, b, c: _jax_forward(net, v, a, b, c))(
        variables, *(jnp.asarray(_nhwc(f)) for f in frames))

    for i, (a, b) in enumerate(zip(ours["features"], ref["features"])):
        _assert_close(f"feature {i}", a, _nhwc(b))
    _assert_close("disp", ours["disp"], _nhwc(ref["disp"]))
    _assert_close("depth", ours["depth"], _nhwc(ref["depth"]), rel=True)
    _assert_close("semantic logits", ours["semantic_logits"], _nhwc(ref["semantic_logits"]))
    # (Not the release's softmax probabilities: with random weights the logits reach ~100, where
    # a 1e-6 relative logit error moves saturated probabilities by ~1e-3.)
    _assert_close("center", ours["center"], _nhwc(ref["center"]))
    _assert_close("offset", ours["offset"], _nhwc(ref["offset"]))
    if architecture["thing_mask"]:
        _assert_close("thing mask logits", ours["thing_mask"], _nhwc(ref["thing_mask_logits"]))
    else:
        assert "thing_mask" not in ours
    _assert_close("pose t->t-1", ours["pose_to_prev"], ref["pose_to_prev"].numpy())
    _assert_close("pose t->t+1", ours["pose_to_next"], ref["pose_to_next"].numpy())
    # The random outputs must not be trivially equal (e.g. all zeros).
    assert np.abs(np.asarray(ours["center"])).max() > 1e-3
    assert np.abs(np.asarray(ours["pose_to_prev"])[:, :3, 3]).max() > 1e-6


def test_architecture_inferred(converted):
    model, architecture, net, _ = converted
    expected_classes = model.semantic_head.semconv_guda.out_channels
    assert architecture == {"encoder_depth": net.encoder_depth, "pose_encoder_depth": 18,
                            "num_classes": expected_classes,
                            "thing_mask": model.instance_head.thing_mask_head is not None,
                            "format_version": 1}


# ------------------------------------------------------------------ error paths and layouts


@pytest.fixture(scope="module")
def small_state():
    torch.manual_seed(0)
    return ReleaseModel(encoder_depth=18).release_state_dict()


def _copy(state):
    return {m: (None if sd is None else dict(sd)) for m, sd in state.items()}


def test_bare_and_flat_state_dicts_accepted(small_state):
    arch_bare, v_bare = convert.convert_state_dict(_copy(small_state))
    arch_full, v_full = convert.convert_state_dict({"config": "", "state_dict": _copy(small_state),
                                                    "training_meta": {}})
    flat = {f"{m}.{k}": v for m, sd in small_state.items() if sd for k, v in sd.items()}
    arch_flat, v_flat = convert.convert_state_dict(flat)
    assert arch_bare == arch_full == arch_flat
    assert arch_bare["encoder_depth"] == 18 and not arch_bare["thing_mask"]
    for other in (v_full, v_flat):
        assert jax.tree.structure(other) == jax.tree.structure(v_bare)
        assert all(np.array_equal(a, b) for a, b in
                   zip(jax.tree.leaves(v_bare), jax.tree.leaves(other)))
    # Layout: OIHW -> HWIO, depthwise (C, 1, 5, 5) -> (5, 5, 1, C), BN stats into batch_stats.
    w = small_state["backbone_po_depth"]["encoder.conv1.weight"].numpy()
    np.testing.assert_array_equal(v_bare["params"]["encoder"]["conv1"]["kernel"],
                                  w.transpose(2, 3, 1, 0))
    dw = small_state["instance_head"]["decoder.net.fuse_0.0.weight"].numpy()
    np.testing.assert_array_equal(
        v_bare["params"]["instance_head"]["decoder"]["fuse_0"]["depthwise"]["kernel"],
        dw.transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(
        v_bare["batch_stats"]["encoder"]["bn1"]["var"],
        small_state["backbone_po_depth"]["encoder.bn1.running_var"].numpy())


def test_unknown_key_named(small_state):
    state = _copy(small_state)
    state["depth_head"]["extra_conv.weight"] = torch.zeros(3)
    with pytest.raises(CheckpointError, match=r"unknown keys \['depth_head.extra_conv.weight'\]"):
        convert.convert_state_dict(state)


def test_missing_key_named(small_state):
    state = _copy(small_state)
    del state["instance_head"]["offset_head.net.conv.bias"]
    with pytest.raises(CheckpointError,
                       match=r"missing keys \['instance_head.offset_head.net.conv.bias'\]"):
        convert.convert_state_dict(state)


def test_shape_mismatch_named(small_state):
    state = _copy(small_state)
    state["pose_head"]["net.1.weight"] = torch.zeros(256, 256, 1, 1)
    with pytest.raises(CheckpointError, match=r"pose_head.net.1.weight: \(256, 256, 1, 1\)"):
        convert.convert_state_dict(state)


def test_missing_module_and_unknown_module(small_state):
    state = _copy(small_state)
    state["semantic_head"] = None
    with pytest.raises(CheckpointError, match="semantic_head"):
        convert.convert_state_dict(state)
    state = _copy(small_state)
    state["mystery_head"] = {}
    with pytest.raises(CheckpointError, match="mystery_head"):
        convert.convert_state_dict(state)
    state = _copy(small_state)
    state["flow_head"] = {"w": torch.zeros(1)}
    with pytest.raises(CheckpointError, match="flow_head"):
        convert.convert_state_dict(state)


def test_unsupported_encoder_named(small_state):
    state = _copy(small_state)
    state["backbone_po_depth"] = {k: v for k, v in state["backbone_po_depth"].items()
                                  if not k.startswith("encoder.layer2.1.")}
    with pytest.raises(CheckpointError,
                       match=r"backbone_po_depth: blocks per stage \(2, 1, 2, 2\)"):
        convert.convert_state_dict(state)


def test_unreadable_file(tmp_path):
    with pytest.raises(CheckpointError, match="no such file"):
        convert.convert_checkpoint(tmp_path / "absent.pth", tmp_path / "out")
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="bad.pth: not a PyTorch checkpoint") as err:
        convert.convert_checkpoint(bad, tmp_path / "out")
    assert "\n" not in str(err.value)
    # a pickle of other Python objects: torch's weights_only refusal runs over paragraphs
    import datetime
    import pickle

    objects = tmp_path / "objects.pth"
    objects.write_bytes(pickle.dumps({"when": datetime.datetime(2024, 1, 1)}, protocol=2))
    with pytest.raises(CheckpointError, match="objects.pth: not a checkpoint of tensors") as err:
        convert.convert_checkpoint(objects, tmp_path / "out")
    assert "\n" not in str(err.value) and len(str(err.value)) < 300
    # a file torch reads that holds no state dict
    listed = tmp_path / "list.pth"
    torch.save([1, 2, 3], listed)
    with pytest.raises(CheckpointError, match="list.pth: expected the release's dict"):
        convert.convert_checkpoint(listed, tmp_path / "out")


def test_torch_missing_message(monkeypatch, tmp_path):
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("No module named 'torch'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(UserError) as info:
        convert.convert_checkpoint(tmp_path / "x.pth", tmp_path / "out")
    assert str(info.value) == ("converting PyTorch weights needs the optional extra: "
                               "pip install 'codeps-jax[torch]'")
    assert not isinstance(info.value, CheckpointError)


# ------------------------------------------------------------------ torchvision (ImageNet) encoders


def _torchvision_resnet(depth: int, seed: int) -> torch.nn.Module:
    """A torchvision-layout ResNet (conv1, bn1, layer1..4, fc) with non-trivial BN state."""
    from torch_release_model import TorchResNet

    torch.manual_seed(seed)
    model = TorchResNet(depth)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for bn in (m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)):
            c = bn.num_features
            bn.running_var.copy_(0.5 + torch.rand(c, generator=gen))
            bn.running_mean.copy_(0.1 * torch.randn(c, generator=gen))
            bn.weight.copy_(0.5 + 0.5 * torch.rand(c, generator=gen))
            bn.bias.copy_(0.1 * torch.randn(c, generator=gen))
    return model.eval()


def test_torchvision_encoder_matches_torch_and_pose_encoder_sees_the_frame_twice():
    """The encoder gives torchvision's features; the 6-channel pose encoder, fed the same frame
    twice, gives the 3-channel network's features on that frame (conv1 repeated and halved)."""
    from codeps_jax.models.codeps import CoDEPSNet

    model = _torchvision_resnet(18, seed=3)
    state = {"module." + k: v for k, v in model.state_dict().items()}  # a DataParallel save
    net = CoDEPSNet(encoder_depth=18, pose_encoder_depth=18, num_classes=5)
    x = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(0))
    from torch_release_model import ResnetEncoder

    wrapper = ResnetEncoder(18)  # the release's five-stage feature forward
    wrapper.encoder = model
    with torch.no_grad():
        ref = [_nhwc(f) for f in wrapper(x)]
    xj = jnp.asarray(_nhwc(x))
    for module, inputs in (("encoder", xj), ("pose_encoder", jnp.concatenate([xj, xj], -1))):
        sub = convert.torchvision_resnet_subtree(state, net, module)
        resnet = net.encoder_module if module == "encoder" else net.pose_encoder_module
        ours = resnet.apply({"params": sub["params"], "batch_stats": sub["batch_stats"]}, inputs,
                            train=False)
        assert len(ours) == len(ref) == 5
        for i, (a, b) in enumerate(zip(ours, ref)):
            _assert_close(f"{module} feature {i}", a, b)
    assert np.abs(ref[-1]).max() > 1e-2


def test_with_torchvision_encoders_replaces_only_the_encoders(tmp_path):
    from codeps_jax.models.codeps import CoDEPSNet

    net = CoDEPSNet(encoder_depth=18, pose_encoder_depth=18, num_classes=5)
    base = net.init(jax.random.PRNGKey(0), (64, 64))
    path = tmp_path / "resnet18.pth"
    torch.save(_torchvision_resnet(18, seed=1).state_dict(), path)
    out = convert.with_torchvision_encoders(base, net, encoder=path)
    w = torch.load(path)["conv1.weight"].numpy().transpose(2, 3, 1, 0)
    np.testing.assert_array_equal(out["params"]["encoder"]["conv1"]["kernel"], w)
    for module in ("pose_encoder", "depth_head", "semantic_head", "instance_head", "pose_head"):
        for a, b in zip(jax.tree.leaves(out["params"][module]), jax.tree.leaves(base["params"][module])):
            np.testing.assert_array_equal(a, b)
    assert not np.array_equal(base["params"]["encoder"]["conv1"]["kernel"], w)  # base untouched
    both = convert.with_torchvision_encoders(base, net, encoder=path, pose_encoder=path)
    np.testing.assert_array_equal(both["params"]["pose_encoder"]["conv1"]["kernel"],
                                  np.concatenate([w, w], axis=2) / 2)


def test_torchvision_encoder_errors_name_the_problem(tmp_path):
    from codeps_jax.models.codeps import CoDEPSNet

    net = CoDEPSNet(encoder_depth=34, pose_encoder_depth=18, num_classes=5)
    state = _torchvision_resnet(18, seed=0).state_dict()
    with pytest.raises(CheckpointError, match=r"r18.pth: a ResNet-18, but the encoder is a ResNet-34"):
        convert.torchvision_resnet_subtree(state, net, "encoder", where="r18.pth")
    broken = {k: v for k, v in state.items() if k != "layer3.1.bn2.running_var"}
    broken["layer3.1.bn2.extra"] = torch.zeros(1)
    with pytest.raises(CheckpointError, match=r"unknown keys \['layer3.1.bn2.extra'\], missing keys "
                                              r"\['layer3.1.bn2.running_var'\]"):
        convert.torchvision_resnet_subtree(broken, net, "pose_encoder")
    bad = dict(state, **{"layer1.0.conv1.weight": torch.zeros(64, 64, 1, 1)})
    with pytest.raises(CheckpointError, match=r"layer1.0.conv1.weight has shape \(64, 64, 1, 1\)"):
        convert.torchvision_resnet_subtree(bad, net, "pose_encoder")
    with pytest.raises(CheckpointError, match="absent.pth: no such file"):
        convert.with_torchvision_encoders(net.init(jax.random.PRNGKey(0)), net,
                                          pose_encoder=tmp_path / "absent.pth")
