"""Tests for codeps_jax.evaluation.metrics: depth errors, confusion matrix / IoU and panoptic quality."""

import itertools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from codeps_jax.evaluation import metrics

THINGS = (2, 3)
NUM_CLASSES = 5


# --------------------------------------------------------------------------------------------------
# Depth
# --------------------------------------------------------------------------------------------------


def _torch():
    return pytest.importorskip("torch")


def _torch_release_depth_errors(pred, gt, min_depth=0.1, max_depth=80.0, median_scaling=True):
    """The release's rule with torch ops: valid = gt > 0; pred *= median(gt) / median(pred) with
    torch.median (lower middle value); then clamp both maps; means over all valid pixels."""
    torch = _torch()
    pred, gt = torch.as_tensor(np.asarray(pred, np.float32)), torch.as_tensor(np.asarray(gt, np.float32))
    valid = gt > 0
    g, p = gt[valid], pred[valid]
    if median_scaling:
        p = p * (torch.median(g) / torch.median(p))
    g, p = torch.clamp(g, min_depth, max_depth), torch.clamp(p, min_depth, max_depth)
    ratio = torch.maximum(g / p, p / g)
    out = {
        "abs_rel": torch.mean(torch.abs(g - p) / g),
        "sq_rel": torch.mean((g - p) ** 2 / g),
        "rmse": torch.sqrt(torch.mean((g - p) ** 2)),
        "rmse_log": torch.sqrt(torch.mean((torch.log(g) - torch.log(p)) ** 2)),
        "a1": (ratio < 1.25).float().mean(),
        "a2": (ratio < 1.25**2).float().mean(),
        "a3": (ratio < 1.25**3).float().mean(),
    }
    return {k: float(v) for k, v in out.items()}


def _release_like_depth(rng, size, num_valid):
    """gt with zeros (invalid), values below 0.1 and above 80 among the valid; pred that leaves
    [0.1, 80] after the scaling."""
    gt = rng.uniform(0.5, 79, size).astype(np.float32)
    flat = gt.reshape(-1)
    order = rng.permutation(gt.size)
    flat[order[num_valid:]] = 0.0
    flat[order[:3]] = (0.03, 85.0, 120.0)  # valid, but clamped
    pred = (gt * rng.uniform(0.3, 2.0, size) + 0.01).astype(np.float32)
    pred[0, 0], pred[-1, -1] = 500.0, 1e-3  # clamped after the scaling
    assert np.sum(gt > 0) == num_valid
    return pred, gt


@pytest.mark.parametrize("median_scaling", [True, False])
@pytest.mark.parametrize("size, num_valid", [((6, 7), 31), ((5, 8), 28), ((9, 12), 64)])
def test_depth_errors_match_the_release_rule_in_torch(median_scaling, size, num_valid):
    rng = np.random.default_rng(size[0] + median_scaling)
    pred, gt = _release_like_depth(rng, size, num_valid)
    expected = _torch_release_depth_errors(pred, gt, median_scaling=median_scaling)
    got = metrics.depth_errors(jnp.asarray(pred), jnp.asarray(gt), median_scaling=median_scaling)
    assert set(got) == set(metrics.DEPTH_METRICS)
    for name in metrics.DEPTH_METRICS:
        np.testing.assert_allclose(float(got[name]), expected[name], rtol=2e-5, err_msg=name)
    with jax.disable_jit():
        eager = metrics.depth_errors(
            jnp.asarray(pred), jnp.asarray(gt), median_scaling=median_scaling
        )
    jitted = jax.jit(lambda p, g: metrics.depth_errors(p, g, median_scaling=median_scaling))
    jitted = jitted(pred, gt)
    for name in metrics.DEPTH_METRICS:
        np.testing.assert_allclose(float(eager[name]), float(got[name]), rtol=1e-6)
        np.testing.assert_allclose(float(jitted[name]), float(got[name]), rtol=1e-6)


