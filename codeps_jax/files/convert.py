"""Conversion of the official PyTorch CoDEPS weights (the release's checkpoint format) to codeps_jax."""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import Any, Mapping

import flax
import jax.numpy as jnp
import numpy as np

from codeps_jax.errors import CheckpointError, UserError
from codeps_jax.files.checkpoint import architecture_of, save_model
from codeps_jax.models.codeps import CoDEPSNet, MODULES
from codeps_jax.models.resnet import BOTTLENECK, STAGE_SIZES

TORCH_MISSING = ("converting PyTorch weights needs the optional extra: "
                 "pip install 'codeps-jax[torch]'")

# Release module name -> ours.
RELEASE_MODULES = {
    "backbone_po_depth": "encoder",
    "backbone_pose_sflow": "pose_encoder",
    "depth_head": "depth_head",
    "pose_head": "pose_head",
    "semantic_head": "semantic_head",
    "instance_head": "instance_head",
}
# Modules of the release we have no counterpart for; accepted only when empty (None).
UNSUPPORTED_MODULES = ("flow_head",)

# Separable conv block (Sequential indices of the release) and instance-head branch prefixes.
_SEPARABLE = {"depthwise": "0", "depthwise_bn": "1", "pointwise": "3", "pointwise_bn": "4"}
_INSTANCE_BRANCH = {"decoder": "decoder.net", "center_head": "center_head.net",
                    "offset_head": "offset_head.net", "thing_mask_head": "thing_mask_head.0.net"}
_LEAF = {("params", "kernel"): "weight", ("params", "bias"): "bias",
         ("params", "scale"): "weight", ("batch_stats", "mean"): "running_mean",
         ("batch_stats", "var"): "running_var"}


def _torch_module_path(module: str, path: tuple[str, ...]) -> str:
    """Torch key prefix (without the leaf name) of a flax submodule path inside `module`."""
    if module in ("encoder", "pose_encoder"):
        parts = ["encoder"]
        for p in path:
            m = re.fullmatch(r"layer(\d)_(\d+)", p)
            if m:
                parts.append(f"layer{m[1]}.{m[2]}")
            elif p == "downsample_conv":
                parts.append("downsample.0")
            elif p == "downsample_bn":
                parts.append("downsample.1")
            else:
                parts.append(p)
        return ".".join(parts)
    if module in ("depth_head", "semantic_head"):
        (p,) = path
        m = re.fullmatch(r"(upconvs_[01])_(\d)", p)
        if m:
            return f"{m[1]}.{m[2]}.0"
        m = re.fullmatch(r"dispconvs_(\d)", p)
        if m:
            return f"dispconvs.{m[1]}.1"
        return p  # semconv_guda
    if module == "pose_head":
        (p,) = path
        return p.replace("_", ".")  # net_j -> net.j
    if module == "instance_head":
        branch, *rest = path
        parts = [_INSTANCE_BRANCH[branch]]
        for p in rest:
            m = re.fullmatch(r"project_(\d)_(conv|bn)", p)
            if m:
                parts.append(f"project_{m[1]}.{'0' if m[2] == 'conv' else '1'}")
            elif p in _SEPARABLE:
                parts[-1] = f"{parts[-1]}.{_SEPARABLE[p]}"
            elif p == "conv" and branch == "decoder":
                parts.append("conv.0")
            else:
                parts.append(p)  # fuse_j, depth_conv, conv
        return ".".join(parts)
    raise ValueError(f"unknown module {module}")


def torch_key_map(net: CoDEPSNet) -> dict[str, dict[str, tuple[str, tuple[str, ...], tuple]]]:
    """For each of our modules: {torch key: (collection, flax path, flax shape)}.

    Args:
      net: the architecture.

    Returns:
      {module: {key as in the release module's state_dict(): ("params"|"batch_stats",
       path inside the module's subtree, shape of the flax leaf)}}.
    """
    abstract = net.abstract_variables()
    out: dict[str, dict] = {m: {} for m in MODULES}
    for collection in ("params", "batch_stats"):
        for module in MODULES:
            flat = flax.traverse_util.flatten_dict(abstract[collection][module])
            for path, leaf in flat.items():
                key = f"{_torch_module_path(module, path[:-1])}.{_LEAF[(collection, path[-1])]}"
                out[module][key] = (collection, path, tuple(leaf.shape))
    return out


