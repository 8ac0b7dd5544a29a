"""Pretraining on the labelled source domain: batches of triplets + panoptic targets -> jitted step."""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from tqdm import tqdm

from codeps_jax.config import Config, dump_config, to_dict
from codeps_jax.data.feed import check_size, open_data
from codeps_jax.data.sample import resize_sample
from codeps_jax.errors import BadFrameError, CheckpointError, UserError
from codeps_jax.files.checkpoint import architecture_of, check_variables, save_model
from codeps_jax.files.run_state import latest_run, load_run, save_run
from codeps_jax.method import pretraining
from codeps_jax.method.state import create_train_state, make_optimizer
from codeps_jax.models.codeps import CoDEPSNet
from codeps_jax.online.batches import panoptic_targets
from codeps_jax.runtime import distributed

log = logging.getLogger("codeps_jax")


def build_net(config: Config) -> CoDEPSNet:
    m = config.model
    return CoDEPSNet(encoder_depth=m.encoder_depth, pose_encoder_depth=m.pose_encoder_depth,
                     num_classes=m.num_classes, thing_mask=m.thing_mask)


def _keys(config: Config) -> tuple[jax.Array, jax.Array]:
    return tuple(jax.random.split(jax.random.PRNGKey(config.seed)))  # (init, train state)


def initial_variables(config: Config) -> dict:
    """The random initialisation `pretrain` starts from when it is given no variables."""
    return build_net(config).init(_keys(config)[0])


def training_example(sample, config: Config, *, warm_start: bool = False) -> dict[str, np.ndarray]:
    """One labelled sample -> the arrays `pretrain_step` reads (panoptic targets included); with
    `warm_start` also those the warm start's supervised terms with a weight > 0 read."""
    if sample.semantic is None:
        raise UserError(f"pretraining needs labelled source frames; {sample.name!r} has none")
    t = panoptic_targets(sample, config)
    example = {"frames": sample.frames, "k": np.asarray(sample.intrinsics, np.float32),
               "semantic": sample.semantic, "semantic_weights": t["semantic_weights"],
               "center": t["center"], "center_weights": t["center_weights"],
               "offset": t["offset"], "offset_weights": t["offset_weights"]}
    if warm_start and config.pretrain.loss_weights.depth_supervised > 0:
        if sample.depth is None:
            raise UserError(f"pretrain.loss_weights.depth_supervised > 0 needs source frames with "
                            f"true depth; {sample.name!r} has none")
        example["depth"] = np.asarray(sample.depth, np.float32)
    if warm_start and config.pretrain.loss_weights.pose_supervised > 0:
        if sample.motion is None:
            raise UserError(f"pretrain.loss_weights.pose_supervised > 0 needs source frames with "
                            f"known camera motion; {sample.name!r} has none")
        example["motion"] = np.asarray(sample.motion, np.float32)
    return example


def warm_start_steps(config: Config) -> int:
    """How many of the `pretrain.steps` are the warm start's (0 without supervised terms)."""
    p = config.pretrain
    if p.loss_weights.depth_supervised <= 0 and p.loss_weights.pose_supervised <= 0:
        return 0
    return p.steps if p.supervised_steps is None else min(p.supervised_steps, p.steps)


