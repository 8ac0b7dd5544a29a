"""Checkpoints of a whole online run: train state plus host state (buffers, RNGs, metrics), kept by
`orbax.checkpoint.CheckpointManager`.

Layout under `<out>/checkpoints/` (one orbax step per checkpoint, the step is the frame count):
  frame_000050/            one complete checkpoint
    state/                 the TrainState (orbax StandardSave)
    host/metadata          the host state as JSON, numpy arrays replaced by references (JsonSave)
    arrays/host.npz        those numpy arrays (buffer frames, similarity matrix, ...), exact dtypes
    _CHECKPOINT_METADATA   orbax's bookkeeping
Orbax writes a save to `frame_000050.orbax-checkpoint-tmp*` and renames it into place once every
item is written, so a kill or a full disk during a save leaves the previous checkpoints untouched;
such leftovers are ignored and removed by the next save. Orbax prunes old checkpoints by deleting
them in place, so a kill (or a reader looking) during a pruning can meet a step directory without
its `_CHECKPOINT_METADATA`: readers skip such a directory and the next save removes it. Saves are
synchronous: when `save_run` returns, the checkpoint is complete on disk. The newest `keep`
checkpoints are kept.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from codeps_jax.errors import CheckpointError
from codeps_jax.runtime import host_memory

log = logging.getLogger(__name__)
_NAMES = ocp.step.standard_name_format(step_prefix="frame", step_format_fixed_length=6)
_ITEMS = ("state", "host", "arrays")
_MARKER = "_CHECKPOINT_METADATA"  # orbax writes it before the rename into place


class _NpzHandler(ocp.CheckpointHandler):
    """Stores a flat dict of numpy arrays as one .npz (orbax's array handlers reject empty arrays)."""

    def save(self, directory, args: _NpzSave):
        with open(Path(directory) / "host.npz", "wb") as f:
            np.savez(f, **args.arrays)

    def restore(self, directory, args: _NpzRestore | None = None) -> dict[str, np.ndarray]:
        with np.load(Path(directory) / "host.npz") as z:
            return {k: z[k] for k in z.files}


@ocp.args.register_with_handler(_NpzHandler, for_save=True)
@dataclasses.dataclass
class _NpzSave(ocp.args.CheckpointArgs):
    arrays: dict[str, np.ndarray]


@ocp.args.register_with_handler(_NpzHandler, for_restore=True)
@dataclasses.dataclass
class _NpzRestore(ocp.args.CheckpointArgs):
    pass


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


def _manager(root: Path, keep: int | None = None, *, write: bool = False) -> ocp.CheckpointManager:
    """Synchronous saves (complete on return); a writer first removes leftover temporary dirs."""
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, step_name_format=_NAMES, enable_async_checkpointing=False,
        create=write, cleanup_tmp_directories=write)
    return ocp.CheckpointManager(root.absolute(), options=options, item_names=_ITEMS)


def _step_path(root: Path, step: int) -> Path:
    return root / _NAMES.build_name(step)


def _step_dirs(root: Path) -> list[tuple[int, Path]]:
    """Every directory under `root` named as a checkpoint step (complete or not), by step."""
    found = []
    for path in root.iterdir() if root.is_dir() else ():
        try:
            step = ocp.step.step_from_checkpoint_name(path.name)
        except ValueError:
            continue
        if path.name == _NAMES.build_name(step):  # not orbax's temporary directories
            found.append((step, path))
    return sorted(found)


def list_checkpoints(root: Path) -> list[tuple[int, Path]]:
    """Complete checkpoints under `root`, oldest first, as (frame, path).

    Read from the directory names and orbax's metadata marker rather than by a CheckpointManager,
    whose constructor fails on a step directory that a pruning (of a running writer, or one
    killed midway) is deleting."""
    return [(step, path) for step, path in _step_dirs(root) if (path / _MARKER).is_file()]


def _remove_incomplete(root: Path) -> None:
    """Removes step directories without orbax's marker: what a kill during a pruning leaves."""
    for step, path in _step_dirs(root):
        if not (path / _MARKER).is_file():
            log.warning("removing the incomplete checkpoint %s (an interrupted deletion)", path)
            shutil.rmtree(path, ignore_errors=True)


def save_run(root: Path, frame: int, train_state: Any, host_state: dict, *, keep: int = 2) -> Path:
    """Writes one complete checkpoint (step `frame`) and prunes old ones; returns its path.

    Saving a frame that already has a checkpoint replaces it (the older checkpoints stay while the
    new one is written). If the save fails (disk full, ...) orbax's temporary directory is left to
    be removed by the next save, the previous checkpoints stay intact, and the error is re-raised
    as CheckpointError.
    """
    final = _step_path(root, frame)
    arrays: dict[str, np.ndarray] = {}
    meta = _split_arrays(host_state, arrays)
    try:
        _remove_incomplete(root)
        mgr = _manager(root, keep, write=True)
    except OSError as e:
        raise CheckpointError(f"could not save the checkpoint {final} ({e}); "
                              "the previous checkpoint is kept") from e
    try:
        if frame in mgr.all_steps():
            mgr.delete(frame)
        mgr.save(frame, force=True, args=ocp.args.Composite(
            state=ocp.args.StandardSave(jax.device_get(train_state)),
            host=ocp.args.JsonSave(meta),
            arrays=_NpzSave({k.replace("/", "|"): v for k, v in arrays.items()})))
        mgr.wait_until_finished()
    except (OSError, ValueError) as e:
        raise CheckpointError(
            f"could not save the checkpoint {final} ({e}); the previous checkpoint is kept") from e
    finally:
        mgr.close()
        # the host copy of the state is freed: its pages go back to the system, where glibc
        # would keep them (a long run's resident memory grew with every save; benchmarks/soak.py)
        host_memory.trim()
    return final


def load_run(path: Path, abstract_train_state: Any) -> tuple[Any, dict]:
    """Restores (train state, host state) from one checkpoint directory (`list_checkpoints` path)."""
    root = path.parent
    try:
        step = ocp.step.step_from_checkpoint_name(path.name)
    except ValueError:
        raise CheckpointError(f"{path} is not a checkpoint directory (expected a name like "
                              f"{_NAMES.build_name(50)})") from None
    if path.name != _step_path(root, step).name or step not in dict(list_checkpoints(root)):
        raise CheckpointError(f"checkpoint {path} is incomplete (an interrupted save) or missing")
    target = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype), abstract_train_state)
    # the step directory alone, not a CheckpointManager over all of them (see list_checkpoints)
    checkpointer = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
    try:
        restored = checkpointer.restore(path.absolute(), args=ocp.args.Composite(
            state=ocp.args.StandardRestore(target), host=ocp.args.JsonRestore(),
            arrays=_NpzRestore()))
    except (OSError, ValueError, KeyError) as e:
        raise CheckpointError(f"checkpoint {path} cannot be read: {e}") from e
    finally:
        checkpointer.close()
    arrays = {k.replace("|", "/"): v for k, v in restored["arrays"].items()}
    return restored["state"], _join_arrays(restored["host"], arrays)


def latest_run(root: Path) -> Path | None:
    found = list_checkpoints(root)
    return found[-1][1] if found else None
