"""The paper's claims against the studies of experiments/claims.sh: one row per claim and metric,
the paired difference with its 95 % interval (Student t over the streams) and a verdict.

  python experiments/claims_report.py runs/claims > claims_table.md

Then a second table: the arms of the forgetting and camera-change analysis, each paired with
CoDEPS itself on the same streams (arm − codeps); and a third: CoDEPS − only source on the light
target under three pretrainings (seeds 0 and 1, and seed 0 under another float rounding).

Verdicts, from the interval of the paired difference (arm − baseline, on the same streams):
- "better" / "worse" claims: holds when the interval excludes 0 in the claimed direction, does not
  hold when it excludes 0 in the other, cannot tell when it holds 0;
- "within X": the arm loses at most X (forgetting "within 1 mIoU point"): holds when the whole
  interval lies above −X (in the metric's good direction), does not hold when it lies below −X;
- "near": no difference seen: holds when the interval holds 0, does not hold when it excludes it
  (at n = 5 this is weak evidence of sameness, and is said so).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from codeps_jax.jobs import study

# (claim, study folder, arm, baseline, metric "protocol_N.key", expectation)
CLAIMS: list[tuple[str, str, str, str, str, str]] = []


def _add(claim, folder, arm, baseline, metrics, expect):
    for m in metrics:
        CLAIMS.append((claim, folder, arm, baseline, m, expect))


TARGET = ("protocol_1.miou", "protocol_1.pq", "protocol_1.abs_rel", "protocol_1.rmse",
          "protocol_2.miou", "protocol_2.pq", "protocol_2.abs_rel", "protocol_2.rmse")
for _folder in ("light", "kitti"):
    _add("Table I: CoDEPS beats only source on the target", _folder, "codeps", study.BASELINE,
         TARGET, "better")
    _add("Table III (P3): CoDEPS keeps the source, within 1 mIoU point", _folder, "codeps",
         study.BASELINE, ("protocol_3.miou",), "within 1")
    _add("Table II: online image only overfits (P2 depth no better than only source)", _folder,
         "online_only", study.BASELINE, ("protocol_2.abs_rel", "protocol_2.rmse"), "near")
    _add("Table II: online image only forgets the source depth (P3 AbsRel up)", _folder,
         "online_only", study.BASELINE, ("protocol_3.abs_rel",), "worse")
    _add("Table II: target replay improves the target depth", _folder, "target_replay",
         study.BASELINE, ("protocol_1.abs_rel", "protocol_2.abs_rel"), "better")
    _add("Table II: target replay forgets the source depth (P3 AbsRel up)", _folder,
         "target_replay", study.BASELINE, ("protocol_3.abs_rel",), "worse")
    _add("Table II: CoDEPS is near target replay on the target depth", _folder, "codeps",
         "target_replay", ("protocol_1.abs_rel", "protocol_2.abs_rel"), "near")
    _add("Table II: CoDEPS keeps the source depth better than target replay", _folder, "codeps",
         "target_replay", ("protocol_3.abs_rel",), "better")
_add("Table III: target replay beats the online image alone on the held-out target (P2)",
     "light", "codeps", "no_target_replay", ("protocol_2.miou", "protocol_2.pq"), "better")
_add("Table III / V: CoDEPS (diversity + RCS) beats random sampling at equal size", "light",
     "codeps", "random_sampling", ("protocol_2.miou", "protocol_2.pq", "protocol_3.miou"), "better")
_add("Table III: CoDEPS beats DACS class-mix", "light", "codeps", "dacs_classmix",
     ("protocol_1.miou", "protocol_2.miou", "protocol_2.pq"), "better")
_add("Table III: CoDEPS beats the GUDA-style baseline (trainable encoder)", "light", "codeps",
     "guda", ("protocol_1.miou", "protocol_2.miou", "protocol_3.miou"), "better")
_add("Table III: GUDA-style forgets the source (P3 mIoU down)", "light", "guda", study.BASELINE,
     ("protocol_3.miou",), "worse")
_add("Table V: a larger buffer helps (60 + 30 against 15 + 8)", "light", "codeps",
     "buffers_15_8", ("protocol_2.miou", "protocol_2.abs_rel", "protocol_3.miou"), "better")
_add("Table VII: after S -> T1 -> T2 the source is kept, within 1 mIoU point", "two_targets",
     "codeps", study.BASELINE, ("protocol_3.miou",), "within 1")


# The arms of the forgetting and camera-change analysis, each paired with CoDEPS as configured
# (arm − codeps): what each change does to the target and to the source.
WHAT_CHANGES = {
    "no_hm": "neither the source replay nor the mixes' source images histogram-matched",
    "no_hm_replay": "the source replay not histogram-matched (the mixes' images are)",
    "own_colours": "one of the two source-replay samples in its own colours (ours)",
    "no_mix_loss": "the mixes' loss weight 0 (no cross-domain mixing signal)",
    "no_source_ce": "the source replay's semantic loss weight 0 (the mixes alone teach)",
    "ema_0.9": "EMA alpha 0.9 instead of 0.99 (56 updates leave 57 % of the start at 0.99)",
    "online_only": "no replay at all (1/0/0)",
    "target_replay": "no source replay (1/2/0)",
}
CAUSES: list[tuple[str, str]] = [
    *[("light", arm) for arm in ("no_hm", "no_hm_replay", "own_colours", "no_mix_loss", "ema_0.9",
                                 "online_only", "target_replay")],
    *[("kitti", arm) for arm in ("no_hm", "own_colours", "no_mix_loss", "no_source_ce",
                                 "online_only", "target_replay")],
]
CAUSE_METRICS = ("protocol_1.miou", "protocol_2.miou", "protocol_3.miou", "protocol_3.pq",
                 "protocol_1.abs_rel", "protocol_3.abs_rel")


def causes_table(root: Path) -> str:
    header = " | ".join(f"P{m.split('.')[0][-1]} {dict((k, h) for k, h, _ in study.METRICS)[m.split('.')[1]]}"
                        for m in CAUSE_METRICS)
    lines = [f"| target | arm | what changes | {header} |",
             "|---|---|---|" + "---:|" * len(CAUSE_METRICS)]
    cache: dict[str, list | None] = {}
    for folder, arm in CAUSES:
        if folder not in cache:
            cache[folder] = records_of(root / folder)
        records = cache[folder]
        cells = []
        for m in CAUSE_METRICS:
            protocol, key = m.split(".")
            d = None if records is None else study.compare(records, arm, "codeps", protocol, key)
            cells.append("–" if d is None or d["low"] is None
                         else study.format_difference(d, 3 if key == "abs_rel" else 2))
        if any(c != "–" for c in cells):
            lines.append(f"| {folder} | {arm} − codeps | {WHAT_CHANGES[arm]} | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# The pretrainings behind the light target's CoDEPS − only source: seeds 0 and 1 (light_pretrain)
# and seed 0 compiled with XLA's LLVM level 1 (light_llvm1: another rounding, so another model),
# labelled 101 here.
PRETRAININGS = (("light_pretrain", None), ("light_llvm1", 101))
PRETRAINING_METRICS = ("protocol_1.miou", "protocol_1.pq", "protocol_1.abs_rel",
                       "protocol_2.miou", "protocol_2.pq", "protocol_2.abs_rel",
                       "protocol_3.miou", "protocol_3.pq", "protocol_3.abs_rel")


def pretraining_table(root: Path) -> str:
    """CoDEPS − only source on the light target per pretraining, the interval over all (pretraining,
    stream) pairs, and the interval over the pretrainings' means (n = pretrainings)."""
    records = []
    for folder, label in PRETRAININGS:
        runs = records_of(root / folder)
        if runs is None:
            return ""
        records += [dict(r, pretrain_seed=label) if label is not None else r for r in runs]
    lines = ["| metric | per pretraining (0, 1, 0 at LLVM 1) | over the pairs | n | over the "
             "pretrainings' means | n |", "|---|---|---:|---:|---:|---:|"]
    for m in PRETRAINING_METRICS:
        protocol, key = m.split(".")
        d = study.compare(records, "codeps", study.BASELINE, protocol, key)
        if d is None or "per_pretraining_mean" not in d:
            continue
        decimals = 3 if key == "abs_rel" else 2
        means = [d["per_pretraining_mean"][k] for k in sorted(d["per_pretraining_mean"], key=int)]
        over = study.summarize(means)
        name = f"P{protocol[-1]} {dict((k, h) for k, h, _ in study.METRICS)[key]}"
        lines.append(f"| {name} | " + ", ".join(f"{v:+.{decimals}f}" for v in means)
                     + f" | {study.format_difference(d, decimals)} | {d['n']} | "
                     f"{study.format_difference(over, decimals)} | {over['n']} |")
    return "\n".join(lines) + "\n"


