"""The pretraining steps on the labelled source: the paper's (`pretrain_step`) and the warm start
(`warm_start_step`), data-parallel over a 1-D device mesh (`make_pretrain_step`)."""

from __future__ import annotations

import functools
from typing import Mapping

import jax
import jax.numpy as jnp
import optax

from codeps_jax.method import geometry, image_ops, losses
from codeps_jax.config import (LossesConfig,
                               PhotometricConfig, PretrainConfig)
from codeps_jax.runtime import compiled
from codeps_jax.models.codeps import CoDEPSNet
from codeps_jax.method.state import (TrainState, all_finite, update_if)
from codeps_jax.method.geometry import intrinsics
from codeps_jax.method.image_ops import jitter_triplets, to_float
from codeps_jax.method.losses import photometric_and_smoothness
from codeps_jax.method.prediction import encode_frames, pair_poses


def _augment_source(k_flip: jax.Array, k_jit: jax.Array, batch: Mapping[str, jax.Array],
                    pretrain: PretrainConfig, photometric: PhotometricConfig
                    ) -> dict[str, jax.Array]:
    """Flip (per sample, probability 1/2, annotations and camera with it) + colour jitter.

    Returns the batch's arrays (frames as floats, semantic as int32; "depth" / "motion" only when
    the batch has them, mirrored with the image) plus "inputs" (the jittered triplets the networks
    see) and "loss_frames" (what the photometric loss compares: the jittered or the plain frames).
    """
    a = dict(batch, frames=to_float(batch["frames"]), semantic=batch["semantic"].astype(jnp.int32))
    b = a["frames"].shape[0]
    if pretrain.flip:
        label_keys = tuple(n for n in ("semantic", "semantic_weights", "center_weights",
                                       "offset_weights", "depth") if n in a)
        flip = jax.random.bernoulli(k_flip, 0.5, (b,))
        f = image_ops.flip_horizontal(a["frames"], maps=(a["center"],),
                                      labels=tuple(a[n] for n in label_keys),
                                      offsets=a["offset"], intrinsics=intrinsics(a["k"]))
        pick = lambda fa, x: jnp.where(flip.reshape((b,) + (1,) * (x.ndim - 1)), fa, x)
        flipped = {"frames": f.images, "center": f.maps[0], "offset": f.offsets,
                   **dict(zip(label_keys, f.labels))}
        if "motion" in a:
            flipped["motion"] = geometry.mirror_motion(a["motion"])
        a.update({n: pick(v, a[n]) for n, v in flipped.items()})
        a["k"] = a["k"].at[:, 2].set(jnp.where(flip, f.intrinsics.cx, a["k"][:, 2]))
    a["inputs"] = jitter_triplets(k_jit, a["frames"], pretrain.color_jitter)
    # the losses compare the jittered network inputs (the release) or the un-jittered frames
    a["loss_frames"] = a["inputs"] if photometric.jittered_targets else a["frames"]
    return a


def _paper_loss(net: CoDEPSNet, params, batch_stats, a: Mapping[str, jax.Array],
                k_noise: jax.Array, pretrain: PretrainConfig, loss: LossesConfig):
    """The paper's pretraining loss on an augmented batch (`_augment_source`).

    Returns (total, terms, new batch stats, depth [B, H, W, 1], poses [B, 2, 4, 4]).
    """
    lw = pretrain.loss_weights
    stats = dict(batch_stats)
    feats, stats["encoder"] = encode_frames(net, params, stats, a["inputs"][:, 1], True)
    disp, depth = net.depth(params["depth_head"], feats)
    poses, st = pair_poses(net, params, stats, a["inputs"], True)
    stats.update(st)
    pe, sm = photometric_and_smoothness(a["loss_frames"], depth, disp, a["k"], poses, k_noise,
                                        loss.photometric)
    logits = net.semantics(params["semantic_head"], feats)
    ce = losses.bootstrapped_cross_entropy(logits, a["semantic"], a["semantic_weights"],
                                           top_k_fraction=loss.semantic_loss.top_k,
                                           on_probabilities=loss.semantic_loss.on_probabilities)
    inst, stats["instance_head"] = net.instances(params["instance_head"], stats["instance_head"],
                                                 feats, train=True)
    weighted = loss.instance_loss.weighted
    lc = losses.center_loss(inst["center"], a["center"], a["center_weights"], weighted=weighted)
    lo = losses.offset_loss(inst["offset"], a["offset"], a["offset_weights"], weighted=weighted)
    pe, sm = jnp.mean(pe), jnp.mean(sm)
    total = (lw.depth_recon * pe + lw.depth_smooth * sm + lw.semantic * ce
             + lw.center * lc + lw.offset * lo)
    terms = {"loss": total, "photometric": pe, "smoothness": sm, "ce": ce, "center": lc,
             "offset": lo}
    return total, terms, stats, depth, poses