def _torch_shape(flax_shape: tuple) -> tuple:
    # Conv kernels: flax HWIO <-> torch OIHW; everything else is 1-D and unchanged.
    if len(flax_shape) == 4:
        h, w, i, o = flax_shape
        return (o, i, h, w)
    return flax_shape


def _to_numpy(value: Any, key: str) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor; no torch import needed to read it
        value = value.detach().cpu().float().numpy()
    try:
        return np.asarray(value, np.float32)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{key}: not an array ({type(value).__name__}: {err})") from None


def _block_counts(sd: Mapping[str, Any], module: str) -> int:
    counts = []
    for n in range(1, 5):
        blocks = {int(m[1]) for k in sd if (m := re.match(rf"encoder\.layer{n}\.(\d+)\.", k))}
        if not blocks:
            raise CheckpointError(f"{module}: no keys 'encoder.layer{n}.*' (missing key "
                                  f"{module}.encoder.layer{n}.0.conv1.weight)")
        counts.append(max(blocks) + 1)
    bottleneck = "encoder.layer1.0.conv3.weight" in sd
    for depth, sizes in STAGE_SIZES.items():
        if tuple(counts) == sizes and BOTTLENECK[depth] == bottleneck:
            return depth
    raise CheckpointError(f"{module}: blocks per stage {tuple(counts)} "
                          f"({'bottleneck' if bottleneck else 'basic'} blocks) match no supported "
                          f"ResNet ({sorted(STAGE_SIZES)})")


def _split_modules(checkpoint: Any) -> dict[str, Mapping[str, Any] | None]:
    """Normalise the accepted layouts to {release module name: state_dict or None}."""
    if isinstance(checkpoint, Mapping) and "state_dict" in checkpoint:
        checkpoint = checkpoint["state_dict"]
    if not isinstance(checkpoint, Mapping) or not checkpoint:
        raise CheckpointError("expected the release's dict {'config', 'state_dict', "
                              "'training_meta'} or a state_dict, got "
                              f"{type(checkpoint).__name__}")
    known = set(RELEASE_MODULES) | set(UNSUPPORTED_MODULES)
    keys = [str(k) for k in checkpoint]
    if all(not hasattr(v, "shape") for v in checkpoint.values()):
        by_module = dict(checkpoint)  # module name -> module state_dict
    else:
        by_module: dict[str, dict] = {}
        for key, value in checkpoint.items():  # flat: "backbone_po_depth.encoder.conv1.weight"
            name = key.removeprefix("module.")
            module, _, rest = name.partition(".")
            by_module.setdefault(module, {})[rest] = value
    unknown = sorted(set(by_module) - known)
    if unknown:
        raise CheckpointError(f"unknown module(s) {unknown} in the checkpoint (known: "
                              f"{sorted(known)}; top-level keys: {keys[:10]})")
    for name in UNSUPPORTED_MODULES:
        if by_module.get(name):
            raise CheckpointError(f"{name}: the checkpoint has a scene-flow head, which codeps_jax "
                                  "does not implement")
    for name, sd in by_module.items():
        if sd is not None and not isinstance(sd, Mapping):
            raise CheckpointError(f"{name}: expected a state_dict, got {type(sd).__name__}")
    return by_module


