"""The online run: stream -> protocol-1 metrics -> one adaptation step -> buffers -> checkpoints.

By default every frame gets one update (the paper), whose pre-update EMA prediction protocol 1
scores. `adapt.schedule` updates only some frames (the others are scored on one jitted prediction
of the current EMA model); `adapt.asynchronous` predicts every frame on the main thread while a
worker thread updates (asynchronous.py). Then protocol 2 (the frozen adapted model on the rest of
the stream) and protocol 3 (the adapted model on the source validation split).

Read top to bottom: `adapt` opens the streams and drives an `OnlineRun` (the run's state and the
work of one frame, which both drivers share) stage by stage; `_frames` is the loop over a
stage's adapted frames, with a `_Synchronous` or an `_Asynchronous` driver deciding how each
frame's prediction and update happen; the files come last.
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
from codeps_jax.data.sample import Sample, resize_sample
from codeps_jax.errors import BadFrameError, CheckpointError, UserError
from codeps_jax.evaluation.protocols import (ProtocolMetrics, evaluate, exclude_ids, make_predict,
                                             panoptic_ground_truth)
from codeps_jax.files.checkpoint import architecture_of, save_model
from codeps_jax.files.run_state import latest_run, load_run, save_run
from codeps_jax.method import adaptation
from codeps_jax.method.adaptation import MixLabels, ema_pseudo_labels
from codeps_jax.method.prediction import make_frame_predict
from codeps_jax.method.state import TrainState, create_train_state, make_optimizer
from codeps_jax.models.codeps import CoDEPSNet
from codeps_jax.models.resnet import feature_channels
from codeps_jax.online import asynchronous
from codeps_jax.online.batches import Batching, MethodBatching, abstract_batch, build_source_buffer
from codeps_jax.online.schedule import UpdateSchedule, novelty
from codeps_jax.report import pictures, plots, tables
from codeps_jax.runtime import compiled, host_memory, program_cache

log = logging.getLogger("codeps_jax")

FIRST_FRAMES = 8  # how many of a stream's first frames must not all be unusable


def adapt(config: Config, net: CoDEPSNet, variables: dict, out_dir: Path, *, resume: bool = False,
          max_frames: int | None = None, stream: str | None = None, method: str | None = None,
          source=None, source_val=None, target=None, show_progress: bool = True,
          batching: Batching = MethodBatching(), clock: asynchronous.Clock | None = None,
          monitor: Callable[[int], None] | None = None) -> dict:
    """Runs the online adaptation (or "only source" with adapt.updates=false) and protocols 1-3.

    With `stages`, the domains are visited in order (S -> T1 -> T2); the train state and both
    buffers (domain-tagged) carry over, each stage with its own EMA alpha; metrics.json then also
    holds "stages" (per-stage protocols 1 and 2), its top-level protocols being the last stage's.
    Writes metrics.json, curve.jsonl, table.md, a TensorBoard log and pictures into `out_dir`, and
    checkpoints of the whole online state every `adapt.checkpoint_every` frames (and on SIGTERM /
    SIGINT). Returns the metrics object.

    `batching`: where the target buffer, its items and the batches come from, and which labels
    the mixes paste (`batches.Batching`; the method's by default). `clock` times the
    asynchronous mode's arrivals (default: the wall clock); `monitor`, when given, is called with
    the global frame count after every consumed online frame (benchmarks/soak.py samples memory
    and disk with it).

    The timings (prediction and update medians, the asynchronous mode's lags and start) go to
    timing.json, never to metrics.json, which stays a deterministic function of the run in the
    synchronous modes; metrics.json gains `updates` and `update_fraction` with any schedule but
    the default.
    """
    started = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stages = stages_of(config)
    if stream is not None and len(stages) > 1:
        raise UserError("--stream replaces the target of a single-stage run; the config has stages")
    streams = _open_streams(config, stages, target, stream, max_frames)
    _check_first_frames(streams[0])  # before anything is compiled
    ckpt_root = out_dir / "checkpoints"
    run = OnlineRun(config, net, variables, method=method or config.method, stages=stages,
                    streams=streams, source=source, ckpt_root=ckpt_root, batching=batching,
                    compile_ahead=not (resume and latest_run(ckpt_root) is not None),
                    started=started, monitor=monitor)
    if resume:
        run.restore()
    clock = clock or asynchronous.RealClock()
    with _CaughtSignals() as signals:
        tb = plots.TensorBoardLogger(out_dir / "tensorboard")
        try:
            while run.stage_index < len(stages):
                _adapt_stage(run, tb, signals, show_progress, clock)
        except _Stop:
            log.warning("stopped by signal %s; resume with --resume", signals.received)
            if config.adapt.asynchronous:  # a live camera stops this way: the results so far
                tables.write_metrics(out_dir / "metrics.json", run.interrupted_metrics())
                tables.write_metrics(out_dir / "timing.json", run.timing_summary())
            raise UserError(f"interrupted; checkpoint saved in {run.ckpt_root} "
                            f"(continue with --resume)") from None
    metrics = run.metrics(_protocol_3(run, source_val))
    _write_outputs(out_dir, run, metrics, tb)
    return metrics


def stages_of(config: Config) -> tuple[StageConfig, ...]:
    """The target domains of the run: `stages` (S -> T1 -> T2 ...) or just `target`."""
    if config.stages:
        return tuple(config.stages)
    return (StageConfig(target=config.target, ema_alpha=config.adapt.ema.alpha),)


class StageStream(NamedTuple):
    """One stage's target stream: the dataset, its usable frames, how many are adapted on
    (protocol 1; the rest are protocol 2's) and the feed size."""

    dataset: Any
    frames: int
    adapt_frames: int
    hw: tuple[int, int]


def _open_streams(config: Config, stages: tuple[StageConfig, ...], target, stream: str | None,
                  max_frames: int | None) -> list[StageStream]:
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
        streams.append(StageStream(ds, n_total,
                                   max(1, int(round(config.adapt.adapt_fraction * n_total))), hw))
    return streams


def _check_first_frames(stream: StageStream) -> None:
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


# ------------------------------------------------------------------------------ the online run


class OnlineRun:
    """An online run: what it carries from frame to frame (what its checkpoints hold) and the
    work of one frame that both drivers share.

    At its start the train state is fresh, the source buffer filled and the target buffer (at
    the first stage's size) empty. With `compile_ahead` the first stage's update step is
    compiled from the shapes of the state and of the batch before the state and the source buffer
    exist, so that the compiler's working set is not on top of them and the first frame does not
    wait; the asynchronous mode instead compiles it beside its first predictions
    (`deferred_compile`).

    Attributes:
      config, net, method, stages, streams: what runs, on which target streams.
      state: the train state (its RNG key included).
      source_buffer, target_buffer: the replay buffers (None without updates / source replay).
      schedule: which frames get an update (None without updates).
      p1: the current stage's protocol-1 metrics; curve, skipped, finished: per-frame points,
        skipped frames' reasons, finished stages' results.
      stage_index, position: the stage, and the frames consumed within it.
      timing: seconds of this process's predictions and updates, the asynchronous mode's lags and
        start (`timing_summary`).
      deferred_compile: (step, its argument shapes) that the asynchronous mode compiles in the
        background; None once compiled.
    """

    def __init__(self, config: Config, net: CoDEPSNet, variables: dict, *, method: str,
                 stages: tuple[StageConfig, ...], streams: list[StageStream], source: Any,
                 ckpt_root: Path, batching: Batching = MethodBatching(),
                 compile_ahead: bool = False, started: float | None = None,
                 monitor: Callable[[int], None] | None = None):
        self.config, self.net, self.method = config, net, method
        self.stages, self.streams, self.ckpt_root = stages, streams, ckpt_root
        self.batching, self.monitor = batching, monitor
        self.started = time.perf_counter() if started is None else started
        self.tx = make_optimizer(config.adapt.lr)
        self.predict_fn = make_predict(net, config)
        # the asynchronous mode's first output waits for it: a warm start does not trace it
        self.frame_predict = compiled.with_stored_program(
            make_frame_predict(net, config.eval), f"frame_predict net={net!r} eval={config.eval!r}",
            program_cache.default_folder(), name="prediction")
        self.n_frames = sum(s.frames for s in streams)
        self.offsets = np.cumsum([0] + [s.adapt_frames for s in streams])  # global frame tags
        self.timing: dict = {"prediction_s": [], "update_s": [], "lag_s": [], "displaced": 0}
        self.curve: list = []
        self.skipped: list = []
        self.finished: list = []
        self.stage_index = self.position = 0
        updates, replay = config.adapt.updates, config.adapt.batch.source_replay
        hw_s = (1, 1)
        if updates and replay:
            source = source if source is not None else open_data(config.source, config.cache_dir)
            hw_s = config.source.hw or first_hw(source)
            check_size(hw_s, "source")
        self._steps: dict[int, compiled.Step] = {}
        self.deferred_compile: tuple | None = None
        if updates and compile_ahead:
            self._compile_first_step(variables, hw_s)
        # not copied: nothing donates the caller's variables (the train state gets buffers of
        # its own, `ensure_state`); a second copy of the weights held ~0.3 GB at ResNet-101.
        # Committed to the device, as a published state's weights are: the stored prediction
        # program would place every leaf again on each call (+40 ms at ResNet-101)
        self.initial = jax.device_put(variables, jax.local_devices()[0])
        self.source_buffer = self.target_buffer = self.schedule = self.state = None
        self._deferred = (variables, source, hw_s)
        self._building = threading.Lock()
        if self.deferred_compile is None:
            self.ensure_state()
        if updates:
            hw = streams[0].hw
            self.target_buffer = batching.make_target_buffer(config, hw, feature_dim(net))
            self.schedule = UpdateSchedule(config.adapt.schedule)
        self.p1 = self._new_metrics()

    def ensure_state(self) -> TrainState:
        """The train state, and the source buffer, built now if they are not yet: at once in
        the synchronous modes, after the update step's compile in an asynchronous start (whose
        first predictions use the pretrained weights, `pretrained`), so that the compiler's
        working set is not on top of them. Thread-safe."""
        with self._building:
            if self.state is None:
                variables, source, hw_s = self._deferred
                # the step donates its state: the state gets buffers of its own, so that the
                # caller's `variables` outlive the run (the demo's ablations adapt the same model)
                self.state = self._fresh_state(jax.tree.map(jnp.copy, variables))
                if self.config.adapt.updates and self.config.adapt.batch.source_replay:
                    self.source_buffer = build_source_buffer(self.config, source, hw_s)
                self._deferred = None
                self.mark("state_built_s")
        return self.state

    def mark(self, event: str) -> None:
        """Records in `timing` the seconds from the run's start to `event`'s first occurrence."""
        self.timing.setdefault(event, time.perf_counter() - self.started)

    @property
    def pretrained(self) -> "PredictionWeights":
        """The weights the run started from, as the predictions read a state."""
        return PredictionWeights(self.initial["params"], self.initial["batch_stats"])

    def _fresh_state(self, variables: dict) -> TrainState:
        return fresh_state(self.config, self.tx, variables)

    def _new_metrics(self) -> ProtocolMetrics:
        c = self.config
        return ProtocolMetrics(exclude_ids(c), c.eval.min_depth, c.eval.max_depth,
                               panoptic_gt=panoptic_ground_truth(c))

    def _compile_first_step(self, variables: dict, hw_s: tuple[int, int]) -> None:
        step = self.stage_step(0)
        hw = self.streams[0].hw
        shapes = (jax.eval_shape(self._fresh_state, variables),
                  abstract_batch(self.batching.batch_spec(self.config, hw, hw_s)))
        if self.config.adapt.asynchronous:  # compiled beside the first predictions
            self.deferred_compile = (step, shapes)
        else:
            log.info("compiling the update step (%dx%d target, %dx%d source)", *hw, *hw_s)
            step.compile_ahead(*shapes)
            self.mark("update_step_compiled_s")

    def stage_step(self, index: int) -> compiled.Step:
        """The update step of stage `index` (its own EMA alpha), built once."""
        if index not in self._steps:
            self._steps[index] = stage_update_step(
                self.config, self.net, self.tx, self.stages[index],
                program_folder=program_cache.default_folder(), mix_labels=self.batching.mix_labels)
        return self._steps[index]

    @property
    def stage(self) -> StageConfig:
        return self.stages[self.stage_index]

    @property
    def stream(self) -> StageStream:
        return self.streams[self.stage_index]

    # -------------------------------------------------------------------------- one frame

    def read_frame(self, i: int) -> Sample | None:
        """Frame `i` of the current stage at its feed size; None (recorded in `skipped`) when it
        cannot be used."""
        try:
            return checked_sample(resize_sample(self.stream.dataset[i], self.stream.hw), i)
        except BadFrameError as e:
            log.warning("skipping frame %d: %s", i, e)
            self.skipped.append(str(e))
            return None

    def predict(self, state: "TrainState | PredictionWeights", sample: Sample) -> dict:
        """The jitted prediction of the online frame by `state`'s EMA model (with the camera
        motion to the previous frame), on the host, timed."""
        t = time.perf_counter()
        out = jax.device_get(self.frame_predict(state.ema_params, state.batch_stats,
                                                sample.frames))
        self.timing["prediction_s"].append(time.perf_counter() - t)
        return {k: v[0] for k, v in out.items()}

    def record(self, sample: Sample, i: int, out: dict, *, lock: threading.Lock | None = None,
               **point: Any) -> None:
        """What every adapted frame gets, whichever driver predicted it: protocol 1 scores the
        EMA model's prediction `out` (before any update on the frame), the target buffer is
        offered the frame (under `lock` where another thread samples it), and the frame's point
        goes on the curve (running metrics, `point`'s entries, the buffer's size)."""
        self.p1.update(out, sample)
        if self.target_buffer is not None:
            item = self.batching.target_item(sample, self.streams[0].hw, self.config)
            domain = sample.domain or self.stage.target.domain or "target"
            with lock if lock is not None else contextlib.nullcontext():
                self.target_buffer.maybe_add(item, out["features"], domain=domain)
        entry = {"frame": i, **{k: self.p1.result().get(k) for k in ("miou", "pq", "abs_rel")}}
        if len(self.stages) > 1:
            entry["stage"] = self.stage_index
        entry.update(point)
        if self.target_buffer is not None:
            entry["buffer"] = len(self.target_buffer)
        self.curve.append(entry)

    # ------------------------------------------------------------------- checkpoints

    def host_state(self) -> dict:
        """Everything but the train state that a checkpoint holds."""
        host = {"method": self.method, "n_frames": self.n_frames, "stage": self.stage_index,
                "position": self.position, "p1": self.p1.state_dict(), "curve": self.curve,
                "skipped": self.skipped, "finished": self.finished}
        for name in ("source_buffer", "target_buffer", "schedule"):
            if getattr(self, name) is not None:
                host[name] = getattr(self, name).state_dict()
        return host

    def checkpoint(self, tag: int, *, state: TrainState | None = None,
                   lock: threading.Lock | None = None) -> None:
        """Saves the whole run as it is now, as checkpoint number `tag`; the asynchronous mode
        passes the published `state` and the `lock` of the buffers."""
        with lock if lock is not None else contextlib.nullcontext():
            host = self.host_state()
        save_run(self.ckpt_root, tag, self.state if state is None else state, host,
                 keep=self.config.adapt.keep_checkpoints)

    def restore(self) -> None:
        """Continues from the newest checkpoint under `ckpt_root`, if there is one."""
        path = latest_run(self.ckpt_root)
        if path is None:
            log.info("no checkpoint under %s: starting from the beginning", self.ckpt_root)
            return
        self.state, host = load_run(path, self.state)
        if host.get("method") != self.method or host.get("n_frames") != self.n_frames:
            raise CheckpointError(f"checkpoint {path} belongs to another run (method "
                                  f"{host.get('method')!r}, {host.get('n_frames')} frames)")
        self.stage_index, self.position = int(host["stage"]), int(host["position"])
        self.p1.load_state_dict(host["p1"])
        self.curve, self.skipped, self.finished = host["curve"], host["skipped"], host["finished"]
        for name in ("source_buffer", "target_buffer", "schedule"):
            if getattr(self, name) is not None and name in host:
                getattr(self, name).load_state_dict(host[name])
        log.info("resumed from %s at stage %d, frame %d", path, self.stage_index, self.position)

    # ------------------------------------------------------------------ stages, results

    def finish_stage(self, p2: dict) -> None:
        """Closes the current stage with its protocol 2 and moves on (checkpointed at the next
        stage's start)."""
        self.finished.append({"domain": self.stage.target.domain, "frames": self.stream.frames,
                              "protocol_1": self.p1.result(), "protocol_2": p2})
        self._steps.pop(self.stage_index, None)  # its compiled program is not needed again
        self.stage_index, self.position = self.stage_index + 1, 0
        self.p1 = self._new_metrics()
        if self.stage_index < len(self.stages):
            self.checkpoint(int(self.offsets[self.stage_index]))

    def check_some_frame_adapted(self) -> None:
        """UserError when the current stage's adapted frames were all skipped."""
        if self.p1.frames:
            return
        domain = self.stage.target.domain
        first = self.skipped[0] if self.skipped else "no reason recorded"
        raise UserError(f"the target stream{f' ({domain})' if domain else ''} had no usable frame "
                        f"among its {self.stream.adapt_frames} adapted frames "
                        f"({len(self.skipped)} skipped; the first: {first})")

    def update_counts(self) -> dict:
        """`updates` and `update_fraction` (of the usable adapted frames) of a run whose schedule
        is not the default one update per frame; nothing otherwise, so that the default
        metrics.json stays what it was."""
        s = self.schedule
        if s is None or (s.is_default and not self.config.adapt.asynchronous):
            return {}
        return {"updates": s.updates, "update_fraction": s.updates / s.frames if s.frames else None}

    def metrics(self, p3: dict | None) -> dict:
        """The metrics object of the run: the last stage's protocols 1 and 2, protocol 3, buffers."""
        last, sb, tb = self.finished[-1], self.source_buffer, self.target_buffer
        metrics = {
            "method": self.method, "frames": self.n_frames, "skipped_frames": len(self.skipped),
            "rejected_updates": int(self.state.rejected),
            "protocol_1": last["protocol_1"], "protocol_2": last["protocol_2"], "protocol_3": p3,
            "buffer_bytes": {"source": sb.nbytes if sb else 0, "target": tb.nbytes if tb else 0},
            "target_buffer_size": len(tb) if tb else 0,
        }
        if tb is not None:
            metrics["target_buffer_domains"] = tb.domain_counts()
        if len(self.stages) > 1:
            metrics["stages"] = self.finished
        metrics.update(self.update_counts())
        return metrics

    def interrupted_metrics(self) -> dict:
        """What an interrupted run has measured: protocol 1 of the current stage so far."""
        return {"method": self.method, "frames": self.n_frames, "interrupted": True,
                "stage": self.stage_index, "position": self.position,
                "skipped_frames": len(self.skipped), "protocol_1": self.p1.result(),
                "protocol_2": None, "protocol_3": None, **self.update_counts()}

    def timing_summary(self) -> dict:
        """This process's timings (a resumed run times only its own frames): medians of the
        separate predictions and of the updates in milliseconds (the first call of each, which
        compiles, left out and given as `*_first_ms`), their counts, and in the asynchronous mode
        how late the main thread took frames, how many the worker missed, and the start: seconds
        from the run's start to its first prediction and to its first update, and how many frames
        were predicted before that update. Both modes: seconds from the run's start to the end of
        the first stage's update-step compile and to the train state's (and source buffer's)
        construction (None when this process did neither, e.g. a resumed run)."""
        t, adapt = self.timing, self.config.adapt
        first = lambda seconds: 1000.0 * seconds[0] if seconds else None
        out = {"method": self.method, "schedule": adapt.schedule.kind,
               "asynchronous": adapt.asynchronous, "fps": adapt.fps,
               "prediction_ms": _warm_median_ms(t["prediction_s"]),
               "prediction_first_ms": first(t["prediction_s"]),
               "predictions": len(t["prediction_s"]),
               "update_ms": _warm_median_ms(t["update_s"]), "update_first_ms": first(t["update_s"]),
               "updates_timed": len(t["update_s"]), "device": str(jax.devices()[0].device_kind),
               "update_step_compiled_s": t.get("update_step_compiled_s"),
               "state_built_s": t.get("state_built_s")}
        if adapt.asynchronous:
            lags = t["lag_s"]
            out.update(lag_ms_median=_median_ms(lags),
                       lag_ms_max=1000.0 * max(lags) if lags else None,
                       late_frames=sum(1 for v in lags if v > 0), displaced_frames=t["displaced"],
                       first_prediction_s=t.get("first_prediction_s"),
                       first_update_s=t.get("first_update_s"),
                       predicted_before_first_update=t.get("predicted_before_first_update"))
        return out


def fresh_state(config: Config, tx: optax.GradientTransformation, variables: dict) -> TrainState:
    """The train state an online run starts from (the configured trainable modules, its key)."""
    adapt = config.adapt
    return create_train_state(variables, tx=tx, trainable=adapt.trainable.modules(),
                              key=jax.random.PRNGKey(config.seed),
                              motion_window=adapt.motion_gate.window)


def stage_update_step(config: Config, net: CoDEPSNet, tx: optax.GradientTransformation,
                      stage: StageConfig, *, program_folder: Path | None = None,
                      mix_labels: MixLabels = ema_pseudo_labels) -> compiled.Step:
    """The update step of one stage (its own EMA alpha), donating its state in every mode (the
    asynchronous mode's predictions read a copy of the weights, `_prediction_weights`)."""
    stage_adapt = dataclasses.replace(
        config.adapt, ema=dataclasses.replace(config.adapt.ema, alpha=stage.ema_alpha))
    return make_update_step(net, tx, stage_adapt, config.losses, config.eval,
                            program_folder=program_folder, mix_labels=mix_labels)


def make_update_step(net: CoDEPSNet, tx: optax.GradientTransformation, adapt: AdaptConfig,
                     losses: LossesConfig, post: EvalConfig, *,
                     program_folder: Path | None = None,
                     mix_labels: MixLabels = ema_pseudo_labels) -> compiled.Step:
    """The adaptation step as the online run calls it (`compiled.Step`: compiled once, ahead of
    its first call or by it), donating the state it is called with (its buffers become the new
    state's). With a `program_folder` the lowered step is kept there and a warm start does not
    trace it; `tx` must then be `make_optimizer(adapt.lr)`, as everywhere here: the key names the
    configuration, not `tx`."""
    if mix_labels is ema_pseudo_labels:
        fn = functools.partial(adaptation.adapt_step, net=net, tx=tx, adapt=adapt, loss=losses,
                               post=post)
    else:
        fn = functools.partial(adaptation.adapt_step, net=net, tx=tx, adapt=adapt, loss=losses,
                               post=post, mix_labels=mix_labels)
    program = None
    if program_folder is not None:
        # what the trace reads besides the arguments and the code
        rule = f"{mix_labels.__module__}.{mix_labels.__qualname__}"
        program = (f"adapt_step net={net!r} adapt={adapt!r} losses={losses!r} eval={post!r} "
                   f"donate=True mix_labels={rule}", Path(program_folder))
    return compiled.Step(fn, donate=True, program=program)


class PredictionWeights(NamedTuple):
    """What a prediction reads of a train state: the (EMA) parameters and batch statistics."""

    ema_params: dict
    batch_stats: dict


def _prediction_weights(state: "TrainState | PredictionWeights") -> PredictionWeights:
    """A copy of what the predictions read of a train state, in buffers of its own: the next
    update donates the state's (the asynchronous mode's worker shows this to the main thread).
    The pretrained weights, which no update donates, are shown as they are."""
    if isinstance(state, PredictionWeights):
        return state
    return PredictionWeights(*jax.tree.map(jnp.copy, (state.ema_params, state.batch_stats)))


def feature_dim(net: CoDEPSNet) -> int:
    """The size of the pooled encoder features (the target buffer's similarity vectors): the
    channels of the encoder's last stage."""
    return feature_channels(net.encoder_depth)[-1]


# ---------------------------------------------------------------------- a stage, frame by frame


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


def _adapt_stage(run: OnlineRun, tb: plots.TensorBoardLogger, signals: _CaughtSignals,
                 show_progress: bool, clock: asynchronous.Clock) -> None:
    """The current stage from `run.position` on: its stream's adapted part frame by frame, then
    protocol 2 on the rest; the run moves on to the next stage."""
    config, n_stages = run.config, len(run.stages)
    step = run.stage_step(run.stage_index) if config.adapt.updates else None
    bar = tqdm(total=run.stream.adapt_frames, initial=run.position, desc=f"{run.method}: adapt"
               + (f" (stage {run.stage_index + 1}/{n_stages})" if n_stages > 1 else ""),
               dynamic_ncols=True, disable=not show_progress)
    if config.adapt.updates and config.adapt.asynchronous:
        driver = _Asynchronous(run, step, tb, bar, clock)
    else:
        driver = _Synchronous(run, step, tb, bar)
    try:
        _frames(run, driver, signals, bar)
    finally:
        driver.close()
        bar.close()
    run.check_some_frame_adapted()
    # Protocol 2 of this stage: the frozen adapted (EMA) model on the rest of its stream.
    ds, n_total, n_adapt, hw = run.stream
    p2 = evaluate(run.net, run.state.ema_params, run.state.batch_stats, Resized(ds, hw), config,
                  indices=range(n_adapt, n_total), predict_fn=run.predict_fn,
                  desc=f"{run.method}: protocol 2", skipped=run.skipped)
    run.finish_stage(p2)


def _frames(run: OnlineRun, driver: "_Synchronous | _Asynchronous", signals: _CaughtSignals,
            bar) -> None:
    """The stage's adapted frames from `run.position` on: each is awaited, read (a bad one is
    skipped) and handed to the driver; every `adapt.checkpoint_every` frames, at the stage's end
    and on a signal the run is checkpointed (one save per frame: a signal at a scheduled frame
    reuses that checkpoint; an asynchronous start skips the scheduled saves while its update
    step compiles), and a signal then stops the run."""
    n_adapt, every = run.stream.adapt_frames, run.config.adapt.checkpoint_every
    while run.position < n_adapt:
        i = run.position
        driver.arrive(i)
        run.position += 1
        tag = int(run.offsets[run.stage_index]) + run.position
        sample = run.read_frame(i)
        if sample is not None:
            driver.frame(sample, i)
        bar.update(1)
        stopping = signals.received is not None
        if run.position % every == 0 or run.position == n_adapt or stopping:
            driver.save(tag, last=stopping or run.position == n_adapt)
        if run.monitor is not None:
            run.monitor(tag)
        if stopping:
            raise _Stop()


class _Synchronous:
    """Each frame predicted, scored, offered to the target buffer and (as the schedule says)
    updated on, one after the other: the run is a deterministic function of its inputs.

    On an updated frame protocol 1 scores the step's own prediction: the EMA model before the
    update, the quantity the jitted prediction computes, without a second encoder pass. Without
    updates ("only source") the frame is scored on the evaluation's prediction."""

    lock = None

    def __init__(self, run: OnlineRun, step: compiled.Step | None, tb: plots.TensorBoardLogger,
                 bar):
        self.run, self.step, self.tb, self.bar = run, step, tb, bar
        self.t0, self.done = time.perf_counter(), 0

    def arrive(self, i: int) -> None:
        """Frames are taken as fast as they are processed."""

    def frame(self, sample: Sample, i: int) -> None:
        run = self.run
        self.done += 1
        if not run.config.adapt.updates:
            out = jax.device_get(run.predict_fn(run.state.ema_params, run.state.batch_stats,
                                                sample.frames[1][None]))
            run.record(sample, i, {k: v[0] for k, v in out.items()})
            return
        out, updated = self._update_or_predict(sample, i)
        point = {} if run.schedule.is_default else {"updated": updated}
        if updated:
            point.update(loss=float(out["loss"]), gated=bool(out["gated"]))
        run.record(sample, i, out, **point)
        if updated and i % run.config.adapt.log_every == 0:
            tag = int(run.offsets[run.stage_index]) + run.position
            self.tb.scalars(tag, {k: float(out[k]) for k in
                                  ("loss", "photometric", "ce_source", "ce_mix")})
            fps = self.done / max(time.perf_counter() - self.t0, 1e-9)
            self.bar.set_postfix(fps=f"{fps:.2f}", loss=f"{float(out['loss']):.3f}",
                                 buf=len(run.target_buffer))

    def _update_or_predict(self, sample: Sample, i: int) -> tuple[dict, bool]:
        """The step's host outputs on a frame the schedule updates, else the prediction's."""
        run = self.run
        pred = signal = None
        if run.schedule.needs_signal:  # the novelty needs the frame's features before deciding
            pred = run.predict(run.state, sample)
            signal = novelty(pred["features"], run.target_buffer.features)
        if not run.schedule.decide(i, signal):
            return (pred if pred is not None else run.predict(run.state, sample)), False
        batch = run.batching.assemble_batch(sample, run.target_buffer, run.source_buffer,
                                            run.config)
        t = time.perf_counter()
        run.state, out = self.step(run.state, batch)
        out = jax.device_get(out)
        run.timing["update_s"].append(time.perf_counter() - t)
        if not out["accepted"]:
            log.warning("frame %d: non-finite loss or gradient, update rejected", i)
        return out, True

    def save(self, tag: int, last: bool) -> None:
        self.run.checkpoint(tag, state=self.run.state)

    def close(self) -> None:
        pass


class _Asynchronous:
    """Frames taken as they arrive (`adapt.fps` on the clock): the main thread predicts each with
    the newest published parameters, scores it and offers it to the target buffer and to the
    update worker, which updates on the newest frame it can take. The buffers are touched under
    one lock (the worker samples them). A step still to compile (`run.deferred_compile`)
    compiles in a thread of its own once the first frame is predicted; the worker takes its
    first frame when it is ready, and frames keep being predicted meanwhile."""

    def __init__(self, run: OnlineRun, step: compiled.Step, tb: plots.TensorBoardLogger, bar,
                 clock: asynchronous.Clock):
        self.run, self.step, self.tb, self.bar = run, step, tb, bar
        self.lock = threading.Lock()
        self.compiling: threading.Thread | None = None
        self.ready = None if run.deferred_compile is None else threading.Event()
        self.worker = asynchronous.UpdateWorker(
            self._update, run.state if run.state is not None else run.pretrained,
            queue_size=run.config.adapt.queue_size, ready=self.ready, show=_prediction_weights)
        self.arrivals = asynchronous.Arrivals(run.config.adapt.fps, clock)
        self.first, self.t0, self.done = run.position, time.perf_counter(), 0
        self.save_pending = False
        self.frames_before, self.updates_before = run.schedule.frames, run.schedule.updates
        self.worker.start()

    def _update(self, state: TrainState, sample: Sample):  # the worker thread
        run = self.run
        if run.deferred_compile is not None:
            raise RuntimeError("compiling the update step failed (see the log)")
        with self.lock:
            batch = run.batching.assemble_batch(sample, run.target_buffer, run.source_buffer,
                                                run.config)
        t = time.perf_counter()
        state, out = self.step(state, batch)
        out = jax.device_get({k: out[k] for k in ("loss", "accepted", "gated")})
        if "first_update_s" not in run.timing:
            run.mark("first_update_s")
            run.timing["predicted_before_first_update"] = len(run.timing["prediction_s"])
        return state, dict(out, seconds=time.perf_counter() - t)

    def _compile_deferred(self) -> None:  # the compiling thread
        step, shapes = self.run.deferred_compile
        log.info("compiling the update step beside the predictions")
        try:
            step.compile_ahead(*shapes)
            self.run.mark("update_step_compiled_s")
            self.worker.publish(self.run.ensure_state())  # the updates start from it
        except Exception:  # the worker's first update reports it; the main thread raises it
            log.exception("compiling the update step failed")
        else:
            self.run.deferred_compile = None
        self.ready.set()

    def arrive(self, i: int) -> None:
        self.run.timing["lag_s"].append(self.arrivals.wait(i - self.first))

    def frame(self, sample: Sample, i: int) -> None:
        run = self.run
        version, weights = self.worker.shown()
        out = run.predict(weights, sample)
        run.mark("first_prediction_s")
        if run.deferred_compile is not None and self.compiling is None:
            host_memory.trim()  # what the prediction's compile freed, before the step's compile
            # not a daemon: a process whose stream ends before the compile does waits for it at
            # exit (XLA aborts the process when a compiling thread is killed at shutdown)
            self.compiling = threading.Thread(target=self._compile_deferred,
                                              name="compile-update-step")
            self.compiling.start()
        run.record(sample, i, out, lock=self.lock, updates=version)
        if not self.worker.offer(sample):
            run.timing["displaced"] += 1
        self.done += 1
        self._save_if_paused()
        if i % run.config.adapt.log_every == 0:
            fps = self.done / max(time.perf_counter() - self.t0, 1e-9)
            self.bar.set_postfix(fps=f"{fps:.2f}", updates=version, buf=len(run.target_buffer))

    def _count(self) -> None:  # the schedule's counters, as checkpoints and metrics report them
        self.run.schedule.frames = self.frames_before + self.done
        self.run.schedule.updates = self.updates_before + self.worker.published()[0]

    def save(self, tag: int, last: bool) -> None:
        """Checkpoints the newest published state. At the end (or a signal): once the running
        update has finished and the worker stopped. A scheduled save pauses the worker and is
        written at the first frame at which no update runs (`_save_if_paused`; the next update
        donates the state, and the predictions do not wait for the running one); one while the
        update step still compiles is skipped, so that the train state is not built on top of
        the compile's working set for it (the next scheduled save, or a signal's, is written)."""
        run = self.run
        if last:
            self.worker.stop()
            self.save_pending = False
            self._count()
            run.checkpoint(tag, state=self._train_state(self.worker.published()[1]),
                           lock=self.lock)
        elif run.state is None:
            log.info("frame %d: no checkpoint while the update step compiles", run.position)
        else:
            self.save_pending = True
            self.worker.pause()
            self._save_if_paused()

    def _save_if_paused(self) -> None:
        """The pending scheduled save, as checkpoint of the frames consumed so far, once the
        worker has paused between two updates; it resumes then."""
        run = self.run
        if not (self.save_pending and self.worker.paused()):
            return
        try:
            self._count()
            run.checkpoint(int(run.offsets[run.stage_index]) + run.position,
                           state=self._train_state(self.worker.published()[1]), lock=self.lock)
        finally:
            self.save_pending = False
            self.worker.resume()

    def _train_state(self, published) -> TrainState:
        """The published state, or the run's fresh one while only the pretrained weights are
        published (the step still compiling)."""
        return published if isinstance(published, TrainState) else self.run.ensure_state()

    def close(self) -> None:
        run = self.run
        if self.compiling is not None and self.compiling.is_alive():
            log.warning("the stream ended before the update step compiled: no update was made; "
                        "the process ends once the compile has")
        self.worker.stop()
        run.state = self._train_state(self.worker.published()[1])
        self._count()
        run.timing["update_s"].extend(info["seconds"] for info in self.worker.infos)
        for n, info in enumerate(self.worker.infos):
            if not info["accepted"]:
                log.warning("update %d: non-finite loss or gradient, update rejected", n)
            elif n % run.config.adapt.log_every == 0:
                self.tb.scalars(int(run.offsets[run.stage_index]) + n, {"loss": float(info["loss"])})


# ------------------------------------------------------------------------------------- files


def _protocol_3(run: OnlineRun, source_val) -> dict | None:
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


def _median_ms(seconds: list) -> float | None:
    return 1000.0 * statistics.median(seconds) if seconds else None


def _warm_median_ms(seconds: list) -> float | None:
    """The median without the first call, which compiles (or loads the compiled program)."""
    return _median_ms(seconds[1:] if len(seconds) > 1 else seconds)


def _write_outputs(out_dir: Path, run: OnlineRun, metrics: dict,
                   tb: plots.TensorBoardLogger) -> None:
    """metrics.json, table.md, curve.png, curve.jsonl, timing.json, the last TensorBoard scalars,
    pictures of the last stage's protocol-2 frames and the adapted (EMA) model."""
    ema, stats = run.state.ema_params, run.state.batch_stats
    tb.scalars(run.n_frames, {f"{p}/{k}": metrics[p][k]
                              for p in ("protocol_1", "protocol_2", "protocol_3")
                              for k in ("miou", "pq", "abs_rel")
                              if metrics[p] and metrics[p].get(k) is not None})
    tb.close()
    plots.write_report(out_dir, {run.method: metrics}, {run.method: run.curve}, metrics=metrics)
    tables.write_metrics(out_dir / "timing.json", run.timing_summary())
    with open(out_dir / "curve.jsonl", "w") as f:
        for point in run.curve:
            f.write(json.dumps(point) + "\n")
    ds, n_total, n_adapt, hw = run.streams[-1]
    _write_pictures(out_dir, run.initial, ema, stats, ds, hw, n_adapt, n_total, run.predict_fn)
    save_model(out_dir / "adapted", {"params": ema, "batch_stats": stats}, architecture_of(run.net))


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
