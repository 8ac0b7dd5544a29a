"""Multi-process data parallelism for the pretraining: `jax.distributed` set-up and the share of
the source set each process loads.

Every process runs the same program on one global mesh over all processes' devices. Each draws
the same permutations of the source set from the seed and loads only the frames at its own
positions of that stream: the global batch is the one a single process would load, every image
is loaded once per epoch by one process. Process 0 alone writes logs, progress and files.
"""

from __future__ import annotations

import logging
from typing import Any, Iterator

import jax
import numpy as np
import orbax.checkpoint as ocp

from codeps_jax.config import DistributedConfig
from codeps_jax.errors import UserError

log = logging.getLogger("codeps_jax")


def initialize(d: DistributedConfig) -> None:
    """Joins the distributed run: `jax.distributed.initialize` with the explicit coordinator,
    process count and id, or (all three null) the cluster's auto-detection (SLURM, Open MPI, TPU).

    Must run before anything touches a JAX device. Raises UserError when only some of the three
    are given or jax cannot start (no cluster detected, a backend already up). A process that
    does not join within `initialization_timeout_s`, or that dies later, makes jax terminate the
    others (exit by SIGABRT, "the JAX distributed service detected fatal errors") after that
    timeout or `heartbeat_timeout_s`.
    """
    explicit = (d.coordinator, d.num_processes, d.process_id)
    if any(v is not None for v in explicit) and not all(v is not None for v in explicit):
        raise UserError("distributed: give all of coordinator, num_processes and process_id "
                        "(--coordinator, --num-processes, --process-id), or none of them for "
                        f"the cluster's auto-detection; got {explicit}")
    # jax aborts the process (with its own message) when another process does not join in time
    # or stops sending heartbeats later; this line says what it was waiting for
    log.info("joining the distributed run at %s as process %s of %s (timeouts: %d s to join, "
             "%d s without heartbeat)", d.coordinator or "the auto-detected coordinator",
             d.process_id, d.num_processes, d.initialization_timeout_s, d.heartbeat_timeout_s)
    try:
        jax.distributed.initialize(coordinator_address=d.coordinator,
                                   num_processes=d.num_processes, process_id=d.process_id,
                                   initialization_timeout=d.initialization_timeout_s,
                                   heartbeat_timeout_seconds=d.heartbeat_timeout_s)
    except (RuntimeError, ValueError) as e:  # jax: no cluster detected, backend already up
        where = d.coordinator or "the auto-detected coordinator"
        raise UserError(f"distributed: could not join the run at {where} as process "
                        f"{d.process_id} of {d.num_processes}: {str(e).splitlines()[0]}") from None


def compiled_together(fn: Any, *args: Any, name: str, timeout_s: int) -> Any:
    """`fn` (a `jax.jit` function) compiled for `args`, the executable to call with them; in a
    multi-process run every process then waits at a barrier of jax's coordination service
    (`name`: the same on every process, once per run) until all have compiled.

    Each process compiles on its own and as fast as its host allows (a cold compile at full size
    can take far longer than a warm cache's load), while XLA:CPU's collectives (gloo) give a peer
    30 s at the first all-reduce; without the barrier a process more than 30 s behind fails the
    others.
    Raises UserError when not every process arrives within `timeout_s`.
    """
    compiled = fn.lower(*args).compile()
    if jax.process_count() > 1:
        try:
            ocp.multihost.get_barrier_sync_fn()(key=name, timeout_ms=timeout_s * 1000)
        except jax.errors.JaxRuntimeError as e:
            if "DEADLINE_EXCEEDED" not in str(e):
                raise
            raise UserError(f"distributed: not every process had compiled the {name} within "
                            f"{timeout_s} s (config key 'distributed.initialization_timeout_s'); "
                            f"process {jax.process_index()} waited for the others") from None
    return compiled


def is_main_process() -> bool:
    """Process 0: the one that logs, shows progress and writes files."""
    return jax.process_index() == 0


def local_batch_size(batch_size: int, process_count: int | None = None) -> int:
    """The rows of the global batch each process loads; raises UserError unless it divides."""
    n = jax.process_count() if process_count is None else process_count
    if batch_size % n:
        raise UserError(f"config key 'pretrain.batch_size' = {batch_size} must be divisible by "
                        f"the {n} processes")
    return batch_size // n


def source_positions(rng: np.random.Generator, size: int, local_batch: int,
                     process_index: int = 0, process_count: int = 1,
                     start: int = 0) -> Iterator[int]:
    """The dataset indices this process loads, in order, forever.

    The stream is a fresh `rng.permutation(size)` per epoch (every process draws the same ones);
    its positions go to the processes in runs of `local_batch`, round robin, so that without
    skipped frames the global batch t is positions [t * B, (t + 1) * B) of the stream in process
    order, the batch one process alone loads (B = local_batch * process_count). With one process
    this is the stream itself. `start` global positions are passed over first (a resumed run:
    the same permutations are drawn, so the stream continues where it stopped).
    """
    position = 0
    while True:
        for i in rng.permutation(size):
            if (position >= start
                    and (position - start) // local_batch % process_count == process_index):
                yield int(i)
            position += 1
