"""Typed, frozen configuration: YAML files under configs/ and dotted command-line overrides.

Keys follow the release's names where they mean the same thing. Loading checks every key and type:
an unknown key or a value of the wrong type is a `ConfigError` that names the dotted key.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any

import yaml

from codeps_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    encoder_depth: int = 101
    pose_encoder_depth: int = 18
    num_classes: int = 14
    thing_mask: bool = False


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """One dataset or stream. `kind` picks the loader (null: none); sizes are the feed size (H, W)."""

    kind: str | None = "synthetic"
    root: str | None = None
    split: str = "train"
    domain: str | None = None
    sequence: str | None = None
    num_frames: int | None = None
    height: int | None = None
    width: int | None = None
    seed: int = 0
    supersample: int = 1  # synthetic only: s x s rays averaged per pixel (odd; 1: no anti-aliasing)
    intrinsics: tuple[float, float, float, float] | None = None

    @property
    def hw(self) -> tuple[int, int] | None:
        if self.height is None or self.width is None:
            return None
        return (self.height, self.width)


@dataclasses.dataclass(frozen=True)
class ColorJitterConfig:
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.1


@dataclasses.dataclass(frozen=True)
class PhotometricConfig:
    num_scales: int = 5
    on_normalized: bool = False
    # How the target, the neighbours and the depth are shrunk for scales 1.. (each directly from
    # full resolution): "bilinear" (the release: torch F.interpolate, align_corners=False, no
    # antialiasing) or "area" (box-filter averaging).
    downscale: str = "bilinear"
    # true (the release): the losses see the colour-jittered frames the networks see; false: the
    # un-jittered frames (Monodepth2's convention).
    jittered_targets: bool = True


@dataclasses.dataclass(frozen=True)
class SemanticLossConfig:
    top_k: float = 0.2
    on_probabilities: bool = False


@dataclasses.dataclass(frozen=True)
class InstanceLossConfig:
    weighted: bool = True
    small_instance_area: int = 4096
    small_instance_weight: float = 3.0
    sigma: float = 8.0


@dataclasses.dataclass(frozen=True)
class LossesConfig:
    photometric: PhotometricConfig = PhotometricConfig()
    semantic_loss: SemanticLossConfig = SemanticLossConfig()
    instance_loss: InstanceLossConfig = InstanceLossConfig()


@dataclasses.dataclass(frozen=True)
class PretrainWeights:
    depth_recon: float = 10.0
    depth_smooth: float = 0.001
    semantic: float = 1.0
    center: float = 20.0
    offset: float = 0.1
    # Not in the paper: L1 of log depth against the source's true depth and L1 of the relative
    # poses against its true camera motion (sources that know them: the synthetic world).
    depth_supervised: float = 0.0
    pose_supervised: float = 0.0


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    steps: int = 1000
    batch_size: int = 6
    lr: float = 1e-4
    loss_weights: PretrainWeights = PretrainWeights()
    # With loss_weights.depth_supervised / pose_supervised > 0: the number of first steps that
    # use them (None: all). The remaining steps are the paper's pretraining, from a fresh
    # optimizer state, so that the model adaptation starts from was last trained on its loss.
    supervised_steps: int | None = None
    color_jitter: ColorJitterConfig = ColorJitterConfig()
    flip: bool = True
    log_every: int = 50
    # A resumable checkpoint (`pretrain --resume`) under OUT/checkpoints every this many steps and
    # at the end of each phase; 0: at the end of each phase only.
    checkpoint_every: int = 500


@dataclasses.dataclass(frozen=True)
class AdaptWeights:
    depth_recon: float = 10.0
    depth_smooth: float = 0.001
    semantic_source: float = 1.0
    semantic_mix: float = 1.0


@dataclasses.dataclass(frozen=True)
class BatchComposition:
    """Replay samples per update, beside the one online frame (the step takes exactly one)."""

    target_replay: int = 2
    source_replay: int = 2
    mixed: int = 2


@dataclasses.dataclass(frozen=True)
class TrainableConfig:
    """Which modules the adaptation updates (all others are frozen: no gradient, no moments)."""

    encoder: bool = False
    pose_encoder: bool = True
    depth_head: bool = True
    pose_head: bool = True
    semantic_head: bool = True
    instance_head: bool = False

    def modules(self) -> tuple[str, ...]:
        """The names of the trained modules, in field order (e.g. ("pose_encoder", ...))."""
        return tuple(m for m, on in dataclasses.asdict(self).items() if on)


@dataclasses.dataclass(frozen=True)
class EmaConfig:
    alpha: float = 0.99
    modules: tuple[str, ...] = ("semantic_head",)


@dataclasses.dataclass(frozen=True)
class MixingConfig:
    mode: str = "cutmix"  # cutmix | classmix | none
    rows: int = 2
    cols: int = 4
    num_cells: int = 2
    # Pseudo-labels of the pasted target pixels whose EMA confidence (max softmax) is below this
    # are ignored (255). 0 = every pasted pixel counts, as in the release (pixel weights 1).
    confidence_threshold: float = 0.0
    # Style transfer of each mix's source image to its target image (the paper's first step).
    histogram_matching: bool = True
    # true: the cells tile the image exactly; false: the release's cells, one pixel short on the
    # bottom and right (an exclusive bound used as an inclusive one).
    exact_cells: bool = True
    # true: pasted pixels that fall outside the target camera's view are ignored (label 255);
    # false: the release's black pixels with border-padded labels.
    ignore_out_of_view: bool = True


@dataclasses.dataclass(frozen=True)
class MotionGateConfig:
    enabled: bool = True
    window: int = 300
    factor: float = 10.0


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
    """Which online frames get an update; every frame is predicted, scored (protocol 1) and
    offered to the target buffer whatever the schedule.

    kind: "every_frame" (the paper: one update per frame), "every" (frames 0, k, 2k, ... of each
    stage, k = `every`), "budget" (a fraction `budget` of the frames, evenly spread) or
    "adaptive" (the same fraction, spent on the frames most novel to the target buffer: one minus
    the largest cosine similarity of the frame's pooled features to the stored ones, the quantity
    the buffer's admission compares with its threshold).
    """

    kind: str = "every_frame"
    every: int = 2
    budget: float = 0.5
    # adaptive: a frame is novel when its novelty reaches the (1 - budget) quantile of the last
    # `window` frames' novelties; an update is spent on it while credit (+budget per frame, -1
    # per update) is at least 1, and credit reaching `max_credit` spends one on the next frame
    # whatever its novelty, so that the fraction of updated frames stays near `budget`.
    window: int = 32
    max_credit: float = 3.0


@dataclasses.dataclass(frozen=True)
class AdaptConfig:
    updates: bool = True  # false: "only source" (the pretrained model, never updated)
    lr: float = 1e-4
    batch: BatchComposition = BatchComposition()
    loss_weights: AdaptWeights = AdaptWeights()
    trainable: TrainableConfig = TrainableConfig()
    ema: EmaConfig = EmaConfig()
    mixing: MixingConfig = MixingConfig()
    motion_gate: MotionGateConfig = MotionGateConfig()
    color_jitter: ColorJitterConfig = ColorJitterConfig()
    histogram_matching: bool = True  # source replay histogram-matched to the online frame
    # false (the release): each source frame matched on its own; true: the three frames of a
    # triplet matched as one stacked image, so they share one mapping and stay consistent.
    match_triplets_jointly: bool = False
    # Not in the paper: the last this many source-replay samples of each batch are not
    # histogram-matched (the source rehearsed in its own colours as well as in the target's);
    # 0: all matched, as in the paper and the release.
    unmatched_source_replay: int = 0
    adapt_fraction: float = 0.7
    checkpoint_every: int = 50
    keep_checkpoints: int = 2
    log_every: int = 10
    schedule: ScheduleConfig = ScheduleConfig()
    # true: the main thread predicts every frame with the newest published parameters while a
    # worker thread updates on the newest frame it can take (not reproducible: what is updated
    # depends on the timing); frames arrive at `fps` per second (None: as fast as they are
    # predicted); the worker's queue holds `queue_size` frames, the oldest giving way.
    asynchronous: bool = False
    fps: float | None = None
    queue_size: int = 1


@dataclasses.dataclass(frozen=True)
class ReplayBufferConfig:
    source_size: int = 300
    target_size: int = 300
    source_sampling: str = "rcs"  # rcs | random
    target_sampling: str = "diversity"  # diversity | random
    temperature: float = 0.01
    similarity_threshold: float = 0.95
    max_bytes: int | None = None


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    min_depth: float = 0.1
    max_depth: float = 80.0
    center_threshold: float = 0.1
    nms_kernel: int = 7
    top_k: int = 200
    exclude_classes: tuple[str, ...] = ()
    max_frames: int | None = None  # protocol 3: evaluate at most this many source-val frames
    # PQ ground truth: "panopticapi" (crowd regions ignored) or "release" (the release's panoptic
    # fusion of the ground-truth centre/offset maps).
    panoptic_ground_truth: str = "panopticapi"


@dataclasses.dataclass(frozen=True)
class StageConfig:
    """One target domain of a multi-domain run (S -> T1 -> T2); state and buffers carry over."""

    target: DataConfig = DataConfig()
    ema_alpha: float = 0.99


@dataclasses.dataclass(frozen=True)
class DistributedConfig:
    """Multi-process data-parallel pretraining (`jax.distributed`); the online adaptation is one
    process. The coordinator, process count and id are detected on SLURM, Open MPI and TPU pods
    when null; elsewhere give all three."""
    enabled: bool = False
    coordinator: str | None = None  # HOST:PORT of process 0's coordinator service
    num_processes: int | None = None
    process_id: int | None = None
    initialization_timeout_s: int = 300  # to join, and each phase to be compiled by all
    heartbeat_timeout_s: int = 100  # a process silent this long is dead: the others stop


@dataclasses.dataclass(frozen=True)
class Config:
    method: str = "codeps"
    seed: int = 0
    model: ModelConfig = ModelConfig()
    source: DataConfig = DataConfig(domain="source")
    source_val: DataConfig = DataConfig(domain="source", split="val")
    target: DataConfig = DataConfig(domain="target")
    stages: tuple[StageConfig, ...] = ()
    losses: LossesConfig = LossesConfig()
    pretrain: PretrainConfig = PretrainConfig()
    adapt: AdaptConfig = AdaptConfig()
    replay_buffer: ReplayBufferConfig = ReplayBufferConfig()
    eval: EvalConfig = EvalConfig()
    distributed: DistributedConfig = DistributedConfig()
    cache_dir: str | None = None

    def validate(self) -> "Config":
        """Checks values that the types alone do not (names the key in the error)."""
        checks = (_variant_checks(self) + _adapt_checks(self) + _pretrain_checks(self)
                  + _distributed_checks(self) + _buffer_size_checks(self))
        for key, ok in checks:
            if not ok:
                raise ConfigError(f"config key {key!r} has an invalid value: {_get(self, key)!r}")
        _check_combinations(self)
        return self


# ----------------------------------------------------------------------------- value checks
# Each returns (dotted key, whether its value is valid) pairs, in the order `validate` reports
# the first invalid one.


def _variant_checks(c: Config) -> list[tuple[str, bool]]:
    """The architecture and the method's variants: names from fixed sets, fractions in [0, 1]."""
    return [
        ("model.encoder_depth", c.model.encoder_depth in (18, 34, 50, 101)),
        ("model.pose_encoder_depth", c.model.pose_encoder_depth in (18, 34)),
        ("adapt.mixing.mode", c.adapt.mixing.mode in ("cutmix", "classmix", "none")),
        ("losses.photometric.downscale", c.losses.photometric.downscale in ("bilinear", "area")),
        ("eval.panoptic_ground_truth", c.eval.panoptic_ground_truth in ("panopticapi", "release")),
        ("adapt.mixing.confidence_threshold", 0.0 <= c.adapt.mixing.confidence_threshold <= 1.0),
        ("replay_buffer.source_sampling", c.replay_buffer.source_sampling in ("rcs", "random")),
        ("replay_buffer.target_sampling",
         c.replay_buffer.target_sampling in ("diversity", "random")),
        ("adapt.ema.alpha", 0.0 <= c.adapt.ema.alpha <= 1.0),
    ]


def _adapt_checks(c: Config) -> list[tuple[str, bool]]:
    """The online adaptation: batch composition, loss, checkpoints, schedule, asynchronous feed."""
    return [
        ("adapt.adapt_fraction", 0.0 < c.adapt.adapt_fraction <= 1.0),
        ("adapt.batch.source_replay", c.adapt.batch.source_replay >= 0),
        ("adapt.batch.target_replay", c.adapt.batch.target_replay >= 0),
        ("adapt.unmatched_source_replay",
         0 <= c.adapt.unmatched_source_replay <= c.adapt.batch.source_replay),
        ("adapt.batch.mixed", 0 <= c.adapt.batch.mixed <= c.adapt.batch.source_replay),
        ("losses.semantic_loss.top_k", 0.0 < c.losses.semantic_loss.top_k <= 1.0),
        ("adapt.checkpoint_every", c.adapt.checkpoint_every >= 1),
        ("adapt.schedule.kind",
         c.adapt.schedule.kind in ("every_frame", "every", "budget", "adaptive")),
        ("adapt.schedule.every", c.adapt.schedule.every >= 1),
        ("adapt.schedule.budget", 0.0 < c.adapt.schedule.budget <= 1.0),
        ("adapt.schedule.window", c.adapt.schedule.window >= 1),
        ("adapt.schedule.max_credit", c.adapt.schedule.max_credit >= 1.0),
        ("adapt.fps", c.adapt.fps is None or c.adapt.fps > 0),
        ("adapt.queue_size", c.adapt.queue_size >= 1),
    ]


def _pretrain_checks(c: Config) -> list[tuple[str, bool]]:
    """The pretraining: batch size, checkpoint interval, the warm start's weights and steps."""
    return [
        ("pretrain.batch_size", c.pretrain.batch_size >= 1),
        ("pretrain.checkpoint_every", c.pretrain.checkpoint_every >= 0),
        ("pretrain.loss_weights.depth_supervised", c.pretrain.loss_weights.depth_supervised >= 0),
        ("pretrain.loss_weights.pose_supervised", c.pretrain.loss_weights.pose_supervised >= 0),
        ("pretrain.supervised_steps",
         c.pretrain.supervised_steps is None or c.pretrain.supervised_steps >= 0),
    ]


def _distributed_checks(c: Config) -> list[tuple[str, bool]]:
    """The multi-process layout: coordinator HOST:PORT, process count and id, timeouts."""
    return [
        ("distributed.coordinator", c.distributed.coordinator is None
         or _is_host_port(c.distributed.coordinator)),
        ("distributed.num_processes",
         c.distributed.num_processes is None or c.distributed.num_processes >= 1),
        ("distributed.process_id", c.distributed.process_id is None
         or 0 <= c.distributed.process_id < (c.distributed.num_processes or 1 << 30)),
        ("distributed.initialization_timeout_s", c.distributed.initialization_timeout_s >= 1),
        ("distributed.heartbeat_timeout_s", c.distributed.heartbeat_timeout_s >= 1),
    ]


def _buffer_size_checks(c: Config) -> list[tuple[str, bool]]:
    """The replay buffers' capacities (at least one sample each)."""
    return [
        ("replay_buffer.target_size", c.replay_buffer.target_size >= 1),
        ("replay_buffer.source_size", c.replay_buffer.source_size >= 1),
    ]


def _check_combinations(c: Config) -> None:
    """ConfigError for valid values that do not go together (names the key and the other one)."""
    if (c.adapt.schedule.kind == "adaptive"
            and c.replay_buffer.target_sampling != "diversity"):
        raise ConfigError("config key 'adapt.schedule.kind' is 'adaptive', which scores "
                          "frames by the target buffer's diversity features; it needs "
                          "replay_buffer.target_sampling 'diversity', not "
                          f"{c.replay_buffer.target_sampling!r}")
    if c.adapt.asynchronous and c.adapt.schedule.kind != "every_frame":
        raise ConfigError("config key 'adapt.schedule.kind' must be 'every_frame' with "
                          "adapt.asynchronous: the worker updates on every frame it can take, "
                          f"got {c.adapt.schedule.kind!r}")
    for module in c.adapt.ema.modules:
        if module not in TrainableConfig.__dataclass_fields__:
            raise ConfigError(f"config key 'adapt.ema.modules' names unknown module {module!r}")


def _is_host_port(address: str) -> bool:
    host, sep, port = address.rpartition(":")
    return bool(sep and host and port.isdigit() and 0 < int(port) < 65536)


def _get(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


# ----------------------------------------------------------------------------- typed loading


def _coerce(tp: Any, value: Any, key: str) -> Any:
    """Returns `value` converted to type `tp`, or raises ConfigError naming `key`."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(arg, value, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"config key {key!r}: bad value {value!r}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"config key {key!r} must be a mapping, got {type(value).__name__}")
        return _from_dict(tp, value, key)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key {key!r} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"config key {key!r} must have {len(args)} entries, got {len(value)}")
        return tuple(_coerce(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"config key {key!r} must be true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"config key {key!r} must be an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"config key {key!r} must be a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"config key {key!r} must be a string, got {value!r}")
    raise ConfigError(f"config key {key!r}: unsupported type {tp}")


def _from_dict(cls: type, data: dict, prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for name, value in data.items():
        key = f"{prefix}.{name}" if prefix else str(name)
        if name not in fields:
            raise ConfigError(f"unknown config key {key!r} (known: {', '.join(sorted(fields))})")
        kwargs[name] = _coerce(hints[name], value, key)
    return cls(**kwargs)


def to_dict(config: Any) -> Any:
    """The config as plain YAML-able python values (tuples become lists)."""
    if dataclasses.is_dataclass(config):
        return {f.name: to_dict(getattr(config, f.name)) for f in dataclasses.fields(config)}
    if isinstance(config, (tuple, list)):
        return [to_dict(v) for v in config]
    return config


def yaml_error_line(error: yaml.YAMLError) -> str:
    """A YAML error in one line: what is wrong and where ("line 3, column 7: ..."), PyYAML's
    multi-line message folded."""
    mark = getattr(error, "problem_mark", None)
    problem = getattr(error, "problem", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    text = problem or " ".join(str(error).split())
    context = getattr(error, "context", None)
    return f"{where}{text}" + (f" ({context})" if context and problem else "")


def _parse_override(item: str) -> tuple[list[str], Any]:
    if "=" not in item:
        raise ConfigError(f"override {item!r} must look like KEY=VALUE (e.g. adapt.ema.alpha=0.9)")
    key, raw = item.split("=", 1)
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as e:
        raise ConfigError(f"override {item!r}: cannot parse value {raw!r}: {yaml_error_line(e)}") from None
    return key.strip().split("."), value


def merge_overrides(data: dict, overrides: typing.Sequence[str]) -> dict:
    """Applies dotted `KEY=VALUE` overrides (values parsed as YAML) to a nested dict copy."""
    import copy

    data = copy.deepcopy(data)
    for item in overrides:
        path, value = _parse_override(item)
        node = data
        for part in path[:-1]:
            child = node.get(part)
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                raise ConfigError(f"override {item!r}: {part!r} is not a mapping")
            node = child
        node[path[-1]] = value
    return data


def from_dict(data: dict | None, overrides: typing.Sequence[str] = ()) -> Config:
    data = merge_overrides(data or {}, overrides)
    return _from_dict(Config, data).validate()


def _deep_merge(base: dict, update: dict) -> dict:
    out = dict(base)
    for k, v in update.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_yaml(path: Path, _seen: tuple[Path, ...] = ()) -> dict:
    """A config file as a dict; a top-level `base: FILE` (relative to this file) is merged under it."""
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    if path.resolve() in _seen:
        raise ConfigError(f"config file {str(path)!r} includes itself through 'base'")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {str(path)!r} is not valid YAML: {yaml_error_line(e)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(path)!r} must hold a mapping at the top level")
    base = data.pop("base", None)
    if base is not None:
        if not isinstance(base, str):
            raise ConfigError(f"config key 'base' in {str(path)!r} must be a file name")
        data = _deep_merge(read_yaml(path.parent / base, _seen + (path.resolve(),)), data)
    return data


def load_config(path: str | Path | None, overrides: typing.Sequence[str] = ()) -> Config:
    """Reads a YAML config (or the defaults when `path` is None) and applies overrides."""
    data: dict = {}
    if path is not None:
        path = Path(path)
        data = read_yaml(path)
    try:
        return from_dict(data, overrides)
    except ConfigError as e:
        where = f" in {str(path)!r}" if path is not None else ""
        raise ConfigError(f"{e}{where}") from None


def dump_config(config: Config) -> str:
    return yaml.safe_dump(to_dict(config), sort_keys=False)
