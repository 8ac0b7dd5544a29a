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

from codeps_jax.config import Config, load_config, to_dict
from codeps_jax.errors import CheckpointError
from codeps_jax.jobs import study
from codeps_jax.online import run as online
from codeps_jax.report import plots, tables

log = logging.getLogger("codeps_jax")

# The demo's arms besides "only source" (which every study runs) and those --full adds: the
# shipped ablation configs (configs/ablations/), as overrides of the demo's config: baselines and
# ablations are configurations of the same engine, never separate code.
DEMO_ARMS: tuple[str, ...] = ("codeps",)
FULL_ARMS: tuple[str, ...] = ("online_only", "target_replay", "no_mixing", "no_histogram_matching",
                              "random_sampling", "dacs_classmix", "guda")
DEMO_STREAMS = 5  # target streams (world seeds 0..4): the demo's intervals are over these


def packaged_config(name: str) -> Path:
    """Path of a YAML config shipped inside the package (codeps_jax/configs/NAME)."""
    return Path(str(resources.files("codeps_jax") / "configs" / name))


def pretrain_key(config: Config) -> str:
    """A short hash of everything that decides the pretrained model."""
    relevant = {k: to_dict(getattr(config, k)) for k in ("model", "source", "pretrain", "losses")}
    relevant["seed"] = config.seed
    return hashlib.sha256(json.dumps(relevant, sort_keys=True).encode()).hexdigest()[:12]


def pretrained_model(config: Config, cache: Path):
    """(net, variables), from the cache when the same pretraining was done before."""
    from codeps_jax.files.checkpoint import load_model
    from codeps_jax.jobs.pretrain import pretrain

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
             overrides: Sequence[str] = (), streams: int = DEMO_STREAMS) -> dict:
    """Runs only source and CoDEPS (with `full`, the ablations too) on `streams` target streams
    and writes DIR/study.json, table.md (means and paired differences with 95 % intervals),
    study.png, and for the first stream metrics.json ({method: metrics}) and curve.png."""
    t0 = time.perf_counter()
    path = config_path or packaged_config("synthetic_demo.yaml")
    arms = [study.shipped_arm(a) for a in (*DEMO_ARMS, *(FULL_ARMS if full else ()))]
    result = run_study_job(path, overrides, arms, [str(i) for i in range(streams)], out, cache)
    first = {r["arm"]: out / r["folder"] for r in result["runs"] if r["stream"] == "0"}
    results = {arm: json.loads((folder / "metrics.json").read_text()) for arm, folder in first.items()}
    curves = {arm: [json.loads(line) for line in open(folder / "curve.jsonl")]
              for arm, folder in first.items()}
    tables.write_metrics(out / "metrics.json", results)
    plots.plot_curve(curves, out / "curve.png")
    print(study.format_study_table(result))
    print(f"demo finished in {time.perf_counter() - t0:.0f} s; report in {out} (table.md, "
          f"study.json, study.png; the first stream's metrics.json and curve.png; each run under "
          f"runs/)")
    return result


def run_study_job(config_path: str | Path, overrides: Sequence[str], arms: Sequence[study.Arm],
                  streams: Sequence[str], out: Path, cache: Path, *,
                  pretrain_seeds: Sequence[int] = (0,),
                  stream_sets: Sequence[str] = ("target.seed={}",),
                  checkpoint: Path | None = None, keep_models: bool = False) -> dict:
    """`codeps-jax study`: the arms on every stream (see codeps_jax.jobs.study), each run an online
    adaptation of the pretrained model of its pretraining seed (made once per seed and cached,
    from the study's config with `seed` set to it) or of `checkpoint`.

    A finished run's resumable checkpoints are deleted (a study redoes an unfinished run from
    its start), and so is its adapted model unless `keep_models`: hundreds of MB a run, where a
    study has dozens of runs."""
    config = load_config(config_path, overrides)
    config = dataclasses.replace(config, cache_dir=str(cache / "data"))
    models: dict[int, tuple] = {}

    def model_of(seed: int):
        if seed not in models:
            if checkpoint is not None:
                from codeps_jax.files.checkpoint import load_model

                models[seed] = load_model(Path(checkpoint))
            else:
                models[seed] = pretrained_model(dataclasses.replace(config, seed=seed), cache)
        return models[seed]

    def adapt_run(cfg: Config, folder: Path, run: study.Run) -> dict:
        net, variables = model_of(run.pretrain_seed)
        shutil.rmtree(folder, ignore_errors=True)  # what an interrupted attempt left
        metrics = online.adapt(cfg, net, variables, folder, method=run.arm.name,
                               show_progress=False)
        shutil.rmtree(folder / "checkpoints", ignore_errors=True)
        if not keep_models:
            shutil.rmtree(folder / "adapted", ignore_errors=True)
        return metrics

    return study.run_study(config, arms, streams, out, run_fn=adapt_run,
                           pretrain_seeds=pretrain_seeds, stream_sets=stream_sets,
                           base_overrides=overrides)
