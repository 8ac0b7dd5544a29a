"""Lowered programs kept on disk (the update step's, the online prediction's): a warm start
neither traces nor lowers them.

XLA's persistent compilation cache keeps the compiled executable, keyed by the lowered program;
to look it up jax must first trace and lower the function, seconds of Python at ResNet-101 (the
update step's; the prediction's 3.6-4.9 s, benchmarks/first_prediction_parts.py). This
module keeps the lowered program itself (`jax.export`'s serialized StableHLO) beside
that cache, keyed by everything the trace reads: the package's source code, jax's and jaxlib's
versions, the backend and the jax settings that change a trace, the convolution lowering in use,
the caller's description of the step's static arguments (the configuration), and the arguments'
tree, shapes and dtypes. A hit deserializes and lowers the stored program (far cheaper than
tracing it) and compiles it, which the compilation cache then answers. Measured by
benchmarks/adapt_step.py --program-cache (`compile_s`); current numbers in benchmarks/README.md.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import logging
import os
from collections.abc import Callable
from pathlib import Path

import jax

from codeps_jax.runtime import conv

log = logging.getLogger("codeps_jax")

FOLDER = "codeps_jax_programs"  # inside the persistent compilation cache's folder
_PACKAGE = Path(__file__).resolve().parent
# jax settings a trace reads (dtypes, precision, random numbers)
_JAX_SETTINGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_default_prng_impl",
                 "jax_numpy_dtype_promotion", "jax_numpy_rank_promotion",
                 "jax_threefry_partitionable")


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 of the package's Python sources (path and bytes, sorted by path) and of jax's and
    jaxlib's versions."""
    h = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        h.update(str(path.relative_to(_PACKAGE)).encode() + b"\0" + path.read_bytes() + b"\0")
    h.update(f"jax {jax.__version__} jaxlib {importlib.metadata.version('jaxlib')}".encode())
    return h.hexdigest()


def program_key(description: str, args: tuple) -> str:
    """The file name (hex sha256) of the program traced from `args` (arrays or
    `jax.ShapeDtypeStruct`s) by a function that `description` names with its static arguments."""
    leaves, treedef = jax.tree.flatten(args)
    settings = {name: str(getattr(jax.config, name, None)) for name in _JAX_SETTINGS}
    parts = [code_fingerprint(), jax.default_backend(), repr(sorted(settings.items())),
             conv.current_implementation(), description, str(treedef),
             repr([(tuple(x.shape), str(x.dtype)) for x in leaves])]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


def default_folder() -> Path | None:
    """`FOLDER` inside jax's persistent compilation cache, or None where that cache is off."""
    cache = jax.config.jax_compilation_cache_dir
    if not cache or not jax.config.jax_enable_compilation_cache:
        return None
    return Path(cache) / FOLDER


def _committed(x) -> bool:
    """An array committed to its device(s), or a shape with a placement."""
    if isinstance(x, jax.Array):
        return x.committed
    return isinstance(x, jax.ShapeDtypeStruct) and x.sharding is not None


def _placed(leaves: list) -> list:
    """`leaves` with those not committed to a device committed to the default one, in one
    batched transfer (a `device_put` per leaf cost +30 ms per call of the prediction at
    ResNet-18, whose weights are 328 leaves: 71.6 against 41.9 ms)."""
    loose = [i for i, x in enumerate(leaves) if not _committed(x)]
    if not loose:
        return leaves
    placed = list(leaves)
    for i, x in zip(loose, jax.device_put([leaves[i] for i in loose], _default_device())):
        placed[i] = x
    return placed


def _default_device() -> jax.sharding.SingleDeviceSharding:
    return jax.sharding.SingleDeviceSharding(jax.devices()[0])


