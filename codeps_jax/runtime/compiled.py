"""The compiled steps the jobs call: how a pure step function becomes a program on this machine.

`Step` is one jitted `(state, batch) -> (state, outputs)`. `compile_ahead(state, batch)` compiles
it from the arguments' shapes (`jax.ShapeDtypeStruct` trees) before they exist, so that the
compiler's working set is not on top of them, and then hands the memory the compiler freed back
to the system (`host_memory.trim`); a first call that finds it not compiled does the same. With a
`program` (a description of the step's static arguments and a folder) the lowered program is kept
on disk (`program_cache.CachedStep`) and a warm start neither traces nor lowers it;
`with_stored_program` does the same for a function that returns no state (the online prediction).

`DataParallelStep` is a step jitted over a 1-D device mesh ("data"): the batch sharded along its
first axis, the state replicated, with the two placements its caller needs.

Neither changes what the step computes: the method's code is the same on every backend.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from codeps_jax.runtime import host_memory, program_cache


class Step:
    """A jitted step `fn(state, batch) -> (new state, outputs)`, compiled once, before its first
    call or ahead of it.

    Args:
      fn: the step with its static arguments bound (e.g. a `functools.partial`).
      donate: the state's buffers are donated to the new state (False where another thread may
        still read the state a call replaces).
      program: (description, folder): keep the lowered program in `folder` under a key that
        `description` (the static arguments, as text) is part of; single-process runs only.

    Attributes:
      compiled: whether `compile_ahead` (or the first call) has compiled it.
    """

    def __init__(self, fn: Callable, *, donate: bool, program: tuple[str, Path] | None = None):
        jitted = jax.jit(fn, donate_argnums=(0,) if donate else ())
        if program is not None and jax.process_count() == 1:
            jitted = program_cache.CachedStep(jitted, program[0], program[1], donate=donate)
        self._jitted = jitted
        self.compiled = False

    @property
    def loaded(self) -> bool | None:
        """Whether the lowered program came from the folder (False: traced and stored now; None:
        no folder, not yet known, or the step cannot be stored)."""
        return getattr(self._jitted, "loaded", None)

    def lower(self, state: Any, batch: Any):
        return self._jitted.lower(state, batch)

    def compile_ahead(self, state: Any, batch: Any) -> None:
        """Compiles for these arguments (arrays or shapes), then trims the heap; the calls after it
        neither trace nor compile again (`lower().compile()` fills jax's caches)."""
        self.lower(state, batch).compile()
        host_memory.trim()
        self.compiled = True

    def __call__(self, state: Any, batch: Any):
        if not self.compiled:
            self.compile_ahead(state, batch)
        return self._jitted(state, batch)


def with_stored_program(fn: Callable, description: str, folder: Path | None, *,
                        name: str) -> Callable:
    """A jitted `fn(*args) -> outputs` (plain containers) that keeps its lowered program in
    `folder` under a key that `description` (its static arguments, as text) is part of, so that a
    warm start neither traces nor lowers it (`program_cache.CachedStep`); `name` is the log's.
    `fn` itself where there is no folder, in a multi-process run, or where `fn` cannot be lowered
    (no `lower`: a test's stand-in)."""
    if folder is None or jax.process_count() > 1 or not hasattr(fn, "lower"):
        return fn
    return program_cache.CachedStep(fn, description, folder, donate=False, returns_state=False,
                                    name=name)


@dataclasses.dataclass(frozen=True)
class DataParallelStep:
    """A step jitted over a device mesh: call it with a state from `place_state` and a batch from
    `shard_batch`.

    Attributes:
      jitted: the jitted `(state, batch) -> (state, outputs)`.
      shard_batch: a host batch -> the mesh; in a multi-process run each process passes its own
        rows (process 0's first) and gets the global batch.
      place_state: a state -> replicated on the mesh (every process passes the same).
    """

    jitted: Callable
    shard_batch: Callable[[Mapping[str, Any]], dict]
    place_state: Callable[[Any], Any]

    def __call__(self, state: Any, batch: Any):
        return self.jitted(state, batch)


def data_parallel(fn: Callable, devices: list | None = None) -> DataParallelStep:
    """`fn(state, batch) -> (state, outputs)` jitted over a 1-D mesh of `devices` (default: all,
    every process's in a multi-process run), the state donated.

    The batch is sharded along its first axis, the state and the outputs replicated; XLA's SPMD
    partitioner inserts the gradient all-reduce (and synchronises BatchNorm statistics, which are
    computed over the global batch), so the result equals the single-device step.
    """
    devices = list(devices or jax.devices())
    mesh = Mesh(np.array(devices), ("data",))
    replicated = NamedSharding(mesh, PartitionSpec())
    data = NamedSharding(mesh, PartitionSpec("data"))
    jitted = jax.jit(fn, in_shardings=(replicated, data), out_shardings=(replicated, replicated),
                     donate_argnums=(0,))
    processes = jax.process_count()

    def shard_batch(batch: Mapping[str, Any]) -> dict:
        b = next(iter(batch.values())).shape[0] * processes
        if b % len(devices):
            raise ValueError(f"batch size {b} is not divisible by the {len(devices)} devices")
        if processes == 1:
            return jax.device_put(dict(batch), data)
        return {k: jax.make_array_from_process_local_data(data, np.asarray(v), (b,) + v.shape[1:])
                for k, v in batch.items()}

    def place_state(state: Any) -> Any:
        if processes == 1:
            return jax.device_put(state, replicated)

        def put(x):
            x = np.asarray(jax.device_get(x))
            return jax.make_array_from_callback(x.shape, replicated, lambda index: x[index])
        return jax.tree.map(put, state)

    return DataParallelStep(jitted, shard_batch, place_state)
