"""Scoring as the protocols do: the PQ ground truth, excluded classes, depth over which frames."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codeps_jax import classes
from codeps_jax.config import from_dict
from codeps_jax.data.sample import Sample
from codeps_jax.errors import UserError
from codeps_jax.method import panoptic
from codeps_jax.evaluation.protocols import (ProtocolMetrics, evaluate, exclude_ids, gt_panoptic,
                                   panoptic_ground_truth)


def test_ground_truth_panoptic_and_excluded_classes():
    sem = np.array([[0, 11], [255, 11]], np.uint8)
    inst = np.array([[0, 11003], [0, 11004]], np.int32)
    np.testing.assert_array_equal(gt_panoptic(sem, inst), [[0, 11003], [255000, 11004]])
    with pytest.raises(UserError, match="eval.exclude_classes"):
        exclude_ids(from_dict({"eval": {"exclude_classes": ["sky", "lava"]}}))
    assert exclude_ids(from_dict({"eval": {"exclude_classes": ["sky"]}})) == (8,)


def _numpy_release_abs_rel_rmse(pred, gt):
    """The release's depth rule in numpy: gt > 0, lower medians, both maps clamped to [0.1, 80]."""
    valid = gt > 0
    g, p = gt[valid].astype(np.float64), pred[valid].astype(np.float64)
    lower_median = lambda x: np.sort(x)[(x.size - 1) // 2]
    p = p * lower_median(g) / lower_median(p)
    g, p = np.clip(g, 0.1, 80.0), np.clip(p, 0.1, 80.0)
    return np.mean(np.abs(g - p) / g), np.sqrt(np.mean((g - p) ** 2))


def test_protocol_2_and_3_average_depth_over_the_labelled_frames_only():
    rng = np.random.default_rng(7)
    hw = (8, 12)
    samples, preds = [], []
    for i in range(5):
        gt = rng.uniform(1.0, 90.0, hw).astype(np.float32)
        gt[rng.random(hw) < 0.3] = 0.0
        labelled = i in (1, 3)
        samples.append(Sample(frames=rng.integers(0, 256, (3, *hw, 3), dtype=np.uint8),
                              intrinsics=(10.0, 10.0, 6.0, 4.0), depth=gt,
                              semantic=rng.integers(0, 14, hw).astype(np.uint8) if labelled else None))
        preds.append({"depth": (gt + rng.uniform(0.5, 20.0, hw)).astype(np.float32),
                      "semantic": rng.integers(0, 14, hw).astype(np.uint8),
                      "panoptic": rng.integers(0, 14, hw).astype(np.int64) * 1000})
    per_frame = [_numpy_release_abs_rel_rmse(p["depth"], s.depth) for p, s in zip(preds, samples)]
    on_labelled = np.mean([per_frame[i] for i in (1, 3)], axis=0)
    on_all = np.mean(per_frame, axis=0)
    assert not np.allclose(on_labelled, on_all, rtol=1e-3)

    config = from_dict({})
    queue = iter(preds)
    fake_predict = lambda params, stats, images: {k: v[None] for k, v in next(queue).items()}
    p2 = evaluate(None, None, None, samples, config, predict_fn=fake_predict)
    assert p2["frames"] == 5 and p2["labelled_frames"] == 2
    np.testing.assert_allclose([p2["abs_rel"], p2["rmse"]], on_labelled, rtol=1e-5)

    p1 = ProtocolMetrics(exclude_ids(config))  # protocol 1: every frame with depth
    for p, s in zip(preds, samples):
        p1.update(p, s)
    result = p1.result()
    np.testing.assert_allclose([result["abs_rel"], result["rmse"]], on_all, rtol=1e-5)
    restored = ProtocolMetrics(depth_labelled_only=True)
    restored.load_state_dict(p1.state_dict())
    assert restored.result() == result


# --------------------------------------------------------------------------------------------------
# Ground truth for PQ
# --------------------------------------------------------------------------------------------------


def _release_rule_ground_truth(semantic, instance, things):
    """The release's PQ ground truth, pixel by pixel: every thing pixel goes to the nearest
    instance centre (its rounded mean pixel) from where its offset points (the instance's mean;
    itself on crowd), centres in raster order break ties; a group takes the majority class of its
    thing pixels (ties: the smaller class); no centre: thing pixels are void."""
    h, w = semantic.shape
    means = {}
    for inst_id in sorted(set(instance.ravel().tolist())):
        if inst_id >= 1000 and inst_id // 1000 in things:
            ys, xs = zip(*[(y, x) for y in range(h) for x in range(w) if instance[y, x] == inst_id])
            means[inst_id] = (sum(ys) / len(ys), sum(xs) / len(xs))
    centres = sorted({(round(my), round(mx)) for my, mx in means.values()})
    group = np.zeros((h, w), np.int64)
    for y in range(h):
        for x in range(w):
            if semantic[y, x] in things and centres:
                ty, tx = means.get(int(instance[y, x]), (y, x))
                d = [(ty - cy) ** 2 + (tx - cx) ** 2 for cy, cx in centres]
                group[y, x] = d.index(min(d)) + 1
    out = np.where(semantic == 255, 255000, semantic.astype(np.int64) * 1000)
    out[np.isin(semantic, things)] = 255000
    for g in range(1, len(centres) + 1):
        classes = semantic[group == g].tolist()
        if classes:
            cls = min(set(classes), key=lambda c: (-classes.count(c), c))
            out[group == g] = cls * 1000 + g
    return out


def _same_segments(a, b):
    """Equal up to the instance numbering: same classes, and a bijection between the ids."""
    assert np.array_equal(a // 1000, b // 1000)
    pairs = set(zip(a.ravel().tolist(), b.ravel().tolist()))
    return len(pairs) == len({p for p, _ in pairs}) == len({q for _, q in pairs})


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_release_ground_truth_matches_the_release_rule(seed):
    things = classes.THING_IDS
    rng = np.random.default_rng(seed)
    cells = (4, 5)
    semantic = rng.choice([0, 3, 255, *things], cells)
    k = rng.integers(0, 3, cells)  # 0 on a thing class: crowd
    instance = np.where(np.isin(semantic, things) & (k > 0), semantic * 1000 + k, 0)
    ones = np.ones((3, 3), np.int64)
    semantic = np.kron(semantic, ones).astype(np.uint8)
    instance = np.kron(instance, ones).astype(np.int32)
    got = gt_panoptic(semantic, instance, ground_truth="release")
    expected = _release_rule_ground_truth(semantic, instance, things)
    assert _same_segments(got, expected)


def test_ground_truth_options_treat_crowd_as_the_release_and_panopticapi_do():
    """A car, a crowd of cars beside it, a person: the prediction is the release's ground truth."""
    car, person = classes.THING_IDS[2], classes.THING_IDS[0]
    semantic = np.zeros((8, 16), np.uint8)
    instance = np.zeros((8, 16), np.int32)
    semantic[2:6, 1:5], instance[2:6, 1:5] = car, car * 1000 + 1
    semantic[2:6, 5:7] = car  # crowd, nearest to the car's centre
    semantic[1:7, 10:14], instance[1:7, 10:14] = person, person * 1000 + 1
    release = gt_panoptic(semantic, instance, ground_truth="release")
    assert len(np.unique(release[semantic == car])) == 1  # the crowd joined the car
    api = gt_panoptic(semantic, instance)
    np.testing.assert_array_equal(api[2:6, 5:7], car * 1000)  # the car's crowd region
    np.testing.assert_array_equal(api, panoptic.panoptic_labels(semantic, instance))
    with pytest.raises(ValueError, match="ground truth"):
        gt_panoptic(semantic, instance, ground_truth="coco")

    sample = Sample(frames=np.zeros((3, 8, 16, 3), np.uint8), intrinsics=(8.0, 8.0, 8.0, 4.0),
                    semantic=semantic, instance=instance)
    pred = {"semantic": semantic, "panoptic": release, "depth": np.ones((8, 16), np.float32)}
    pq = {}
    for option in ("panopticapi", "release"):
        config = from_dict({"eval": {"panoptic_ground_truth": option}})
        metrics = ProtocolMetrics(panoptic_gt=panoptic_ground_truth(config))
        metrics.update(pred, sample)
        pq[option] = metrics.panoptic.result()["pq_per_class"][car]
    # Release: a perfect match. panopticapi: the crowd pixels stay in the union, IoU 16/24.
    assert pq["release"] == pytest.approx(100.0)
    assert pq["panopticapi"] == pytest.approx(100 * 16 / 24)
