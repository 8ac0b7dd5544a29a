"""Accuracy against the fraction of updated frames: protocols 1-3 of CoDEPS when only some online
frames get an update (`adapt.schedule`), on the demo's synthetic stream and the KITTI-like target.

Every run predicts and scores every frame; what changes is how many frames the model learns from:
all (the paper), every k-th (50 / 25 / 10 %), or the same budget given to the frames most novel
to the target buffer (`adaptive`, 50 / 25 %). "only source" is the model never updated. Runs one
after the other from a fresh clone (the pretrained model is made once and cached, as the demo
does):

  python experiments/camera_rate_study.py --out runs/camera_rate
  python experiments/camera_rate_study.py --out /tmp/cr --config configs/synthetic_tiny.yaml \\
      --checkpoint runs/pretrained --max-frames 8 --streams demo --runs only_source,every_frame,every_2

Writes OUT/results.json (every run's metrics and timings), OUT/table.md and
OUT/accuracy_vs_updates.png, and each run's own outputs under OUT/<stream>/<run>/.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from matplotlib.figure import Figure

from codeps_jax import online
from codeps_jax.cli import default_cache, enable_compilation_cache
from codeps_jax.config import load_config
from codeps_jax.demo import method_config, packaged_config, pretrained_model

STREAMS = {
    "demo": (),  # the demo's target: the source's streets in the target's light
    "kitti": ("target.domain=target", "target.width=128"),  # camera, light, layout, texture
}
# name -> (overrides, nominal update fraction); "every_frame" and "only_source" are the demo's
# codeps and only_source runs exactly (their metrics.json are the demo's).
RUNS = {
    "only_source": (("adapt.updates=false",), 0.0),
    "every_frame": ((), 1.0),
    "every_2": (("adapt.schedule.kind=every", "adapt.schedule.every=2"), 0.5),
    "every_4": (("adapt.schedule.kind=every", "adapt.schedule.every=4"), 0.25),
    "every_10": (("adapt.schedule.kind=every", "adapt.schedule.every=10"), 0.1),
    "adaptive_50": (("adapt.schedule.kind=adaptive", "adapt.schedule.budget=0.5"), 0.5),
    "adaptive_25": (("adapt.schedule.kind=adaptive", "adapt.schedule.budget=0.25"), 0.25),
}
METRICS = (("miou", "mIoU", True), ("pq", "PQ", True), ("abs_rel", "AbsRel", False))
PROTOCOLS = ("protocol_1", "protocol_2", "protocol_3")


def _method_name(run: str) -> str:
    return {"only_source": "only_source", "every_frame": "codeps"}.get(run, f"codeps_{run}")


def run_study(out: Path, config_path: str | None, overrides: list[str], streams: list[str],
              runs: list[str], cache: Path, checkpoint: str | None, max_frames: int | None) -> dict:
    results: dict = {"streams": {}, "commit": _commit()}
    for stream in streams:
        config = load_config(config_path or packaged_config("synthetic_demo.yaml"),
                             [*overrides, *STREAMS[stream]])
        config = dataclasses.replace(config, cache_dir=str(cache / "data"))
        if checkpoint:
            from codeps_jax.checkpoint import load_model
            net, variables = load_model(Path(checkpoint))
        else:  # the stream changes the target only: one pretrained model serves both
            net, variables = pretrained_model(config, cache)
        results["streams"][stream] = {}
        for run in runs:
            run_overrides, nominal = RUNS[run]
            name = _method_name(run)
            cfg = method_config(config, name, run_overrides)
            t = time.perf_counter()
            # a copy per run: the donating step consumes the buffers of the variables it got
            fresh = jax.tree.map(jnp.copy, variables)
            metrics = online.adapt(cfg, net, fresh, out / stream / run, method=name,
                                   max_frames=max_frames)
            timing = json.loads((out / stream / run / "timing.json").read_text())
            frames = metrics["protocol_1"]["frames"]
            fraction = metrics.get("update_fraction",
                                   0.0 if run == "only_source" else 1.0 if frames else None)
            results["streams"][stream][run] = {
                "nominal_fraction": nominal, "update_fraction": fraction,
                "seconds": time.perf_counter() - t, "timing": timing,
                **{p: metrics[p] for p in PROTOCOLS}}
            print(f"{stream}/{run}: {summary(results['streams'][stream][run])}", flush=True)
            # after every run, so that an interrupted study keeps what it has measured
            (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
        write_table(out, results)
        plot(out, results)
    return results


def summary(r: dict) -> str:
    cells = [f"{p[-1]}:{k}={_fmt(r[p] and r[p].get(k))}" for p in PROTOCOLS for k, _, _ in METRICS]
    return f"fraction {_fmt(r['update_fraction'])} " + " ".join(cells)


def _fmt(v, digits=3) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def retained_gain(runs: dict, run: str, protocol: str, key: str, higher: bool) -> float | None:
    """The share of the full method's gain over only source that `run` keeps (1 = all of it)."""
    try:
        src = runs["only_source"][protocol][key]
        full = runs["every_frame"][protocol][key]
        got = runs[run][protocol][key]
    except (KeyError, TypeError):
        return None
    if None in (src, full, got) or (full > src) != higher or full == src:
        return None  # the full method has no gain to keep
    return (got - src) / (full - src)


