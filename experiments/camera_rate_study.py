"""Accuracy against the fraction of updated frames: protocols 1-3 of CoDEPS when only some online
frames get an update (`adapt.schedule`), on the demo's synthetic stream and the KITTI-like target,
over several target streams with paired differences (the study runner of `codeps-jax study`).

Every run predicts and scores every frame; what changes is how many frames the model learns from:
all (the paper, "codeps"), every k-th (50 / 25 / 10 %), or the same budget given to the frames most novel
to the target buffer (`adaptive`, 50 / 25 %). "only source" is the model never updated. Each arm
is paired with only source on every stream, and `adaptive` with `every k` at the same budget
(adaptive_50 − every_2, adaptive_25 − every_4), each difference with its 95 % interval:

  python experiments/camera_rate_study.py --out runs/camera_rate [--seeds 5]
  python experiments/camera_rate_study.py --out /tmp/cr --config configs/synthetic_tiny.yaml \\
      --checkpoint runs/pretrained --set target.num_frames=8 --seeds 2 --streams demo \\
      --runs codeps,every_2,adaptive_50

Writes, per stream, OUT/<stream>/ (the study's study.json, table.md, study.png and runs/) and
OUT/study_<stream>.json, and OUT/table.md and OUT/accuracy_vs_updates.png over all streams.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from codeps_jax.cli import default_cache, enable_compilation_cache
from codeps_jax.jobs import study
from codeps_jax.jobs.demo import packaged_config, run_study_job

STREAMS = {
    "demo": (),  # the demo's target: the source's streets in the target's light
    "kitti": ("target.domain=target", "target.width=128"),  # camera, light, layout, texture
}
# name -> (overrides, nominal update fraction); "codeps" (every frame) is the demo's codeps run,
# under its name, so that a study folder shared with the demo's runs reuses them.
RUNS = {
    "codeps": ((), 1.0),
    "every_2": (("adapt.schedule.kind=every", "adapt.schedule.every=2"), 0.5),
    "every_4": (("adapt.schedule.kind=every", "adapt.schedule.every=4"), 0.25),
    "every_10": (("adapt.schedule.kind=every", "adapt.schedule.every=10"), 0.1),
    "adaptive_50": (("adapt.schedule.kind=adaptive", "adapt.schedule.budget=0.5"), 0.5),
    "adaptive_25": (("adapt.schedule.kind=adaptive", "adapt.schedule.budget=0.25"), 0.25),
}
# adaptive against every k at the same budget
SAME_BUDGET = (("adaptive_50", "every_2"), ("adaptive_25", "every_4"))
METRICS = (("miou", "mIoU", True), ("pq", "PQ", True), ("abs_rel", "AbsRel", False))


def run(out: Path, config_path, overrides, streams, runs, seeds, cache, checkpoint) -> dict:
    results = {}
    for stream in streams:
        arms = [study.Arm(name, RUNS[name][0]) for name in runs]
        results[stream] = run_study_job(config_path or packaged_config("synthetic_demo.yaml"),
                                        [*overrides, *STREAMS[stream]], arms, seeds, out / stream,
                                        cache, checkpoint=checkpoint)
        # kept beside the stream's folder too, which another study may share and rewrite
        (out / f"study_{stream}.json").write_text(json.dumps(results[stream], indent=1) + "\n")
    return results


def update_fraction(result: dict, arm: str) -> float | None:
    """The arm's mean fraction of updated frames over its runs (only source: 0)."""
    if arm == study.BASELINE:
        return 0.0
    values = [r["metrics"].get("update_fraction", 1.0 if arm == "codeps" else None)
              for r in result["runs"] if r["arm"] == arm]
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def median_timing(out: Path, result: dict, arm: str, key: str) -> float | None:
    values = []
    for r in result["runs"]:
        path = out / r["folder"] / "timing.json"
        if r["arm"] == arm and path.is_file():
            v = json.loads(path.read_text()).get(key)
            if v is not None:
                values.append(v)
    return float(np.median(values)) if values else None


