"""The online loop: stream -> protocol-1 metrics -> one adaptation step -> buffers -> checkpoints.

By default every frame gets one update (the paper), whose pre-update EMA prediction protocol 1
scores. `adapt.schedule` updates only some frames (the others are scored on one jitted prediction
of the current EMA model); `adapt.asynchronous` predicts every frame on the main thread while a
worker thread updates (asynchronous.py).

Then protocol 2 (the frozen adapted model on the last 30 % of the stream) and protocol 3 (the
adapted model on the source validation split). The host-side work it drives lives beside it,
nowhere in the jitted core: frames in feed.py, buffers and batches in batches.py, the protocols'
metrics in evaluation.py, files in pictures.py.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import signal
import statistics
import threading
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from codeps_jax.config import AdaptConfig, Config, EvalConfig, LossesConfig, StageConfig
from codeps_jax.data.feed import Resized, check_size, checked_sample, first_hw, open_data
from codeps_jax.data.sample import resize_sample
from codeps_jax.errors import BadFrameError, CheckpointError, UserError
from codeps_jax.evaluation.protocols import (ProtocolMetrics, evaluate, exclude_ids, make_predict,
                                             panoptic_ground_truth)
from codeps_jax.files.checkpoint import architecture_of, save_model
from codeps_jax.files.run_state import latest_run, load_run, save_run
from codeps_jax.method import adaptation, image_ops, prediction
from codeps_jax.method.state import TrainState, create_train_state, make_optimizer
from codeps_jax.models.codeps import CoDEPSNet
from codeps_jax.online import asynchronous, batches
from codeps_jax.online.batches import build_source_buffer
from codeps_jax.online.buffers import SourceBuffer, TargetBuffer
from codeps_jax.online.schedule import UpdateSchedule, novelty
from codeps_jax.report import pictures, plots, tables
from codeps_jax.runtime import host_memory, program_cache

log = logging.getLogger("codeps_jax")


# ------------------------------------------------------------------------------ the online run


class _Stop(Exception):
    """Raised inside the stream loop after SIGTERM/SIGINT, once the checkpoint is written."""


class _CaughtSignals:
    """Within the block SIGTERM and SIGINT only record their number (`received`), so that the loop
    can write a checkpoint and stop; the previous handlers come back on exit."""

    def __enter__(self) -> "_CaughtSignals":
        self.received = None
        self._previous = {s: signal.signal(s, self._record) for s in (signal.SIGTERM, signal.SIGINT)}
        return self

    def _record(self, signum, _frame) -> None:
        self.received = signum

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class _StageStream(NamedTuple):
    """One stage's target stream: the dataset, its usable frames, how many are adapted on
    (protocol 1; the rest are protocol 2's) and the feed size."""

    dataset: Any
    frames: int
    adapt_frames: int
    hw: tuple[int, int]


@dataclasses.dataclass
class _Run:
    """Everything an online run carries from frame to frame, and what its checkpoints hold.

    Attributes:
      config, net, method: what runs; `stages` and `streams` its target domains in order.
      predict_fn: the jitted frozen-model prediction; `initial`: the variables it started from.
      tx, state: the optimiser and the train state (its RNG key included).
      source_buffer, target_buffer: the replay buffers (None without updates / source replay).
      new_metrics: a fresh protocol-1 accumulator; `p1` the current stage's.
      curve, skipped, finished: per-frame points, skipped frames' reasons, finished stages' results.
      stage_index, position: where the run is: stage and frames consumed within it.
      ckpt_root, n_frames, offsets: checkpoint folder, frames of all stages, global frame tags.
      batching: where the target buffer, its items and the batches come from (see `adapt`).
      schedule: which frames get an update (None without updates); clock: the asynchronous
        mode's time; frame_predict: the jitted prediction of an online frame (with its pose).
      timing: seconds of this process's predictions and updates, the asynchronous mode's lags.
      steps_ahead: {stage index: its update step}, compiled before the state existed.
      monitor: called with the global frame count after each consumed frame (see `adapt`).
      deferred_compile: (step, its argument shapes) of the asynchronous mode's first stage,
        compiled in the background once the first frame is predicted; started: when the run
        began (`time.perf_counter`), for the start-up times of timing.json.
    """

    config: Config
    net: CoDEPSNet
    method: str
    stages: tuple[StageConfig, ...]
    streams: list[_StageStream]
    predict_fn: Callable
    initial: dict
    tx: optax.GradientTransformation
    state: TrainState
    source_buffer: SourceBuffer | None
    target_buffer: TargetBuffer | None
    new_metrics: Callable[[], ProtocolMetrics]
    p1: ProtocolMetrics
    ckpt_root: Path
    n_frames: int
    offsets: np.ndarray
    curve: list = dataclasses.field(default_factory=list)
    skipped: list = dataclasses.field(default_factory=list)
    finished: list = dataclasses.field(default_factory=list)
    stage_index: int = 0
    position: int = 0
    batching: Any = batches
    schedule: UpdateSchedule | None = None
    clock: Any = None
    frame_predict: Callable | None = None
    timing: dict = dataclasses.field(default_factory=lambda: {
        "prediction_s": [], "update_s": [], "lag_s": [], "displaced": 0})
    steps_ahead: dict = dataclasses.field(default_factory=dict)
    monitor: Callable[[int], None] | None = None
    deferred_compile: tuple | None = None
    started: float = 0.0


def _stages(config: Config) -> tuple[StageConfig, ...]:
    """The target domains of the run: `stages` (S -> T1 -> T2 ...) or just `target`."""
    if config.stages:
        return tuple(config.stages)
    return (StageConfig(target=config.target, ema_alpha=config.adapt.ema.alpha),)


def adapt(config: Config, net: CoDEPSNet, variables: dict, out_dir: Path, *, resume: bool = False,
          max_frames: int | None = None, stream: str | None = None, method: str | None = None,
          source=None, source_val=None, target=None, show_progress: bool = True,
          batching: Any = batches, clock: asynchronous.Clock | None = None,
          monitor: Callable[[int], None] | None = None) -> dict:
    """Runs the online adaptation (or "only source" with adapt.updates=false) and protocols 1-3.

    With `stages`, the domains are visited in order (S -> T1 -> T2); the train state and both
    buffers (domain-tagged) carry over, each stage with its own EMA alpha; metrics.json then also
    holds "stages" (per-stage protocols 1 and 2), its top-level protocols being the last stage's.
    Writes metrics.json, curve.jsonl, table.md, a TensorBoard log and pictures into `out_dir`, and
    checkpoints of the whole online state every `adapt.checkpoint_every` frames (and on SIGTERM /
    SIGINT). Returns the metrics object. `clock` times the asynchronous mode's arrivals
    (default: the wall clock); `monitor`, when given, is called with the global frame count
    after every consumed online frame (benchmarks/soak.py samples memory and disk with it).

    `batching` provides `make_target_buffer`, `target_item`, `assemble_batch` and `batch_spec`
    with the signatures of codeps_jax.online.batches (the default, the method): a hook for experiments
    that store more of each frame and hand the step more (experiments/ground_truth_mixing.py).

    The timings (prediction and update medians, the asynchronous mode's lags) go to timing.json,
    never to metrics.json, which stays a deterministic function of the run in the synchronous
    modes; metrics.json gains `updates` and `update_fraction` with any schedule but the default.
    """
    started = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stages = _stages(config)
    if stream is not None and len(stages) > 1:
        raise UserError("--stream replaces the target of a single-stage run; the config has stages")
    streams = _open_streams(config, stages, target, stream, max_frames)
    _check_first_frames(streams[0])  # before anything is compiled
    ckpt_root = out_dir / "checkpoints"
    run = _start_run(config, net, variables, method or config.method, stages, streams, source,
                     ckpt_root, batching,
                     compile_ahead=not (resume and latest_run(ckpt_root) is not None))
    run.clock = clock or asynchronous.RealClock()
    run.monitor, run.started = monitor, started
    if resume:
        _restore(run)
    with _CaughtSignals() as signals:
        tb = plots.TensorBoardLogger(out_dir / "tensorboard")
        try:
            while run.stage_index < len(stages):
                _adapt_stage(run, tb, signals, show_progress)
        except _Stop:
            log.warning("stopped by signal %s; resume with --resume", signals.received)
            if config.adapt.asynchronous:  # a live camera stops this way: the results so far
                tables.write_metrics(out_dir / "metrics.json", _interrupted_metrics(run))
                _write_timing(out_dir, run)
            raise UserError(f"interrupted; checkpoint saved in {run.ckpt_root} "
                            f"(continue with --resume)") from None
    metrics = _run_metrics(run, _protocol_3(run, source_val))
    _write_outputs(out_dir, run, metrics, tb)
    return metrics


FIRST_FRAMES = 8  # how many of a stream's first frames must not all be unusable


def _check_first_frames(stream: _StageStream) -> None:
    """UserError when none of the stream's first FIRST_FRAMES adapted frames can be read."""
    n = min(FIRST_FRAMES, stream.adapt_frames)
    reasons = []
    for i in range(n):
        try:
            checked_sample(resize_sample(stream.dataset[i], stream.hw), i)
            return
        except BadFrameError as e:
            reasons.append(str(e))
    raise UserError(f"none of the first {n} frames of the target stream can be used (frame 0: "
                    f"{reasons[0]}); nothing was compiled or written")


def _check_some_frame_adapted(run: _Run) -> None:
    """UserError when the current stage's adapted frames were all skipped."""
    if not run.p1.frames:
        stream = run.streams[run.stage_index]
        domain = run.stages[run.stage_index].target.domain
        first = run.skipped[0] if run.skipped else "no reason recorded"
        raise UserError(f"the target stream{f' ({domain})' if domain else ''} had no usable frame "
                        f"among its {stream.adapt_frames} adapted frames ({len(run.skipped)} "
                        f"skipped; the first: {first})")


def _open_streams(config: Config, stages: tuple[StageConfig, ...], target, stream: str | None,
                  max_frames: int | None) -> list[_StageStream]:
    """Each stage's target stream (`target` replaces the first, `stream` each), sizes checked."""
    streams = []
    for i, stage in enumerate(stages):
        ds = target if (target is not None and i == 0) else open_data(stage.target, config.cache_dir,
                                                                      stream=stream)
        n_total = len(ds) if max_frames is None else min(len(ds), max_frames)
        if n_total < 2:
            raise UserError(f"the target stream of stage {i} has {n_total} usable frames; "
                            f"at least 2 are needed")
        hw = stage.target.hw or first_hw(ds)
        check_size(hw, f"target of stage {i}")
        streams.append(_StageStream(ds, n_total,
                                    max(1, int(round(config.adapt.adapt_fraction * n_total))), hw))
    return streams


def _start_run(config: Config, net: CoDEPSNet, variables: dict, method: str,
               stages: tuple[StageConfig, ...], streams: list[_StageStream], source,
               ckpt_root: Path, batching: Any = batches, compile_ahead: bool = False) -> _Run:
    """The run at its first frame: a fresh train state, the source buffer filled, the target
    buffer (at the first stage's size) empty. With `compile_ahead` the first stage's update step
    is compiled (from `batching.batch_spec`) before the state and the source
    buffer exist, from their shapes: the compiler's working set (~3 GB at ResNet-101) is then not
    on top of them, and the first frame does not wait for the compile."""
    hw_buffer = streams[0].hw
    predict_fn = make_predict(net, config)
    tx = make_optimizer(config.adapt.lr)
    new_state = lambda v: create_train_state(v, tx=tx, trainable=config.adapt.trainable.modules(),
                                             key=jax.random.PRNGKey(config.seed),
                                             motion_window=config.adapt.motion_gate.window)
    hw_s, steps_ahead = (1, 1), {}
    if config.adapt.updates and config.adapt.batch.source_replay:
        source = source if source is not None else open_data(config.source, config.cache_dir)
        hw_s = config.source.hw or first_hw(source)
        check_size(hw_s, "source")
    deferred = None
    if config.adapt.updates and compile_ahead:
        step = _stage_step(config, net, tx, stages[0])
        shapes = (jax.eval_shape(new_state, variables),
                  batches.abstract_batch(batching.batch_spec(config, hw_buffer, hw_s)))
        if config.adapt.asynchronous:  # compiled beside the first predictions: _asynchronous_frames
            deferred = (step, shapes)
        else:
            log.info("compiling the update step (%dx%d target, %dx%d source)", *hw_buffer, *hw_s)
            step.compile_ahead(*shapes)
        steps_ahead[0] = step
    # the step donates its state: the state gets buffers of its own, so that the caller's
    # `variables` outlive the run (the demo's ablations adapt the same model again)
    state = new_state(jax.tree.map(jnp.copy, variables))
    initial = jax.tree.map(jnp.copy, variables)
    source_buffer = target_buffer = schedule = None
    if config.adapt.updates:
        if config.adapt.batch.source_replay:
            source_buffer = build_source_buffer(config, source, hw_s)
        target_buffer = batching.make_target_buffer(config, hw_buffer,
                                                    int(_feature_dim(net, variables, hw_buffer)))
        schedule = UpdateSchedule(config.adapt.schedule)
    exclude = exclude_ids(config)
    new_metrics = lambda: ProtocolMetrics(exclude, config.eval.min_depth, config.eval.max_depth,
                                          panoptic_gt=panoptic_ground_truth(config))
    return _Run(config=config, net=net, method=method, stages=stages, streams=streams,
                predict_fn=predict_fn, initial=initial, tx=tx, state=state,
                source_buffer=source_buffer, target_buffer=target_buffer, new_metrics=new_metrics,
                p1=new_metrics(), ckpt_root=ckpt_root, n_frames=sum(t.frames for t in streams),
                offsets=np.cumsum([0] + [t.adapt_frames for t in streams]),  # global frame tags
                batching=batching, schedule=schedule,
                frame_predict=make_frame_predict(net, config), steps_ahead=steps_ahead,
                deferred_compile=deferred)


def _restore(run: _Run) -> None:
    """Continues from the newest checkpoint under `run.ckpt_root`, if there is one."""
    path = latest_run(run.ckpt_root)
    if path is None:
        log.info("no checkpoint under %s: starting from the beginning", run.ckpt_root)
        return
    run.state, host = load_run(path, run.state)
    if host.get("method") != run.method or host.get("n_frames") != run.n_frames:
        raise CheckpointError(f"checkpoint {path} belongs to another run "
                              f"(method {host.get('method')!r}, {host.get('n_frames')} frames)")
    run.stage_index, run.position = int(host["stage"]), int(host["position"])
    run.p1.load_state_dict(host["p1"])
    run.curve, run.skipped, run.finished = host["curve"], host["skipped"], host["finished"]
    if run.source_buffer is not None:
        run.source_buffer.load_state_dict(host["source_buffer"])
    if run.target_buffer is not None:
        run.target_buffer.load_state_dict(host["target_buffer"])
    if run.schedule is not None and "schedule" in host:
        run.schedule.load_state_dict(host["schedule"])
    log.info("resumed from %s at stage %d, frame %d", path, run.stage_index, run.position)


def _checkpoint(run: _Run, stage: int, frame: int, tag: int, lock: threading.Lock | None = None,
                state: TrainState | None = None) -> None:
    """Saves the whole online state as at `frame` of `stage` (checkpoint number `tag`); the
    asynchronous mode passes the published `state` and the `lock` of the buffers."""
    with lock if lock is not None else contextlib.nullcontext():
        host = _host_state(run, stage, frame)
    save_run(run.ckpt_root, tag, run.state if state is None else state, host,
             keep=run.config.adapt.keep_checkpoints)


def _host_state(run: _Run, stage: int, frame: int) -> dict:
    host = {"method": run.method, "n_frames": run.n_frames, "stage": stage, "position": frame,
            "p1": run.p1.state_dict(), "curve": run.curve, "skipped": run.skipped,
            "finished": run.finished}
    if run.source_buffer is not None:
        host["source_buffer"] = run.source_buffer.state_dict()
    if run.target_buffer is not None:
        host["target_buffer"] = run.target_buffer.state_dict()
    if run.schedule is not None:
        host["schedule"] = run.schedule.state_dict()
    return host


def _stage_step(config: Config, net: CoDEPSNet, tx: optax.GradientTransformation,
                stage: StageConfig) -> Callable:
    """The update step of one stage (its own EMA alpha); the state is not donated in the
    asynchronous mode."""
    stage_adapt = dataclasses.replace(
        config.adapt, ema=dataclasses.replace(config.adapt.ema, alpha=stage.ema_alpha))
    return make_update_step(net, tx, stage_adapt, config.losses, config.eval,
                            donate=not config.adapt.asynchronous,
                            program_folder=program_cache.default_folder())


def make_update_step(net: CoDEPSNet, tx: optax.GradientTransformation, adapt: AdaptConfig,
                     losses: LossesConfig, post: EvalConfig, *, donate: bool = True,
                     program_folder: Path | None = None) -> Callable:
    """The jitted adaptation step; its first call compiles and hands the compiler's freed memory
    back before it runs (`host_memory.compile_then_trim`; `.compile_ahead(state shapes, batch
    shapes)` does that before the arguments exist). `donate=False` where another thread
    may still read the state it replaces (the asynchronous mode's predictions): a donated state's
    buffers are gone. With a `program_folder` (single process) the lowered step is kept there
    (`program_cache.CachedStep`) and a warm start does not trace it; `tx` must then be
    `make_optimizer(adapt.lr)`, as everywhere here: the key names the configuration, not `tx`."""
    if donate:
        step = adaptation.make_adapt_step(net, tx, adapt, losses, post)
    else:
        step = jax.jit(functools.partial(adaptation.adapt_step, net=net, tx=tx, adapt=adapt,
                                         loss=losses, post=post))
    if program_folder is not None and jax.process_count() == 1:
        # what the trace reads besides the arguments and the code
        description = (f"adapt_step net={net!r} adapt={adapt!r} losses={losses!r} "
                       f"eval={post!r} donate={donate}")
        step = program_cache.CachedStep(step, description, program_folder, donate=donate)
    return host_memory.compile_then_trim(step)


def make_frame_predict(net: CoDEPSNet, config: Config) -> Callable:
    """The jitted prediction of one online frame `(params, stats, triplet uint8 [3, H, W, 3])`:
    `prediction.predict` of frame t (depth, semantics, panoptic, pooled features, batch of 1) and
    `pose_prev` [1, 4, 4], the camera motion t -> t-1 (eval-mode pose network)."""
    def predict_frame(params, stats, triplet):
        out = prediction.predict(net, params, stats, triplet[1:2], config.eval)
        frames = image_ops.to_float(triplet)
        pose = lambda tree: {k: tree[k] for k in ("pose_encoder", "pose_head")}
        (to_prev, _), _ = net.poses(pose(params), pose(stats), frames[0:1], frames[1:2],
                                    frames[1:2], train=False)
        out["pose_prev"] = to_prev
        return out

    return jax.jit(predict_frame)


def _adapt_stage(run: _Run, tb: plots.TensorBoardLogger, signals: _CaughtSignals,
                 show_progress: bool) -> None:
    """The current stage from `run.position` on: its stream's adapted part frame by frame, then
    protocol 2 on the rest; the run moves on to the next stage (checkpointed at its start)."""
    config, method, n_stages = run.config, run.method, len(run.stages)
    ds, n_total, n_adapt, hw_t = run.streams[run.stage_index]
    stage = run.stages[run.stage_index]
    asynchronous_updates = config.adapt.updates and config.adapt.asynchronous
    step_fn = (run.steps_ahead.pop(run.stage_index, None)
               or _stage_step(config, run.net, run.tx, stage)) if config.adapt.updates else None
    bar = tqdm(total=n_adapt, initial=run.position, desc=f"{method}: adapt"
               + (f" (stage {run.stage_index + 1}/{n_stages})" if n_stages > 1 else ""),
               dynamic_ncols=True, disable=not show_progress)
    try:
        if asynchronous_updates:
            _asynchronous_frames(run, step_fn, stage, tb, signals, bar)
        else:
            _synchronous_frames(run, step_fn, stage, tb, signals, bar)
    finally:
        bar.close()
    _check_some_frame_adapted(run)
    # Protocol 2 of this stage: the frozen adapted (EMA) model on the rest of its stream.
    p2 = evaluate(run.net, run.state.ema_params, run.state.batch_stats, Resized(ds, hw_t), config,
                  indices=range(n_adapt, n_total), predict_fn=run.predict_fn,
                  desc=f"{method}: protocol 2", skipped=run.skipped)
    run.finished.append({"domain": stage.target.domain, "frames": n_total,
                         "protocol_1": run.p1.result(), "protocol_2": p2})
    run.stage_index, run.position = run.stage_index + 1, 0
    run.p1 = run.new_metrics()
    if run.stage_index < n_stages:
        _checkpoint(run, run.stage_index, 0, int(run.offsets[run.stage_index]))


def _synchronous_frames(run: _Run, step_fn: Callable | None, stage: StageConfig,
                        tb: plots.TensorBoardLogger, signals: _CaughtSignals, bar) -> None:
    """The stage's adapted frames from `run.position` on, each predicted, scored, offered to the
    target buffer and (as the schedule says) updated on, one after the other."""
    config, n_adapt = run.config, run.streams[run.stage_index].adapt_frames
    t0, done_here = time.perf_counter(), 0
    while run.position < n_adapt:
        i = run.position
        run.position += 1
        tag = int(run.offsets[run.stage_index]) + run.position
        sample = _read_frame(run, i)
        if sample is None:  # a bad frame, skipped
            bar.update(1)
            continue
        out, updated = _online_frame(run, step_fn, stage, sample, i)
        done_here += 1
        _record_frame(run, out, i, tag, tb, bar, done_here, t0, updated=updated)
        bar.update(1)
        # one save per frame: a signal at a scheduled frame reuses that checkpoint
        if (run.position % config.adapt.checkpoint_every == 0 or run.position == n_adapt
                or signals.received is not None):
            _checkpoint(run, run.stage_index, run.position, tag)
        if run.monitor is not None:
            run.monitor(tag)
        if signals.received is not None:
            raise _Stop()


def _read_frame(run: _Run, i: int):
    """Frame `i` of the current stage at its feed size; None (recorded in `run.skipped`) when it
    cannot be used."""
    ds, hw_t = run.streams[run.stage_index].dataset, run.streams[run.stage_index].hw
    try:
        return checked_sample(resize_sample(ds[i], hw_t), i)
    except BadFrameError as e:
        log.warning("skipping frame %d: %s", i, e)
        run.skipped.append(str(e))
        return None


def _online_frame(run: _Run, step_fn: Callable | None, stage: StageConfig, sample, i: int
                  ) -> tuple[dict, bool]:
    """Frame `i` of the current stage: one adaptation step (or the frozen model's prediction),
    the target buffer's admission, protocol 1. Returns the host outputs (the step's, or the
    prediction's on a frame the schedule does not update) and whether an update ran.

    On an updated frame protocol 1 scores the step's own prediction: the EMA model before the
    update, the quantity the jitted prediction computes, without a second encoder pass.
    """
    updated = False
    if run.config.adapt.updates:
        schedule, pred, signal = run.schedule, None, None
        if schedule.needs_signal:  # the novelty needs the frame's features before deciding
            pred = _predict_frame(run, run.state, sample)
            signal = novelty(pred["features"], run.target_buffer.features)
        if schedule.decide(i, signal):
            batch = run.batching.assemble_batch(sample, run.target_buffer, run.source_buffer,
                                                run.config)
            t = time.perf_counter()
            run.state, out = step_fn(run.state, batch)
            out = jax.device_get(out)
            run.timing["update_s"].append(time.perf_counter() - t)
            updated = True
            if not out["accepted"]:
                log.warning("frame %d: non-finite loss or gradient, update rejected", i)
        else:
            out = pred if pred is not None else _predict_frame(run, run.state, sample)
        item = run.batching.target_item(sample, run.streams[0].hw, run.config)  # first stage's size
        run.target_buffer.maybe_add(item, out["features"], domain=sample.domain
                                    or stage.target.domain or "target")
    else:
        out = jax.device_get(run.predict_fn(run.state.ema_params, run.state.batch_stats,
                                            sample.frames[1][None]))
        out = {k: v[0] for k, v in out.items()}
    run.p1.update(out, sample)
    return out, updated


def _predict_frame(run: _Run, state: TrainState, sample) -> dict:
    """The jitted prediction of the online frame by `state`'s EMA model, on the host, timed."""
    t = time.perf_counter()
    out = jax.device_get(run.frame_predict(state.ema_params, state.batch_stats, sample.frames))
    run.timing["prediction_s"].append(time.perf_counter() - t)
    return {k: v[0] for k, v in out.items()}


def _asynchronous_frames(run: _Run, step_fn: Callable, stage: StageConfig,
                         tb: plots.TensorBoardLogger, signals: _CaughtSignals, bar) -> None:
    """The stage's adapted frames from `run.position` on, as they arrive (`adapt.fps` on
    `run.clock`): the main thread predicts each with the newest published parameters, scores it
    and offers it to the target buffer and to the update worker, which updates on the newest
    frame it can take. The buffers are touched under one lock (the worker samples them)."""
    config, n_adapt = run.config, run.streams[run.stage_index].adapt_frames
    lock = threading.Lock()
    domain = stage.target.domain or "target"
    # the deferred step compiles in a thread of its own once the first frame is predicted; the
    # worker takes its first frame when it is ready (frames keep being predicted meanwhile)
    compiling: list = []
    ready = None if run.deferred_compile is None else threading.Event()

    def update(state, sample):  # the worker thread
        if run.deferred_compile is not None:
            raise RuntimeError("compiling the update step failed (see the log)")
        with lock:
            batch = run.batching.assemble_batch(sample, run.target_buffer, run.source_buffer, config)
        t = time.perf_counter()
        state, out = step_fn(state, batch)
        out = jax.device_get({k: out[k] for k in ("loss", "accepted", "gated")})
        if "first_update_s" not in run.timing:
            run.timing["first_update_s"] = time.perf_counter() - run.started
            run.timing["predicted_before_first_update"] = len(run.timing["prediction_s"])
        return state, dict(out, seconds=time.perf_counter() - t)

    def compile_deferred() -> None:
        step, shapes = run.deferred_compile
        log.info("compiling the update step beside the predictions")
        try:
            step.compile_ahead(*shapes)
        except Exception:  # the worker's first update reports it; the main thread raises it
            log.exception("compiling the update step failed")
        else:
            run.deferred_compile = None
        ready.set()

    worker = asynchronous.UpdateWorker(update, run.state, queue_size=config.adapt.queue_size,
                                       ready=ready)
    arrivals = asynchronous.Arrivals(config.adapt.fps, run.clock)
    first, t0, done_here = run.position, time.perf_counter(), 0
    frames_before, updates_before = run.schedule.frames, run.schedule.updates

    def count() -> None:  # the schedule's counters, as checkpoints and metrics report them
        run.schedule.frames = frames_before + done_here
        run.schedule.updates = updates_before + worker.published()[0]

    worker.start()
    try:
        while run.position < n_adapt:
            i = run.position
            run.timing["lag_s"].append(arrivals.wait(i - first))
            run.position += 1
            tag = int(run.offsets[run.stage_index]) + run.position
            sample = _read_frame(run, i)
            if sample is not None:
                version, state = worker.published()
                out = _predict_frame(run, state, sample)
                if "first_prediction_s" not in run.timing:
                    run.timing["first_prediction_s"] = time.perf_counter() - run.started
                if run.deferred_compile is not None and not compiling:
                    compiling.append(threading.Thread(target=compile_deferred,
                                                      name="compile-update-step", daemon=True))
                    compiling[0].start()
                run.p1.update(out, sample)
                item = run.batching.target_item(sample, run.streams[0].hw, config)
                with lock:
                    run.target_buffer.maybe_add(item, out["features"],
                                                domain=sample.domain or domain)
                if not worker.offer(sample):
                    run.timing["displaced"] += 1
                done_here += 1
                run.curve.append(_point(run, i, updates=version))
                if i % config.adapt.log_every == 0:
                    fps = done_here / max(time.perf_counter() - t0, 1e-9)
                    bar.set_postfix(fps=f"{fps:.2f}", updates=version,
                                    buf=len(run.target_buffer))
            bar.update(1)
            if (run.position % config.adapt.checkpoint_every == 0 or run.position == n_adapt
                    or signals.received is not None):
                if signals.received is not None or run.position == n_adapt:
                    worker.stop()  # the running update finishes and is published
                _, state = worker.published()
                count()
                _checkpoint(run, run.stage_index, run.position, tag, lock=lock, state=state)
            if run.monitor is not None:
                run.monitor(tag)
            if signals.received is not None:
                raise _Stop()
    finally:
        worker.stop()
        _, run.state = worker.published()
        count()
        run.timing["update_s"].extend(info["seconds"] for info in worker.infos)
        for n, info in enumerate(worker.infos):
            if not info["accepted"]:
                log.warning("update %d: non-finite loss or gradient, update rejected", n)
            elif n % config.adapt.log_every == 0:
                tb.scalars(int(run.offsets[run.stage_index]) + n, {"loss": float(info["loss"])})


def _point(run: _Run, i: int, **extra) -> dict:
    point = {"frame": i, **{k: run.p1.result().get(k) for k in ("miou", "pq", "abs_rel")}}
    if len(run.stages) > 1:
        point["stage"] = run.stage_index
    point.update(extra)
    return point


def _record_frame(run: _Run, out: dict, i: int, tag: int, tb: plots.TensorBoardLogger, bar,
                  done_here: int, t0: float, *, updated: bool = True) -> None:
    """The frame's point on the curve (running protocol-1 metrics, the loss) and its logs (the
    progress bar shows the frames per second of the `done_here` frames since `t0`). With a
    schedule other than every frame the point says whether the frame was `updated`."""
    point = _point(run, i)
    if run.config.adapt.updates:
        if not run.schedule.is_default:
            point["updated"] = updated
        if updated:
            point.update(loss=float(out["loss"]), gated=bool(out["gated"]))
        point["buffer"] = len(run.target_buffer)
        if updated and i % run.config.adapt.log_every == 0:
            tb.scalars(tag, {k: float(out[k]) for k in
                             ("loss", "photometric", "ce_source", "ce_mix")})
            fps = done_here / max(time.perf_counter() - t0, 1e-9)
            bar.set_postfix(fps=f"{fps:.2f}", loss=f"{float(out['loss']):.3f}",
                            buf=len(run.target_buffer))
    run.curve.append(point)


def _protocol_3(run: _Run, source_val) -> dict | None:
    """Protocol 3: the adapted (EMA) model on the source validation split (None without one)."""
    config = run.config
    if not config.source_val.kind:
        return None
    val = source_val if source_val is not None else open_data(config.source_val, config.cache_dir)
    hw_v = config.source_val.hw or first_hw(val)
    n_val = len(val) if config.eval.max_frames is None else min(len(val), config.eval.max_frames)
    return evaluate(run.net, run.state.ema_params, run.state.batch_stats, Resized(val, hw_v),
                    config, indices=range(n_val), predict_fn=run.predict_fn,
                    desc=f"{run.method}: protocol 3")


def _run_metrics(run: _Run, p3: dict | None) -> dict:
    """The metrics object of the run: the last stage's protocols 1 and 2, protocol 3, buffers."""
    last = run.finished[-1]
    source_buffer, target_buffer = run.source_buffer, run.target_buffer
    metrics = {
        "method": run.method, "frames": run.n_frames, "skipped_frames": len(run.skipped),
        "rejected_updates": int(run.state.rejected),
        "protocol_1": last["protocol_1"], "protocol_2": last["protocol_2"], "protocol_3": p3,
        "buffer_bytes": {"source": source_buffer.nbytes if source_buffer else 0,
                         "target": target_buffer.nbytes if target_buffer else 0},
        "target_buffer_size": len(target_buffer) if target_buffer else 0,
    }
    if target_buffer is not None:
        metrics["target_buffer_domains"] = target_buffer.domain_counts()
    if len(run.stages) > 1:
        metrics["stages"] = run.finished
    metrics.update(_update_counts(run))
    return metrics


def _update_counts(run: _Run) -> dict:
    """`updates` and `update_fraction` (of the usable adapted frames) of a run whose schedule is
    not the default one update per frame; nothing otherwise, so that the default metrics.json
    stays what it was."""
    schedule = run.schedule
    if schedule is None or (schedule.is_default and not run.config.adapt.asynchronous):
        return {}
    return {"updates": schedule.updates,
            "update_fraction": schedule.updates / schedule.frames if schedule.frames else None}


def _interrupted_metrics(run: _Run) -> dict:
    """What an interrupted run has measured: protocol 1 of the current stage so far."""
    return {"method": run.method, "frames": run.n_frames, "interrupted": True,
            "stage": run.stage_index, "position": run.position,
            "skipped_frames": len(run.skipped), "protocol_1": run.p1.result(),
            "protocol_2": None, "protocol_3": None, **_update_counts(run)}


def _median_ms(seconds: list) -> float | None:
    return 1000.0 * statistics.median(seconds) if seconds else None


def _warm_median_ms(seconds: list) -> float | None:
    """The median without the first call, which compiles (or loads the compiled program)."""
    return _median_ms(seconds[1:] if len(seconds) > 1 else seconds)


def timing_summary(run: _Run) -> dict:
    """This process's timings (a resumed run times only its own frames): medians of the
    separate predictions and of the updates in milliseconds (the first call of each, which
    compiles, left out and given as `*_first_ms`), their counts, and in the asynchronous mode
    how late the main thread took frames, how many the worker missed, and the start: seconds
    from the run's start to its first prediction and to its first update, and how many frames
    were predicted before that update."""
    t = run.timing
    first = lambda seconds: 1000.0 * seconds[0] if seconds else None
    out = {"method": run.method, "schedule": run.config.adapt.schedule.kind,
           "asynchronous": run.config.adapt.asynchronous, "fps": run.config.adapt.fps,
           "prediction_ms": _warm_median_ms(t["prediction_s"]),
           "prediction_first_ms": first(t["prediction_s"]), "predictions": len(t["prediction_s"]),
           "update_ms": _warm_median_ms(t["update_s"]), "update_first_ms": first(t["update_s"]),
           "updates_timed": len(t["update_s"]),
           "device": str(jax.devices()[0].device_kind)}
    if run.config.adapt.asynchronous:
        lags = t["lag_s"]
        out.update(lag_ms_median=_median_ms(lags), lag_ms_max=1000.0 * max(lags) if lags else None,
                   late_frames=sum(1 for v in lags if v > 0), displaced_frames=t["displaced"],
                   first_prediction_s=t.get("first_prediction_s"),
                   first_update_s=t.get("first_update_s"),
                   predicted_before_first_update=t.get("predicted_before_first_update"))
    return out


def _write_timing(out_dir: Path, run: _Run) -> None:
    tables.write_metrics(out_dir / "timing.json", timing_summary(run))


def _write_outputs(out_dir: Path, run: _Run, metrics: dict, tb: plots.TensorBoardLogger) -> None:
    """metrics.json, table.md, curve.png, curve.jsonl, the last TensorBoard scalars, pictures of
    the last stage's protocol-2 frames and the adapted (EMA) model."""
    ema, stats = run.state.ema_params, run.state.batch_stats
    tb.scalars(run.n_frames, {f"{p}/{k}": metrics[p][k]
                              for p in ("protocol_1", "protocol_2", "protocol_3")
                              for k in ("miou", "pq", "abs_rel")
                              if metrics[p] and metrics[p].get(k) is not None})
    tb.close()
    plots.write_report(out_dir, {run.method: metrics}, {run.method: run.curve}, metrics=metrics)
    _write_timing(out_dir, run)
    with open(out_dir / "curve.jsonl", "w") as f:
        for point in run.curve:
            f.write(json.dumps(point) + "\n")
    ds, n_total, n_adapt, hw_t = run.streams[-1]
    _write_pictures(out_dir, run.initial, ema, stats, ds, hw_t, n_adapt, n_total, run.predict_fn)
    save_model(out_dir / "adapted", {"params": ema, "batch_stats": stats}, architecture_of(run.net))


def _feature_dim(net, variables, hw) -> int:
    shapes = jax.eval_shape(lambda v, x: net.encode(v["params"]["encoder"], v["batch_stats"]["encoder"],
                                                    x, train=False)[0], variables,
                            jax.ShapeDtypeStruct((1, hw[0], hw[1], 3), jnp.float32))
    return shapes[-1].shape[-1]


def _write_pictures(out_dir, initial, ema, stats, target, hw, n_adapt, n_total, predict_fn,
                    count=3) -> None:
    """Predictions of the initial and the adapted model on frames of protocol 2 (of the whole
    stream when every frame was adapted on), as pictures."""
    first = n_adapt if n_adapt < n_total else 0
    picks = np.unique(np.linspace(first, n_total - 1, count).round().astype(int))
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
    pictures.write_pictures(out_dir, shown, images, before, after)
