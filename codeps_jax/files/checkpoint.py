"""Saving and loading network variables (orbax) together with the architecture that fits them."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping

import flax
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from codeps_jax.errors import CheckpointError
from codeps_jax.models.codeps import CoDEPSNet
from codeps_jax.models.resnet import STAGE_SIZES

FORMAT_VERSION = 1
ARCHITECTURE_KEYS = ("encoder_depth", "pose_encoder_depth", "num_classes", "thing_mask",
                     "format_version")
MODEL_DIR = "model"
ARCHITECTURE_FILE = "architecture.json"


def architecture_of(net: CoDEPSNet) -> dict[str, Any]:
    """The JSON-serialisable architecture of a network.

    Args:
      net: the network.

    Returns:
      {"encoder_depth", "pose_encoder_depth", "num_classes", "thing_mask", "format_version"}.
    """
    return {"encoder_depth": int(net.encoder_depth),
            "pose_encoder_depth": int(net.pose_encoder_depth),
            "num_classes": int(net.num_classes),
            "thing_mask": bool(net.thing_mask),
            "format_version": FORMAT_VERSION}


def net_from_architecture(architecture: Mapping[str, Any], *, where: str = "architecture"
                          ) -> CoDEPSNet:
    """Build the network an architecture dict describes.

    Args:
      architecture: as written by `architecture_of`.
      where: named in error messages (e.g. the path of architecture.json).

    Returns:
      CoDEPSNet.

    Raises:
      CheckpointError: missing or unknown keys, a wrong format version or invalid values.
    """
    if not isinstance(architecture, Mapping):
        raise CheckpointError(f"{where}: expected a JSON object, got {type(architecture).__name__}")
    missing = [k for k in ARCHITECTURE_KEYS if k not in architecture]
    unknown = sorted(set(architecture) - set(ARCHITECTURE_KEYS))
    if missing or unknown:
        raise CheckpointError(f"{where}: missing keys {missing}, unknown keys {unknown}")
    if architecture["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"{where}: format_version {architecture['format_version']!r} is not "
                              f"supported (expected {FORMAT_VERSION})")
    for key in ("encoder_depth", "pose_encoder_depth"):
        if architecture[key] not in STAGE_SIZES:
            raise CheckpointError(f"{where}: {key} = {architecture[key]!r}, expected one of "
                                  f"{sorted(STAGE_SIZES)}")
    classes = architecture["num_classes"]
    if not isinstance(classes, int) or isinstance(classes, bool) or classes < 1:
        raise CheckpointError(f"{where}: num_classes = {classes!r}, expected a positive integer")
    if not isinstance(architecture["thing_mask"], bool):
        raise CheckpointError(f"{where}: thing_mask = {architecture['thing_mask']!r}, "
                              "expected true or false")
    return CoDEPSNet(encoder_depth=architecture["encoder_depth"],
                     pose_encoder_depth=architecture["pose_encoder_depth"],
                     num_classes=classes, thing_mask=architecture["thing_mask"])


def _path_str(path: tuple) -> str:
    return "/".join(str(p) for p in path)


def check_variables(net: CoDEPSNet, variables: Mapping[str, Any], *, where: str = "variables"
                    ) -> None:
    """Check that a variables tree has exactly the keys and shapes `net.init` produces.

    Raises:
      CheckpointError: naming the missing / unexpected keys or the first shape mismatches.
    """
    expected = flax.traverse_util.flatten_dict(net.abstract_variables())
    try:
        got = flax.traverse_util.flatten_dict(dict(variables))
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{where}: not a nested dict of arrays ({err})") from None
    missing = sorted(_path_str(p) for p in set(expected) - set(got))
    unknown = sorted(_path_str(p) for p in set(got) - set(expected))
    if missing or unknown:
        raise CheckpointError(f"{where} does not fit the architecture {architecture_of(net)}: "
                              f"missing {missing[:10]}{' ...' if len(missing) > 10 else ''}, "
                              f"unexpected {unknown[:10]}{' ...' if len(unknown) > 10 else ''}")
    bad = [f"{_path_str(p)}: {tuple(np.shape(got[p]))} != {tuple(expected[p].shape)}"
           for p in sorted(expected) if tuple(np.shape(got[p])) != tuple(expected[p].shape)]
    if bad:
        raise CheckpointError(f"{where}: shape mismatch (got != expected) at {bad[:10]}")


def save_model(out_dir: str | os.PathLike, variables: Mapping[str, Any],
               architecture: Mapping[str, Any]) -> Path:
    """Write network variables (orbax, under out_dir/model) and out_dir/architecture.json.

    Args:
      out_dir: target directory (created; an existing model there is replaced). In a
        multi-process run every process calls this with the same variables; orbax synchronises
        them and process 0 writes the files.
      variables: {"params": ..., "batch_stats": ...} as `CoDEPSNet.init` returns.
      architecture: as `architecture_of` returns.

    Returns:
      The absolute out_dir.

    Raises:
      CheckpointError: the variables do not fit the architecture.
    """
    out_dir = Path(out_dir).absolute()
    net = net_from_architecture(architecture)
    check_variables(net, variables)
    out_dir.mkdir(parents=True, exist_ok=True)
    tree = jax.tree.map(lambda x: np.asarray(x, np.float32), dict(variables))
    with ocp.StandardCheckpointer() as checkpointer:  # multi-process: all call it, process 0 writes
        checkpointer.save(out_dir / MODEL_DIR, tree, force=True)
    if jax.process_index() == 0:
        tmp = out_dir / (ARCHITECTURE_FILE + ".tmp")
        tmp.write_text(json.dumps(architecture_of(net), indent=2) + "\n")
        tmp.replace(out_dir / ARCHITECTURE_FILE)
    return out_dir


def load_model(model_dir: str | os.PathLike) -> tuple[CoDEPSNet, dict[str, Any]]:
    """Load a model written by `save_model` (or `convert_checkpoint`).

    Args:
      model_dir: the directory holding architecture.json and model/.

    Returns:
      (net, variables), variables as float32 jnp arrays with the tree of `net.init`.

    Raises:
      CheckpointError: a missing or corrupt directory, or variables that do not fit the
        architecture; the message names the path or key.
    """
    model_dir = Path(model_dir).absolute()
    arch_path = model_dir / ARCHITECTURE_FILE
    if not arch_path.is_file():
        raise CheckpointError(f"{arch_path}: not found (is {model_dir} a codeps_jax model "
                              "directory?)")
    try:
        architecture = json.loads(arch_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{arch_path}: cannot be read as JSON ({err})") from None
    net = net_from_architecture(architecture, where=str(arch_path))
    weights_path = model_dir / MODEL_DIR
    if not weights_path.is_dir():
        raise CheckpointError(f"{weights_path}: not found")
    try:
        with ocp.StandardCheckpointer() as checkpointer:
            restored = checkpointer.restore(weights_path)
    except Exception as err:  # orbax raises a variety of types for damaged checkpoints
        raise CheckpointError(f"{weights_path}: cannot be restored "
                              f"({type(err).__name__}: {err})") from None
    # Orbax does not keep empty subtrees (the batch_stats of heads without BN): rebuild the tree
    # from the architecture and fill it leaf by leaf.
    flat = flax.traverse_util.flatten_dict(restored) if isinstance(restored, Mapping) else {}
    if not isinstance(restored, Mapping):
        raise CheckpointError(f"{weights_path}: expected a dict of variables")
    expected = net.abstract_variables()
    expected_flat = flax.traverse_util.flatten_dict(expected)
    missing = sorted(_path_str(p) for p in set(expected_flat) - set(flat))
    unknown = sorted(_path_str(p) for p in set(flat) - set(expected_flat))
    if missing or unknown:
        raise CheckpointError(f"{weights_path} does not fit {arch_path}: missing {missing[:10]}, "
                              f"unexpected {unknown[:10]}")

    def leaf(path, spec):
        key = tuple(k.key for k in path)
        value = jnp.asarray(flat[key], jnp.float32)
        if value.shape != spec.shape:
            raise CheckpointError(f"{weights_path}: {_path_str(key)} has shape {value.shape}, "
                                  f"the architecture needs {spec.shape}")
        return value

    return net, jax.tree_util.tree_map_with_path(leaf, expected)