def convert_state_dict(state_dict_by_module: Mapping[str, Any]) -> tuple[dict, dict]:
    """Convert release weights to codeps_jax variables.

    Accepts the release's full dict {"config", "state_dict", "training_meta"}, its "state_dict"
    (release module name -> that module's state_dict()), or one flat state_dict whose keys are
    prefixed with the module name ("backbone_po_depth.encoder.conv1.weight", ...). Values may be
    torch tensors or numpy arrays.

    Conv kernels OIHW -> HWIO (depthwise (C, 1, 5, 5) -> (5, 5, 1, C)); BN weight/bias -> params
    scale/bias, running_mean/var -> batch_stats mean/var; num_batches_tracked and encoder.fc.*
    are dropped. Everything else must match exactly.

    Args:
      state_dict_by_module: the checkpoint (see above).

    Returns:
      (architecture dict as `checkpoint.architecture_of`, variables as `CoDEPSNet.init`).

    Raises:
      CheckpointError: unknown or missing modules or keys, shape mismatches, an unsupported
        encoder; the message names the key(s) as "<release module>.<key>".
    """
    by_module = _split_modules(state_dict_by_module)
    missing_modules = [name for name in RELEASE_MODULES if by_module.get(name) is None]
    if missing_modules:
        raise CheckpointError(f"the checkpoint lacks module(s) {missing_modules}; codeps_jax needs "
                              f"all of {list(RELEASE_MODULES)}")
    # Drop what has no counterpart: BN step counters and the unused ImageNet classifier.
    sds = {}
    for name in RELEASE_MODULES:
        sds[name] = {k: v for k, v in by_module[name].items()
                     if not k.endswith("num_batches_tracked")
                     and not (name.startswith("backbone") and k.startswith("encoder.fc."))}

    semantic_key = "semconv_guda.weight"
    if semantic_key not in sds["semantic_head"]:
        raise CheckpointError(f"missing key semantic_head.{semantic_key} (only the GUDA-fusion "
                              "semantic head is supported)")
    net = CoDEPSNet(
        encoder_depth=_block_counts(sds["backbone_po_depth"], "backbone_po_depth"),
        pose_encoder_depth=_block_counts(sds["backbone_pose_sflow"], "backbone_pose_sflow"),
        num_classes=int(np.shape(sds["semantic_head"][semantic_key])[0]),
        thing_mask=any(k.startswith("thing_mask_head.") for k in sds["instance_head"]))

    key_map = torch_key_map(net)
    unknown, missing, bad_shape = [], [], []
    variables: dict[str, dict] = {"params": {m: {} for m in MODULES},
                                  "batch_stats": {m: {} for m in MODULES}}
    flat: dict[str, dict] = {"params": {}, "batch_stats": {}}
    for release_name, ours in RELEASE_MODULES.items():
        sd, expected = sds[release_name], key_map[ours]
        unknown += [f"{release_name}.{k}" for k in sorted(set(sd) - set(expected))]
        missing += [f"{release_name}.{k}" for k in sorted(set(expected) - set(sd))]
        for key in sorted(set(sd) & set(expected)):
            collection, path, flax_shape = expected[key]
            value = _to_numpy(sd[key], f"{release_name}.{key}")
            if value.shape != _torch_shape(flax_shape):
                bad_shape.append(f"{release_name}.{key}: {value.shape} != expected "
                                 f"{_torch_shape(flax_shape)}")
                continue
            if value.ndim == 4:
                value = value.transpose(2, 3, 1, 0)
            flat[collection][(ours, *path)] = jnp.asarray(value)
    problems = []
    if unknown:
        problems.append(f"unknown keys {unknown}")
    if missing:
        problems.append(f"missing keys {missing}")
    if bad_shape:
        problems.append(f"shape mismatches {bad_shape}")
    if problems:
        raise CheckpointError(f"checkpoint does not fit the inferred architecture "
                              f"{architecture_of(net)}: " + "; ".join(problems))
    for collection in ("params", "batch_stats"):
        tree = flax.traverse_util.unflatten_dict(flat[collection]) if flat[collection] else {}
        variables[collection] = {m: tree.get(m, {}) for m in MODULES}
    return architecture_of(net), variables


def _import_torch():
    try:
        import torch  # noqa: PLC0415  (optional dependency)
    except ImportError:
        raise UserError(TORCH_MISSING) from None
    return torch


