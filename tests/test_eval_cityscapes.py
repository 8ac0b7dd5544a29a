"""PQ / SQ / RQ and semantic IoU of codeps_jax.evaluation.metrics against cityscapesScripts' own evaluators.

Small random maps are written as the PNG + JSON files the official scripts read (panoptic: COCO
format with crowd segments; semantics: Cityscapes label-id images), and the scripts' inner
functions (``pq_compute_single_core``, ``evaluatePair``) score them.
"""

import types

import numpy as np
import pytest
from cityscapesscripts.evaluation import evalPanopticSemanticLabeling as cs_pq
from cityscapesscripts.evaluation import evalPixelLevelSemanticLabeling as cs_sem
from PIL import Image

from codeps_jax.classes import NUM_CLASSES, THING_IDS
from codeps_jax.data.labels import to_cityscapes_ids
from codeps_jax.evaluation.metrics import PanopticAccumulator, SemanticAccumulator
from codeps_jax.method.panoptic import panoptic_labels

# Our class c is Cityscapes category / label id CITYSCAPES_ID[c].
CITYSCAPES_ID = to_cityscapes_ids(np.arange(NUM_CLASSES, dtype=np.uint8)).astype(np.int64)
VOID = 255 * 1000


def _random_labels(rng, cells=(6, 8), block=4):
    """Blocky semantic and instance maps: thing cells with k in 1..3 or none (crowd), void cells."""
    semantic = rng.integers(0, NUM_CLASSES, cells)
    semantic[rng.random(cells) < 0.1] = 255
    k = rng.integers(0, 4, cells)  # 0: no instance id (a crowd region on thing classes)
    instance = np.where(np.isin(semantic, THING_IDS) & (k > 0), semantic * 1000 + k, 0)
    ones = np.ones((block, block), np.int64)
    return np.kron(semantic, ones).astype(np.uint8), np.kron(instance, ones).astype(np.int32)


def _random_prediction(rng, gt):
    """The ground truth with cells and pixels changed, and instances predicted on crowd regions."""
    pred = np.where(gt == VOID, 0, gt).astype(np.int64)
    h, w = gt.shape
    for _ in range(6):  # rectangles of random segments, some over crowd regions and void
        y, x = rng.integers(0, h - 2), rng.integers(0, w - 2)
        cls = rng.choice(THING_IDS) if rng.random() < 0.7 else rng.integers(0, NUM_CLASSES)
        k = rng.integers(1, 4) if cls in THING_IDS else 0
        pred[y : y + rng.integers(2, 9), x : x + rng.integers(2, 9)] = cls * 1000 + k
    noise = rng.random(gt.shape) < 0.15
    cls = rng.integers(0, NUM_CLASSES, gt.shape)
    pred[noise] = (cls * 1000 + np.where(np.isin(cls, THING_IDS), rng.integers(1, 4, gt.shape), 0))[noise]
    pred[rng.random(gt.shape) < 0.03] = VOID
    return pred


