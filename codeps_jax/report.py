"""Results as the paper shows them: Markdown tables, a JSON file, colour maps, the curve over frames, TensorBoard."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import matplotlib
import numpy as np
from matplotlib.figure import Figure

from codeps_jax.classes import CLASS_NAMES, LABEL_DIVISOR, PALETTE, THING_IDS

PROTOCOLS: tuple[str, ...] = ("protocol_1", "protocol_2", "protocol_3")

# The paper's tab:baselines / tab:continual-learning columns plus delta_1 of tab:depth-adaptation.
TABLE_METRICS: tuple[str, ...] = ("miou", "pq", "sq", "rq", "rmse", "abs_rel", "a1")

# (header, higher is better, decimals). Percent metrics get two decimals like the paper; relative
# errors and accuracies get three because the differences between methods are often below 0.01.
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
_BOUNDARY_COLOR = np.array((255, 255, 255), np.uint8)
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_MAGMA_LUT = (matplotlib.colormaps["magma"](np.linspace(0.0, 1.0, 256))[:, :3] * 255.0 + 0.5).astype(np.uint8)
_PALETTE = np.asarray(PALETTE, np.uint8)


# ----------------------------------------------------------------------------------------------
# Tables and JSON
# ----------------------------------------------------------------------------------------------


def _as_number(value: Any) -> float | None:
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
        frames = _as_number(results[method].get("frames"))
        skipped = _as_number(results[method].get("skipped_frames"))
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
                cells.append(_as_number(block.get(metric)) if isinstance(block, Mapping) else None)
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
        cells = [_as_number(results[m][protocol]["class_iou"].get(name)) for m in methods]
        columns.append(_bold_best(cells, True, 2))
    header.append("mIoU")
    align.append("---:")
    columns.append(_bold_best([_as_number(results[m][protocol].get("miou")) for m in methods], True, 2))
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


# ----------------------------------------------------------------------------------------------
# Pictures
# ----------------------------------------------------------------------------------------------


def _check_map(name: str, array: np.ndarray) -> np.ndarray:
    array = np.asarray(array)
    if array.ndim == 3 and array.shape[-1] == 1:
        array = array[..., 0]
    if array.ndim != 2:
        raise ValueError(f"{name} must be [H, W] (or [H, W, 1]), got shape {array.shape}")
    return array


def _check_rgb(name: str, rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
    return rgb


def colorize_depth(depth: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Colours inverse depth with magma, scaled from its minimum to its 95th percentile (Monodepth2).

    Nearer pixels are brighter. Pixels that are invalid (mask False, depth <= 0 or not finite) are
    black and do not enter the scale.

    Args:
      depth: [H, W] or [H, W, 1] float depth in metres.
      valid: optional [H, W] bool mask of pixels to show.

    Returns:
      uint8 RGB [H, W, 3].
    """
    depth = _check_map("depth", depth).astype(np.float64)
    ok = np.isfinite(depth) & (depth > 0)
    if valid is not None:
        valid = _check_map("valid", valid)
        if valid.shape != depth.shape:
            raise ValueError(f"valid has shape {valid.shape}, depth {depth.shape}")
        ok &= valid.astype(bool)
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not ok.any():
        return out
    disp = 1.0 / depth[ok]
    vmin, vmax = float(disp.min()), float(np.percentile(disp, 95))
    scaled = (disp - vmin) / max(vmax - vmin, 1e-12)
    out[ok] = _MAGMA_LUT[np.clip(np.round(scaled * 255.0), 0, 255).astype(np.int64)]
    return out


def colorize_semantic(semantic: np.ndarray) -> np.ndarray:
    """Colours class ids with the Cityscapes palette of classes.PALETTE; void (255, any id outside
    0..NUM_CLASSES-1) is black.

    Args:
      semantic: [H, W] integer class ids.

    Returns:
      uint8 RGB [H, W, 3].
    """
    semantic = _check_map("semantic", semantic).astype(np.int64)
    known = (semantic >= 0) & (semantic < len(PALETTE))
    out = np.zeros(semantic.shape + (3,), np.uint8)
    out[known] = _PALETTE[semantic[known]]
    return out