def _fmt(v, digits=2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def same_budget_rows(result: dict) -> list[str]:
    """Markdown rows: adaptive − every k at the same budget, paired by stream."""
    rows = []
    for a, b in SAME_BUDGET:
        cells = []
        for p in study.PROTOCOLS:
            for key, _, _ in METRICS:
                d = study.compare(result["runs"], a, b, p, key)
                cells.append(study.format_difference(d, 3 if key == "abs_rel" else 2) if d else "–")
        if any(c != "–" for c in cells):
            rows.append(f"| {a} − {b} | " + " | ".join(cells) + " |")
    return rows


def write_table(out: Path, results: dict) -> str:
    lines = ["# Accuracy against the fraction of updated frames", ""]
    for stream, result in results.items():
        arms = list(result["results"])
        lines += [f"## {stream}", "", "| run | updated | prediction ms | update ms |",
                  "|---|---:|---:|---:|"]
        for arm in arms:
            frac = update_fraction(result, arm)
            lines.append(f"| {arm} | {_fmt(None if frac is None else 100 * frac, 0)} % | "
                         f"{_fmt(median_timing(out / stream, result, arm, 'prediction_ms'), 1)} | "
                         f"{_fmt(median_timing(out / stream, result, arm, 'update_ms'), 1)} |")
        lines += ["", study.format_study_table(result)]
        rows = same_budget_rows(result)
        if rows:
            header = " | ".join(f"P{p[-1]} {h}" for p in study.PROTOCOLS for _, h, _ in METRICS)
            lines += ["Adaptive against every k at the same budget, paired by stream, mean [95 % "
                      "interval]:", "", f"| difference | {header} |",
                      "|---|" + "---:|" * (len(study.PROTOCOLS) * len(METRICS)), *rows, ""]
    text = "\n".join(lines)
    (out / "table.md").write_text(text)
    return text


def plot(out: Path, results: dict) -> Path:
    """Per stream and metric: each arm's paired difference to only source (mean and 95 %
    interval) against its update fraction; every k joined by a line, adaptive as stars."""
    streams = list(results)
    fig = Figure(figsize=(4.0 * len(METRICS), 3.2 * len(streams)), dpi=100, layout="constrained")
    axes = fig.subplots(len(streams), len(METRICS), squeeze=False)
    colors = {"protocol_1": "tab:blue", "protocol_2": "tab:orange", "protocol_3": "tab:green"}
    for row, stream in zip(axes, streams):
        result = results[stream]
        for ax, (key, name, higher) in zip(row, METRICS):
            for p in study.PROTOCOLS:
                for kind, marker in (("every", "-o"), ("adaptive", "*")):
                    points = []
                    for arm, cells in result["results"].items():
                        d = cells.get(f"{p}.{key}", {}).get("difference")
                        frac = update_fraction(result, arm)
                        ours = arm.startswith(kind) or (kind == "every" and arm == "codeps")
                        if ours and d is not None and frac is not None:
                            half = 0.0 if d["low"] is None else (d["high"] - d["low"]) / 2
                            points.append((frac, d["mean"], half))
                    if kind == "every":
                        points.append((0.0, 0.0, 0.0))  # only source itself
                    points.sort()
                    if len(points) > (1 if kind == "every" else 0):
                        x, y, err = zip(*points)
                        ax.errorbar(x, y, yerr=err, fmt=marker, color=colors[p], capsize=3,
                                    markersize=9 if kind == "adaptive" else 4,
                                    label=f"P{p[-1]} {kind}")
            ax.axhline(0.0, color="black", linewidth=0.8)
            ax.set_title(f"{stream}: {name} − only source {'↑' if higher else '↓'}")
            ax.set_xlabel("fraction of frames updated")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize="x-small")
    path = out / "accuracy_vs_updates.png"
    fig.savefig(path, format="png")
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--config", default=None, help="default: the packaged synthetic_demo.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--streams", default=",".join(STREAMS))
    ap.add_argument("--runs", default=",".join(RUNS))
    ap.add_argument("--seeds", default="5", help="target streams: N (world seeds 0..N-1) or a list")
    ap.add_argument("--cache", default=None, help="default: the demo's (~/.cache/codeps_jax)")
    ap.add_argument("--checkpoint", default=None,
                    help="a model checkpoint to start from instead of the (cached) pretraining")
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
    results = run(out, args.config, args.overrides, streams, runs, study.parse_seeds(args.seeds),
                  cache, Path(args.checkpoint) if args.checkpoint else None)
    print(write_table(out, results))
    print(f"plot: {plot(out, results)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
