"""One online adaptation update (`adapt_step`): the EMA model's pre-update prediction, the
photometric depth loss on the online and replayed triplets, the cross-domain mixes (histogram
matching, intrinsics warp, cut-mix with EMA pseudo-labels) and the guarded update of the
trainable modules.

The step is a module-level pure function `(state, batch) -> (state, outputs)`; its static pieces
(the network, the optimizer, the frozen sub-configs of `codeps_jax.config`) are bound with
`functools.partial` and the result is jitted once (`make_adapt_step`). Batches are dicts of
arrays; images arrive as uint8 NHWC (one host->device copy per frame) and become [0, 1] floats on
the device; intrinsics travel as float32 [..., 4] = (fx, fy, cx, cy)."""

from __future__ import annotations

import functools
from typing import Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import optax

from codeps_jax.classes import IGNORE_LABEL
from codeps_jax.method import image_ops, losses
from codeps_jax.config import (AdaptConfig, ColorJitterConfig, EvalConfig, LossesConfig,
                               MixingConfig)
from codeps_jax.models.codeps import CoDEPSNet, IMAGENET_MEAN, pooled_features
from codeps_jax.method.state import (TrainState, all_finite, ema_update, select_tree, trainable_subtree,
                              update_if)
from codeps_jax.method.geometry import intrinsics
from codeps_jax.method.image_ops import jitter_triplets, match_triplets, to_float, to_uint8
from codeps_jax.method.losses import photometric_and_smoothness
from codeps_jax.method.prediction import encode_frames, pair_poses, pose_variables, predict_panoptic


def _weighted_mean(values: jax.Array, weights: jax.Array) -> jax.Array:
    return jnp.sum(values * weights) / jnp.maximum(jnp.sum(weights), 1e-6)


def pseudo_labels(logits: jax.Array, confidence_threshold: float = 0.0) -> jax.Array:
    """Argmax labels int32 [B, H, W] of logits [B, H, W, C]; 255 where max softmax < threshold."""
    labels = jnp.argmax(logits, axis=-1).astype(jnp.int32)
    if confidence_threshold <= 0.0:
        return labels
    confident = jnp.max(jax.nn.softmax(logits, axis=-1), axis=-1) >= confidence_threshold
    return jnp.where(confident, labels, IGNORE_LABEL)


def ema_pseudo_labels(ema_logits: jax.Array, batch: Mapping[str, jax.Array],
                      mixing: MixingConfig) -> jax.Array:
    """The labels the method's mixes paste: the EMA model's pseudo-labels int32 [n, H, W] of its
    logits [n, H, W, C] of the online frame and of target-replay frame 0 (`batch` unused: a
    `MixLabels` rule may read labels the batch carries)."""
    return pseudo_labels(ema_logits, mixing.confidence_threshold)


MixLabels = Callable[[jax.Array, Mapping[str, jax.Array], MixingConfig], jax.Array]


