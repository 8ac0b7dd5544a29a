"""The immutable train state, the trainable/frozen optimizer partition and the EMA update."""

from __future__ import annotations

from typing import Mapping, Sequence

import flax
import jax
import jax.numpy as jnp
import optax

Params = dict


@flax.struct.dataclass
class TrainState:
    """Everything the jitted steps read and write.

    Attributes:
      step: int32 [] number of steps taken (accepted or rejected).
      params: {module: params subtree} of the student.
      ema_params: {module: params subtree}; modules under EMA average the student, other trained
        modules copy it, frozen ones are (bit for bit) the student's, made once by
        `create_train_state`. The EMA model predicts the pseudo-labels and is the model that is
        evaluated.
      batch_stats: {module: BatchNorm statistics subtree} (shared by student and EMA model).
      opt_state: Adam state over the *trainable* modules only (frozen modules have no moments).
      key: PRNG key; each step uses `fold_in(key, step)`.
      motion_window: float32 [W] rolling window of online translation magnitudes.
      motion_count: int32 [] how many magnitudes were ever added to the window.
      rejected: int32 [] how many updates were rejected for a non-finite loss or gradient.
    """

    step: jax.Array
    params: Params
    ema_params: Params
    batch_stats: Params
    opt_state: optax.OptState
    key: jax.Array
    motion_window: jax.Array
    motion_count: jax.Array
    rejected: jax.Array


def trainable_subtree(params: Mapping[str, Params], trainable: Sequence[str]) -> dict:
    """The {module: subtree} dict restricted to the trainable modules (in MODULES order)."""
    return {m: params[m] for m in params if m in trainable}


def make_optimizer(lr: float) -> optax.GradientTransformation:
    """Adam over the trainable subtree.

    Frozen modules are simply not part of the tree the optimizer sees: they get no gradient (the
    loss is differentiated with respect to the trainable subtree only) and keep no moments. This
    is what `optax.multi_transform(..., set_to_zero)` would give, without materialising zero
    gradients for a frozen ResNet-101 on every step.
    """
    return optax.adam(lr)


def create_train_state(variables: Mapping[str, Params], *, tx: optax.GradientTransformation,
                       trainable: Sequence[str], key: jax.Array,
                       motion_window: int = 300) -> TrainState:
    """A fresh train state from network variables {"params": ..., "batch_stats": ...}."""
    params = dict(variables["params"])
    copy = lambda tree: jax.tree.map(jnp.copy, tree)  # a copy, so that donation works
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        ema_params=copy(params),
        batch_stats=dict(variables.get("batch_stats", {})),
        opt_state=tx.init(trainable_subtree(params, trainable)),
        key=key,
        motion_window=jnp.zeros((motion_window,), jnp.float32),
        motion_count=jnp.zeros((), jnp.int32),
        rejected=jnp.zeros((), jnp.int32),
    )


def ema_update(ema_params: Mapping[str, Params], params: Mapping[str, Params], *,
               alpha: float | jax.Array, modules: Sequence[str]) -> dict:
    """EMA per module: ema <- alpha * ema + (1 - alpha) * params for `modules`, copy for the rest."""
    out = {}
    for m, p in params.items():
        if m in modules:
            out[m] = optax.incremental_update(p, ema_params[m], step_size=1.0 - alpha)
        else:
            out[m] = p
    return out


def all_finite(*trees) -> jax.Array:
    """bool [] True iff every leaf of every tree is finite."""
    leaves = [jnp.all(jnp.isfinite(x)) for t in trees for x in jax.tree.leaves(t)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def select_tree(pred: jax.Array, on_true, on_false):
    """Leafwise `where(pred, a, b)`: keeps static shapes where a `cond` would also do."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def update_if(accepted: jax.Array, update, kept):
    """`update()` when `accepted`, else `kept` (a tree of the same structure), as one `lax.cond`.

    The guard of a step's parameter, moment and statistics updates. Leafwise `where`s
    (`select_tree`) compute the same values, but as one more kernel per leaf after the `accepted`
    reduction over every gradient: the adaptation step's update of its trained leaves (pose
    network and heads, Adam, EMA) compiles and runs faster as one cond (measured at ResNet-101;
    current numbers in benchmarks/README.md, "XLA:CPU flags", the `state.update_if` row).

    Args:
      accepted: bool [].
      update: () -> tree, the updated values (traced only inside the accepted branch).
      kept: tree like `update()`'s, the values to keep.
    """
    return jax.lax.cond(accepted, update, lambda: kept)
