"""The online loop: stream -> protocol-1 metrics -> one adaptation step -> buffers -> checkpoints.

Then protocol 2 (the frozen adapted model on the last 30 % of the stream) and protocol 3 (the
adapted model on the source validation split). Host-side work (buffers, metrics, files) lives here
and nowhere in the jitted core.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import signal
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from codeps_jax import report, steps
from codeps_jax.batches import assemble_batch, build_source_buffer, make_target_buffer, target_item
from codeps_jax.checkpoint import architecture_of, save_model
from codeps_jax.config import Config, StageConfig
from codeps_jax.data.sample import resize_sample
from codeps_jax.errors import BadFrameError, CheckpointError, UserError
from codeps_jax.evaluation import ProtocolMetrics, evaluate, exclude_ids, make_predict, panoptic_ground_truth
from codeps_jax.feed import Resized, check_size, checked_sample, first_hw, open_data
from codeps_jax.models.codeps import CoDEPSNet
from codeps_jax.run_state import latest_run, load_run, save_run
from codeps_jax.state import create_train_state, make_optimizer

log = logging.getLogger("codeps_jax")


# ------------------------------------------------------------------------------ the online run


class _Stop(Exception):
    """Raised inside the stream loop after SIGTERM/SIGINT, once the checkpoint is written."""


def _stages(config: Config) -> tuple[StageConfig, ...]:
    """The target domains of the run: `stages` (S -> T1 -> T2 ...) or just `target`."""
    if config.stages:
        return tuple(config.stages)
    return (StageConfig(target=config.target, ema_alpha=config.adapt.ema.alpha),)


def adapt(config: Config, net: CoDEPSNet, variables: dict, out_dir: Path, *, resume: bool = False,
          max_frames: int | None = None, stream: str | None = None, method: str | None = None,
          source=None, source_val=None, target=None, show_progress: bool = True) -> dict:
    """Runs the online adaptation (or "only source" with adapt.updates=false) and protocols 1-3.

    With `stages`, the domains are visited in order (S -> T1 -> T2); the train state and both
    buffers (domain-tagged) carry over, each stage with its own EMA alpha; metrics.json then also
    holds "stages" (per-stage protocols 1 and 2), its top-level protocols being the last stage's.
    Writes metrics.json, curve.jsonl, table.md, a TensorBoard log and pictures into `out_dir`, and
    checkpoints of the whole online state every `adapt.checkpoint_every` frames (and on SIGTERM /
    SIGINT). Returns the metrics object.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    method = method or config.method
    cache = config.cache_dir
    stages = _stages(config)
    if stream is not None and len(stages) > 1:
        raise UserError("--stream replaces the target of a single-stage run; the config has stages")
    targets = []
    for i, stage in enumerate(stages):
        ds = target if (target is not None and i == 0) else open_data(stage.target, cache,
                                                                      stream=stream)
        n_total = len(ds) if max_frames is None else min(len(ds), max_frames)
        if n_total < 2:
            raise UserError(f"the target stream of stage {i} has {n_total} usable frames; "
                            f"at least 2 are needed")
        hw = stage.target.hw or first_hw(ds)
        check_size(hw, f"target of stage {i}")
        targets.append((ds, n_total, max(1, int(round(config.adapt.adapt_fraction * n_total))), hw))
    hw_buffer = targets[0][3]

    predict_fn = make_predict(net, config)
    initial = jax.tree.map(jnp.copy, variables)
    updates = config.adapt.updates
    trainable = config.adapt.trainable.modules()
    tx = make_optimizer(config.adapt.lr)
    state = create_train_state(variables, tx=tx, trainable=trainable,
                               key=jax.random.PRNGKey(config.seed),
                               motion_window=config.adapt.motion_gate.window)
    source_buffer = target_buffer = None
    if updates:
        if config.adapt.batch.source_replay:
            source = source if source is not None else open_data(config.source, cache)
            hw_s = config.source.hw or first_hw(source)
            check_size(hw_s, "source")
            source_buffer = build_source_buffer(config, source, hw_s)
        target_buffer = make_target_buffer(config, hw_buffer,
                                           int(_feature_dim(net, variables, hw_buffer)))

    exclude = exclude_ids(config)
    new_metrics = lambda: ProtocolMetrics(exclude, config.eval.min_depth, config.eval.max_depth,
                                          panoptic_gt=panoptic_ground_truth(config))
    p1 = new_metrics()
    curve: list[dict] = []
    skipped: list[str] = []
    finished: list[dict] = []  # per-stage results of the stages already done
    stage_index, position = 0, 0
    ckpt_root = out_dir / "checkpoints"
    n_frames = sum(t[1] for t in targets)
    if resume:
        path = latest_run(ckpt_root)
        if path is None:
            log.info("no checkpoint under %s: starting from the beginning", ckpt_root)
        else:
            state, host = load_run(path, state)
            if host.get("method") != method or host.get("n_frames") != n_frames:
                raise CheckpointError(f"checkpoint {path} belongs to another run "
                                      f"(method {host.get('method')!r}, {host.get('n_frames')} frames)")
            stage_index, position = int(host["stage"]), int(host["position"])
            p1.load_state_dict(host["p1"])
            curve, skipped, finished = host["curve"], host["skipped"], host["finished"]
            if source_buffer is not None:
                source_buffer.load_state_dict(host["source_buffer"])
            if target_buffer is not None:
                target_buffer.load_state_dict(host["target_buffer"])
            log.info("resumed from %s at stage %d, frame %d", path, stage_index, position)

    def checkpoint(stage: int, frame: int, tag: int) -> None:
        host = {"method": method, "n_frames": n_frames, "stage": stage, "position": frame,
                "p1": p1.state_dict(), "curve": curve, "skipped": skipped, "finished": finished}
        if source_buffer is not None:
            host["source_buffer"] = source_buffer.state_dict()
        if target_buffer is not None:
            host["target_buffer"] = target_buffer.state_dict()
        save_run(ckpt_root, tag, state, host, keep=config.adapt.keep_checkpoints)

    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old_handlers = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    tb = report.TensorBoardLogger(out_dir / "tensorboard")
    offsets = np.cumsum([0] + [t[2] for t in targets])  # global frame tags across stages
    try:
        while stage_index < len(stages):
            ds, n_total, n_adapt, hw_t = targets[stage_index]
            stage = stages[stage_index]
            stage_adapt = dataclasses.replace(
                config.adapt, ema=dataclasses.replace(config.adapt.ema, alpha=stage.ema_alpha))
            step_fn = (steps.make_adapt_step(net, tx, stage_adapt, config.losses, config.eval)
                       if updates else None)
            bar = tqdm(total=n_adapt, initial=position, desc=f"{method}: adapt"
                       + (f" (stage {stage_index + 1}/{len(stages)})" if len(stages) > 1 else ""),
                       dynamic_ncols=True, disable=not show_progress)
            t0, done_here = time.perf_counter(), 0
            try:
                while position < n_adapt:
                    i = position
                    position += 1
                    tag = int(offsets[stage_index]) + position
                    try:
                        sample = checked_sample(resize_sample(ds[i], hw_t), i)
                    except BadFrameError as e:
                        log.warning("skipping frame %d: %s", i, e)
                        skipped.append(str(e))
                        bar.update(1)
                        continue
                    if updates:
                        batch = assemble_batch(sample, target_buffer, source_buffer, config)
                        state, out = step_fn(state, batch)
                        out = jax.device_get(out)
                        if not out["accepted"]:
                            log.warning("frame %d: non-finite loss or gradient, update rejected", i)
                        item = target_item(sample, hw_buffer, config)
                        target_buffer.maybe_add(item, out["features"], domain=sample.domain
                                                or stage.target.domain or "target")
                    else:
                        out = jax.device_get(predict_fn(state.ema_params, state.batch_stats,
                                                        sample.frames[1][None]))
                        out = {k: v[0] for k, v in out.items()}
                    p1.update(out, sample)
                    done_here += 1
                    point = {"frame": i, **{k: p1.result().get(k) for k in ("miou", "pq", "abs_rel")}}
                    if len(stages) > 1:
                        point["stage"] = stage_index
                    if updates:
                        point.update(loss=float(out["loss"]), gated=bool(out["gated"]),
                                     buffer=len(target_buffer))
                        if i % config.adapt.log_every == 0:
                            tb.scalars(tag, {k: float(out[k]) for k in
                                             ("loss", "photometric", "ce_source", "ce_mix")})
                            fps = done_here / max(time.perf_counter() - t0, 1e-9)
                            bar.set_postfix(fps=f"{fps:.2f}", loss=f"{float(out['loss']):.3f}",
                                            buf=len(target_buffer))
                    curve.append(point)
                    bar.update(1)
                    # one save per frame: a signal at a scheduled frame reuses that checkpoint
                    if (position % config.adapt.checkpoint_every == 0 or position == n_adapt
                            or stop["signal"] is not None):
                        checkpoint(stage_index, position, tag)
                    if stop["signal"] is not None:
                        raise _Stop()
            finally:
                bar.close()
            # Protocol 2 of this stage: the frozen adapted (EMA) model on the rest of its stream.
            p2 = evaluate(net, state.ema_params, state.batch_stats, Resized(ds, hw_t), config,
                          indices=range(n_adapt, n_total), predict_fn=predict_fn,
                          desc=f"{method}: protocol 2", skipped=skipped)
            finished.append({"domain": stage.target.domain, "frames": n_total,
                             "protocol_1": p1.result(), "protocol_2": p2})
            stage_index, position = stage_index + 1, 0
            p1 = new_metrics()
            if stage_index < len(stages):
                checkpoint(stage_index, 0, int(offsets[stage_index]))
    except _Stop:
        log.warning("stopped by signal %s; resume with --resume", stop["signal"])
        raise UserError(f"interrupted; checkpoint saved in {ckpt_root} (continue with --resume)") from None
    finally:
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)

    ema, stats = state.ema_params, state.batch_stats
    # Protocol 3: the adapted model on the source validation split.
    p3 = None
    if config.source_val.kind:
        val = source_val if source_val is not None else open_data(config.source_val, cache)
        hw_v = config.source_val.hw or first_hw(val)
        n_val = len(val) if config.eval.max_frames is None else min(len(val), config.eval.max_frames)
        p3 = evaluate(net, ema, stats, Resized(val, hw_v), config, indices=range(n_val),
                      predict_fn=predict_fn, desc=f"{method}: protocol 3")
    last = finished[-1]
    metrics = {
        "method": method, "frames": n_frames, "skipped_frames": len(skipped),
        "rejected_updates": int(state.rejected),
        "protocol_1": last["protocol_1"], "protocol_2": last["protocol_2"], "protocol_3": p3,
        "buffer_bytes": {"source": source_buffer.nbytes if source_buffer else 0,
                         "target": target_buffer.nbytes if target_buffer else 0},
        "target_buffer_size": len(target_buffer) if target_buffer else 0,
    }
    if target_buffer is not None:
        metrics["target_buffer_domains"] = target_buffer.domain_counts()
    if len(stages) > 1:
        metrics["stages"] = finished
    tb.scalars(n_frames, {f"{p}/{k}": metrics[p][k] for p in ("protocol_1", "protocol_2", "protocol_3")
                          for k in ("miou", "pq", "abs_rel")
                          if metrics[p] and metrics[p].get(k) is not None})
    tb.close()
    report.write_report(out_dir, {method: metrics}, {method: curve}, metrics=metrics)
    with open(out_dir / "curve.jsonl", "w") as f:
        for point in curve:
            f.write(json.dumps(point) + "\n")
    ds, n_total, n_adapt, hw_t = targets[-1]
    _write_pictures(out_dir, initial, ema, stats, ds, hw_t, n_adapt, n_total, predict_fn)
    save_model(out_dir / "adapted", {"params": ema, "batch_stats": stats}, architecture_of(net))
    return metrics