def mixed_images(key, *, source_t, source_sem, source_k, mix_targets, mix_target_labels,
                  target_k, mixing: MixingConfig, jitter: ColorJitterConfig,
                  mix_references=None):
    """Cross-domain mixing (paper Sec. III-C): returns (images float [M, Hs, Ws, 3], labels [M, Hs, Ws]).

    Args:
      source_t: uint8 [M, Hs, Ws, 3] frame t of M distinct source-replay samples.
      source_sem: uint8 [M, Hs, Ws] their labels; source_k: float [M, 4].
      mix_targets: float [M, Ht, Wt, 3] the target image of each mix (as fed to the network).
      mix_target_labels: int [M, Ht, Wt] the EMA model's pseudo-labels of those images.
      target_k: float [M, 4].
      mix_references: uint8 [M, Hr, Wr, 3] the image each source image is histogram-matched to:
        the un-jittered target image (the release); None: the mix targets themselves.
    """
    m, hs, ws, _ = source_t.shape
    k_jit, k_mask = jax.random.split(key)
    # 1. style transfer: each source image histogram-matched to its own target image.
    if mixing.histogram_matching:
        references = to_uint8(mix_targets) if mix_references is None else mix_references
        styled = image_ops.match_histograms(source_t, references)
    else:
        styled = source_t
    styled = jitter_triplets(k_jit, to_float(styled)[:, None], jitter)[:, 0]
    # 2. the target image seen through the source camera (constant depth).
    warped, warped_labels = image_ops.warp_to_camera(
        mix_targets, mix_target_labels, intrinsics(target_k), intrinsics(source_k), (hs, ws),
        ignore_out_of_view=mixing.ignore_out_of_view,
        fill=None if mixing.ignore_out_of_view else IMAGENET_MEAN)
    # 3. paste: grid cells of the warped target (cut-mix) or source classes (DACS class-mix).
    keys = jax.random.split(k_mask, m)
    source_sem = source_sem.astype(jnp.int32)
    if mixing.mode == "classmix":
        # DACS: pixels of half of the source classes go onto the (warped) target image.
        masks = jax.vmap(image_ops.classmix_mask)(keys, source_sem)
        images = jnp.where(masks[..., None], styled, warped)
        labels = jnp.where(masks, source_sem, warped_labels)
    else:
        masks = jax.vmap(lambda k: image_ops.cutmix_mask(
            k, (hs, ws), rows=mixing.rows, cols=mixing.cols,
            num_cells=mixing.num_cells, exact_cells=mixing.exact_cells))(keys)
        images = jnp.where(masks[..., None], warped, styled)
        labels = jnp.where(masks, warped_labels, source_sem)
    return images, labels


class _AdaptInputs(NamedTuple):
    """What one adaptation step feeds its networks and losses (built by `_adapt_inputs`).

    group_t float [1 + Nt, 3, Ht, Wt, 3] (online, then target replay: the network inputs),
    group_s float [Ns, 3, Hs, Ws, 3] (source replay), frames_t / frames_s: what the photometric
    losses compare (the same, or un-jittered), k_t float [1 + Nt, 4], target_valid float [Nt];
    nt, ns: the replay counts (static).
    """
    group_t: jax.Array
    group_s: jax.Array
    frames_t: jax.Array
    frames_s: jax.Array
    k_t: jax.Array
    target_valid: jax.Array
    nt: int
    ns: int


def _adapt_inputs(batch: Mapping[str, jax.Array], k_jit_t: jax.Array, k_jit_s: jax.Array,
                  adapt: AdaptConfig, loss: LossesConfig) -> _AdaptInputs:
    """The batch's uint8 triplets -> the networks' float inputs: the source replay
    histogram-matched to the online frame t, the replay colour-jittered (one draw per triplet),
    the online triplet as is."""
    online = to_float(batch["online"])[None]                   # [1, 3, Ht, Wt, 3]
    target = to_float(batch["target"])                          # [Nt, 3, Ht, Wt, 3]
    nt = target.shape[0]
    ns = batch["source"].shape[0]
    target_valid = batch["target_valid"].astype(jnp.float32)
    if ns and adapt.histogram_matching:  # styled like the (un-jittered) online frame t
        source_hm = match_triplets(batch["source"], jnp.broadcast_to(
            batch["online"][1], (ns,) + batch["online"].shape[1:]), adapt.match_triplets_jointly)
        keep = adapt.unmatched_source_replay  # the last `keep` samples rehearse in own colours
        if keep:
            source_hm = jnp.concatenate([source_hm[:ns - keep], batch["source"][ns - keep:]], axis=0)
        source = to_float(source_hm)
    elif ns:
        source = to_float(batch["source"])
    else:  # "online image only" / "target replay" baselines: no source replay at all
        source = jnp.zeros((0,) + batch["source"].shape[1:], jnp.float32)

    # Network inputs: online as is, replay colour-jittered (one draw per triplet).
    group_t = jnp.concatenate([online, jitter_triplets(k_jit_t, target, adapt.color_jitter)], axis=0)
    group_s = jitter_triplets(k_jit_s, source, adapt.color_jitter) if ns else source
    # What the photometric and smoothness losses compare: the network inputs (the release) or
    # the un-jittered frames.
    if loss.photometric.jittered_targets:
        frames_t, frames_s = group_t, group_s
    else:
        frames_t, frames_s = jnp.concatenate([online, target], axis=0), source
    k_t = jnp.concatenate([batch["online_k"][None], batch["target_k"]], axis=0)
    return _AdaptInputs(group_t, group_s, frames_t, frames_s, k_t, target_valid, nt, ns)


