"""Repeated, paired runs: every arm on every target stream (and pretraining), compared with "only
source" stream by stream, each paired difference reported with a 95 % Student-t interval.

A study is a grid of runs: arms (method variants, each a list of config overrides) x streams
(target streams of one domain: world seeds, or real sequences) x pretrainings (pretraining seeds).
"Only source" runs once per stream and pretraining; every other arm's metric is paired with it
on the same stream and the same pretrained model, so that what the streams share (how hard each
one is) cancels out of the difference. The unit of the interval is one (pretraining, stream)
pair, so with a single pretraining the interval says nothing of the spread that pretraining adds.

Each run is stored under OUT/runs/, in a folder keyed by a hash of its resolved config; a run
counts as done once its `run.json` is written, after its own outputs. A study that is run again
(or continued after a kill) reuses every finished run and redoes only the missing ones.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import shlex
import time
from importlib import resources
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import yaml

from codeps_jax.config import Config, from_dict, to_dict
from codeps_jax.errors import ConfigError

log = logging.getLogger("codeps_jax")

BASELINE = "only_source"
BASELINE_OVERRIDES: tuple[str, ...] = ("adapt.updates=false",)
PROTOCOLS: tuple[str, ...] = ("protocol_1", "protocol_2", "protocol_3")
# (metric key, header, higher is better)
METRICS: tuple[tuple[str, str, bool], ...] = (
    ("miou", "mIoU", True), ("pq", "PQ", True), ("abs_rel", "AbsRel", False),
    ("rmse", "RMSE", False))
# what a run's record keeps of its metrics.json beside the protocols
KEPT: tuple[str, ...] = ("stages", "updates", "update_fraction", "skipped_frames",
                         "rejected_updates")
CONFIDENCE = 0.95
INTERVAL = "Student t, 95 %, over the (pretraining, stream) pairs"

# The paper's differences to "only source" on KITTI-360 sequence 10 (Tables II and III; AbsRel and
# RMSE from Table II, mIoU and PQ from Table III), for the forest plot: {arm: {(protocol, metric):
# value}}. "online_only" is Table II's "online image" (1/0/0).
PAPER_DIFFERENCES: dict[str, dict[tuple[str, str], float]] = {
    "codeps": {("protocol_1", "miou"): 1.08, ("protocol_1", "pq"): 0.90,
               ("protocol_1", "abs_rel"): -0.13, ("protocol_1", "rmse"): -0.87,
               ("protocol_2", "miou"): 4.17, ("protocol_2", "pq"): 1.29,
               ("protocol_2", "abs_rel"): -0.18, ("protocol_2", "rmse"): -2.33,
               ("protocol_3", "miou"): 0.03, ("protocol_3", "pq"): 0.57,
               ("protocol_3", "abs_rel"): 0.02, ("protocol_3", "rmse"): 1.22},
    "online_only": {("protocol_1", "abs_rel"): -0.08, ("protocol_1", "rmse"): 0.27,
                    ("protocol_2", "abs_rel"): 0.00, ("protocol_2", "rmse"): -1.84,
                    ("protocol_3", "abs_rel"): 0.38, ("protocol_3", "rmse"): 3.56},
    # Table III's "CoDEPS (online image)": the online frame is the only target image (no target
    # replay), source replay and mixing as in CoDEPS
    "no_target_replay": {("protocol_1", "miou"): 1.28, ("protocol_1", "pq"): 0.86,
                         ("protocol_2", "miou"): 3.77, ("protocol_2", "pq"): 0.87,
                         ("protocol_3", "miou"): -0.06, ("protocol_3", "pq"): 0.64},
    "target_replay": {("protocol_1", "abs_rel"): -0.16, ("protocol_1", "rmse"): -1.71,
                      ("protocol_2", "abs_rel"): -0.18, ("protocol_2", "rmse"): -2.56,
                      ("protocol_3", "abs_rel"): 0.25, ("protocol_3", "rmse"): 2.32},
    "random_sampling": {("protocol_1", "miou"): 0.42, ("protocol_1", "pq"): 0.64,
                        ("protocol_2", "miou"): 3.04, ("protocol_2", "pq"): 0.88,
                        ("protocol_3", "miou"): -0.82, ("protocol_3", "pq"): -0.08},
    "guda": {("protocol_1", "miou"): -6.38, ("protocol_1", "pq"): -2.90,
             ("protocol_2", "miou"): 1.88, ("protocol_2", "pq"): 0.41,
             ("protocol_3", "miou"): -6.30, ("protocol_3", "pq"): -4.80},
    "dacs_classmix": {("protocol_1", "miou"): -0.80, ("protocol_1", "pq"): -0.51,
                      ("protocol_2", "miou"): -0.50, ("protocol_2", "pq"): -1.57,
                      ("protocol_3", "miou"): -0.21, ("protocol_3", "pq"): 0.08},
}


@dataclasses.dataclass(frozen=True)
class Arm:
    """One method variant of a study.

    Attributes:
      name: the arm's name in the tables (also the run's `method`).
      overrides: dotted `KEY=VALUE` overrides applied on top of the study's config.
    """

    name: str
    overrides: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class Run:
    """One cell of the grid: an arm on one stream with one pretrained model."""

    arm: Arm
    stream: str
    pretrain_seed: int


# ------------------------------------------------------------------------------- arms and grid


def flatten_overrides(data: Mapping, prefix: str = "") -> list[str]:
    """A nested config mapping as dotted overrides: {"a": {"b": 1}} -> ["a.b=1"].

    Values are written as YAML flow scalars/lists, so `from_dict` parses them back to themselves.
    """
    out = []
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            out += flatten_overrides(value, f"{dotted}.")
        else:
            text = yaml.safe_dump(value, default_flow_style=True, width=1 << 20).strip()
            out.append(f"{dotted}={text.removesuffix('...').strip()}")
    return out


def shipped_arm(name: str) -> Arm:
    """An arm by name: "codeps" (the method as configured), "only_source", or a shipped ablation
    config (`configs/ablations/NAME.yaml`: its keys but `base` and `method` become overrides)."""
    if name == "codeps":
        return Arm("codeps")
    if name == BASELINE:
        return Arm(BASELINE, BASELINE_OVERRIDES)
    path = Path(str(resources.files("codeps_jax") / "configs" / "ablations" / f"{name}.yaml"))
    if not path.is_file():
        known = sorted(p.stem for p in path.parent.glob("*.yaml"))
        raise ConfigError(f"unknown arm {name!r}: neither 'codeps' nor a shipped ablation "
                          f"(configs/ablations/: {', '.join(known)}); define it with "
                          f"--arm NAME='KEY=VALUE ...'")
    # the file's own keys only (its `base` is the paper's setting, which the study's config is)
    data = {k: v for k, v in (yaml.safe_load(path.read_text()) or {}).items()
            if k not in ("base", "method")}
    return Arm(name, tuple(flatten_overrides(data)))


def parse_arm(text: str) -> Arm:
    """`NAME` (see shipped_arm) or `NAME=KEY=VALUE [KEY=VALUE ...]` (a `--set` before an
    override is allowed: `NAME=--set a.b=1 --set c=2`)."""
    name, sep, rest = text.partition("=")
    name = name.strip()
    if not name or not all(c.isalnum() or c in "_-." for c in name):
        raise ConfigError(f"arm {text!r}: expected NAME or NAME='KEY=VALUE ...' with a name of "
                          f"letters, digits, '_', '-' or '.'")
    if not sep:
        return shipped_arm(name)
    overrides = tuple(t for t in shlex.split(rest) if t != "--set")
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"arm {name!r}: override {item!r} must look like KEY=VALUE")
    if name == BASELINE:
        raise ConfigError(f"arm name {BASELINE!r} is the baseline every study runs; pick another")
    return Arm(name, overrides)


def parse_seeds(text: str) -> list[str]:
    """`5` -> the first five streams ("0".."4"); `0,3,7` or `00,02` -> those, as given."""
    text = text.strip()
    if text.isdigit() and "," not in text and not (len(text) > 1 and text.startswith("0")):
        n = int(text)
        if n < 1:
            raise ConfigError(f"--seeds {text!r}: need at least one stream")
        return [str(i) for i in range(n)]
    values = [v.strip() for v in text.split(",") if v.strip()]
    if not values or len(set(values)) != len(values):
        raise ConfigError(f"--seeds {text!r}: expected N or a comma-separated list of distinct "
                          f"values")
    return values


def grid(arms: Sequence[Arm], streams: Sequence[str], pretrain_seeds: Sequence[int]) -> list[Run]:
    """Every run of the study, the baseline first, then arm by arm (so that one arm's compiled
    step serves all its streams), each over pretrainings, then streams."""
    names = [a.name for a in arms]
    if len(set(names)) != len(names):
        raise ConfigError(f"arm names must be distinct, got {names}")
    ordered = [Arm(BASELINE, BASELINE_OVERRIDES)] + [a for a in arms if a.name != BASELINE]
    return [Run(arm, s, p) for arm in ordered for p in pretrain_seeds for s in streams]


def run_overrides(run: Run, stream_sets: Sequence[str]) -> list[str]:
    """The overrides of one run: its stream (`stream_sets`, each with `{}` for the stream's
    value), its pretraining seed and its arm's own, in that order."""
    return [*(s.replace("{}", run.stream) for s in stream_sets), f"seed={run.pretrain_seed}",
            *run.arm.overrides]