def test_median_scaling_uses_the_lower_middle_value_and_clamps_the_ground_truth():
    # Even count with distinct middles: torch.median takes the lower one, np.median their mean.
    torch = _torch()
    gt = np.array([[0.0, 2.0, 4.0, 6.0, 90.0]], np.float32)
    pred = np.array([[7.0, 1.0, 1.0, 3.0, 5.0]], np.float32)
    assert float(torch.median(torch.tensor([2.0, 4.0, 6.0, 90.0]))) == 4.0  # the lower middle
    got = metrics.depth_errors(jnp.asarray(pred), jnp.asarray(gt))
    expected = _torch_release_depth_errors(pred, gt)
    for name in metrics.DEPTH_METRICS:
        np.testing.assert_allclose(float(got[name]), expected[name], rtol=1e-6, err_msg=name)
    # By hand: ratio 4 / 1 = 4, pred [4, 4, 12, 20], gt clamped to [2, 4, 6, 80].
    g, p = np.array([2.0, 4.0, 6.0, 80.0]), np.array([4.0, 4.0, 12.0, 20.0])
    assert float(got["abs_rel"]) == pytest.approx(np.mean(np.abs(g - p) / g), rel=1e-6)
    assert float(got["rmse"]) == pytest.approx(np.sqrt(np.mean((g - p) ** 2)), rel=1e-6)
    # The mean of the middles (np.median) and an unclamped ground truth both give other numbers.
    mean_middle = pred[gt > 0] * (np.median(gt[gt > 0]) / np.median(pred[gt > 0]))
    assert not np.isclose(float(got["abs_rel"]), np.mean(np.abs(g - mean_middle) / g), rtol=1e-3)
    unclamped = gt[gt > 0]
    assert not np.isclose(float(got["abs_rel"]), np.mean(np.abs(unclamped - p) / unclamped), rtol=1e-3)


@pytest.mark.parametrize("count", [1, 2, 7, 8, 40])
def test_masked_lower_median_is_torch_median(count):
    torch = _torch()
    rng = np.random.default_rng(count)
    values = rng.integers(0, 6, (6, 8)).astype(np.float32)  # ties
    mask = np.zeros(values.size, bool)
    mask[rng.permutation(values.size)[:count]] = True
    mask = mask.reshape(values.shape)
    got = metrics._masked_lower_median(jnp.asarray(values), jnp.asarray(mask))
    assert float(got) == float(torch.median(torch.as_tensor(values[mask])))
    assert np.isnan(float(metrics._masked_lower_median(jnp.asarray(values), jnp.zeros_like(mask))))


def test_median_scaling_removes_a_global_scale():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 70, (8, 9)).astype(np.float32)
    gt[rng.random(gt.shape) < 0.3] = 0.0  # invalid
    gt[0, :3] = (0.05, 95.0, 150.0)  # valid, outside [0.1, 80]: both maps clamp alike
    got = metrics.depth_errors(jnp.asarray(gt * 0.37), jnp.asarray(gt))
    assert float(got["abs_rel"]) == pytest.approx(0.0, abs=1e-6)
    assert float(got["rmse"]) == pytest.approx(0.0, abs=1e-4)
    assert float(got["rmse_log"]) == pytest.approx(0.0, abs=1e-5)
    assert float(got["a1"]) == 1.0
    unscaled = metrics.depth_errors(jnp.asarray(gt * 0.37), jnp.asarray(gt), median_scaling=False)
    g = np.clip(gt[gt > 0], 0.1, 80.0)
    p = np.clip(0.37 * gt[gt > 0], 0.1, 80.0)
    assert float(unscaled["abs_rel"]) == pytest.approx(np.mean(np.abs(g - p) / g), rel=1e-5)