def _mixes(k_mix: jax.Array, batch: Mapping[str, jax.Array], x: _AdaptInputs, pseudo: jax.Array,
           adapt: AdaptConfig) -> tuple[jax.Array, jax.Array | None, int]:
    """The semantic head's source-camera inputs: (source frames t then the m mixed images
    [Ns + m, Hs, Ws, 3], the mixes' labels [m, Hs, Ws] or None, m).

    Mix 0 targets the online frame, mix 1 a target-replay frame (the online frame while the target
    buffer is still empty); `pseudo` [min(2, 1 + Nt), Ht, Wt] labels them.
    """
    nt, ns = x.nt, x.ns
    m = min(adapt.batch.mixed, ns) if adapt.mixing.mode != "none" else 0
    if not m:
        return x.group_s[:, 1], None, 0
    idx = jnp.array([0] + [1] * (m - 1)) if min(2, 1 + nt) > 1 else jnp.zeros((m,), jnp.int32)
    use_replay = (idx == 1) & (x.target_valid[0] > 0 if nt else False)
    idx = jnp.where(use_replay, idx, 0)
    mix_targets = x.group_t[idx, 1]
    # the source image is styled like the un-jittered target image (the release)
    plain_t = jnp.concatenate([batch["online"][None, 1], batch["target"][:, 1]], axis=0)
    mix_labels = pseudo[idx]
    mixed, mixed_labels = mixed_images(
        k_mix, source_t=batch["source"][:m, 1], source_sem=batch["source_semantic"][:m],
        source_k=batch["source_k"][:m], mix_targets=mix_targets,
        mix_target_labels=mix_labels, target_k=x.k_t[idx], mixing=adapt.mixing,
        jitter=adapt.color_jitter, mix_references=plain_t[idx])
    return jnp.concatenate([x.group_s[:, 1], mixed], axis=0), mixed_labels, m


def _pose_passes(net: CoDEPSNet, p, stats: dict, x: _AdaptInputs, train: bool):
    """The relative poses (t->t-1, t->t+1) of the source-replay triplets [Ns, 2, 4, 4] (None
    without) and of the online and target-replay ones [1 + Nt, 2, 4, 4]; `stats` takes the pose
    network's new statistics when it trains.

    The pose network runs on each group in its own pass, in the release's order: source replay,
    the online triplet alone, target replay. In training mode each pass normalises with its own
    batch statistics and updates the running ones in turn; while the target buffer is empty
    (filler slots only) the release has no target-replay pass, so that update is dropped.
    """
    poses_s = None
    if x.ns:
        poses_s, st = pair_poses(net, p, stats, x.group_s, train)
        if train:
            stats.update(st)
    poses_t, st = pair_poses(net, p, stats, x.group_t[:1], train)
    if train:
        stats.update(st)
    if x.nt:
        poses_r, st = pair_poses(net, p, stats, x.group_t[1:], train)
        if train:
            stats.update(select_tree(jnp.any(x.target_valid > 0), st, pose_variables(stats)))
        poses_t = jnp.concatenate([poses_t, poses_r], axis=0)
    return poses_s, poses_t