class CachedStep:
    """A jitted `fn(state, *rest) -> (new_state, outputs)` that runs the program stored under
    `folder` for its arguments' shapes, exporting (tracing, lowering, serializing) it there first
    where none is stored.

    Like a `jax.jit` function it has `.lower(*args)` and is called with the arguments; the new
    state has the input state's tree (the step's contract), the outputs are plain containers.
    `donate`: the state's buffers are donated, as `fn`'s are. With `returns_state=False` `fn` is
    any `fn(*args) -> outputs` (plain containers; nothing donated), e.g. a prediction. `name`
    says in the log which program was loaded.

    Attributes:
      loaded: whether the program came from the folder (False: exported now; None: not yet, or
        `fn` cannot be exported and runs itself).
    """

    def __init__(self, fn: Callable, description: str, folder: Path | str, *, donate: bool,
                 returns_state: bool = True, name: str = "update step"):
        if donate and not returns_state:
            raise ValueError("only a step that returns its state can donate it")
        self.fn, self.description, self.folder, self.donate = fn, description, Path(folder), donate
        self.returns_state, self.name = returns_state, name
        self.loaded: bool | None = None
        self._runs: dict[tuple, Callable] = {}

    def _run_for(self, args: tuple, leaves: list, treedef) -> Callable | None:
        """The jitted flat call of the stored program for `args` (flattened: `leaves`,
        `treedef`); None where the step cannot be exported (then `fn` itself runs)."""
        signature = (treedef, tuple((tuple(x.shape), x.dtype) for x in leaves))
        if signature not in self._runs:
            state_def = jax.tree.structure(args[0])
            key = program_key(self.description, args)
            exported = self._load(key) or self._export(key, treedef, state_def, leaves)
            donated = tuple(range(state_def.num_leaves)) if self.donate else ()
            self._runs[signature] = None if exported is None else jax.jit(
                exported.call, donate_argnums=donated)
        return self._runs[signature]

    def _load(self, key: str):
        path = self.folder / f"{key}.jaxexport"
        if not path.exists():
            return None
        try:
            data = path.read_bytes()
            digest, blob = data[:32], data[32:]
            if hashlib.sha256(blob).digest() != digest:
                raise ValueError("its checksum does not match its contents")
            exported = jax.export.deserialize(bytearray(blob))
        except (ValueError, TypeError, RuntimeError, OSError) as e:
            log.warning("stored program %s is unreadable (%s: %s): tracing the step again",
                        path, type(e).__name__, e)
            return None
        self.loaded = True
        log.info("%s loaded from %s (not traced)", self.name, path)
        return exported

    def _export(self, key: str, treedef, state_def, leaves):
        def flat(*xs):
            if not self.returns_state:
                return self.fn(*jax.tree.unflatten(treedef, xs))
            new_state, outputs = self.fn(*jax.tree.unflatten(treedef, xs))
            if jax.tree.structure(new_state) != state_def:
                raise ValueError(f"{self.description}: the new state's tree differs from the "
                                 "input state's")
            return jax.tree.leaves(new_state), outputs

        shapes = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
        try:
            exported = jax.export.export(jax.jit(flat))(*shapes)
        except (ValueError, NotImplementedError) as e:  # e.g. a custom call jax cannot serialize
            log.warning("%s cannot be exported (%s): it is traced on every start", self.description,
                        e)
            return None
        self.loaded = False
        path = self.folder / f"{key}.jaxexport"
        try:
            blob = exported.serialize()
            self.folder.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            tmp.write_bytes(hashlib.sha256(blob).digest() + blob)  # checked on loading
            tmp.replace(path)  # whole or absent, for a process reading it meanwhile
        except (OSError, ValueError) as e:
            log.warning("could not store the %s's program in %s (%s): the next start traces it "
                        "again", self.name, path, e)
        return exported

    def lower(self, *args):
        leaves, treedef = jax.tree.flatten(args)
        run = self._run_for(args, leaves, treedef)
        if run is None:
            return self.fn.lower(*args)
        # placed as `__call__` places them (committed to the default device), so that the call
        # after `lower(...).compile()` runs that program instead of compiling another
        device = _default_device()
        return run.lower(*[x if _committed(x) else jax.ShapeDtypeStruct(x.shape, x.dtype,
                                                                         sharding=device)
                           for x in leaves])

    def __call__(self, *args):
        leaves, treedef = jax.tree.flatten(args)
        run = self._run_for(args, leaves, treedef)
        if run is None:
            return self.fn(*args)
        # every argument committed to the default device, as `lower` places them: the exported
        # program's call compiles once per placement (uncommitted, committed), where a jitted
        # function compiles once
        result = run(*_placed(leaves))
        if not self.returns_state:
            return result
        state_leaves, outputs = result
        return jax.tree.unflatten(jax.tree.structure(args[0]), state_leaves), outputs