def test_depth_accumulator_means_over_images_and_round_trips():
    rng = np.random.default_rng(1)
    gts = rng.uniform(1, 60, (3, 6, 6)).astype(np.float32)
    preds = gts * rng.uniform(0.5, 1.5, (3, 6, 6)).astype(np.float32)
    gts[2] = 0.0  # no valid pixel: skipped
    batched = jax.vmap(metrics.depth_errors)(jnp.asarray(preds), jnp.asarray(gts))
    acc = metrics.DepthAccumulator()
    acc.update(batched)
    per_image = [metrics.depth_errors(jnp.asarray(p), jnp.asarray(g)) for p, g in zip(preds[:2], gts[:2])]
    result = acc.result()
    assert result["count"] == 2 and acc.skipped == 1
    for name in metrics.DEPTH_METRICS:
        np.testing.assert_allclose(result[name], np.mean([e[name] for e in per_image]), rtol=1e-5)
    restored = metrics.DepthAccumulator()
    restored.load_state_dict(json.loads(json.dumps(acc.state_dict())))
    assert restored.result() == result
    one = metrics.DepthAccumulator()
    one.update({k: v[0] for k, v in batched.items()})
    assert one.result()["count"] == 1
    with pytest.raises(ValueError, match="lack"):
        one.update({"abs_rel": 0.1})


def test_depth_errors_rejects_bad_shapes():
    with pytest.raises(ValueError, match="pred"):
        metrics.depth_errors(jnp.zeros((1, 4, 4)), jnp.zeros((1, 4, 4)))
    with pytest.raises(ValueError, match="gt shape"):
        metrics.depth_errors(jnp.zeros((4, 4)), jnp.zeros((4, 5)))


# --------------------------------------------------------------------------------------------------
# Semantic
# --------------------------------------------------------------------------------------------------


def test_confusion_matrix_matches_numpy_and_ignores_void():
    rng = np.random.default_rng(2)
    gt = rng.integers(0, 4, (2, 7, 9))
    gt[rng.random(gt.shape) < 0.2] = 255
    pred = rng.integers(0, 4, (2, 7, 9))
    expected = np.zeros((4, 4), np.int64)
    keep = gt != 255
    np.add.at(expected, (gt[keep], pred[keep]), 1)
    got = metrics.confusion_matrix(jnp.asarray(pred), jnp.asarray(gt), 4)
    assert got.shape == (4, 4)
    np.testing.assert_array_equal(got, expected)
    with jax.disable_jit():
        eager = metrics.confusion_matrix(jnp.asarray(pred), jnp.asarray(gt), 4)
    np.testing.assert_array_equal(eager, expected)
    with pytest.raises(ValueError, match="shape"):
        metrics.confusion_matrix(jnp.asarray(pred), jnp.asarray(gt[0]), 4)


def test_semantic_accumulator_known_answers():
    gt = np.array([[0, 0, 1, 1], [2, 2, 255, 255]])
    acc = metrics.SemanticAccumulator(4)
    acc.update(gt.clip(0, 3), gt)
    result = acc.result()
    assert result["miou"] == 1.0
    assert result["iou"][:3] == [1.0, 1.0, 1.0] and np.isnan(result["iou"][3])  # 3 absent from GT
    acc.reset()
    pred = np.array([[0, 1, 1, 1], [3, 2, 0, 0]])
    acc.update(pred, gt)
    iou = acc.result()["iou"]
    np.testing.assert_allclose(iou[:3], [1 / 2, 2 / 3, 1 / 2])
    assert np.isnan(iou[3])  # predicted but absent from the GT: excluded
    assert acc.result()["miou"] == pytest.approx((1 / 2 + 2 / 3 + 1 / 2) / 3)
    excluded = metrics.SemanticAccumulator(4, exclude=(1,))
    excluded.load_state_dict(json.loads(json.dumps(acc.state_dict())))
    # Class 1 leaves rows and columns: the class-0 pixel predicted as 1 counts against nothing.
    assert excluded.result()["miou"] == pytest.approx((1 + 1 / 2) / 2)
    assert np.isnan(excluded.result()["iou"][1])
    with pytest.raises(ValueError, match="classes"):
        metrics.SemanticAccumulator(3).load_state_dict(acc.state_dict())