def _depth_terms(net: CoDEPSNet, p, feats_t, feats_s, poses_s, poses_t, x: _AdaptInputs,
                 batch: Mapping[str, jax.Array], k_noise: jax.Array, window_full: jax.Array,
                 window_mean: jax.Array, adapt: AdaptConfig, loss: LossesConfig):
    """Photometric and smoothness losses (scalars) over the online, target-replay and
    source-replay triplets, the motion gate and empty slots weighted out; also the online frame's
    motion magnitude and whether the gate dropped it."""
    ns = x.ns
    disp_t, depth_t = net.depth(p["depth_head"], feats_t)
    kn_t, kn_s = jax.random.split(k_noise)
    pe_t, sm_t = photometric_and_smoothness(x.frames_t, depth_t, disp_t, x.k_t, poses_t, kn_t,
                                            loss.photometric)
    pe_s = sm_s = jnp.zeros((0,))
    if ns:
        feats_src = jax.tree.map(lambda f: f[:ns], feats_s)
        disp_s, depth_s = net.depth(p["depth_head"], feats_src)
        pe_s, sm_s = photometric_and_smoothness(x.frames_s, depth_s, disp_s, batch["source_k"],
                                                poses_s, kn_s, loss.photometric)

    magnitude = jax.lax.stop_gradient(jnp.mean(jnp.linalg.norm(poses_t[0, :, :3, 3], axis=-1)))
    gate = adapt.motion_gate
    gated = gate.enabled & window_full & (window_mean > gate.factor * magnitude)
    w = jnp.concatenate([jnp.where(gated, 0.0, 1.0)[None], x.target_valid, jnp.ones((ns,))])
    pe = _weighted_mean(jnp.concatenate([pe_t, pe_s]), w)
    sm = _weighted_mean(jnp.concatenate([sm_t, sm_s]), w)
    return pe, sm, magnitude, gated


def _semantic_terms(net: CoDEPSNet, p, feats_s, batch: Mapping[str, jax.Array], mixed_labels,
                    ns: int, m: int, loss: LossesConfig):
    """Bootstrapped cross-entropy (scalars) on the source-replay frames and on the `m` mixes
    (`feats_s`: features of the source frames followed by the mixes)."""
    bce = functools.partial(losses.bootstrapped_cross_entropy,
                            top_k_fraction=loss.semantic_loss.top_k,
                            on_probabilities=loss.semantic_loss.on_probabilities)
    ce_source = ce_mix = jnp.zeros(())
    if ns:
        logits = net.semantics(p["semantic_head"], feats_s)
        ce_source = bce(logits[:ns], batch["source_semantic"].astype(jnp.int32),
                        batch["source_weights"])
    if m:
        ce_mix = bce(logits[ns:], mixed_labels.astype(jnp.int32),
                     jnp.ones(mixed_labels.shape, jnp.float32))
    return ce_source, ce_mix


def _adaptation_loss(tp, *, p0, stats0, feats_t0, feats_s0, group_sem, mixed_labels, m: int,
                     x: _AdaptInputs, batch: Mapping[str, jax.Array], k_noise: jax.Array,
                     window_full: jax.Array, window_mean: jax.Array, net: CoDEPSNet,
                     adapt: AdaptConfig, loss: LossesConfig):
    """The adaptation loss of the trainable parameters `tp`: photometric + smoothness over the
    online, target-replay and source-replay triplets (the motion gate and empty slots weighted
    out), bootstrapped cross-entropy on the source frames and the mixes.

    Returns (total, (terms, the trainable modules' new batch statistics, the online frame's motion
    magnitude, gated)).
    """
    trainable = adapt.trainable.modules()
    ns = x.ns
    p = {**p0, **tp}
    stats = dict(stats0)
    if "encoder" in trainable:  # GUDA-style variant: the shared encoder learns from depth
        feats_t, st = encode_frames(net, p, stats, x.group_t[:, 1], True)
        stats["encoder"] = st
        feats_s = encode_frames(net, p, stats, group_sem, True)[0] if ns else None
    else:
        feats_t, feats_s = feats_t0, feats_s0
    poses_s, poses_t = _pose_passes(net, p, stats, x, "pose_encoder" in trainable)
    pe, sm, magnitude, gated = _depth_terms(net, p, feats_t, feats_s, poses_s, poses_t, x, batch,
                                            k_noise, window_full, window_mean, adapt, loss)
    ce_source, ce_mix = _semantic_terms(net, p, feats_s, batch, mixed_labels, ns, m, loss)
    lw = adapt.loss_weights
    total = (lw.depth_recon * pe + lw.depth_smooth * sm
             + lw.semantic_source * ce_source + lw.semantic_mix * ce_mix)
    terms = {"loss": total, "photometric": pe, "smoothness": sm, "ce_source": ce_source,
             "ce_mix": ce_mix}
    return total, (terms, {k: stats[k] for k in stats if k in trainable}, magnitude, gated)


