"""Soak: the online loop on a long synthetic stream, sampling the process's memory and the output
folder's disk use as it goes, to show whether they stay flat over thousands of frames.

  python benchmarks/soak.py --frames 3000 --out runs/soak --json benchmarks/results/soak.json

Runs the tiny config's network (untrained: the resources, not the accuracy, are measured) with
checkpoints every `--checkpoint-every` frames (the newest `--keep` kept), on a stream rendered once
into `--cache`. Every `--sample-every` frames it records the resident set size (VmRSS), the bytes
under the output folder (checkpoints, TensorBoard events) and the newest checkpoint's size.
Reports, after the first `--warmup` fraction of the frames, the least-squares slope of each per
1,000 frames with its 95 % interval (scipy.stats.linregress's standard error, Student t), and
writes the samples as JSON and a plot (the JSON's name with .png).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def rss_bytes() -> int:
    """The resident set size of this process (Linux /proc), in bytes."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status (Linux only)")


def folder_bytes(path: Path) -> int:
    total = 0
    for dirpath, _, files in os.walk(path):
        for name in files:
            try:
                total += os.path.getsize(os.path.join(dirpath, name))
            except OSError:  # a file a save is renaming or pruning right now
                pass
    return total


def slope_per_1000(frames, values) -> dict:
    """Least-squares slope of `values` against `frames`, per 1,000 frames, with its 95 % interval."""
    from scipy import stats

    frames, values = np.asarray(frames, float), np.asarray(values, float)
    if frames.size < 3:
        return {"slope": None, "low": None, "high": None, "n": int(frames.size)}
    fit = stats.linregress(frames, values)
    half = stats.t.ppf(0.975, frames.size - 2) * fit.stderr
    return {"slope": 1000 * fit.slope, "low": 1000 * (fit.slope - half),
            "high": 1000 * (fit.slope + half), "n": int(frames.size)}


class Sampler:
    """The online loop's monitor: every `every` frames, one sample of memory and disk."""

    def __init__(self, out: Path, every: int):
        from codeps_jax.files.run_state import list_checkpoints

        self.out, self.every, self.samples = out, every, []
        self._list = list_checkpoints
        self._t0 = time.perf_counter()

    def __call__(self, frame: int) -> None:
        if frame % self.every:
            return
        kept = self._list(self.out / "checkpoints")
        self.samples.append({
            "frame": frame, "seconds": time.perf_counter() - self._t0, "rss": rss_bytes(),
            "out_bytes": folder_bytes(self.out), "checkpoints": len(kept),
            "checkpoint_bytes": folder_bytes(kept[-1][1]) if kept else 0,
            "tensorboard_bytes": folder_bytes(self.out / "tensorboard")})


def summarize(samples: list[dict], warmup: float) -> dict:
    last = samples[-1]["frame"] if samples else 0
    kept = [s for s in samples if s["frame"] >= warmup * last]
    frames = [s["frame"] for s in kept]
    out = {key: slope_per_1000(frames, [s[key] for s in kept])
           for key in ("rss", "out_bytes", "checkpoint_bytes", "tensorboard_bytes")}
    out["max_checkpoints"] = max((s["checkpoints"] for s in samples), default=0)
    return out


def plot(samples: list[dict], path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 3.2), dpi=100, layout="constrained")
    axes = fig.subplots(1, 3)
    frames = [s["frame"] for s in samples]
    for ax, (key, title) in zip(axes, (("rss", "resident memory [MB]"),
                                       ("out_bytes", "output folder [MB]"),
                                       ("checkpoint_bytes", "newest checkpoint [MB]"))):
        ax.plot(frames, [s[key] / 2**20 for s in samples], "-o", markersize=2)
        ax.set_title(title)
        ax.set_xlabel("frame")
        ax.grid(True, alpha=0.3)
    fig.savefig(path, format="png")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3000, help="adapted frames (default 3000)")
    ap.add_argument("--config", default=str(ROOT / "configs" / "synthetic_tiny.yaml"))
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--checkpoint-every", type=int, default=100)
    ap.add_argument("--keep", type=int, default=2)
    ap.add_argument("--sample-every", type=int, default=50)
    ap.add_argument("--warmup", type=float, default=0.2, help="fraction of frames left out of the slopes")
    ap.add_argument("--out", required=True, help="the run's output folder (emptied first)")
    ap.add_argument("--cache", default=None, help="rendered frames (default: OUT/../soak_cache)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    import dataclasses
    import shutil

    from codeps_jax.cli import enable_compilation_cache
    from codeps_jax.config import load_config
    from codeps_jax.jobs.pretrain import build_net, initial_variables
    from codeps_jax.online import run as online

    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    cache = Path(args.cache) if args.cache else out.parent / "soak_cache"
    enable_compilation_cache(cache)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    config = load_config(args.config, [
        f"target.num_frames={args.frames + 2}", "adapt.adapt_fraction=1.0", "source_val.kind=null",
        f"adapt.checkpoint_every={args.checkpoint_every}", f"adapt.keep_checkpoints={args.keep}",
        *args.overrides])
    config = dataclasses.replace(config, cache_dir=str(cache / "data"))
    sampler = Sampler(out, args.sample_every)
    t = time.perf_counter()
    online.adapt(config, build_net(config), initial_variables(config), out, monitor=sampler,
                 show_progress=False)
    result = {"frames": args.frames, "seconds": time.perf_counter() - t,
              "checkpoint_every": args.checkpoint_every, "keep": args.keep,
              "final_out_bytes": folder_bytes(out), "samples": sampler.samples,
              "slopes_per_1000_frames": summarize(sampler.samples, args.warmup)}
    for key, s in result["slopes_per_1000_frames"].items():
        if isinstance(s, dict) and s["slope"] is not None:
            print(f"{key}: {s['slope'] / 2**20:+.3f} MB / 1000 frames "
                  f"[{s['low'] / 2**20:+.3f}, {s['high'] / 2**20:+.3f}]")
    print(f"max checkpoints kept: {result['slopes_per_1000_frames']['max_checkpoints']}; "
          f"final output folder {result['final_out_bytes'] / 2**20:.1f} MB; "
          f"{result['seconds']:.0f} s")
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(result, indent=1) + "\n")
        plot(sampler.samples, path.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