def _source_update(state: TrainState, tx: optax.GradientTransformation, loss_fn):
    """One guarded update of every module: `loss_fn(params) -> (total, (terms, batch stats))`;
    a non-finite loss or gradient leaves the state as it was (counted in `rejected`)."""
    grads, (terms, new_stats) = jax.grad(loss_fn, has_aux=True)(state.params)
    accepted = all_finite(terms["loss"], grads)

    def update():
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        new_params = optax.apply_updates(state.params, updates)
        return new_params, new_params, new_stats, opt_state

    params, ema_params, batch_stats, opt_state = update_if(
        accepted, update, (state.params, state.ema_params, state.batch_stats, state.opt_state))
    new_state = state.replace(
        step=state.step + 1,
        params=params,
        ema_params=ema_params,
        batch_stats=batch_stats,
        opt_state=opt_state,
        rejected=state.rejected + (~accepted).astype(jnp.int32),
    )
    return new_state, dict(terms, accepted=accepted)


def _step_keys(state: TrainState) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(flip, jitter, photometric noise) keys of this step, from the state's key and step."""
    return tuple(jax.random.split(jax.random.fold_in(state.key, state.step), 3))


def pretrain_step(state: TrainState, batch: Mapping[str, jax.Array], *, net: CoDEPSNet,
                  tx: optax.GradientTransformation, pretrain: PretrainConfig,
                  loss: LossesConfig):
    """One update of the paper's pretraining: supervised panoptic + self-supervised depth.

    Args:
      batch: dict with frames uint8 [B, 3, H, W, 3]; k float [B, 4]; semantic uint8 [B, H, W];
        semantic_weights, center_weights, offset_weights float [B, H, W]; center float
        [B, H, W, 1]; offset float [B, H, W, 2] (y, x).
      pretrain, loss: the pretraining and loss options.
    Returns:
      (new state, loss terms); every module is trained, BatchNorm in training mode.
    """
    k_flip, k_jit, k_noise = _step_keys(state)
    a = _augment_source(k_flip, k_jit, batch, pretrain, loss.photometric)

    def loss_fn(params):
        total, terms, stats, _, _ = _paper_loss(net, params, state.batch_stats, a, k_noise,
                                                pretrain, loss)
        return total, (terms, stats)

    return _source_update(state, tx, loss_fn)


def warm_start_step(state: TrainState, batch: Mapping[str, jax.Array], *, net: CoDEPSNet,
                    tx: optax.GradientTransformation, pretrain: PretrainConfig,
                    loss: LossesConfig):
    """One update of the warm start (not in the paper): the paper's pretraining loss plus
    `loss_weights.depth_supervised` x L1 of log depth against the true depth and
    `loss_weights.pose_supervised` x L1 of the relative poses against the true camera motion.

    Args:
      batch: `pretrain_step`'s batch, with `loss_weights.depth_supervised` > 0 also depth float
        [B, H, W] (metres, 0 where unknown), with `loss_weights.pose_supervised` > 0 motion float
        [B, 2, 4, 4] (the true transforms from camera t to t-1 and t+1).
    Returns:
      (new state, loss terms, with depth_supervised / pose_supervised).
    """
    lw = pretrain.loss_weights
    k_flip, k_jit, k_noise = _step_keys(state)
    a = _augment_source(k_flip, k_jit, batch, pretrain, loss.photometric)

    def loss_fn(params):
        total, terms, stats, depth, poses = _paper_loss(net, params, state.batch_stats, a,
                                                        k_noise, pretrain, loss)
        if lw.depth_supervised > 0:
            sd = losses.supervised_depth_loss(depth, a["depth"])
            total = total + lw.depth_supervised * sd
            terms.update(loss=total, depth_supervised=sd)
        if lw.pose_supervised > 0:
            sp = losses.supervised_pose_loss(poses, a["motion"])
            total = total + lw.pose_supervised * sp
            terms.update(loss=total, pose_supervised=sp)
        return total, (terms, stats)

    return _source_update(state, tx, loss_fn)


def make_pretrain_step(net: CoDEPSNet, tx: optax.GradientTransformation,
                       pretrain: PretrainConfig, loss: LossesConfig,
                       devices: list | None = None, *,
                       warm_start: bool = False) -> compiled.DataParallelStep:
    """The pretraining step (`warm_start`: the warm start's), data-parallel over `devices`
    (default: all, every process's in a multi-process run; `compiled.data_parallel`): the
    result equals the single-device step."""
    fn = warm_start_step if warm_start else pretrain_step
    return compiled.data_parallel(functools.partial(fn, net=net, tx=tx, pretrain=pretrain,
                                                    loss=loss), devices)