@pytest.mark.parametrize("seed", range(4))
def test_excluded_classes_leave_the_confusion_matrix_as_in_the_release(seed):
    """The release's rule, in torch: ground-truth pixels of excluded classes are not counted, then
    the excluded rows and columns are cut out of the confusion matrix before IoU = tp / union."""
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(seed)
    c, exclude = 6, (2, 5)
    gt = rng.integers(0, c, (3, 20, 30))
    gt[rng.uniform(size=gt.shape) < 0.1] = 255
    pred = np.where(rng.uniform(size=gt.shape) < 0.6, gt % c, rng.integers(0, c, gt.shape))
    t_gt, t_pred = torch.tensor(gt), torch.tensor(pred)
    valid = (t_gt != 255) & ~sum(t_gt == i for i in exclude).bool()
    conf = torch.zeros(c * c, dtype=torch.int64)
    conf.index_add_(0, t_gt[valid] * c + t_pred[valid], torch.ones(int(valid.sum()), dtype=torch.int64))
    keep = torch.tensor([i for i in range(c) if i not in exclude])
    conf = conf.view(c, c)[keep][:, keep].double()
    expected = conf.diag() / (conf.sum(1) + conf.sum(0) - conf.diag())
    acc = metrics.SemanticAccumulator(c, exclude=exclude)
    acc.update(pred, gt)
    result = acc.result()
    np.testing.assert_allclose(np.asarray(result["iou"])[keep.numpy()], expected.numpy(), rtol=1e-12)
    assert all(np.isnan(result["iou"][i]) for i in exclude)
    assert result["miou"] == pytest.approx(float(expected.mean()), rel=1e-12)


# --------------------------------------------------------------------------------------------------
# Panoptic quality
# --------------------------------------------------------------------------------------------------


