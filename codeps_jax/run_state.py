"""Checkpoints of a whole online run: train state (orbax) plus host state (buffers, RNGs, metrics).

Layout under `<out>/checkpoints/`:
  frame_000050/            one complete checkpoint (the frame count in its name)
    state/                 the TrainState, written by orbax
    host.npz               numpy arrays of the host state (buffer frames, similarity matrix, ...)
    host.json              the rest of the host state (positions, RNG states, accumulators, curve)
    COMPLETE               written last: a directory without it is an interrupted save
A save goes to a temporary sibling directory first and is renamed into place, so a kill or a full
disk during a save leaves the previous checkpoint untouched. The newest `keep` complete
checkpoints are kept.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from codeps_jax.errors import CheckpointError

log = logging.getLogger(__name__)
_PREFIX = "frame_"


def _split_arrays(tree: Any, arrays: dict, path: str = "") -> Any:
    """Moves numpy arrays out of a nested dict/list into `arrays`, leaving references."""
    if isinstance(tree, dict):
        return {k: _split_arrays(v, arrays, f"{path}/{k}") for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_split_arrays(v, arrays, f"{path}/{i}") for i, v in enumerate(tree)]
    if isinstance(tree, np.ndarray):
        arrays[path] = tree
        return {"__array__": path}
    if isinstance(tree, np.generic):
        return tree.item()
    return tree


def _join_arrays(tree: Any, arrays: Any) -> Any:
    if isinstance(tree, dict):
        if set(tree) == {"__array__"}:
            return np.asarray(arrays[tree["__array__"]])
        return {k: _join_arrays(v, arrays) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_join_arrays(v, arrays) for v in tree]
    return tree


def list_checkpoints(root: Path) -> list[tuple[int, Path]]:
    """Complete checkpoints under `root`, oldest first, as (frame, path)."""
    if not root.is_dir():
        return []
    found = []
    for p in root.iterdir():
        if p.name.startswith(_PREFIX) and (p / "COMPLETE").is_file():
            try:
                found.append((int(p.name[len(_PREFIX):]), p))
            except ValueError:
                continue
    return sorted(found)


def save_run(root: Path, frame: int, train_state: Any, host_state: dict, *, keep: int = 2) -> Path:
    """Writes one complete checkpoint atomically and prunes old ones; returns its path.

    If the save fails (disk full, ...) the partial directory is removed, the previous checkpoints
    stay intact, and the error is re-raised as CheckpointError.
    """
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"{_PREFIX}{frame:06d}"
    tmp = root / f".tmp_{_PREFIX}{frame:06d}_{os.getpid()}"
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        ckptr = ocp.StandardCheckpointer()
        ckptr.save((tmp / "state").absolute(), jax.device_get(train_state))
        ckptr.wait_until_finished()
        arrays: dict[str, np.ndarray] = {}
        meta = _split_arrays(host_state, arrays)
        with open(tmp / "host.npz", "wb") as f:
            np.savez(f, **{k.replace("/", "|"): v for k, v in arrays.items()})
        (tmp / "host.json").write_text(json.dumps(meta))
        (tmp / "COMPLETE").write_text(str(frame))
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise CheckpointError(
            f"could not save the checkpoint {final} ({e}); the previous checkpoint is kept") from e
    for _, old in list_checkpoints(root)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def load_run(path: Path, abstract_train_state: Any) -> tuple[Any, dict]:
    """Restores (train state, host state) from one checkpoint directory."""
    if not (path / "COMPLETE").is_file():
        raise CheckpointError(f"checkpoint {path} is incomplete (no COMPLETE marker)")
    try:
        target = jax.tree.map(
            lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), abstract_train_state)
        state = ocp.StandardCheckpointer().restore((path / "state").absolute(), target)
        with np.load(path / "host.npz") as z:
            arrays = {k.replace("|", "/"): z[k] for k in z.files}
        meta = json.loads((path / "host.json").read_text())
    except (OSError, ValueError, KeyError) as e:
        raise CheckpointError(f"checkpoint {path} cannot be read: {e}") from e
    return state, _join_arrays(meta, arrays)


def latest_run(root: Path) -> Path | None:
    found = list_checkpoints(root)
    return found[-1][1] if found else None