def _guarded_update(state: TrainState, tx: optax.GradientTransformation, tp, grads, new_stats,
                    accepted: jax.Array, adapt: AdaptConfig):
    """(params, EMA params, batch statistics, optimiser state) after one guarded update of the
    trainable parameters `tp` by `grads`; an update with a non-finite loss or gradient
    (`accepted` False) leaves them as they were."""
    trainable, p0, ema, stats0 = (adapt.trainable.modules(), state.params, state.ema_params,
                                  state.batch_stats)
    # A module neither trained nor averaged is the student's, unchanged: the EMA model keeps its
    # copy (create_train_state made it; no step changes either) instead of copying it again.
    kept = {m: ema[m] for m in ema if m not in trainable and m not in adapt.ema.modules}

    def update():
        updates, opt_state = tx.update(grads, state.opt_state, tp)
        new_tp = optax.apply_updates(tp, updates)
        new_ema = ema_update(ema, {m: p for m, p in {**p0, **new_tp}.items() if m not in kept},
                             alpha=adapt.ema.alpha, modules=adapt.ema.modules)
        return new_tp, new_ema, new_stats, opt_state

    new_tp, new_ema, new_stats, opt_state = update_if(
        accepted, update, (tp, {m: ema[m] for m in ema if m not in kept},
                           {m: stats0[m] for m in new_stats}, state.opt_state))
    return {**p0, **new_tp}, {**new_ema, **kept}, {**stats0, **new_stats}, opt_state