def _write_coco_panoptic(folder, name, panoptic, is_gt):
    """One PNG (segment id = value + 1, void 0) and its segments_info (ground truth: with the area
    and crowd flag createPanopticImgs writes)."""
    ids = np.where(panoptic == VOID, 0, panoptic + 1)
    rgb = np.stack([ids % 256, ids // 256 % 256, ids // 65536], -1).astype(np.uint8)
    Image.fromarray(rgb).save(folder / name)
    segments = []
    values, areas = np.unique(panoptic, return_counts=True)
    for value, area in zip(values, areas):
        if value == VOID:
            continue
        cls = int(value) // 1000
        segment = {"id": int(value) + 1, "category_id": int(CITYSCAPES_ID[cls])}
        if is_gt:
            segment["area"] = int(area)
            segment["iscrowd"] = int(cls in THING_IDS and value % 1000 == 0)
        segments.append(segment)
    return {"image_id": name[:-4], "file_name": name, "segments_info": segments}


def test_panoptic_quality_matches_cityscapesscripts(tmp_path, capsys):
    rng = np.random.default_rng(0)
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    acc = PanopticAccumulator(NUM_CLASSES, THING_IDS)
    pairs = []
    crowd_pixels = 0
    for i in range(4):
        semantic, instance = _random_labels(rng)
        gt = panoptic_labels(semantic, instance).astype(np.int64)
        pred = _random_prediction(rng, gt)
        crowd_pixels += np.sum(np.isin(semantic, THING_IDS) & (instance == 0))
        acc.update(pred, gt)
        pairs.append((_write_coco_panoptic(gt_dir, f"f{i}.png", gt, True),
                      _write_coco_panoptic(pred_dir, f"f{i}.png", pred, False)))
    assert crowd_pixels > 100
    categories = {int(CITYSCAPES_ID[c]): {"id": int(CITYSCAPES_ID[c]), "name": str(c),
                                          "isthing": int(c in THING_IDS)}
                  for c in range(NUM_CLASSES)}
    stat = cs_pq.pq_compute_single_core(0, pairs, str(gt_dir), str(pred_dir), categories)
    capsys.readouterr()  # the script's progress lines

    for c in range(NUM_CLASSES):
        theirs = stat[int(CITYSCAPES_ID[c])]
        assert (acc.tp[c], acc.fp[c], acc.fn[c]) == (theirs.tp, theirs.fp, theirs.fn), c
        np.testing.assert_allclose(acc.iou[c], theirs.iou, rtol=1e-12, atol=1e-12)
    assert acc.tp.sum() > 10 and acc.fp.sum() > 10 and acc.fn.sum() > 5

    expected = cs_pq.average_pq(stat, categories)
    result = acc.result()
    for ours, name in (("", "All"), ("_th", "Things"), ("_st", "Stuff")):
        for metric in ("pq", "sq", "rq"):
            np.testing.assert_allclose(result[metric + ours], 100 * expected[name][metric],
                                       rtol=1e-9, err_msg=metric + ours)
    for c in range(NUM_CLASSES):
        theirs = expected["per_class"][int(CITYSCAPES_ID[c])]["pq"]
        if acc.tp[c] + acc.fp[c] + acc.fn[c]:
            np.testing.assert_allclose(result["pq_per_class"][c], 100 * theirs, rtol=1e-9)


def test_crowd_is_not_void_for_panopticapi():
    """Crowd regions differ from void in two ways: a match's union keeps the predicted pixels on
    crowd, and only a same-class prediction on crowd is forgiven (checked against the script)."""
    car, person = THING_IDS[2], THING_IDS[0]
    gt = np.zeros((4, 10), np.int64)
    gt[:, :4] = car * 1000 + 1  # a 16 px car
    gt[:, 4:8] = car * 1000  # an 16 px crowd of cars
    pred = np.zeros_like(gt)
    pred[:, :6] = car * 1000 + 1  # the car and half the crowd: IoU 16/24 (not 16/16)
    pred[:, 6:8] = person * 1000 + 1  # a person on the crowd of cars: a false positive
    acc = PanopticAccumulator(NUM_CLASSES, THING_IDS)
    acc.update(pred, gt)
    assert (acc.tp[car], acc.fp[car], acc.fn[car]) == (1, 0, 0)
    assert acc.iou[car] == pytest.approx(16 / 24)
    assert acc.fp[person] == 1
    # Treating crowd as void instead would give IoU 1 and no false positive.
    void = PanopticAccumulator(NUM_CLASSES, THING_IDS)
    void.update(pred, np.where(gt == car * 1000, VOID, gt))
    assert void.iou[car] == pytest.approx(1.0) and void.fp[person] == 0


def test_semantic_iou_matches_cityscapesscripts(tmp_path, capsys):
    rng = np.random.default_rng(1)
    args = types.SimpleNamespace(evalInstLevelScore=False, evalPixelAccuracy=False,
                                 evalLabels=[], normalized=True)
    confusion = cs_sem.generateMatrix(args)
    acc = SemanticAccumulator(NUM_CLASSES)
    for i in range(3):
        gt = rng.integers(0, NUM_CLASSES - 1, (20, 28))  # the last class is never in the GT
        gt[rng.random(gt.shape) < 0.1] = 255
        pred = np.where(rng.random(gt.shape) < 0.3, rng.integers(0, NUM_CLASSES, gt.shape),
                        np.where(gt == 255, 0, gt))
        acc.update(pred, gt)
        gt_png, pred_png = tmp_path / f"gt{i}.png", tmp_path / f"pred{i}.png"
        Image.fromarray(to_cityscapes_ids(gt.astype(np.uint8))).save(gt_png)
        Image.fromarray(to_cityscapes_ids(pred.astype(np.uint8))).save(pred_png)
        cs_sem.evaluatePair(str(pred_png), str(gt_png), confusion, {}, {}, args)
    capsys.readouterr()
    theirs = np.array([cs_sem.getIouScoreForLabel(int(CITYSCAPES_ID[c]), confusion, args)
                       for c in range(NUM_CLASSES)])
    result = acc.result()
    iou = np.asarray(result["iou"])
    np.testing.assert_allclose(iou[:-1], theirs[:-1], rtol=1e-12)
    assert 0.3 < result["miou"] < 0.9
    np.testing.assert_allclose(result["miou"], np.mean(theirs[:-1]), rtol=1e-12)
    # A class predicted but absent from the ground truth: IoU 0 for the script (and in its mean),
    # NaN and left out of the mean here, as the release's "classes with ground truth" average.
    assert theirs[-1] == 0.0 and np.isnan(iou[-1])