def instance_color(class_id: int, instance_id: int) -> tuple[int, int, int]:
    """The shade of `class_id`'s palette colour for one instance, a pure function of the ids.

    The golden-ratio sequence spreads consecutive instance ids over [-0.5, 0.5): negative values
    darken the class colour towards black, positive ones lighten it towards white, so instances of
    one class stay recognisably that class and neighbouring ids differ most. Id 0 (no instance)
    gets the plain class colour.
    """
    base = _PALETTE[class_id].astype(np.float64)
    if instance_id <= 0:
        return tuple(int(c) for c in base)
    shade = (instance_id * _GOLDEN) % 1.0 - 0.5
    color = base + shade * (255.0 - base) if shade > 0 else base * (1.0 + shade)
    return tuple(int(c) for c in np.clip(np.round(color), 0, 255))


def colorize_instance(instance: np.ndarray) -> np.ndarray:
    """A random but stable colour per instance id, black where there is none."""
    ids = instance.astype(np.int64)
    h = (ids * 2654435761) & 0xFFFFFF
    rgb = np.stack([(h >> 16) & 255, (h >> 8) & 255, h & 255], -1).astype(np.uint8)
    rgb = (rgb // 2 + 100).astype(np.uint8)
    rgb[ids == 0] = 0
    return rgb


def panoptic_overlay(image: np.ndarray, panoptic: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """Blends the panoptic map over the image and draws white instance boundaries.

    Stuff segments take their class colour, thing instances a per-instance shade (instance_color);
    void pixels (class >= NUM_CLASSES, e.g. IGNORE_LABEL * LABEL_DIVISOR, or negative values) keep
    the image. Boundaries are the thing-instance pixels whose 4-neighbour has another panoptic id,
    drawn at full opacity whatever `alpha`.

    Args:
      image: uint8 RGB [H, W, 3].
      panoptic: [H, W] int, class * LABEL_DIVISOR + instance id (stuff: class * LABEL_DIVISOR).
      alpha: opacity of the colours in [0, 1].

    Returns:
      uint8 RGB [H, W, 3].
    """
    image = _check_rgb("image", image)
    panoptic = _check_map("panoptic", panoptic).astype(np.int64)
    if panoptic.shape != image.shape[:2]:
        raise ValueError(f"panoptic has shape {panoptic.shape}, image {image.shape[:2]}")
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    classes, ids = panoptic // LABEL_DIVISOR, panoptic % LABEL_DIVISOR
    labelled = (panoptic >= 0) & (classes < len(PALETTE))
    is_thing = labelled & np.isin(classes, THING_IDS) & (ids > 0)

    values, inverse = np.unique(np.where(labelled, panoptic, -1), return_inverse=True)
    lut = np.zeros((len(values), 3), np.float64)
    for i, value in enumerate(values):
        if value >= 0:
            cls, inst = divmod(int(value), LABEL_DIVISOR)
            lut[i] = instance_color(cls, inst if cls in THING_IDS else 0)
    colors = lut[inverse.reshape(panoptic.shape)]

    out = image.astype(np.float64)
    out[labelled] = (1.0 - alpha) * out[labelled] + alpha * colors[labelled]
    out = np.clip(np.round(out), 0, 255).astype(np.uint8)

    edge = np.zeros(panoptic.shape, bool)
    dy = panoptic[1:, :] != panoptic[:-1, :]
    dx = panoptic[:, 1:] != panoptic[:, :-1]
    edge[1:, :] |= dy
    edge[:-1, :] |= dy
    edge[:, 1:] |= dx
    edge[:, :-1] |= dx
    out[edge & is_thing] = _BOUNDARY_COLOR
    return out


def _put_header(width: int, height: int, titles: Sequence[str], tile_width: int) -> np.ndarray:
    band = np.full((height, width, 3), 255, np.uint8)
    scale = max(0.3, min(0.6, tile_width / 320.0))
    for i, title in enumerate(titles):
        (tw, th), _ = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        x = i * tile_width + max(2, (tile_width - tw) // 2)
        cv2.putText(band, title, (x, (height + th) // 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return band


def _placeholder(hw: tuple[int, int]) -> np.ndarray:
    tile = np.full(hw + (3,), 128, np.uint8)
    cv2.putText(tile, "n/a", (4, max(12, hw[0] // 2)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                cv2.LINE_AA)
    return tile


def _fit(array: np.ndarray, hw: tuple[int, int], interpolation: int) -> np.ndarray:
    if array.shape[:2] == hw:
        return array
    return cv2.resize(array, (hw[1], hw[0]), interpolation=interpolation)


def _upscale(tile: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour enlargement by an integer factor (each pixel becomes a factor² block)."""
    return tile if factor == 1 else np.repeat(np.repeat(tile, factor, axis=0), factor, axis=1)


def panoptic_legend(class_ids: Sequence[int], width: int) -> np.ndarray:
    """A white band of colour swatches with the class names of `class_ids`, wrapped to `width`;
    ids outside our classes (void) are left out.

    Returns:
      uint8 RGB [rows * 22 + 4, width, 3].
    """
    font, scale, box, pad = cv2.FONT_HERSHEY_SIMPLEX, 0.45, 14, 8
    items, x, row = [], pad, 0
    for c in sorted(set(int(c) for c in class_ids) & set(range(len(CLASS_NAMES)))):
        name = CLASS_NAMES[c] + (" (shades: instances)" if c in THING_IDS else "")
        (tw, _), _ = cv2.getTextSize(name, font, scale, 1)
        step = box + 4 + tw + 2 * pad
        if x + step > width and x > pad:
            x, row = pad, row + 1
        items.append((c, name, x, row))
        x += step
    band = np.full(((row + 1) * 22 + 4, width, 3), 255, np.uint8)
    for c, name, x0, r in items:
        y0 = 4 + r * 22
        band[y0:y0 + box, x0:x0 + box] = _PALETTE[c]
        cv2.putText(band, name, (x0 + box + 4, y0 + box - 2), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return band


def before_after_strip(images: Sequence[np.ndarray], before: Sequence[Mapping[str, np.ndarray]],
                       after: Sequence[Mapping[str, np.ndarray]], *,
                       min_tile_width: int = 256) -> np.ndarray:
    """Tiles frames with their predictions before and after adaptation, under a row of titles and
    above a legend of the panoptic colours.

    Columns: RGB | depth before | depth after | panoptic before | panoptic after. Depth is coloured
    with colorize_depth, panoptic maps with panoptic_overlay over the frame. Predictions of another
    size are resized to the frame (bilinear depth, nearest panoptic); a missing key gives a grey
    "n/a" tile. Small frames are enlarged by the smallest integer factor s (nearest neighbour,
    after colouring) that makes a tile at least `min_tile_width` pixels wide.

    Args:
      images: N uint8 RGB frames [H, W, 3] (a list, or an array [N, H, W, 3]), all one size.
      before, after: N dicts each with "depth" [H', W'] metres and "panoptic" [H', W'] int.

    Returns:
      uint8 RGB [header + N * s * H + legend, 5 * s * W, 3].
    """
    if not (len(images) == len(before) == len(after)) or len(images) == 0:
        raise ValueError(f"need as many frames as predictions (>= 1): {len(images)} images, "
                         f"{len(before)} before, {len(after)} after")
    hw = tuple(_check_rgb("images[0]", images[0]).shape[:2])
    factor = max(1, -(-min_tile_width // hw[1]))
    rows, classes = [], set()
    for i, image in enumerate(images):
        image = _check_rgb(f"images[{i}]", image)
        if image.shape[:2] != hw:
            raise ValueError(f"images[{i}] has size {image.shape[:2]}, images[0] {hw}")
        tiles = [image]
        for preds in (before[i], after[i]):
            if preds.get("depth") is None:
                tiles.append(_placeholder(hw))
            else:
                depth = _check_map("depth", preds["depth"]).astype(np.float32)
                tiles.append(colorize_depth(_fit(depth, hw, cv2.INTER_LINEAR)))
        for preds in (before[i], after[i]):
            if preds.get("panoptic") is None:
                tiles.append(_placeholder(hw))
            else:
                pan = _fit(_check_map("panoptic", preds["panoptic"]).astype(np.int32), hw,
                           cv2.INTER_NEAREST)
                cls = pan[pan >= 0] // LABEL_DIVISOR
                classes.update(np.unique(cls[cls < len(PALETTE)]).tolist())
                tiles.append(panoptic_overlay(image, pan))
        rows.append(np.concatenate([_upscale(t, factor) for t in tiles], axis=1))
    body = np.concatenate(rows, axis=0)
    tile_width = factor * hw[1]
    titles = ("RGB", "depth before", "depth after", "panoptic before", "panoptic after")
    header = _put_header(body.shape[1], max(14, min(24, tile_width // 8)), titles, tile_width)
    parts = [header, body] + ([panoptic_legend(sorted(classes), body.shape[1])] if classes else [])
    return np.concatenate(parts, axis=0)


def write_pictures(out_dir: str | os.PathLike, frames: Sequence[int], images: Sequence[np.ndarray],
                   before: Sequence[Mapping[str, np.ndarray]],
                   after: Sequence[Mapping[str, np.ndarray]]) -> None:
    """Depth colour maps, panoptic overlays and a before/after strip of a run's frames.

    Writes depth_<frame>.png (colorize_depth) and panoptic_<frame>.png (panoptic_overlay) of the
    `after` predictions for each frame, and before_after.png (before_after_strip) of them all;
    nothing when no frame is given.

    Args:
      out_dir: the folder to write into.
      frames: N frame indices, the files' numbers (five digits).
      images: N uint8 RGB frames [H, W, 3].
      before, after: N dicts each with "depth" [H, W] metres and "panoptic" [H, W] int.
    """
    for i, image, preds in zip(frames, images, after):
        save_png(os.path.join(out_dir, f"depth_{i:05d}.png"), colorize_depth(preds["depth"]))
        save_png(os.path.join(out_dir, f"panoptic_{i:05d}.png"), panoptic_overlay(image, preds["panoptic"]))
    if images:
        save_png(os.path.join(out_dir, "before_after.png"), before_after_strip(images, before, after))


def contact_sheet(seq: dict, frames: tuple[int, ...] | None = None) -> np.ndarray:
    """A grid (rows: frames; columns: RGB, depth, semantics, instances) of a synthetic sequence.

    Args:
      seq: the dict of `synthetic.render_sequence`.
      frames: frame indices to show (default: 4 spread over the sequence).
    Returns:
      uint8 [rows*H + gaps, 4*W + gaps, 3] RGB.
    """
    n = len(seq["rgb"])
    if frames is None:
        frames = tuple(sorted(set(np.linspace(0, n - 1, min(4, n)).round().astype(int).tolist())))
    h, w = seq["rgb"].shape[1:3]
    gap = 2
    sheet = np.full((len(frames) * (h + gap) - gap, 4 * (w + gap) - gap, 3), 255, np.uint8)
    for r, t in enumerate(frames):
        tiles = (seq["rgb"][t], colorize_depth(seq["depth"][t]),
                 colorize_semantic(seq["semantic"][t]), colorize_instance(seq["instance"][t]))
        for c, tile in enumerate(tiles):
            sheet[r * (h + gap):r * (h + gap) + h, c * (w + gap):c * (w + gap) + w] = tile
    return sheet


def save_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Writes a uint8 RGB [H, W, 3] array as PNG (cv2, so converted to BGR); creates parent folders."""
    rgb = _check_rgb("rgb", rgb)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    if not cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")


def plot_curve(curves: Mapping[str, Sequence[Mapping[str, Any]]], path: str | os.PathLike,
               keys: Sequence[str] = ("miou", "abs_rel")) -> None:
    """Plots running metrics over frames per method, one subplot per metric (the paper's Fig. 5).

    Points whose value is None / NaN / missing are skipped; a metric no method has says "no data".

    Args:
      curves: {method: [{"frame": int, key: float | None, ...}, ...]} (running means so far).
      path: the PNG to write (parent folders are created).
      keys: the metrics to plot, one subplot each.
    """
    if not keys:
        raise ValueError("plot_curve needs at least one key")
    # A bare Figure renders with Agg and leaves pyplot's global state and backend alone.
    fig = Figure(figsize=(4.2 * len(keys), 3.2), dpi=100, layout="constrained")
    axes = fig.subplots(1, len(keys), squeeze=False)[0]
    for ax, key in zip(axes, keys):
        name, higher, _ = METRIC_INFO.get(key, (key, True, 3))
        plotted = False
        for method, points in curves.items():
            xy = [(p.get("frame"), _as_number(p.get(key))) for p in points]
            xy = [(x, y) for x, y in xy if x is not None and y is not None]
            if xy:
                xs, ys = zip(*xy)
                ax.plot(xs, ys, label=str(method), linewidth=1.5)
                plotted = True
        if plotted:
            ax.legend(fontsize="small")
        else:
            ax.text(0.5, 0.5, "no data", ha="center", va="center", transform=ax.transAxes)
        unit = " [%]" if key in ("miou", "pq", "sq", "rq") else ""
        ax.set_title(f"{name} {'↑' if higher else '↓'}")
        ax.set_xlabel("frame")
        ax.set_ylabel(f"running mean {name}{unit}")
        ax.grid(True, alpha=0.3)
    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, format="png")


# ----------------------------------------------------------------------------------------------
# TensorBoard and the whole report
# ----------------------------------------------------------------------------------------------


class TensorBoardLogger:
    """A tensorboardX SummaryWriter that takes nested dicts and drops None / NaN / Inf values.

    Attributes:
      log_dir: the folder of the event files.
    """

    def __init__(self, log_dir: str | os.PathLike):
        from tensorboardX import SummaryWriter  # imported here: only runs that log pay for it

        self.log_dir = os.fspath(log_dir)
        self._writer = SummaryWriter(logdir=self.log_dir)

    def scalars(self, step: int, values: Mapping[str, Any], prefix: str = "") -> None:
        """Logs every finite number of `values` at `step`; nested dicts become "outer/inner" tags."""
        for key, value in values.items():
            tag = f"{prefix}{key}"
            if isinstance(value, Mapping):
                self.scalars(step, value, prefix=f"{tag}/")
                continue
            number = _as_number(value)
            if number is not None:
                self._writer.add_scalar(tag, number, int(step))

    def image(self, tag: str, step: int, rgb: np.ndarray) -> None:
        """Logs a uint8 RGB [H, W, 3] image."""
        self._writer.add_image(tag, _check_rgb("rgb", rgb), int(step), dataformats="HWC")

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> TensorBoardLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_report(out_dir: str | os.PathLike, results: Mapping[str, Mapping[str, Any]],
                 curves: Mapping[str, Sequence[Mapping[str, Any]]],
                 strips: Mapping[str, np.ndarray] | np.ndarray | None = None,
                 curve_keys: Sequence[str] = ("miou", "abs_rel"), *,
                 metrics: Any = None) -> dict[str, str]:
    """Writes metrics.json (`metrics`, else `results` as given), table.md, curve.png and the strips.

    Args:
      out_dir: the folder to write into (created).
      results: {method: metrics object} (see format_table).
      curves: {method: per-frame running metrics} (see plot_curve).
      strips: optional uint8 RGB pictures: one array (-> strip.png) or {name: array} (-> strip_<name>.png).
      curve_keys: the metrics of curve.png.
      metrics: what metrics.json holds, when not `results` (one run writes its own metrics object).

    Returns:
      {what: path} of the files written.
    """
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    written = {"metrics": os.path.join(out_dir, "metrics.json"), "table": os.path.join(out_dir, "table.md"),
               "curve": os.path.join(out_dir, "curve.png")}
    write_metrics(written["metrics"], results if metrics is None else metrics)
    write_table(written["table"], results)
    plot_curve(curves, written["curve"], keys=curve_keys)
    if strips is not None:
        named = {"": strips} if isinstance(strips, np.ndarray) else dict(strips)
        for name, rgb in named.items():
            safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(name))
            key = f"strip_{safe}" if safe else "strip"
            written[key] = os.path.join(out_dir, f"{key}.png")
            save_png(written[key], rgb)
    return written