def _brute_force_pq(frames, num_classes, things):
    """Independent PQ: loops over segment pairs with boolean masks."""
    void = 255000
    tp, fp, fn, iou_sum = (np.zeros(num_classes) for _ in range(4))
    for pred, gt in frames:
        gt_segs = [s for s in np.unique(gt) if s != void]
        pred_segs = [s for s in np.unique(pred) if s != void]
        matched_gt, matched_pred = set(), set()
        for g, p in itertools.product(gt_segs, pred_segs):
            if g // 1000 != p // 1000:
                continue
            gm, pm = gt == g, pred == p
            inter = np.sum(gm & pm)
            union = np.sum(gm | pm) - np.sum(pm & (gt == void))
            if inter / union > 0.5:
                tp[g // 1000] += 1
                iou_sum[g // 1000] += inter / union
                matched_gt.add(g)
                matched_pred.add(p)
        for g in gt_segs:
            if g not in matched_gt:
                fn[g // 1000] += 1
        for p in pred_segs:
            pm = pred == p
            if p not in matched_pred and np.sum(pm & (gt == void)) <= 0.5 * np.sum(pm):
                fp[p // 1000] += 1

    def average(classes):
        rows = []
        for c in classes:
            if tp[c] + fp[c] + fn[c] == 0:
                continue
            d = tp[c] + fp[c] / 2 + fn[c] / 2
            rows.append((iou_sum[c] / d, iou_sum[c] / tp[c] if tp[c] else 0.0, tp[c] / d))
        return 100 * np.mean(rows, axis=0) if rows else np.full(3, np.nan)

    out = {}
    stuff = [c for c in range(num_classes) if c not in things]
    for suffix, classes in (("", range(num_classes)), ("_th", things), ("_st", stuff)):
        out.update(zip(("pq" + suffix, "sq" + suffix, "rq" + suffix), average(classes)))
    return out


def _random_panoptic(rng, shape):
    semantic = rng.integers(0, NUM_CLASSES, shape)
    ids = rng.integers(1, 4, shape)
    pan = semantic * 1000 + np.where(np.isin(semantic, THINGS), ids, 0)
    return np.where(rng.random(shape) < 0.1, 255000, pan)


def test_panoptic_accumulator_matches_brute_force():
    rng = np.random.default_rng(4)
    frames = []
    for _ in range(6):
        # Blocky maps so that segments are large enough to match.
        gt = np.kron(_random_panoptic(rng, (3, 4)), np.ones((3, 3), np.int64))
        pred = gt.copy()
        flip = rng.random(gt.shape) < 0.25
        pred[flip] = _random_panoptic(rng, gt.shape)[flip]
        frames.append((pred, gt))
    acc = metrics.PanopticAccumulator(NUM_CLASSES, THINGS)
    for pred, gt in frames[:3]:
        acc.update(pred, gt)
    acc.update(np.stack([p for p, _ in frames[3:]]), np.stack([g for _, g in frames[3:]]))
    expected = _brute_force_pq(frames, NUM_CLASSES, THINGS)
    result = acc.result()
    assert 0 < result["pq"] < 100 and result["rq"] < 100
    for key, value in expected.items():
        np.testing.assert_allclose(result[key], value, rtol=1e-9, err_msg=key)
    restored = metrics.PanopticAccumulator(NUM_CLASSES, THINGS)
    restored.load_state_dict(json.loads(json.dumps(acc.state_dict())))
    assert restored.result() == result  # no NaN here: every class appears


def test_panoptic_known_answers():
    gt = np.zeros((4, 10), np.int64)  # stuff 0 everywhere
    gt[:, :5] = 3001  # a 20 px car
    gt[:, 8:] = 255000  # void
    acc = metrics.PanopticAccumulator(NUM_CLASSES, THINGS)
    acc.update(gt, gt)
    result = acc.result()
    assert result["pq"] == result["sq"] == result["rq"] == 100.0
    assert result["pq_th"] == 100.0 and result["pq_st"] == 100.0

    pred = gt.copy()
    pred[:, 8:] = 1000  # stuff 1 entirely on void: no FP
    pred[0, :5] = 0  # car IoU 15/20
    acc.reset()
    acc.update(pred, gt)
    result = acc.result()
    assert result["pq_th"] == pytest.approx(75.0) and result["rq_th"] == 100.0
    assert result["pq_per_class"][1] != result["pq_per_class"][1]  # class 1 never appeared: NaN
    assert result["pq_st"] == pytest.approx(100 * 12 / 17)  # stuff 0: 12 px of GT, 17 predicted

    pred[:3, :5] = 2001  # car IoU 5/20: an FN and an FP; the person an FP; stuff 0 back to IoU 1
    acc.reset()
    acc.update(pred, gt)
    stats = metrics.panoptic_matching(pred, gt, NUM_CLASSES)
    np.testing.assert_array_equal(stats["tp"], [1, 0, 0, 0, 0])
    np.testing.assert_array_equal(stats["fp"], [0, 0, 1, 1, 0])
    np.testing.assert_array_equal(stats["fn"], [0, 0, 0, 1, 0])
    result = acc.result()
    assert result["pq"] == pytest.approx(100 / 3)
    assert result["pq_th"] == 0.0 and result["pq_st"] == 100.0
    with pytest.raises(ValueError, match="classes outside"):
        acc.update(np.full((2, 2), 7000), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="matching"):
        acc.update(np.zeros((2, 2)), np.zeros((2, 3)))


def test_panoptic_exclude_and_empty():
    acc = metrics.PanopticAccumulator(NUM_CLASSES, THINGS, exclude=(0,))
    acc.update(np.zeros((3, 3)), np.zeros((3, 3)))
    result = acc.result()
    assert np.isnan(result["pq"]) and np.isnan(result["pq_th"])
    assert result["pq_per_class"][0] == 100.0
