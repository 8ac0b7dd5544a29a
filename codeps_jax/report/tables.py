"""Results as the paper shows them: Markdown tables and JSON files."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from codeps_jax.classes import CLASS_NAMES


PROTOCOLS: tuple[str, ...] = ("protocol_1", "protocol_2", "protocol_3")


TABLE_METRICS: tuple[str, ...] = ("miou", "pq", "sq", "rq", "rmse", "abs_rel", "a1")


METRIC_INFO: dict[str, tuple[str, bool, int]] = {
    "miou": ("mIoU", True, 2),
    "pq": ("PQ", True, 2),
    "sq": ("SQ", True, 2),
    "rq": ("RQ", True, 2),
    "rmse": ("RMSE", False, 2),
    "abs_rel": ("AbsRel", False, 3),
    "sq_rel": ("SqRel", False, 3),
    "rmse_log": ("RMSElog", False, 3),
    "a1": ("δ1", True, 3),
    "a2": ("δ2", True, 3),
    "a3": ("δ3", True, 3),
    "loss": ("loss", False, 4),
}


MISSING = "–"


def as_number(value: Any) -> float | None:
    """A finite float, or None for None / NaN / Inf / anything that is not a number."""
    if value is None or isinstance(value, bool):
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _bold_best(cells: list[float | None], higher_is_better: bool, decimals: int) -> list[str]:
    """Formats one column; the best displayed value (all ties) is bold when two or more exist."""
    shown = [None if c is None else round(c, decimals) for c in cells]
    present = [c for c in shown if c is not None]
    best = (max if higher_is_better else min)(present) if len(present) >= 2 else None
    out = []
    for value in shown:
        if value is None:
            out.append(MISSING)
        elif best is not None and value == best:
            out.append(f"**{value:.{decimals}f}**")
        else:
            out.append(f"{value:.{decimals}f}")
    return out


def _markdown(header: list[str], align: list[str], columns: list[list[str]]) -> list[str]:
    rows = list(zip(*columns)) if columns else []
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def format_table(results: Mapping[str, Mapping[str, Any]], metrics: Sequence[str] = TABLE_METRICS) -> str:
    """Formats per-method results as a Markdown table in the layout of the paper's Tables II-IV.

    Rows are methods (in the order of `results`), then per protocol present in any method one
    column group with `metrics` (default: mIoU, PQ, SQ, RQ [%], RMSE [m], AbsRel, δ1). The best
    value of each column is bold (higher or lower is better per metric, ties all bold, compared at
    the displayed precision, only where two or more methods have a value); a missing protocol or
    metric, None and NaN show as "–". A legend line follows the table.

    Args:
      results: {method: metrics object} with keys "frames", "skipped_frames", "protocol_1..3";
        each protocol a dict of metric -> number (or None / missing).
      metrics: the metric keys of each column group, from METRIC_INFO.

    Returns:
      The Markdown text, ending with a newline.
    """
    unknown = [m for m in metrics if m not in METRIC_INFO]
    if unknown:
        raise ValueError(f"unknown metric(s) {unknown}; known: {sorted(METRIC_INFO)}")
    methods = list(results)
    protocols = [p for p in PROTOCOLS if any(isinstance(results[m].get(p), Mapping) for m in methods)]

    header, align = ["Method", "Frames"], [":---", "---:"]
    columns: list[list[str]] = [[str(m) for m in methods], []]
    for method in methods:
        frames = as_number(results[method].get("frames"))
        skipped = as_number(results[method].get("skipped_frames"))
        text = MISSING if frames is None else str(int(frames))
        if skipped:
            text += f" ({int(skipped)} skipped)"
        columns[1].append(text)

    for protocol in protocols:
        short = "P" + protocol.rsplit("_", 1)[-1]
        for metric in metrics:
            name, higher, decimals = METRIC_INFO[metric]
            header.append(f"{short} {name} {'↑' if higher else '↓'}")
            align.append("---:")
            cells = []
            for method in methods:
                block = results[method].get(protocol)
                cells.append(as_number(block.get(metric)) if isinstance(block, Mapping) else None)
            columns.append(_bold_best(cells, higher, decimals))

    lines = _markdown(header, align, columns)
    lines.append("")
    lines.append(
        "P1: online frames of the adapt part, scored before each update; P2: the held-out eval part "
        "after adaptation; P3: the source val split (forgetting). mIoU, PQ, SQ, RQ in %, RMSE in m. "
        "↑ higher / ↓ lower is better; best per column in bold; – not evaluated."
    )
    return "\n".join(lines) + "\n"


def format_class_table(results: Mapping[str, Mapping[str, Any]], protocol: str = "protocol_2") -> str:
    """Formats the per-class IoU of one protocol (the paper's Table V layout), best per class bold.

    Args:
      results: {method: metrics object}; `results[m][protocol]["class_iou"]` maps class name to
        IoU in percent or None.
      protocol: which protocol's class IoUs to show.

    Returns:
      Markdown text (rows = methods, columns = CLASS_NAMES then mIoU), or "" when no method has
      class IoUs for `protocol`.
    """
    methods = [m for m in results if isinstance(results[m].get(protocol), Mapping)
               and isinstance(results[m][protocol].get("class_iou"), Mapping)]
    if not methods:
        return ""
    header, align = ["Method"], [":---"]
    columns: list[list[str]] = [[str(m) for m in methods]]
    for name in CLASS_NAMES:
        header.append(name.replace("_", " "))
        align.append("---:")
        cells = [as_number(results[m][protocol]["class_iou"].get(name)) for m in methods]
        columns.append(_bold_best(cells, True, 2))
    header.append("mIoU")
    align.append("---:")
    columns.append(_bold_best([as_number(results[m][protocol].get("miou")) for m in methods], True, 2))
    return "\n".join(_markdown(header, align, columns)) + "\n"


def _jsonable(obj: Any) -> Any:
    """Plain JSON types: NaN/Inf -> None, numpy scalars/arrays -> Python, tuples -> lists."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if obj is None or isinstance(obj, str):
        return obj
    raise TypeError(f"cannot write a {type(obj).__name__} to JSON: {obj!r}")


def write_text(path: str | os.PathLike, text: str) -> None:
    # Written next to the target and renamed, so a killed run never leaves half a file behind.
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def write_metrics(path: str | os.PathLike, obj: Any) -> None:
    """Writes `obj` as indented JSON with sorted keys; NaN and Inf become null, numpy becomes Python.

    Args:
      path: the output file (parent folders are created; written atomically).
      obj: nested dicts / lists of numbers, strings, None, numpy scalars or arrays.

    Raises:
      TypeError: for a value that has no JSON form.
    """
    write_text(path, json.dumps(_jsonable(obj), sort_keys=True, indent=2, allow_nan=False) + "\n")


def write_table(path: str | os.PathLike, results: Mapping[str, Mapping[str, Any]]) -> None:
    """Writes format_table(results), then the per-class IoU table of protocol 2 if any, as Markdown."""
    text = "# Results\n\n" + format_table(results)
    classes = format_class_table(results, "protocol_2")
    if classes:
        text += "\n## Class IoU [%], protocol 2\n\n" + classes
    write_text(path, text)