def run_key(config: Config) -> str:
    """A hash of everything that decides a run's result: its resolved config (but the method's
    name and the cache folder) and the XLA flags (they change the rounding)."""
    data = to_dict(dataclasses.replace(config, method="", cache_dir=None))
    data["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "")
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:12]


def run_dir(root: Path, run: Run, key: str) -> Path:
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in run.stream)
    return root / "runs" / run.arm.name / f"stream_{safe}-pretrain_{run.pretrain_seed}-{key}"


# ------------------------------------------------------------------------------------ statistics


def t_interval(values: Sequence[float], confidence: float = CONFIDENCE
               ) -> tuple[float, float | None, float | None]:
    """(mean, low, high) of the Student-t interval of the mean; low = high = None for n < 2.

    mean ± t_{(1+confidence)/2, n-1} · s / sqrt(n), s the sample standard deviation (ddof 1).
    """
    from scipy import stats

    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1 or x.size == 0 or not np.all(np.isfinite(x)):
        raise ValueError(f"t_interval needs a non-empty 1-D sequence of finite numbers, got {values!r}")
    mean = float(x.mean())
    if x.size < 2:
        return mean, None, None
    half = float(stats.t.ppf((1 + confidence) / 2, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return mean, mean - half, mean + half


def summarize(values: Sequence[float]) -> dict:
    """{mean, low, high, sd, n, values, excludes_zero} of `values` (see t_interval)."""
    mean, low, high = t_interval(values)
    return {"mean": mean, "low": low, "high": high, "n": len(values),
            "sd": float(np.std(values, ddof=1)) if len(values) > 1 else None,
            "values": [float(v) for v in values],
            "excludes_zero": None if low is None else bool(low > 0 or high < 0)}


def metric_of(metrics: Mapping, protocol: str, key: str) -> float | None:
    """A number of a run's metrics.json, None when the protocol or metric is absent / not finite."""
    p = metrics.get(protocol)
    value = None if not p else p.get(key)
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def paired_differences(records: Sequence[Mapping], arm: str, protocol: str, key: str,
                       baseline: str = BASELINE) -> tuple[list[tuple[int, str]], list[float]]:
    """The units (pretraining, stream) where both `arm` and `baseline` have the metric, and
    arm − baseline on each: the pairing is by unit, never by position in a list."""
    by_unit: dict[str, dict[tuple[int, str], float]] = {arm: {}, baseline: {}}
    for r in records:
        if r["arm"] in by_unit:
            value = metric_of(r["metrics"], protocol, key)
            if value is not None:
                by_unit[r["arm"]][(int(r["pretrain_seed"]), str(r["stream"]))] = value
    units = sorted(set(by_unit[arm]) & set(by_unit[baseline]))
    return units, [by_unit[arm][u] - by_unit[baseline][u] for u in units]


def compare(records: Sequence[Mapping], arm: str, baseline: str, protocol: str, key: str
            ) -> dict | None:
    """The paired difference arm − baseline of one metric (see summarize), with its units and
    verdict; None when no unit has both."""
    units, diffs = paired_differences(records, arm, protocol, key, baseline)
    if not diffs:
        return None
    d = summarize(diffs)
    d["units"] = [list(u) for u in units]
    d["verdict"] = verdict(d, dict((k, h) for k, _, h in METRICS).get(key, True))
    seeds = sorted({u[0] for u in units})
    if len(seeds) > 1:
        d["per_pretraining_mean"] = {
            str(s): float(np.mean([x for u, x in zip(units, diffs) if u[0] == s])) for s in seeds}
    return d


def analyze(records: Sequence[Mapping], arms: Sequence[str]) -> dict:
    """Per arm, protocol and metric: the arm's values (mean and interval) and its paired
    difference to the baseline (mean, interval, whether it excludes 0, "better" in the metric's
    direction), with the per-pretraining means of the difference when there are several."""
    out: dict = {}
    for arm in [BASELINE, *[a for a in arms if a != BASELINE]]:
        out[arm] = {}
        for protocol in PROTOCOLS:
            for key, _, _ in METRICS:
                values = [v for r in records if r["arm"] == arm
                          for v in [metric_of(r["metrics"], protocol, key)] if v is not None]
                if not values:
                    continue
                cell = {"value": summarize(values)}
                d = None if arm == BASELINE else compare(records, arm, BASELINE, protocol, key)
                if d is not None:
                    cell["difference"] = d
                out[arm][f"{protocol}.{key}"] = cell
    return out


def verdict(difference: Mapping, higher_is_better: bool) -> str:
    """"better" / "worse" (the interval excludes 0, in the metric's direction) or "cannot tell"."""
    if not difference.get("excludes_zero"):
        return "cannot tell"
    return "better" if (difference["mean"] > 0) == higher_is_better else "worse"


# ------------------------------------------------------------------------------------ running


RunFn = Callable[[Config, Path, Run], dict]


def run_study(config: Config, arms: Sequence[Arm], streams: Sequence[str], out: Path, *,
              run_fn: RunFn, pretrain_seeds: Sequence[int] = (0,),
              stream_sets: Sequence[str] = ("target.seed={}",), base_overrides: Sequence[str] = ()
              ) -> dict:
    """Runs every missing run of the grid (reusing finished ones), then writes OUT/study.json,
    OUT/table.md and OUT/study.png. Returns the study object (what study.json holds).

    Args:
      config: the study's config; each run is `from_dict(to_dict(config), run_overrides(...))`.
      arms: the arms besides the baseline (which every study runs).
      streams: the stream values substituted into `stream_sets`.
      out: the study's folder.
      run_fn: `(run_config, run_folder, run) -> metrics` (one online adaptation).
      pretrain_seeds: the `seed` of each pretraining (a run's seed is its pretraining's).
      stream_sets: overrides with `{}` where the stream's value goes.
      base_overrides: recorded in study.json (already applied to `config`).
    """
    out = Path(out)
    runs = grid(arms, streams, pretrain_seeds)
    base = to_dict(config)
    planned = []
    for run in runs:
        cfg = dataclasses.replace(from_dict(base, run_overrides(run, stream_sets)), method=run.arm.name)
        key = run_key(cfg)
        planned.append((run, cfg, key, run_dir(out, run, key)))
    done = sum((d / "run.json").is_file() for *_, d in planned)
    log.info("study: %d runs, %d already done, %d to run", len(planned), done, len(planned) - done)
    code = source_fingerprint()
    records = []
    for i, (run, cfg, key, folder) in enumerate(planned):
        record_path = folder / "run.json"
        if record_path.is_file():
            record = json.loads(record_path.read_text())
            if record.get("code") != code:
                log.warning("reusing %s, made by other code of the package (delete the folder to "
                            "run it again)", folder)
        else:
            log.info("study: run %d/%d (%d done, %d left): %s on stream %s, pretraining %d",
                     i + 1, len(planned), done, len(planned) - done, run.arm.name, run.stream,
                     run.pretrain_seed)
            t = time.perf_counter()
            metrics = run_fn(cfg, folder, run)
            record = {"arm": run.arm.name, "stream": run.stream, "pretrain_seed": run.pretrain_seed,
                      "overrides": run_overrides(run, stream_sets), "key": key, "code": code,
                      "seconds": round(time.perf_counter() - t, 1),
                      "metrics": {p: metrics.get(p) for p in (*PROTOCOLS, *KEPT)
                                  if metrics.get(p) is not None}}
            _write_json(record_path, record)  # last: the run counts as done from here on
            done += 1
        records.append(record)
    study = {"interval": INTERVAL, "confidence": CONFIDENCE, "base_overrides": list(base_overrides),
             "stream_sets": list(stream_sets), "streams": list(streams),
             "pretrain_seeds": list(pretrain_seeds),
             "arms": {r.arm.name: list(r.arm.overrides) for r in runs},
             "results": analyze(records, [a.name for a in arms]),
             "runs": [{**{k: r[k] for k in ("arm", "stream", "pretrain_seed", "key", "seconds",
                                           "metrics")},
                       "folder": str(folder.relative_to(out))}
                      for r, (*_, folder) in zip(records, planned)]}
    write_outputs(out, study)
    return study


def source_fingerprint() -> str:
    from codeps_jax.runtime.program_cache import code_fingerprint

    return code_fingerprint()[:12]


def _write_json(path: Path, obj) -> None:
    from codeps_jax.report.tables import write_metrics

    write_metrics(path, obj)


# ------------------------------------------------------------------------------------ reporting


def format_difference(d: Mapping | None, decimals: int) -> str:
    if not d:
        return "–"
    if d["low"] is None:
        return f"{d['mean']:+.{decimals}f} (n=1)"
    mark = "**" if d["excludes_zero"] else ""
    return f"{mark}{d['mean']:+.{decimals}f}{mark} [{d['low']:+.{decimals}f}, {d['high']:+.{decimals}f}]"


def format_value(d: Mapping | None, decimals: int) -> str:
    if not d:
        return "–"
    if d["low"] is None:
        return f"{d['mean']:.{decimals}f}"
    return f"{d['mean']:.{decimals}f} ± {(d['high'] - d['low']) / 2:.{decimals}f}"


def _decimals(key: str) -> int:
    return 3 if key == "abs_rel" else 2


def format_study_table(study: Mapping) -> str:
    """Markdown: each arm's means ± half-interval, then the paired differences to only source."""
    results = study["results"]
    cols = [(p, k, h) for p in PROTOCOLS for k, h, _ in METRICS
            if any(f"{p}.{k}" in r for r in results.values())]
    header = "| arm | " + " | ".join(f"P{p[-1]} {h}" for p, _, h in cols) + " |"
    rule = "|---|" + "---:|" * len(cols)
    n = sorted({c["value"]["n"] for r in results.values() for c in r.values()})
    lines = [f"Means over runs ± half of the 95 % interval (n = {', '.join(map(str, n))} runs; "
             f"{study['interval']}):", "", header, rule]
    for arm, r in results.items():
        lines.append(f"| {arm} | " + " | ".join(
            format_value(r.get(f"{p}.{k}", {}).get("value"), _decimals(k)) for p, k, _ in cols) + " |")
    lines += ["", f"Paired difference arm − {BASELINE}, mean [95 % interval]; bold where the "
                  "interval excludes 0 (↑: higher is better, ↓: lower):", "",
              "| arm | " + " | ".join(f"P{p[-1]} {h} {'↑' if _higher(k) else '↓'}"
                                     for p, k, h in cols) + " |", rule]
    for arm, r in results.items():
        if arm == BASELINE:
            continue
        lines.append(f"| {arm} | " + " | ".join(
            format_difference(r.get(f"{p}.{k}", {}).get("difference"), _decimals(k)) for p, k, _ in cols) + " |")
    return "\n".join(lines) + "\n"


def _higher(key: str) -> bool:
    return dict((k, h) for k, _, h in METRICS)[key]


def plot_forest(study: Mapping, path: Path) -> None:
    """study.png: one row per arm and metric, the paired difference's interval and mean, and the
    paper's difference (a cross) where it has one; one panel per protocol."""
    from matplotlib.figure import Figure

    results = study["results"]
    arms = [a for a in results if a != BASELINE]
    rows = [(a, k, h) for a in arms for k, h, _ in METRICS]
    fig = Figure(figsize=(4.0 * len(PROTOCOLS), 1.2 + 0.22 * max(1, len(rows))), dpi=100,
                 layout="constrained")
    axes = fig.subplots(1, len(PROTOCOLS), squeeze=False)[0]
    for ax, protocol in zip(axes, PROTOCOLS):
        ys = np.arange(len(rows))[::-1]
        for y, (arm, key, _) in zip(ys, rows):
            d = results[arm].get(f"{protocol}.{key}", {}).get("difference")
            if d is None:
                continue
            scale = 100.0 if key == "abs_rel" else 1.0  # AbsRel in hundredths, beside the points
            colour = "tab:blue" if d["excludes_zero"] else "tab:gray"
            if d["low"] is not None:
                ax.plot([d["low"] * scale, d["high"] * scale], [y, y], color=colour, linewidth=2)
            ax.plot([d["mean"] * scale], [y], "o", color=colour, markersize=4)
            paper = PAPER_DIFFERENCES.get(arm, {}).get((protocol, key))
            if paper is not None:
                ax.plot([paper * scale], [y], "x", color="tab:red", markersize=6)
        ax.axvline(0.0, color="black", linewidth=0.8)
        ax.set_yticks(ys, [f"{a} {h}{' ×100' if k == 'abs_rel' else ''}" for a, k, h in rows],
                      fontsize="small")
        ax.set_title(f"protocol {protocol[-1]}: arm − {BASELINE}")
        ax.grid(True, axis="x", alpha=0.3)
    handles = [axes[0].plot([], [], "x", color="tab:red", label="paper (KITTI-360 seq. 10)")[0],
               axes[0].plot([], [], "o-", color="tab:blue", label="95 % interval excludes 0")[0],
               axes[0].plot([], [], "o-", color="tab:gray", label="cannot tell")[0]]
    fig.legend(handles=handles, loc="outside lower center", ncols=3, fontsize="small")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")


def write_outputs(out: Path, study: Mapping) -> None:
    from codeps_jax.report.tables import write_text

    _write_json(out / "study.json", study)
    write_text(out / "table.md", "# Study\n\n" + format_study_table(study))
    plot_forest(study, out / "study.png")