def judge(d: dict, key: str, expect: str) -> str:
    higher = dict((k, h) for k, _, h in study.METRICS)[key]
    sign = 1.0 if higher else -1.0  # the difference in the metric's good direction
    lo, hi = sorted((sign * d["low"], sign * d["high"]))
    if expect in ("better", "worse"):
        if lo > 0:
            return "holds" if expect == "better" else "does not hold"
        if hi < 0:
            return "holds" if expect == "worse" else "does not hold"
        return "cannot tell"
    if expect.startswith("within"):
        x = float(expect.split()[1])
        return "holds" if lo > -x else "does not hold" if hi < -x else "cannot tell"
    if expect == "near":
        return "holds (no difference seen)" if lo <= 0 <= hi else "does not hold"
    raise ValueError(expect)


def records_of(folder: Path) -> list[dict] | None:
    """The runs of the study in `folder` (its study.json), each with its metrics (read from the
    run's run.json where study.json has none)."""
    path = folder / "study.json"
    if not path.is_file():
        return None
    runs = json.loads(path.read_text())["runs"]
    if all("metrics" in r for r in runs):
        return runs
    by_key = {}
    for record in folder.glob("runs/*/*/run.json"):
        r = json.loads(record.read_text())
        by_key[(r["arm"], r["key"])] = r
    return [r if "metrics" in r else by_key[(r["arm"], r["key"])] for r in runs]


def table(root: Path) -> str:
    lines = ["| claim | target | arm − baseline | metric | difference [95 % interval] | n | verdict |",
             "|---|---|---|---|---:|---:|---|"]
    cache: dict[str, list | None] = {}
    for claim, folder, arm, baseline, metric, expect in CLAIMS:
        if folder not in cache:
            cache[folder] = records_of(root / folder)
        records = cache[folder]
        protocol, key = metric.split(".")
        d = None if records is None else study.compare(records, arm, baseline, protocol, key)
        name = f"P{protocol[-1]} {dict((k, h) for k, h, _ in study.METRICS)[key]}"
        if d is None or d["low"] is None:
            lines.append(f"| {claim} | {folder} | {arm} − {baseline} | {name} | not run | – | – |")
            continue
        cell = study.format_difference(d, 3 if key == "abs_rel" else 2)
        lines.append(f"| {claim} | {folder} | {arm} − {baseline} | {name} | {cell} | {d['n']} | "
                     f"{judge(d, key, expect)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", help="the studies' folder (experiments/claims.sh's OUT)")
    args = ap.parse_args(argv)
    print(table(Path(args.root)))
    print(causes_table(Path(args.root)))
    print(pretraining_table(Path(args.root)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