def write_table(out: Path, results: dict) -> str:
    lines = ["# Accuracy against the fraction of updated frames", ""]
    for stream, runs in results["streams"].items():
        lines += [f"## {stream}", "",
                  "| run | updated | " + " | ".join(f"P{p[-1]} {n}" for p in PROTOCOLS
                                                   for _, n, _ in METRICS)
                  + " | prediction ms | update ms |",
                  "|---|---:|" + "---:|" * (len(PROTOCOLS) * len(METRICS)) + "---:|---:|"]
        for run, r in runs.items():
            cells = [_fmt(r[p] and r[p].get(k), 3 if k == "abs_rel" else 2)
                     for p in PROTOCOLS for k, _, _ in METRICS]
            t = r["timing"]
            frac = r["update_fraction"]
            lines.append(f"| {run} | {_fmt(None if frac is None else 100 * frac, 0)} % | "
                         + " | ".join(cells)
                         + f" | {_fmt(t.get('prediction_ms'), 1)} | {_fmt(t.get('update_ms'), 1)} |")
        lines += ["", "Share of the full method's gain over only source that a run keeps "
                      "(1.00 = all of it; negative: worse than only source; – where the full "
                      "method is no better than only source):", "",
                  "| run | P1 mIoU | P2 mIoU | P1 AbsRel | P2 AbsRel |", "|---|---:|---:|---:|---:|"]
        for run in runs:
            if run in ("only_source", "every_frame"):
                continue
            cells = [retained_gain(runs, run, p, k, h) for p, k, h in
                     (("protocol_1", "miou", True), ("protocol_2", "miou", True),
                      ("protocol_1", "abs_rel", False), ("protocol_2", "abs_rel", False))]
            lines.append(f"| {run} | " + " | ".join(_fmt(c, 2) for c in cells) + " |")
        lines.append("")
    text = "\n".join(lines)
    (out / "table.md").write_text(text)
    return text


def plot(out: Path, results: dict) -> Path:
    streams = list(results["streams"])
    fig = Figure(figsize=(4.0 * len(METRICS), 3.2 * len(streams)), dpi=100, layout="constrained")
    axes = fig.subplots(len(streams), len(METRICS), squeeze=False)
    colors = {"protocol_1": "tab:blue", "protocol_2": "tab:orange", "protocol_3": "tab:green"}
    for row, stream in zip(axes, streams):
        runs = results["streams"][stream]
        for ax, (key, name, higher) in zip(row, METRICS):
            for p in PROTOCOLS:
                every = sorted((r["update_fraction"], r[p][key]) for n, r in runs.items()
                               if (n.startswith("every") or n == "only_source") and r[p]
                               and r[p].get(key) is not None and r["update_fraction"] is not None)
                if every:
                    ax.plot(*zip(*every), "-o", color=colors[p], label=f"P{p[-1]} every k")
                adaptive = [(r["update_fraction"], r[p][key]) for n, r in runs.items()
                            if n.startswith("adaptive") and r[p] and r[p].get(key) is not None]
                if adaptive:
                    ax.plot(*zip(*adaptive), "*", markersize=11, color=colors[p],
                            label=f"P{p[-1]} adaptive")
            ax.set_title(f"{stream}: {name} {'↑' if higher else '↓'}")
            ax.set_xlabel("fraction of frames updated")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize="x-small")
    path = out / "accuracy_vs_updates.png"
    fig.savefig(path, format="png")
    return path


def _commit() -> str:
    import subprocess
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", default=None, help="default: the packaged synthetic_demo.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--streams", default=",".join(STREAMS))
    ap.add_argument("--runs", default=",".join(RUNS))
    ap.add_argument("--cache", default=None, help="default: the demo's (~/.cache/codeps_jax)")
    ap.add_argument("--checkpoint", default=None,
                    help="a model checkpoint to start from instead of the (cached) pretraining")
    ap.add_argument("--max-frames", type=int, default=None)
    args = ap.parse_args(argv)
    streams, runs = args.streams.split(","), args.runs.split(",")
    unknown = [s for s in streams if s not in STREAMS] + [r for r in runs if r not in RUNS]
    if unknown:
        ap.error(f"unknown streams/runs {unknown} (streams: {list(STREAMS)}, runs: {list(RUNS)})")
    cache = Path(args.cache) if args.cache else default_cache()
    enable_compilation_cache(cache)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = run_study(out, args.config, args.overrides, streams, runs, cache, args.checkpoint,
                        args.max_frames)
    print(write_table(out, results))
    print(f"plot: {plot(out, results)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