def _feature_dim(net, variables, hw) -> int:
    shapes = jax.eval_shape(lambda v, x: net.encode(v["params"]["encoder"], v["batch_stats"]["encoder"],
                                                    x, train=False)[0], variables,
                            jax.ShapeDtypeStruct((1, hw[0], hw[1], 3), jnp.float32))
    return shapes[-1].shape[-1]


def _write_pictures(out_dir, initial, ema, stats, target, hw, n_adapt, n_total, predict_fn,
                    count=3) -> None:
    """Predictions of the initial and the adapted model on frames of protocol 2, as pictures."""
    picks = np.unique(np.linspace(n_adapt, n_total - 1, count).round().astype(int))
    shown, images, before, after = [], [], [], []
    for i in picks:
        try:
            s = resize_sample(target[int(i)], hw)
        except BadFrameError:
            continue
        img = s.frames[1]
        b = jax.device_get(predict_fn(initial["params"], initial["batch_stats"], img[None]))
        a = jax.device_get(predict_fn(ema, stats, img[None]))
        shown.append(int(i))
        images.append(img)
        before.append({"depth": b["depth"][0], "panoptic": b["panoptic"][0]})
        after.append({"depth": a["depth"][0], "panoptic": a["panoptic"][0]})
    report.write_pictures(out_dir, shown, images, before, after)
