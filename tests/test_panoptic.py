"""Tests for codeps_jax.method.panoptic: instance targets and the jitted panoptic post-processing."""

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from codeps_jax.evaluation.metrics import PanopticAccumulator
from codeps_jax.method import panoptic

THINGS = (2, 3)
NUM_CLASSES = 5


def _two_instances():
    """A 32x40 scene: road (0), a car (3, id 3001) and a person (2, id 2002), a void strip."""
    semantic = np.zeros((32, 40), np.uint8)
    instance = np.zeros((32, 40), np.int32)
    semantic[4:10, 5:15] = 3
    instance[4:10, 5:15] = 3001
    semantic[18:30, 24:35] = 2
    instance[18:30, 24:35] = 2002
    semantic[:, 38:] = 255
    return semantic, instance


# --------------------------------------------------------------------------------------------------
# instance_targets
# --------------------------------------------------------------------------------------------------


def test_instance_targets_known_answers():
    semantic, instance = _two_instances()
    t = panoptic.instance_targets(
        semantic, instance, sigma=2.0, thing_ids=THINGS, small_instance_area=100
    )
    assert t["center"].shape == (32, 40, 1) and t["center"].dtype == np.float32
    assert t["offset"].shape == (32, 40, 2) and t["offset"].dtype == np.float32
    center = t["center"][..., 0]
    # Car: mean pixel (6.5, 9.5) -> peak at (6, 10); person: (23.5, 29) -> (24, 29) (halves to even).
    assert center[6, 10] == 1.0 and center[24, 29] == 1.0
    np.testing.assert_allclose(center[6, 12], np.exp(-4 / 8), rtol=1e-6)
    np.testing.assert_allclose(center[8, 11], np.exp(-5 / 8), rtol=1e-6)
    assert center[6, 10 + 8] == 0.0  # beyond 3 sigma + 1 = 7 px
    assert center.max() == 1.0
    np.testing.assert_allclose(t["offset"][4, 5], [6.5 - 4, 9.5 - 5])
    np.testing.assert_allclose(t["offset"][29, 24], [23.5 - 29, 29.0 - 24])
    assert np.all(t["offset"][instance == 0] == 0)
    np.testing.assert_array_equal(t["offset_weights"], (instance > 0).astype(np.float32))
    np.testing.assert_array_equal(t["center_weights"], (semantic != 255).astype(np.float32))
    # Car has 60 px < 100 (weight 3), the person 132 px (weight 1); void weight 0.
    sw = t["semantic_weights"]
    assert np.all(sw[instance == 3001] == 3) and np.all(sw[instance == 2002] == 1)
    assert np.all(sw[semantic == 255] == 0) and np.all(sw[(instance == 0) & (semantic == 0)] == 1)


def test_instance_targets_heatmap_is_max_over_instances_and_ignores_stuff_ids():
    semantic = np.zeros((20, 20), np.uint8)
    instance = np.zeros((20, 20), np.int32)
    semantic[5, 5] = semantic[5, 9] = 3
    instance[5, 5], instance[5, 9] = 3001, 3002
    instance[15, 15] = 1001  # class 1 is stuff: not an instance
    t = panoptic.instance_targets(semantic, instance, sigma=3.0, thing_ids=THINGS)
    ys, xs = np.mgrid[:20, :20]
    def gaussian(y, x):  # sigma 3, cut off at 3 sigma + 1 = 10 px
        g = np.exp(-((ys - y) ** 2 + (xs - x) ** 2) / 18.0)
        return g * (np.abs(ys - y) <= 10) * (np.abs(xs - x) <= 10)

    expected = np.maximum(gaussian(5, 5), gaussian(5, 9))
    np.testing.assert_allclose(t["center"][..., 0], expected, rtol=1e-6, atol=1e-7)
    assert t["offset_weights"][15, 15] == 0