def adapt_step(state: TrainState, batch: Mapping[str, jax.Array], *, net: CoDEPSNet,
               tx: optax.GradientTransformation, adapt: AdaptConfig, loss: LossesConfig,
               post: EvalConfig, mix_labels: MixLabels = ema_pseudo_labels):
    """One online update: everything for one incoming frame in one call.

    Args:
      state: the TrainState.
      batch: dict with
        online uint8 [3, Ht, Wt, 3] (t-1, t, t+1); online_k float [4];
        target uint8 [Nt, 3, Ht, Wt, 3]; target_k float [Nt, 4]; target_valid float [Nt] (0 marks
          an empty slot while the target buffer is still filling);
        source uint8 [Ns, 3, Hs, Ws, 3]; source_k float [Ns, 4]; source_semantic uint8 [Ns, Hs, Ws];
          source_weights float [Ns, Hs, Ws] (CE pixel weights: 3 small instances, 0 void);
      adapt, loss: the adaptation and loss options; post: the panoptic post-processing of the
        predictions (center_threshold, nms_kernel, top_k).
      mix_labels: the labels the two mixes paste, from the EMA model's logits of the online frame
        and of target-replay frame 0 (the method: its pseudo-labels, `ema_pseudo_labels`).
    Returns:
      (new state, outputs): outputs hold the EMA model's protocol-1 predictions of the online frame
      *before* the update (depth [Ht, Wt], semantic, panoptic, center, offset), the pooled encoder
      features [C] of the online frame, the loss terms, `accepted` (False: non-finite update
      rejected), `gated` (the motion gate dropped the online frame) and `motion` (its magnitude).
    """
    trainable = adapt.trainable.modules()
    key = jax.random.fold_in(state.key, state.step)
    k_noise, k_jit_t, k_jit_s, k_mix, k_pick = jax.random.split(key, 5)
    x = _adapt_inputs(batch, k_jit_t, k_jit_s, adapt, loss)
    nt, ns = x.nt, x.ns

    # The frozen encoder sees frame t of every sample once; student and EMA model share it.
    p0, stats0 = state.params, state.batch_stats
    feats_t0, _ = encode_frames(net, p0, stats0, x.group_t[:, 1], False)
    feats_t0 = jax.tree.map(jax.lax.stop_gradient, feats_t0)

    # EMA predictions before the update: protocol 1 on the online frame, and pseudo-labels.
    ema = state.ema_params
    n_ema = min(2, 1 + nt)
    ema_logits = net.semantics(ema["semantic_head"], jax.tree.map(lambda f: f[:n_ema], feats_t0))
    pseudo = mix_labels(ema_logits, batch, adapt.mixing)  # [n_ema, Ht, Wt]
    preds = predict_panoptic(net, ema, stats0, jax.tree.map(lambda f: f[:1], feats_t0), post,
                             logits=ema_logits[:1])

    group_sem, mixed_labels, m = _mixes(k_mix, batch, x, pseudo, adapt)
    feats_s0 = None
    if ns:
        feats_s0, _ = encode_frames(net, p0, stats0, group_sem, False)
        feats_s0 = jax.tree.map(jax.lax.stop_gradient, feats_s0)

    # Motion gate bookkeeping (the window holds magnitudes of past non-gated online frames).
    window_full = state.motion_count >= state.motion_window.shape[0]
    window_mean = jnp.mean(state.motion_window)
    loss_fn = functools.partial(
        _adaptation_loss, p0=p0, stats0=stats0, feats_t0=feats_t0, feats_s0=feats_s0,
        group_sem=group_sem, mixed_labels=mixed_labels, m=m, x=x, batch=batch, k_noise=k_noise,
        window_full=window_full, window_mean=window_mean, net=net, adapt=adapt, loss=loss)

    tp = trainable_subtree(p0, trainable)
    grads, (terms, new_stats, magnitude, gated) = jax.grad(loss_fn, has_aux=True)(tp)
    accepted = all_finite(terms["loss"], grads)
    params, ema_params, batch_stats, opt_state = _guarded_update(state, tx, tp, grads, new_stats,
                                                                 accepted, adapt)
    add = accepted & ~gated & jnp.isfinite(magnitude)
    slot = state.motion_count % state.motion_window.shape[0]
    window = jnp.where(add, state.motion_window.at[slot].set(magnitude), state.motion_window)
    new_state = state.replace(
        step=state.step + 1,
        params=params,
        ema_params=ema_params,
        batch_stats=batch_stats,
        opt_state=opt_state,
        motion_window=window,
        motion_count=state.motion_count + add.astype(jnp.int32),
        rejected=state.rejected + (~accepted).astype(jnp.int32),
    )
    outputs = {k: v[0] for k, v in preds.items() if k != "semantic_logits"}
    outputs.update(features=pooled_features(feats_t0)[0], accepted=accepted, gated=gated,
                   motion=magnitude, **terms)
    return new_state, outputs


def make_adapt_step(net: CoDEPSNet, tx: optax.GradientTransformation, adapt: AdaptConfig,
                    loss: LossesConfig, post: EvalConfig):
    """`adapt_step` with its static pieces bound, jitted once, the state donated."""
    return jax.jit(functools.partial(adapt_step, net=net, tx=tx, adapt=adapt, loss=loss, post=post),
                   donate_argnums=(0,))

