"""How the costs grow: adapt step vs image size and replay counts, target buffer vs capacity, RCS vs dataset size.

Four sweeps, each selectable with --sweeps (default: all four):

  image   the jitted adapt step (one frame's update, compile excluded) at several image sizes; the
          source images have the target size, so the step's work is proportional to H*W and a
          log-log slope near 1 is expected once the size-independent overhead is small.
  replay  the same step at several (target_replay, source_replay) counts at one image size; the
          work grows linearly with the number of images in the batch (1 + nt + ns + mixed), so a
          straight line in seconds per batch image is expected (fitted and printed).
  buffer  TargetBuffer.maybe_add per offered frame at full capacity N with random D=2048
          features (cosine ~ 0, so every frame is admitted and one item evicted): one row of dot
          products, O(N*D), plus the row sums of the exact similarity matrix, O(N^2). The log-log
          slope is expected between 1 (N << D) and 2 (N >> D).
  source  rare_class_sample (the source-buffer construction) against the dataset size N for a
          fixed capacity: capacity draws of O(N*C) each, so a log-log slope near 1 is expected.

  python benchmarks/scaling.py --encoder 101 --json benchmarks/results/scaling_cpu.json \
      --plots benchmarks/results/plots
  python benchmarks/scaling.py --sweeps buffer,source --capacities 100,300,1000,3000

The image and replay sweeps share one jitted step, so a point they have in common (the first
image size at the default counts) is compiled once. Timings are medians over --iters runs.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import numpy as np

# Run as a script, this file's folder is sys.path[0]: the per-frame benchmark's helpers are
# imported from it, not copied.
from adapt_step import commit, parse_hw, peak_rss_gb, write_json

from codeps_jax.classes import NUM_CLASSES
from codeps_jax.config import Config, from_dict
from codeps_jax.data.sample import Sample
from codeps_jax.method import adaptation
from codeps_jax.method.state import create_train_state, make_optimizer
from codeps_jax.models.codeps import CoDEPSNet
from codeps_jax.online.batches import assemble_batch, make_target_buffer, source_spec, target_spec
from codeps_jax.online.buffers import SourceBuffer, TargetBuffer, rare_class_sample

SWEEPS = ("image", "replay", "buffer", "source")
FEATURE_DIM = 2048  # ResNet-50/101 pooled features, as the paper's target buffer sees them


# ---------------------------------------------------------------------------------- parsing


def _sizes(text: str) -> list[tuple[int, int]]:
    """'32,64;64,128' -> [(32, 64), (64, 128)]."""
    return [parse_hw(t) for t in text.split(";") if t]


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v]


def _counts(text: str) -> list[tuple[int, int]]:
    """'0:0,2:2' -> [(0, 0), (2, 2)] as (target_replay, source_replay)."""
    out = []
    for item in text.split(","):
        nt, ns = (int(v) for v in item.split(":"))
        out.append((nt, ns))
    return out


# ---------------------------------------------------------------------------------- fitting


def loglog_slope(x, y) -> float | None:
    """Least-squares slope of log(y) against log(x); None with fewer than two distinct x."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(np.unique(x)) < 2 or (x <= 0).any() or (y <= 0).any():
        return None
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def linear_fit(x, y) -> tuple[float, float] | None:
    """(slope, intercept) of y = slope * x + intercept; None with fewer than two distinct x."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(np.unique(x)) < 2:
        return None
    slope, intercept = np.polyfit(x, y, 1)
    return float(slope), float(intercept)


def _median_min(fn, iters: int) -> tuple[float, float]:
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), min(times)


# ------------------------------------------------------------------------- adapt-step sweeps


class AdaptStepTimer:
    """One network, one state and one jitted adapt step, timed at any image size and batch counts.

    The step is `adaptation.make_adapt_step`, state donated, exactly as benchmarks/adapt_step.py and
    the online loop build it, so a point at adapt_step.py's sizes compiles the very program that
    benchmark compiled (the persistent compilation cache, when set, serves it). The network's
    parameters do not depend on the image size, so one state serves every size, and jit's cache
    shares the compile of any (size, counts) point that two sweeps have in common.
    """

    def __init__(self, encoder: int, seed: int = 0):
        self.net = CoDEPSNet(encoder_depth=encoder, pose_encoder_depth=18)
        variables = self.net.init(jax.random.PRNGKey(seed), (64, 64))
        self.config = Config()
        tx = make_optimizer(1e-4)
        self.state = create_train_state(variables, tx=tx,
                                        trainable=self.config.adapt.trainable.modules(),
                                        key=jax.random.PRNGKey(seed + 1))
        self.step = adaptation.make_adapt_step(self.net, tx, self.config.adapt, self.config.losses,
                                          self.config.eval)
        self.feature_dim = 2048 if encoder >= 50 else 512
        self.rng = np.random.default_rng(seed)

    def batch(self, hw_t: tuple[int, int], hw_s: tuple[int, int], nt: int, ns: int) -> dict:
        """A numpy batch as the online loop assembles it, both buffers holding random frames."""
        (ht, wt), (hs, ws) = hw_t, hw_s
        mixed = min(self.config.adapt.batch.mixed, ns)
        config = from_dict(None, [f"adapt.batch.target_replay={nt}",
                                  f"adapt.batch.source_replay={ns}", f"adapt.batch.mixed={mixed}"])
        rng = self.rng
        source = SourceBuffer(source_spec(hw_s), max(ns, 1), seed=0)
        for _ in range(max(ns, 1)):
            source.add({"frames": rng.integers(0, 256, (3, hs, ws, 3), dtype=np.uint8),
                        "intrinsics": np.array([1.1 * ws, 1.1 * ws, ws / 2, hs / 2], np.float32),
                        "semantic": rng.integers(0, NUM_CLASSES, (hs, ws)).astype(np.uint8),
                        "semantic_weights": np.ones((hs, ws), np.float32)})
        target = make_target_buffer(config, hw_t, self.feature_dim)
        k = (0.39 * wt, 0.39 * wt, wt / 2, ht / 2)
        for _ in range(nt):  # fill the replay slots, so that every slot counts (target_valid = 1)
            target.maybe_add({"frames": rng.integers(0, 256, (3, ht, wt, 3), dtype=np.uint8),
                              "intrinsics": np.asarray(k, np.float32)},
                             rng.standard_normal(self.feature_dim))
        sample = Sample(frames=rng.integers(0, 256, (3, ht, wt, 3), dtype=np.uint8),
                        intrinsics=k, name="bench")
        return assemble_batch(sample, target, source, config)

    def measure(self, hw_t, hw_s, nt: int, ns: int, iters: int) -> dict:
        """Compile time and median/min of `iters` steps (host->device copy of the batch included)."""
        batch = self.batch(hw_t, hw_s, nt, ns)
        times = []
        for i in range(iters + 1):  # call 0 compiles (or loads the compiled program)
            t = time.perf_counter()
            self.state, out = self.step(self.state, batch)
            jax.block_until_ready(out)
            times.append(time.perf_counter() - t)
        adapt = self.config.adapt
        mixed = min(adapt.batch.mixed, ns) if adapt.mixing.mode != "none" else 0
        return {"target_size": list(hw_t), "source_size": list(hw_s), "target_replay": nt,
                "source_replay": ns, "mixed": mixed, "batch_images": 1 + nt + ns + mixed,
                "median_s": statistics.median(times[1:]), "min_s": min(times[1:]),
                "compile_s": times[0]}


def image_sweep(timer: AdaptStepTimer, sizes, iters: int) -> dict:
    points = []
    for hw in sizes:
        p = timer.measure(hw, hw, 2, 2, iters)
        p["pixels"] = hw[0] * hw[1]
        points.append(p)
        print(f"image {hw[0]}x{hw[1]}: {p['median_s'] * 1e3:.1f} ms "
              f"(compile {p['compile_s']:.1f} s)", flush=True)
    slope = loglog_slope([p["pixels"] for p in points], [p["median_s"] for p in points])
    return {"points": points, "x": "pixels", "loglog_slope": slope, "expected_slope": 1.0,
            "note": "source size = target size; target_replay = source_replay = 2"}


def replay_sweep(timer: AdaptStepTimer, hw, counts, iters: int) -> dict:
    points = []
    for nt, ns in counts:
        p = timer.measure(hw, hw, nt, ns, iters)
        points.append(p)
        print(f"replay nt={nt} ns={ns} ({p['batch_images']} images): "
              f"{p['median_s'] * 1e3:.1f} ms (compile {p['compile_s']:.1f} s)", flush=True)
    x = [p["batch_images"] for p in points]
    y = [p["median_s"] for p in points]
    fit = linear_fit(x, y)
    return {"points": points, "x": "batch_images", "loglog_slope": loglog_slope(x, y),
            "seconds_per_image": None if fit is None else fit[0],
            "intercept_s": None if fit is None else fit[1], "expected_slope": 1.0,
            "note": "batch_images = 1 online + target_replay + source_replay + mixed"}


# ----------------------------------------------------------------------------- host sweeps


def full_target_buffer(capacity: int, rng: np.random.Generator, item_hw=(32, 32)) -> TargetBuffer:
    """A diversity target buffer at full capacity with random unit features.

    Filled through `load_state_dict` (one matrix product for the similarity matrix) rather than
    `capacity` offers, which would take O(capacity^2 * D) before the first measurement.
    """
    buffer = TargetBuffer(target_spec(item_hw), capacity, FEATURE_DIM, seed=0)
    state = buffer.state_dict()
    features = rng.standard_normal((capacity, FEATURE_DIM))
    features /= np.linalg.norm(features, axis=1, keepdims=True)
    state.update(size=capacity, num_offered=capacity, domain_names=["target"],
                 domain_ids=np.zeros(capacity, np.int32),
                 items={name: np.zeros((capacity, *shape), dtype)
                        for name, (shape, dtype) in buffer.spec.items()},
                 features=features, similarity=features @ features.T)
    buffer.load_state_dict(state)
    return buffer


def buffer_sweep(capacities, offers: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    points = []
    for n in capacities:
        buffer = full_target_buffer(n, rng)
        item = {name: np.zeros(shape, dtype) for name, (shape, dtype) in buffer.spec.items()}
        feats = iter(rng.standard_normal((offers + 1, FEATURE_DIM)))
        buffer.maybe_add(item, next(feats))  # warm-up (page faults in the spare row)
        admitted = []
        median_s, min_s = _median_min(lambda: admitted.append(buffer.maybe_add(item, next(feats))),
                                      offers)
        points.append({"capacity": n, "median_s": median_s, "min_s": min_s, "offers": offers,
                       "kept": int(sum(admitted)), "similarity_mb": buffer.similarity.nbytes / 1e6})
        print(f"buffer N={n}: {median_s * 1e3:.2f} ms per offered frame", flush=True)
    slope = loglog_slope([p["capacity"] for p in points], [p["median_s"] for p in points])
    return {"points": points, "x": "capacity", "feature_dim": FEATURE_DIM, "loglog_slope": slope,
            "expected_slope": [1.0, 2.0],
            "note": "full buffer, every frame admitted: O(N*D) row + O(N^2) eviction"}


def synthetic_class_counts(num_images: int, rng: np.random.Generator, pixels: int = 512 * 1024):
    """int64 [N, C] per-image class pixel counts with a long tail (a few classes dominate)."""
    base = 0.6 ** np.arange(NUM_CLASSES)  # class frequencies falling geometrically, as in street scenes
    present = rng.random((num_images, NUM_CLASSES)) < np.clip(base * 2, 0.05, 1.0)
    shares = rng.dirichlet(np.ones(NUM_CLASSES), num_images) * present * base
    shares /= np.maximum(shares.sum(axis=1, keepdims=True), 1e-12)
    return np.floor(shares * pixels).astype(np.int64)


def source_sweep(sizes, capacity: int, iters: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    points = []
    for n in sizes:
        counts = synthetic_class_counts(n, rng)
        median_s, min_s = _median_min(
            lambda: rare_class_sample(counts, capacity, rng=np.random.default_rng(seed)), iters)
        points.append({"dataset_size": n, "capacity": capacity, "median_s": median_s,
                       "min_s": min_s})
        print(f"source N={n}: {median_s * 1e3:.1f} ms for {capacity} picks", flush=True)
    slope = loglog_slope([p["dataset_size"] for p in points], [p["median_s"] for p in points])
    return {"points": points, "x": "dataset_size", "capacity": capacity, "loglog_slope": slope,
            "expected_slope": 1.0, "note": "capacity draws of O(N * C) each"}


# ------------------------------------------------------------------------------------ plots


_LABELS = {"image": ("pixels per image (H*W)", "adapt step [s]"),
           "replay": ("images in the batch", "adapt step [s]"),
           "buffer": ("target buffer capacity N", "maybe_add per offered frame [s]"),
           "source": ("source dataset size N", "rare_class_sample [s]")}


def plot(name: str, sweep: dict, out_dir: Path) -> Path:
    """One PNG per sweep: measured points, the fitted power law, log-log axes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.array([p[sweep["x"]] for p in sweep["points"]], np.float64)
    y = np.array([p["median_s"] for p in sweep["points"]], np.float64)
    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
    ax.plot(x, y, "o-", label="measured (median)")
    slope = sweep.get("loglog_slope")
    if slope is not None:
        a, b = np.polyfit(np.log(x), np.log(y), 1)
        xs = np.geomspace(x.min(), x.max(), 50)
        ax.plot(xs, np.exp(b) * xs ** a, "--", label=f"fit: slope {slope:.2f}")
    expected = sweep.get("expected_slope")
    expected = "-".join(f"{e:g}" for e in expected) if isinstance(expected, list) else f"{expected:g}"
    title = f"{name}: log-log slope " + ("n/a" if slope is None else f"{slope:.2f}")
    title += f" (expected {expected})"
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(_LABELS[name][0])
    ax.set_ylabel(_LABELS[name][1])
    ax.set_title(title, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"scaling_{name}.png"
    fig.savefig(path)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------- main


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweeps", default=",".join(SWEEPS),
                    help=f"comma-separated subset of {','.join(SWEEPS)}")
    ap.add_argument("--encoder", type=int, default=101, help="ResNet depth of the image/replay sweeps")
    ap.add_argument("--image-sizes", type=_sizes, default=_sizes("96,352;192,704;384,1408"),
                    help="'H,W;H,W;...' (multiples of 32)")
    ap.add_argument("--replay-size", type=parse_hw, default=None,
                    help="H,W of the replay sweep (default: the first image size)")
    ap.add_argument("--replay-counts", type=_counts, default=_counts("0:0,1:1,2:2,4:4"),
                    help="'nt:ns,...' target_replay:source_replay pairs")
    ap.add_argument("--capacities", type=_ints, default=_ints("100,300,1000,3000"))
    ap.add_argument("--offers", type=int, default=50, help="timed offers per buffer capacity")
    ap.add_argument("--dataset-sizes", type=_ints, default=_ints("1000,3000,10000,30000"))
    ap.add_argument("--source-capacity", type=int, default=300)
    ap.add_argument("--iters", type=int, default=5, help="timed repetitions per point")
    ap.add_argument("--json", default=None)
    ap.add_argument("--plots", default=None, help="folder for scaling_<sweep>.png")
    args = ap.parse_args(argv)
    chosen = [s.strip() for s in args.sweeps.split(",") if s.strip()]
    unknown = sorted(set(chosen) - set(SWEEPS))
    if unknown:
        ap.error(f"unknown sweeps {unknown}; choose from {','.join(SWEEPS)}")
    if args.iters < 1 or args.offers < 1:
        ap.error("--iters and --offers must be >= 1")

    result = {"sweeps_run": chosen, "device": str(jax.devices()[0].device_kind),
              "platform": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
              "jax": jax.__version__, "commit": commit(), "encoder": args.encoder,
              # BLAS threads matter for the buffer sweep: on a busy machine a multithreaded
              # matrix-vector product can be many times slower than a single-threaded one.
              "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
              "iters": args.iters, "sweeps": {}}
    if "image" in chosen or "replay" in chosen:
        timer = AdaptStepTimer(args.encoder)
        if "image" in chosen:
            result["sweeps"]["image"] = image_sweep(timer, args.image_sizes, args.iters)
        if "replay" in chosen:
            hw = args.replay_size or args.image_sizes[0]
            result["sweeps"]["replay"] = replay_sweep(timer, hw, args.replay_counts, args.iters)
    if "buffer" in chosen:
        result["sweeps"]["buffer"] = buffer_sweep(args.capacities, args.offers)
    if "source" in chosen:
        result["sweeps"]["source"] = source_sweep(args.dataset_sizes, args.source_capacity,
                                                  args.iters)
    for name, sweep in result["sweeps"].items():
        slope = sweep["loglog_slope"]
        print(f"{name}: fitted log-log slope "
              f"{'n/a' if slope is None else f'{slope:.2f}'} (expected {sweep['expected_slope']})")
        if args.plots:
            sweep["plot"] = str(plot(name, sweep, Path(args.plots)))
    result["peak_rss_gb"] = peak_rss_gb()
    write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