def _release_rule_targets(instance, sigma, things):
    """The release's centre/offset rule, pixel by pixel: the peak at the mean pixel rounded half to
    even, the Gaussian cut off at 3 sigma + 1 px per axis, the maximum over instances; offsets to
    the unrounded mean."""
    h, w = instance.shape
    center = np.zeros((h, w))
    offset = np.zeros((h, w, 2))
    reach = 3 * sigma + 1
    for inst_id in sorted(set(instance.ravel().tolist())):
        if inst_id < 1000 or inst_id // 1000 not in things:
            continue
        pixels = [(y, x) for y in range(h) for x in range(w) if instance[y, x] == inst_id]
        my = sum(y for y, _ in pixels) / len(pixels)
        mx = sum(x for _, x in pixels) / len(pixels)
        py, px = round(my), round(mx)  # Python's round: halves to even
        for y in range(h):
            for x in range(w):
                if abs(y - py) <= reach and abs(x - px) <= reach:
                    g = math.exp(-((y - py) ** 2 + (x - px) ** 2) / (2 * sigma**2))
                    center[y, x] = max(center[y, x], g)
        for y, x in pixels:
            offset[y, x] = (my - y, mx - x)
    return center, offset


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    boxes=st.lists(
        st.tuples(st.integers(0, 13), st.integers(0, 17), st.integers(1, 6), st.integers(1, 6),
                  st.sampled_from([1, 2, 3, 4])),
        min_size=1, max_size=5,
    ),
)
def test_instance_targets_match_the_release_rule(seed, boxes):
    """Random rectangles (even sides give means ending in .5) and scattered instance pixels."""
    rng = np.random.default_rng(seed)
    instance = np.zeros((14, 18), np.int32)
    for k, (y, x, bh, bw, cls) in enumerate(boxes, start=1):
        instance[y : y + bh, x : x + bw] = cls * 1000 + k
    scatter = rng.random(instance.shape) < 0.05
    instance[scatter] = rng.choice([2001, 3001, 3999, 1005, 2, 3], scatter.sum())
    semantic = np.where(instance >= 1000, instance // 1000, 0).astype(np.uint8)
    sigma = 2.0
    t = panoptic.instance_targets(semantic, instance, sigma=sigma, thing_ids=THINGS)
    center, offset = _release_rule_targets(instance, sigma, THINGS)
    np.testing.assert_allclose(t["center"][..., 0], center, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(t["offset"], offset, rtol=1e-6, atol=1e-5)


def test_instance_centre_rounds_halves_to_even():
    """Means 2.5 and 5.5 (x), 0.5 (y): peaks at x = 2 and 6, y = 0, where truncation gives 2, 5, 0."""
    semantic = np.full((3, 12), 3, np.uint8)
    instance = np.zeros((3, 12), np.int32)
    instance[0:2, 2:4] = 3001  # mean (0.5, 2.5) -> (0, 2)
    instance[0:2, 5:7] = 3002  # mean (0.5, 5.5) -> (0, 6)
    t = panoptic.instance_targets(semantic, instance, sigma=1.0, thing_ids=THINGS)
    c = t["center"][..., 0]
    assert c[0, 2] == 1.0 and c[0, 6] == 1.0 and c[0, 5] < 1.0 and c[1, 2] < 1.0
    np.testing.assert_allclose(t["offset"][1, 3], [0.5 - 1, 2.5 - 3])


def test_instance_targets_rejects_bad_shapes():
    with pytest.raises(ValueError, match="semantic"):
        panoptic.instance_targets(np.zeros((2, 3, 1)), np.zeros((2, 3, 1)))
    with pytest.raises(ValueError, match="instance shape"):
        panoptic.instance_targets(np.zeros((2, 3)), np.zeros((3, 2)))


def test_panoptic_labels():
    semantic = np.array([[0, 3, 3, 255], [1, 3, 2, 2]], np.uint8)
    instance = np.array([[0, 3001, 3001, 0], [0, 0, 2005, 2005]], np.int32)
    # The car pixel without an instance id is the car's crowd region, 3000.
    expected = [[0, 3001, 3001, 255000], [1000, 3000, 2005, 2005]]
    got = panoptic.panoptic_labels(semantic, instance, thing_ids=THINGS)
    np.testing.assert_array_equal(got, expected)
    # Instance k = 0 (Cityscapes counts from 0) moves to the smallest free k of its class.
    semantic = np.array([[3, 3, 3, 3, 2]], np.uint8)
    instance = np.array([[3000, 3001, 3003, 0, 2000]], np.int32)
    got = panoptic.panoptic_labels(semantic, instance, thing_ids=THINGS)
    np.testing.assert_array_equal(got, [[3002, 3001, 3003, 3000, 2001]])


# --------------------------------------------------------------------------------------------------
# find_centers / group_pixels
# --------------------------------------------------------------------------------------------------


def _brute_force_centers(heat, threshold, kernel):
    h, w = heat.shape
    r = kernel // 2
    found = []
    for y, x in itertools.product(range(h), range(w)):
        window = heat[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1]
        if heat[y, x] > threshold and heat[y, x] >= window.max():
            found.append((heat[y, x], y, x))
    return sorted(found, reverse=True)


@pytest.mark.parametrize("kernel", [3, 7])
def test_find_centers_matches_brute_force_nms(kernel):
    rng = np.random.default_rng(kernel)
    heat = rng.random((13, 17)).astype(np.float32)
    expected = _brute_force_centers(heat, 0.3, kernel)
    heat_j = jnp.asarray(heat[..., None])
    yx, valid = panoptic.find_centers(heat_j, threshold=0.3, nms_kernel=kernel, top_k=50)
    assert yx.shape == (50, 2) and yx.dtype == jnp.int32 and valid.shape == (50,)
    assert int(valid.sum()) == len(expected) > 1
    yx_expected = [(y, x) for _, y, x in expected]
    np.testing.assert_array_equal(np.asarray(yx)[np.asarray(valid)], yx_expected)
    # A smaller top_k keeps the best-scoring ones.
    yx2, valid2 = panoptic.find_centers(heat_j, threshold=0.3, nms_kernel=kernel, top_k=2)
    assert bool(valid2.all())
    np.testing.assert_array_equal(np.asarray(yx2), yx_expected[:2])


def test_find_centers_threshold_and_tiny_image():
    heat = np.zeros((3, 4, 1), np.float32)
    heat[1, 2] = 0.5
    heat[0, 0] = 0.1  # not above the threshold
    yx, valid = panoptic.find_centers(jnp.asarray(heat), threshold=0.1, top_k=20)  # 12 px < top_k
    assert yx.shape == (20, 2) and int(valid.sum()) == 1
    np.testing.assert_array_equal(yx[0], [1, 2])
    _, valid = panoptic.find_centers(jnp.zeros((4, 4, 1)))
    assert not bool(valid.any())


def test_find_centers_jit_and_errors():
    heat = jnp.asarray(np.random.default_rng(0).random((9, 11, 1)), jnp.float32)
    a = panoptic.find_centers(heat, top_k=10)
    b = jax.jit(lambda c: panoptic.find_centers(c, top_k=10))(heat)
    with jax.disable_jit():
        c = panoptic.find_centers(heat, top_k=10)
    for x, y in ((a, b), (a, c)):
        np.testing.assert_array_equal(x[0], y[0])
        np.testing.assert_array_equal(x[1], y[1])
    with pytest.raises(ValueError, match="center"):
        panoptic.find_centers(jnp.zeros((9, 11)))
    with pytest.raises(ValueError, match="odd"):
        panoptic.find_centers(heat, nms_kernel=4)


def test_group_pixels_matches_brute_force():
    rng = np.random.default_rng(1)
    offset = rng.normal(0, 4, (7, 9, 2)).astype(np.float32)
    yx = rng.integers(0, 7, (6, 2)).astype(np.int32)
    valid = np.array([True, False, True, True, False, True])
    index = panoptic.group_pixels(jnp.asarray(offset), jnp.asarray(yx), jnp.asarray(valid))
    index = np.asarray(index)
    assert index.dtype == np.int32
    for y, x in itertools.product(range(7), range(9)):
        p = np.array([y, x]) + offset[y, x]
        d = [np.sum((p - c) ** 2) if v else np.inf for c, v in zip(yx, valid)]
        assert index[y, x] == int(np.argmin(d)) + 1
    assert set(np.unique(index)) <= {1, 3, 4, 6}
    none = panoptic.group_pixels(jnp.asarray(offset), jnp.asarray(yx), jnp.zeros(6, bool))
    assert not np.asarray(none).any()
    with pytest.raises(ValueError, match="valid"):
        panoptic.group_pixels(jnp.asarray(offset), jnp.asarray(yx), jnp.zeros(5, bool))
    with pytest.raises(ValueError, match="offset"):
        panoptic.group_pixels(jnp.zeros((7, 9, 3)), jnp.asarray(yx), jnp.asarray(valid))


# --------------------------------------------------------------------------------------------------
# panoptic_fusion
# --------------------------------------------------------------------------------------------------


def _fuse(semantic, center, offset, **kw):
    kw.setdefault("thing_ids", THINGS)
    args = (jnp.asarray(semantic), jnp.asarray(center), jnp.asarray(offset))
    return np.asarray(panoptic.panoptic_fusion(*args, **kw))


def test_fusion_of_perfect_targets_gives_pq_100():
    semantic, instance = _two_instances()
    t = panoptic.instance_targets(semantic, instance, sigma=2.0, thing_ids=THINGS)
    pan = _fuse(semantic, t["center"], t["offset"])
    assert pan.dtype == np.int32
    gt = panoptic.panoptic_labels(semantic, instance, thing_ids=THINGS)
    # The car and the person are the first instance of their class each.
    np.testing.assert_array_equal(pan, np.where(instance > 0, instance // 1000 * 1000 + 1, gt))
    acc = PanopticAccumulator(NUM_CLASSES, THINGS)
    acc.update(pan, gt)
    assert acc.result()["pq"] == pytest.approx(100.0)


def test_fusion_majority_vote_per_class_ids_void_and_stuff_area():
    semantic = np.zeros((12, 16), np.int32)
    semantic[:, 10:] = 1  # stuff class 1: 72 px
    semantic[0, 0] = 4  # stuff class 4: 1 px
    semantic[2:6, 1:5] = 3  # instance A: 12 px car + 4 px person -> car
    semantic[2, 1:5] = 2
    semantic[8:11, 1:4] = 2  # instance B: person
    semantic[8:11, 5:8] = 2  # instance C: person
    semantic[11, 15] = 255
    center = np.zeros((12, 16, 1), np.float32)
    centers = [(3, 2), (9, 2), (9, 6)]
    for (y, x), score in zip(centers, (0.9, 0.8, 0.7)):
        center[y, x] = score
    ys, xs = np.mgrid[:12, :16]
    owner = np.select(
        [(ys < 7), (xs < 5)], [0, 1], default=2
    )  # nearest-centre layout of the three blobs
    cy = np.array([c[0] for c in centers])[owner]
    cx = np.array([c[1] for c in centers])[owner]
    offset = np.stack([cy - ys, cx - xs], -1).astype(np.float32)
    pan = _fuse(semantic, center, offset, stuff_area=2)
    assert np.all(pan[2:6, 1:5] == 3001)  # person pixels of A take the majority class
    assert np.all(pan[8:11, 1:4] == 2001) and np.all(pan[8:11, 5:8] == 2002)
    assert np.all(pan[semantic == 0] == 0) and np.all(pan[semantic == 1] == 1000)
    assert pan[0, 0] == 255000  # stuff below stuff_area
    assert pan[11, 15] == 255000
    assert _fuse(semantic, center, offset)[0, 0] == 4000
    # No centre above the threshold: thing pixels become void.
    pan = _fuse(semantic, np.zeros_like(center), offset)
    assert np.all(pan[np.isin(semantic, THINGS)] == 255000)


def test_fusion_jit_vmap_and_no_jit_agree():
    rng = np.random.default_rng(3)
    sem = jnp.asarray(rng.integers(0, NUM_CLASSES, (3, 10, 12)), jnp.int32)
    ctr = jnp.asarray(rng.random((3, 10, 12, 1)), jnp.float32)
    off = jnp.asarray(rng.normal(0, 3, (3, 10, 12, 2)), jnp.float32)

    def fuse(s, c, o):
        return panoptic.panoptic_fusion(s, c, o, thing_ids=THINGS, top_k=8, nms_kernel=3)

    batched = np.asarray(jax.jit(jax.vmap(fuse))(sem, ctr, off))
    with jax.disable_jit():
        eager = np.stack([np.asarray(fuse(s, c, o)) for s, c, o in zip(sem, ctr, off)])
    np.testing.assert_array_equal(batched, eager)
    assert np.any(batched % 1000 > 0)


def test_fusion_rejects_bad_shapes():
    sem, ctr, off = jnp.zeros((4, 5), jnp.int32), jnp.zeros((4, 5, 1)), jnp.zeros((4, 5, 2))
    with pytest.raises(ValueError, match="semantic"):
        panoptic.panoptic_fusion(sem[None], ctr, off)
    with pytest.raises(ValueError, match="offset"):
        panoptic.panoptic_fusion(sem, ctr, off[:, :4])
    with pytest.raises(ValueError, match="center"):
        panoptic.panoptic_fusion(sem, ctr[..., 0], off)
    with pytest.raises(ValueError, match="thing_ids"):
        panoptic.panoptic_fusion(sem, ctr, off, thing_ids=())


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), num_peaks=st.integers(0, 6))
def test_fusion_invariants(seed, num_peaks):
    rng = np.random.default_rng(seed)
    h, w = 9, 11
    semantic = rng.integers(0, NUM_CLASSES, (h, w))
    semantic[rng.random((h, w)) < 0.1] = 255
    center = rng.random((h, w, 1)).astype(np.float32) * 0.1  # all below the threshold
    for _ in range(num_peaks):
        center[rng.integers(h), rng.integers(w)] = rng.uniform(0.2, 1.0)
    offset = rng.normal(0, 3, (h, w, 2)).astype(np.float32)
    pan = _fuse(semantic, center, offset, top_k=5, nms_kernel=3)
    yx, valid = panoptic.find_centers(jnp.asarray(center), nms_kernel=3, top_k=5)
    index = np.asarray(panoptic.group_pixels(jnp.asarray(offset), yx, valid))

    thing = np.isin(semantic, THINGS)
    assert np.all(pan[semantic == 255] == 255000)
    stuff = ~thing & (semantic != 255)
    np.testing.assert_array_equal(pan[stuff], semantic[stuff] * 1000)
    if bool(valid.any()):
        # Every thing pixel is in exactly one instance of a thing class ...
        assert np.all(np.isin(pan[thing] // 1000, THINGS))
        assert np.all((pan[thing] % 1000 >= 1) & (pan[thing] % 1000 <= 5))
        # ... and instances are the groups: one panoptic id per group and one group per id.
        pairs = set(zip(index[thing].tolist(), pan[thing].tolist()))
        assert len(pairs) == len({g for g, _ in pairs}) == len({p for _, p in pairs})
    else:
        assert np.all(pan[thing] == 255000)