def stack(examples: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


def _next_examples(indices, dataset, hw: tuple[int, int], config: Config, count: int,
                   warm_start: bool) -> tuple[list[dict], int]:
    """The next `count` training examples from the position stream `indices`, and how many frames
    were skipped as bad (reported) on the way."""
    examples, skipped = [], 0
    while len(examples) < count:
        i = next(indices)
        try:
            examples.append(training_example(resize_sample(dataset[i], hw), config,
                                             warm_start=warm_start))
        except BadFrameError as e:
            log.warning("pretrain: skipping %s", e)
            skipped += 1
    return examples, skipped


def _resume_key(config: Config) -> dict:
    """What a resumed run's config must share with the checkpoint's: all but the step count,
    the logging / checkpoint intervals and the process layout."""
    pretrain = dataclasses.replace(config.pretrain, steps=0, log_every=1, checkpoint_every=0)
    key = to_dict(dataclasses.replace(config, pretrain=pretrain))
    key.pop("distributed")
    return json.loads(json.dumps(key))  # as the JSON host state holds it


def _stream_start(config: Config, resumed: dict | None) -> tuple[int, int]:
    """(global stream position, positions of this process's part to pass over) that continue a
    resumed stream: `resumed` holds the checkpoint's start and each of its processes' count of
    drawn positions (skipped frames included). With the same number of processes the stream goes
    on exactly; with another, from the next global batch boundary after the furthest process
    (the same position unless frames were skipped)."""
    if resumed is None:
        return 0, 0
    start, consumed = resumed["start"], resumed["consumed"]
    if len(consumed) == jax.process_count():
        return start, consumed[jax.process_index()]
    old_bs = config.pretrain.batch_size // len(consumed)
    return start + max(-(-n // old_bs) for n in consumed) * config.pretrain.batch_size, 0


def _consumed(count: int) -> list[int]:
    """Every process's count of drawn stream positions (the same list on every process)."""
    if jax.process_count() == 1:
        return [count]
    from jax.experimental import multihost_utils

    return [int(n) for n in multihost_utils.process_allgather(np.asarray(count, np.int64))]


def pretrain(config: Config, out_dir: Path, *, dataset: Any = None, variables: dict | None = None,
             show_progress: bool = True, resume: bool = False) -> tuple[CoDEPSNet, dict]:
    """Pretrains all modules on the source set and writes a model checkpoint into `out_dir`.

    `variables` (e.g. a loaded checkpoint: a pretraining to continue, converted weights) replace
    the random initialisation; they must fit the config's architecture. With
    `pretrain.loss_weights.depth_supervised` / `pose_supervised` > 0 the first
    `pretrain.supervised_steps` steps are the warm start (`pretraining.warm_start_step`, not in the
    paper), the rest the paper's pretraining (`pretraining.pretrain_step`); each phase starts from a
    fresh optimizer state.

    In a multi-process run (`distributed.initialize` first) every process calls this with the
    same config and `variables`: each loads only its rows of each global batch
    (`distributed.source_positions`), the state lives on the global mesh, and process 0 alone
    shows progress and writes the files other than the model's.

    A resumable checkpoint (`run_state.save_run`: train state + step, phase, data stream position,
    history) goes to `out_dir/checkpoints` every `pretrain.checkpoint_every` steps and at the end
    of each phase. With `resume` the run continues from the newest one (`variables` are then
    ignored), ending as the uninterrupted run would; its config may differ from the checkpoint's
    only in `pretrain.steps` (not below the checkpoint's step, with the same phase at that step),
    the logging / checkpoint intervals and the process layout, else CheckpointError.

    Returns (net, variables). `out_dir` then holds `model/` + `architecture.json` (loadable by
    adapt / evaluate / predict), `config.yaml` and `pretrain_log.json` (loss per logged step).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)  # every process: orbax writes there from several
    dataset = dataset if dataset is not None else open_data(config.source, config.cache_dir)
    hw = config.source.hw or dataset[0].hw
    check_size(hw, "source")
    net = build_net(config)
    tx, state = _initial_state(net, config, hw, variables)
    main = distributed.is_main_process()
    phases = _phases(config)
    ckpt_root = out_dir / "checkpoints"
    done, resumed, history, seconds, phase_done = 0, None, [], 0.0, None
    if resume:
        state, done, resumed, history, seconds, phase_done = _restore(
            ckpt_root, state, config, len(dataset), phases)
    # this process's rows of each global batch; the same indices as one process loads, when one
    local_bs = distributed.local_batch_size(config.pretrain.batch_size)
    stream_start, drawn = _stream_start(config, resumed)  # drawn: positions this process drew
    feed = _Feed(dataset, hw, config, local_bs,
                 _positions(config, len(dataset), local_bs, stream_start, drawn))
    progress = _Progress(state, done, drawn, history)
    checkpoints = _Checkpoints(ckpt_root, config, len(dataset), stream_start, seconds)
    bar = tqdm(total=config.pretrain.steps, initial=done, desc="pretrain", dynamic_ncols=True,
               disable=not (show_progress and main))
    for phase in phases:
        if progress.done < phase.end:
            _run_phase(phase, progress, config=config, net=net, tx=tx, feed=feed,
                       checkpoints=checkpoints, bar=bar, resumed_phase=phase_done)
    bar.close()
    variables = _write_results(out_dir, config, net, progress, checkpoints.elapsed(), main=main)
    return net, variables


class _Phase(NamedTuple):
    """One phase of the pretraining: steps [start, end), each phase its own step and a fresh
    optimizer state."""

    name: str
    start: int
    end: int
    warm_start: bool  # the warm start's supervised terms (else the paper's pretraining)


def _phases(config: Config) -> list[_Phase]:
    """The phases that have steps: the warm start (steps [0, n_warm)) then the pretraining."""
    n_warm = warm_start_steps(config)
    phases = (_Phase("warm start", 0, n_warm, True),
              _Phase("pretrain", n_warm, config.pretrain.steps, False))
    return [p for p in phases if p.end > p.start]


def _initial_state(net: CoDEPSNet, config: Config, hw: tuple[int, int],
                   variables: dict | None) -> tuple[Any, Any]:
    """(optimizer, train state) that start the pretraining: from `variables` (checked against
    the architecture) or, when None, the seeded random initialisation at the feed size `hw`."""
    k_init, k_state = _keys(config)
    if variables is None:
        variables = net.init(k_init, hw)
    else:
        check_variables(net, variables, where="initial variables")
    tx = make_optimizer(config.pretrain.lr)
    state = create_train_state(variables, tx=tx, trainable=tuple(variables["params"]), key=k_state)
    return tx, state


def _positions(config: Config, size: int, local_bs: int, start: int, drawn: int) -> Iterator[int]:
    """This process's dataset positions of the seeded stream over `size` items, from global
    position `start`, the first `drawn` of them passed over (those a resumed run drew)."""
    return itertools.islice(distributed.source_positions(
        np.random.default_rng(config.seed), size, local_bs, jax.process_index(),
        jax.process_count(), start=start), drawn, None)


@dataclasses.dataclass
class _Progress:
    """Where the run stands: the train state, the steps done, the stream positions this process
    drew (skipped frames included) and the losses of the logged steps (one dict each)."""

    state: Any
    done: int
    drawn: int
    history: list[dict]


@dataclasses.dataclass(frozen=True)
class _Feed:
    """This process's part of the training stream: `local_bs` examples per step."""

    dataset: Any
    hw: tuple[int, int]
    config: Config
    local_bs: int
    indices: Iterator[int]

    def next_examples(self, warm_start: bool) -> tuple[list[dict], int]:
        """(this step's examples, frames skipped as bad on the way): `_next_examples`."""
        return _next_examples(self.indices, self.dataset, self.hw, self.config, self.local_bs,
                              warm_start)


@dataclasses.dataclass(frozen=True)
class _Checkpoints:
    """The run's resumable checkpoints under `root` and its clock: `seconds` a resumed run had
    taken before, counted on from when this is made."""

    root: Path
    config: Config
    dataset_size: int
    stream_start: int
    seconds: float
    t0: float = dataclasses.field(default_factory=time.perf_counter)

    def elapsed(self) -> float:
        """The run's seconds so far, a resumed run's earlier ones included."""
        return self.seconds + time.perf_counter() - self.t0

    def due(self, done: int, end: int) -> bool:
        """Whether a checkpoint follows step `done`: at a phase's `end` and every
        `pretrain.checkpoint_every` steps (0: at the ends only)."""
        every = self.config.pretrain.checkpoint_every
        return done == end or bool(every and done % every == 0)

    def save(self, progress: _Progress, phase: str) -> None:
        """Writes the train state and the host state `_restore` reads (every process: orbax
        synchronises them; each process's drawn count is gathered)."""
        host = {"config": _resume_key(self.config), "dataset_size": self.dataset_size,
                "step": progress.done, "phase": phase,
                "stream": {"start": self.stream_start, "consumed": _consumed(progress.drawn)},
                "history": progress.history, "seconds": self.elapsed()}
        save_run(self.root, progress.done, progress.state, host)


def _run_phase(phase: _Phase, progress: _Progress, *, config: Config, net: CoDEPSNet, tx: Any,
               feed: _Feed, checkpoints: _Checkpoints, bar: tqdm,
               resumed_phase: str | None) -> None:
    """Runs the steps of `phase` from `progress.done` to its end, updating `progress` and
    checkpointing as due; a phase not resumed mid-way (`resumed_phase`: the checkpoint's) starts
    from a fresh optimizer state."""
    step = pretraining.make_pretrain_step(net, tx, config.pretrain, config.losses,
                                          warm_start=phase.warm_start)
    state = progress.state
    if progress.done == phase.start or resumed_phase != phase.name:  # not one resumed mid-way
        state = state.replace(opt_state=tx.init(state.params))
    progress.state = step.place_state(state)
    bar.set_description(phase.name)
    run = None
    for it in range(progress.done, phase.end):
        examples, skipped = feed.next_examples(phase.warm_start)
        progress.drawn += len(examples) + skipped
        batch = step.shard_batch(stack(examples))
        if run is None:  # the processes start the phase together, each having compiled
            run = distributed.compiled_together(
                step.jitted, progress.state, batch, name=f"{phase.name} step",
                timeout_s=config.distributed.initialization_timeout_s)
        progress.state, terms = run(progress.state, batch)
        if it % config.pretrain.log_every == 0 or it == config.pretrain.steps - 1:
            _log_terms(it, terms, progress.history, bar)
        bar.update()
        progress.done = it + 1
        if checkpoints.due(progress.done, phase.end):
            checkpoints.save(progress, phase.name)


def _log_terms(it: int, terms: dict, history: list[dict], bar: tqdm) -> None:
    """Appends step `it`'s loss terms (fetched to floats) to `history` and shows the main ones."""
    terms = {k: float(v) for k, v in jax.device_get(terms).items()}
    history.append({"step": it, **terms})
    bar.set_postfix(loss=f"{terms['loss']:.3f}", ce=f"{terms['ce']:.3f}",
                    pe=f"{terms['photometric']:.3f}")


def _write_results(out_dir: Path, config: Config, net: CoDEPSNet, progress: _Progress,
                   elapsed: float, *, main: bool) -> dict:
    """Writes the model (every process: orbax synchronises them) and, on the main process,
    `config.yaml` and `pretrain_log.json`; returns the final variables on the host."""
    state = progress.state
    variables = jax.device_get({"params": state.params, "batch_stats": state.batch_stats})
    save_model(out_dir, variables, architecture_of(net))
    if main:
        (out_dir / "config.yaml").write_text(dump_config(config))
        (out_dir / "pretrain_log.json").write_text(json.dumps(
            {"steps": config.pretrain.steps, "seconds": elapsed, "rejected": int(state.rejected),
             "processes": jax.process_count(), "history": progress.history}, indent=1))
    return variables


def _restore(root: Path, state: Any, config: Config, size: int, phases: list) -> tuple:
    """(state, steps done, consumed positions, history, seconds, phase) from the newest
    checkpoint under `root`; CheckpointError when there is none or it is another run's."""
    path = latest_run(root)
    if path is None:
        raise CheckpointError(f"--resume: no pretraining checkpoint under {root}")
    state, host = load_run(path, state)
    if host.get("config") != _resume_key(config) or host.get("dataset_size") != size:
        theirs, ours = host.get("config") or {}, _resume_key(config)
        diff = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
        raise CheckpointError(
            f"checkpoint {path} belongs to another pretraining (differs in config sections "
            f"{diff or ['source dataset size']}); only pretrain.steps, pretrain.log_every, "
            "pretrain.checkpoint_every and the distributed section may change on --resume")
    done, phase = int(host["step"]), host["phase"]
    here = [name for name, start, end, _ in phases if start < done <= end]
    if here[:1] != [phase]:
        where = f"in phase {here[0]!r}" if here else "past the end"
        raise CheckpointError(f"checkpoint {path} is after step {done} of phase {phase!r}; "
                              f"pretrain.steps={config.pretrain.steps} puts that step {where}")
    log.info("resumed the pretraining from %s at step %d (%s)", path, done, phase)
    stream = {"start": int(host["stream"]["start"]),
              "consumed": [int(n) for n in host["stream"]["consumed"]]}
    return state, done, stream, host["history"], float(host["seconds"]), phase
