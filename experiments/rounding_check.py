"""How far a change of float rounding alone moves a study's means, against their intervals.

Two studies of the same arms and streams that differ only in how XLA rounds (e.g. one run with
XLA_FLAGS=--xla_backend_optimization_level=1, which also gives another pretrained model):

  python experiments/rounding_check.py runs/claims/light/study.json runs/claims/light_llvm1/study.json

prints, per arm (and its paired difference to only source), protocol and metric: both means, the
shift, the half-width of the first study's 95 % interval, and shift / half-width. Where that
ratio exceeds 0.5 the streams' spread understates the uncertainty: the rounding moves the mean by
more than half of what the interval allows. Writes the rows as JSON with --json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from codeps_jax.jobs import study


def rows(a: dict, b: dict, arms: list[str] | None = None) -> list[dict]:
    out = []
    for arm in arms or [x for x in a["results"] if x in b["results"]]:
        for cell, ca in a["results"][arm].items():
            cb = b["results"][arm].get(cell)
            if cb is None:
                continue
            for what in ("value", "difference"):
                da, db = ca.get(what), cb.get(what)
                if not da or not db or da["low"] is None:
                    continue
                half = (da["high"] - da["low"]) / 2
                shift = db["mean"] - da["mean"]
                out.append({"arm": arm, "metric": cell, "what": what, "mean_a": da["mean"],
                            "mean_b": db["mean"], "shift": shift, "half_interval_a": half,
                            # no spread (e.g. only source on the shared source split): no ratio
                            "shift_over_half": abs(shift) / half if half > 1e-9 else None})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="study.json of the reference rounding")
    ap.add_argument("b", help="study.json of the other rounding")
    ap.add_argument("--arms", default=None, help="comma-separated (default: every common arm)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    a, b = (json.loads(Path(p).read_text()) for p in (args.a, args.b))
    result = rows(a, b, args.arms.split(",") if args.arms else None)
    print("| arm | metric | mean (a) | mean (b) | shift | half interval (a) | shift / half |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for r in result:
        name = r["arm"] if r["what"] == "value" else f"{r['arm']} − {study.BASELINE}"
        ratio = "–" if r["shift_over_half"] is None else f"{r['shift_over_half']:.2f}"
        mark = "**" if (r["shift_over_half"] or 0) > 0.5 else ""
        print(f"| {name} | {r['metric']} | {r['mean_a']:.3f} | {r['mean_b']:.3f} | "
              f"{r['shift']:+.3f} | {r['half_interval_a']:.3f} | {mark}{ratio}{mark} |")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
