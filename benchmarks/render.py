"""Synthetic-world render speed: frames/s per domain at 128x256 on one core; writes contact sheets.

    python benchmarks/render.py --json render.json [--frames 40] [--sheets docs/]
"""

from __future__ import annotations

import argparse
import json
import os
import time

# One core: BLAS threads off before numpy is imported, and the process pinned to one CPU.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from codeps_jax.data import synthetic  # noqa: E402
from codeps_jax.report.pictures import contact_sheet


def benchmark(domain: str, frames: int, hw: tuple[int, int], seed: int = 0) -> dict:
    """Renders `frames` frames (after one warm-up frame) and returns the timing."""
    scene = synthetic.Scene(domain, frames + 1, hw, seed, "train")
    scene.render(0)
    start = time.perf_counter()
    for t in range(1, frames + 1):
        scene.render(t)
    seconds = time.perf_counter() - start
    return {"domain": domain, "hw": list(hw), "frames": frames, "seconds": seconds,
            "fps": frames / seconds}


def write_sheets(out_dir: str, seed: int = 0) -> list[str]:
    """docs/synthetic_<domain>.png: 4 frames x (RGB, inverse depth, semantics, instances)."""
    import cv2

    paths = []
    os.makedirs(out_dir, exist_ok=True)
    for domain in synthetic.DOMAINS:
        seq = synthetic.render_sequence(domain, 40, None, seed=seed)
        sheet = contact_sheet(seq, (0, 13, 26, 39))
        path = os.path.join(out_dir, f"synthetic_{domain}.png")
        cv2.imwrite(path, sheet[..., ::-1])
        paths.append(path)
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--hw", type=int, nargs=2, default=(128, 256))
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--sheets", default=None, help="folder for the contact sheets")
    parser.add_argument("--no-pin", action="store_true", help="do not pin to one CPU")
    args = parser.parse_args()
    if not args.no_pin and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    results = [benchmark(d, args.frames, tuple(args.hw)) for d in synthetic.DOMAINS]
    for r in results:
        print(f"{r['domain']:>7s} {r['hw'][0]}x{r['hw'][1]}: {r['fps']:6.1f} frames/s "
              f"({r['frames']} frames in {r['seconds']:.2f} s)")
    report = {"benchmark": "synthetic_render", "numpy": np.__version__,
              "cpu_count": os.cpu_count(), "results": results}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
    if args.sheets:
        for p in write_sheets(args.sheets):
            print("wrote", p)


if __name__ == "__main__":
    main()