def _torch_load(src: Path) -> Any:
    torch = _import_torch()
    if not src.is_file():
        raise CheckpointError(f"{src}: no such file")
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols of foreign files
            warnings.simplefilter("ignore")
            return torch.load(src, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for foreign or damaged files
        # torch's message runs over paragraphs; the reason is the first line after this marker
        text = str(err).split("WeightsUnpickler error:", 1)[-1]
        reason = next((line.strip() for line in text.splitlines() if line.strip()),
                      type(err).__name__)[:160]
        found = re.search(r"Unsupported global: GLOBAL (\S+)", reason)
        if found:
            raise CheckpointError(f"{src}: not a checkpoint of tensors: it pickles "
                                  f"{found.group(1)}, and torch.load(weights_only=True) runs no "
                                  "pickled code") from None
        raise CheckpointError(f"{src}: not a PyTorch checkpoint (torch.load: {reason})") from None


def torchvision_resnet_subtree(state_dict: Mapping[str, Any], net: CoDEPSNet, module: str,
                               *, where: str = "state_dict") -> dict[str, dict]:
    """A torchvision ResNet's state_dict (e.g. its ImageNet weights) -> one of our encoders.

    The keys are torchvision's ("conv1.weight", "layer1.0.bn1.running_mean", ...; a "module."
    prefix is stripped; "fc.*" and "num_batches_tracked" are dropped). For the pose encoder,
    whose first convolution sees two stacked RGB frames, the 3-channel conv1 kernel is repeated
    over both frames and halved (Monodepth2's initialisation of its pose ResNet).

    Args:
      state_dict: torch tensors or numpy arrays.
      net: the architecture; the ResNet depth of `module` must be the state_dict's.
      module: "encoder" or "pose_encoder".
      where: how errors name the source (a file name).

    Returns:
      {"params": subtree, "batch_stats": subtree} for `module`.

    Raises:
      CheckpointError: naming the depth mismatch or the unknown / missing / mis-shaped keys.
    """
    if module not in ("encoder", "pose_encoder"):
        raise ValueError(f"module must be 'encoder' or 'pose_encoder', got {module!r}")
    if not isinstance(state_dict, Mapping) or not state_dict:
        raise CheckpointError(f"{where}: expected a torchvision ResNet state_dict, got "
                              f"{type(state_dict).__name__}")
    sd = {"encoder." + str(k).removeprefix("module."): v for k, v in state_dict.items()
          if not str(k).endswith("num_batches_tracked")
          and not str(k).removeprefix("module.").startswith("fc.")}
    depth = _block_counts(sd, where)
    want = net.encoder_depth if module == "encoder" else net.pose_encoder_depth
    if depth != want:
        raise CheckpointError(f"{where}: a ResNet-{depth}, but the {module} is a ResNet-{want}")
    expected = torch_key_map(net)[module]
    unknown = sorted(set(sd) - set(expected))
    missing = sorted(set(expected) - set(sd))
    if unknown or missing:
        raise CheckpointError(f"{where}: not a torchvision ResNet-{depth} state_dict: unknown keys "
                              f"{[k.removeprefix('encoder.') for k in unknown[:10]]}, missing keys "
                              f"{[k.removeprefix('encoder.') for k in missing[:10]]}")
    flat: dict[str, dict] = {"params": {}, "batch_stats": {}}
    for key, (collection, path, flax_shape) in expected.items():
        value = _to_numpy(sd[key], f"{where}: {key.removeprefix('encoder.')}")
        want_shape = _torch_shape(flax_shape)
        if key == "encoder.conv1.weight" and value.shape[1] * 2 == want_shape[1]:
            value = np.concatenate([value, value], axis=1) / 2
        if value.shape != want_shape:
            raise CheckpointError(f"{where}: {key.removeprefix('encoder.')} has shape "
                                  f"{value.shape}, expected {want_shape}")
        flat[collection][path] = jnp.asarray(value.transpose(2, 3, 1, 0) if value.ndim == 4
                                             else value)
    return {c: flax.traverse_util.unflatten_dict(flat[c]) for c in flat}


def with_torchvision_encoders(variables: Mapping[str, Any], net: CoDEPSNet, *,
                              encoder: str | os.PathLike | None = None,
                              pose_encoder: str | os.PathLike | None = None) -> dict:
    """`variables` with the encoder and/or pose encoder replaced by torchvision ResNet weights.

    Args:
      variables: {"params", "batch_stats"} of `net` (e.g. a fresh `net.init`).
      encoder, pose_encoder: torch.save files of torchvision ResNet state_dicts
        (e.g. resnet101-*.pth, resnet18-*.pth from torchvision's ImageNet weights), or None.

    Returns:
      The new variables (the input is not modified).
    """
    out = {c: dict(variables[c]) for c in ("params", "batch_stats")}
    for module, path in (("encoder", encoder), ("pose_encoder", pose_encoder)):
        if path is None:
            continue
        sub = torchvision_resnet_subtree(_torch_load(Path(path)), net, module, where=str(path))
        for c in out:
            out[c][module] = sub[c]
    return out


def convert_checkpoint(src_path: str | os.PathLike, out_dir: str | os.PathLike) -> dict:
    """Convert a release checkpoint file (e.g. cityscapes_pretrain.pth) to a codeps_jax model dir.

    Args:
      src_path: the torch.save file.
      out_dir: where `checkpoint.save_model` writes model/ and architecture.json.

    Returns:
      The architecture dict.

    Raises:
      UserError: torch is not installed.
      CheckpointError: the file is missing or unreadable, or its contents do not convert.
    """
    src = Path(src_path)
    checkpoint = _torch_load(src)
    try:
        architecture, variables = convert_state_dict(checkpoint)
    except CheckpointError as err:
        raise CheckpointError(f"{src}: {err}") from None
    save_model(out_dir, variables, architecture)
    return architecture
