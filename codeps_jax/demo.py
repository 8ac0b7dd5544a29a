"""The zero-download demo: render the synthetic world, pretrain (cached), adapt, compare, report."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import shutil
import time
from importlib import resources
from pathlib import Path
from typing import Sequence

from codeps_jax import online, report
from codeps_jax.config import Config, from_dict, load_config, to_dict
from codeps_jax.errors import CheckpointError

log = logging.getLogger("codeps_jax")

# The methods of the demo as overrides of one config: baselines and ablations are configurations
# of the same engine, never separate code.
METHODS: dict[str, tuple[str, ...]] = {
    "only_source": ("adapt.updates=false",),
    "codeps": (),
}
ABLATIONS: dict[str, tuple[str, ...]] = {
    "online_only": ("adapt.batch.target_replay=0", "adapt.batch.source_replay=0",
                    "adapt.batch.mixed=0"),
    "target_replay": ("adapt.batch.source_replay=0", "adapt.batch.mixed=0"),
    "no_mixing": ("adapt.mixing.mode=none",),
    # Not in the paper: source replay as is, not histogram-matched to the online frame (the
    # mixing's style transfer stays). On the synthetic world this matching costs source mIoU.
    "no_histogram_matching": ("adapt.histogram_matching=false",),
    "random_sampling": ("replay_buffer.source_sampling=random",
                        "replay_buffer.target_sampling=random"),
    "dacs_classmix": ("adapt.mixing.mode=classmix",),
    "guda": ("adapt.trainable.encoder=true", "adapt.mixing.mode=none"),
}


def packaged_config(name: str) -> Path:
    """Path of a YAML config shipped inside the package (codeps_jax/configs/NAME)."""
    return Path(str(resources.files("codeps_jax") / "configs" / name))


def method_config(config: Config, name: str, overrides: Sequence[str]) -> Config:
    return dataclasses.replace(from_dict(to_dict(config), overrides), method=name)


def pretrain_key(config: Config) -> str:
    """A short hash of everything that decides the pretrained model."""
    relevant = {k: to_dict(getattr(config, k)) for k in ("model", "source", "pretrain", "losses")}
    relevant["seed"] = config.seed
    return hashlib.sha256(json.dumps(relevant, sort_keys=True).encode()).hexdigest()[:12]


def pretrained_model(config: Config, cache: Path):
    """(net, variables), from the cache when the same pretraining was done before."""
    from codeps_jax.checkpoint import load_model
    from codeps_jax.pretrain import pretrain

    where = cache / "pretrained" / pretrain_key(config)
    if (where / "architecture.json").is_file():
        try:
            net, variables = load_model(where)
            log.info("using the cached pretrained model in %s", where)
            return net, variables
        except CheckpointError as e:
            log.warning("cached model unusable (%s); pretraining again", e)
    net, variables = pretrain(config, where)
    # the cache keeps the model; the resumable checkpoints of the finished pretraining (the
    # train state with its optimizer moments, hundreds of MB) are of no further use there
    shutil.rmtree(where / "checkpoints", ignore_errors=True)
    return net, variables


def run_demo(out: Path, cache: Path, *, full: bool = False, config_path: str | None = None,
             overrides: Sequence[str] = ()) -> dict:
    """Runs the demo and writes DIR/metrics.json ({method: metrics}), table.md and pictures."""
    t0 = time.perf_counter()
    path = config_path or packaged_config("synthetic_demo.yaml")
    config = load_config(path, overrides)
    config = dataclasses.replace(config, cache_dir=str(cache / "data"))
    net, variables = pretrained_model(config, cache)
    methods = dict(METHODS)
    if full:
        methods.update(ABLATIONS)
    results, curves = {}, {}
    for name, method_overrides in methods.items():
        cfg = method_config(config, name, method_overrides)
        metrics = online.adapt(cfg, net, variables, out / name, method=name)
        results[name] = metrics
        with open(out / name / "curve.jsonl") as f:
            curves[name] = [json.loads(line) for line in f]
    report.write_report(out, results, curves)
    table = report.format_table(results)
    print(table)
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s; report in {out} "
          f"(metrics.json, table.md, curve.png, <method>/before_after.png)")
    return results
