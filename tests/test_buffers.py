"""Tests of codeps_jax.online.buffers: rare class sampling, the source cycle sampler, the diversity target buffer."""

import copy
import itertools
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.stats import chi2_contingency, chisquare

from codeps_jax.errors import CheckpointError
from codeps_jax.online import buffers
from codeps_jax.online.buffers import SourceBuffer, TargetBuffer

H, W = 4, 6
SPEC = {
    "frames": ((3, H, W, 3), np.uint8),
    "intrinsics": ((4,), np.float32),
    "semantic": ((H, W), np.uint8),
    "semantic_weights": ((H, W), np.float32),
}
ID_SPEC = {"id": ((), np.int64)}
HYPO = settings(max_examples=60, deadline=None)


def make_item(i: int) -> dict:
    return {
        "frames": np.full((3, H, W, 3), i % 256, np.uint8),
        "intrinsics": np.array([i, 2.0, 3.0, 4.0], np.float32),
        "semantic": np.full((H, W), i % 14, np.uint8),
        "semantic_weights": np.ones((H, W), np.float32),
    }


def id_item(i: int) -> dict:
    return {"id": np.int64(i)}


def stored_ids(buf) -> list[int]:
    return [int(v) for v in buf.get(np.arange(len(buf)))["id"]]


def unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


# ---------------------------------------------------------------------------------------------
# Rare class sampling
# ---------------------------------------------------------------------------------------------


def test_count_class_pixels_known_answer():
    sem = np.array([[0, 0, 255], [3, 13, 0]], np.uint8)
    counts = buffers.count_class_pixels(sem)
    expected = np.zeros(14, np.int64)
    expected[[0, 3, 13]] = [3, 1, 1]
    np.testing.assert_array_equal(counts, expected)
    with pytest.raises(ValueError):
        buffers.count_class_pixels(np.array([[14]], np.uint8))


def test_class_frequencies_both_denominators():
    counts = np.array([[2, 0, 1], [4, 1, 0]])
    np.testing.assert_allclose(buffers.class_frequencies(counts), [6 / 8, 1 / 8, 1 / 8])
    # The paper's |S| * H * W denominator (void pixels count).
    np.testing.assert_allclose(buffers.class_frequencies(counts, pixels_per_image=10), [0.3, 0.05, 0.05])


def test_class_probabilities_stable_and_temperature_limits():
    f = np.array([0.9, 0.09, 0.01])
    p = buffers.class_sampling_probabilities(f, 1e-6)  # logits up to 1e6: must not overflow
    assert np.isfinite(p).all() and p.argmax() == 2 and p[2] > 0.999
    np.testing.assert_allclose(buffers.class_sampling_probabilities(f, 1e6), np.full(3, 1 / 3), atol=1e-5)
    # Reference softmax for a moderate temperature.
    logits = (1 - f) / 0.5
    np.testing.assert_allclose(buffers.class_sampling_probabilities(f, 0.5), np.exp(logits) / np.exp(logits).sum())
    with pytest.raises(ValueError):
        buffers.class_sampling_probabilities(f, 0.0)


@HYPO
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40), c=st.integers(1, 6),
       capacity=st.integers(0, 45), temperature=st.sampled_from([1e-4, 0.01, 1.0, 100.0]))
def test_rcs_returns_capacity_distinct_indices(seed, n, c, capacity, temperature):
    data_rng = np.random.default_rng(seed)
    # Sparse counts: many zero entries, some all-zero images and never-present classes.
    counts = data_rng.integers(0, 50, size=(n, c)) * (data_rng.random((n, c)) < 0.3)
    picks = buffers.rare_class_sample(counts, capacity, temperature=temperature,
                                      rng=np.random.default_rng(seed))
    assert picks.dtype == np.int64
    assert len(picks) == min(capacity, n)
    assert len(set(picks.tolist())) == len(picks)
    assert ((picks >= 0) & (picks < n)).all()
    if capacity >= n:
        np.testing.assert_array_equal(picks, np.arange(n))
    # Every image that holds some labelled pixel is preferred to an unlabelled one.
    labelled = counts.sum(1) > 0
    if capacity <= labelled.sum():
        assert labelled[picks].all()


def one_class_per_image(num_common: int, num_rare: int) -> np.ndarray:
    counts = np.zeros((num_common + num_rare, 2), np.int64)
    counts[:num_common, 0] = 1000
    counts[num_common:, 1] = 1000
    return counts


def test_rcs_over_represents_rare_class():
    counts = np.zeros((200, 3), np.int64)
    counts[:, 0] = 5000                          # road everywhere
    counts[:, 1] = np.arange(200) + 100          # a common class, varying amounts
    rare = np.arange(190, 200)                   # 10 images hold the rare class
    counts[rare, 2] = np.arange(1, 11) * 20
    rcs_hits, random_hits = [], []
    for seed in range(20):
        rcs = buffers.rare_class_sample(counts, 20, temperature=0.01, rng=np.random.default_rng(seed))
        rnd = buffers.random_sample(200, 20, np.random.default_rng(seed))
        rcs_hits.append(np.isin(rcs, rare).sum())
        random_hits.append(np.isin(rnd, rare).sum())
    # Random sampling expects 20 * 10 / 200 = 1 rare image; RCS at T = 0.01 takes nearly all 10.
    assert np.mean(random_hits) < 2.5
    assert np.mean(rcs_hits) > 8.0


def test_rcs_pixel_count_weighting_within_a_class():
    # One class, two candidate images: picks must follow 900:100 pixel counts.
    counts = np.array([[900], [100]])
    first = [buffers.rare_class_sample(counts, 1, rng=np.random.default_rng(s))[0] for s in range(2000)]
    frac = np.mean(np.array(first) == 0)
    assert abs(frac - 0.9) < 0.03


def test_rcs_high_temperature_approaches_class_uniform():
    counts = one_class_per_image(num_common=90, num_rare=10)
    rare_fraction = np.mean([np.mean(buffers.rare_class_sample(counts, 10, temperature=0.01,
                                                               rng=np.random.default_rng(s)) >= 90)
                             for s in range(300)])
    # At T -> inf each draw takes either class with probability 1/2: so does the first image.
    first_rare = np.mean([buffers.rare_class_sample(counts, 10, temperature=1e6,
                                                    rng=np.random.default_rng(s))[0] >= 90
                          for s in range(2000)])
    random_fraction = np.mean([np.mean(buffers.random_sample(100, 10, np.random.default_rng(s)) >= 90)
                               for s in range(300)])
    assert rare_fraction == 1.0                   # the rare class wins every draw
    assert abs(first_rare - 0.5) < 0.04           # classes drawn uniformly
    assert abs(random_fraction - 0.1) < 0.03      # images drawn uniformly


def release_rcs(counts: np.ndarray, capacity: int, temperature: float, rng: np.random.Generator) -> tuple:
    """Brute force of the release's rule: draw a class from softmax((1 - f) / T), f the class's
    share of all labelled pixels, then an image among all images holding it, weighted by its
    pixels of that class; an image chosen before is dropped and both draws are repeated."""
    per_class = counts.sum(axis=0)
    frequency = per_class / per_class.sum()
    class_cdf = np.cumsum(np.exp((1.0 - frequency) / temperature))
    image_cdfs = np.cumsum(counts, axis=0)            # column c: cumulative pixels of class c
    chosen: list[int] = []
    while len(chosen) < capacity:
        c = int(np.searchsorted(class_cdf, rng.random() * class_cdf[-1], side="right"))
        if per_class[c] == 0:  # a class without images offers nothing: draw again
            continue
        image = int(np.searchsorted(image_cdfs[:, c], rng.random() * image_cdfs[-1, c], side="right"))
        if image not in chosen:
            chosen.append(image)
    return tuple(chosen)


def ordered_pick_table(draw, runs: int) -> dict:
    table: dict = {}
    for run in range(runs):
        key = draw(run)
        table[key] = table.get(key, 0) + 1
    return table


@pytest.mark.parametrize("temperature, counts", [
    # an uneven table at a moderate T: classes and images weigh very differently
    (0.5, [[50, 30, 0], [40, 0, 5], [60, 10, 0], [20, 20, 20], [70, 0, 0]]),
    # the paper's T = 0.01 on classes of similar frequency (so that the brute force stays fast)
    (0.01, [[30, 0, 10, 9], [0, 25, 20, 0], [10, 10, 0, 30], [20, 0, 0, 15], [5, 30, 35, 0]]),
])
def test_rcs_follows_the_release_distribution(temperature, counts):
    counts = np.asarray(counts, np.int64)
    runs, capacity = 12000, 3
    brute_rng = np.random.default_rng(2024)
    ref = ordered_pick_table(lambda _: release_rcs(counts, capacity, temperature, brute_rng), runs)
    ours = ordered_pick_table(lambda run: tuple(buffers.rare_class_sample(
        counts, capacity, temperature=temperature, rng=np.random.default_rng(run)).tolist()), runs)
    keys = sorted(set(ref) | set(ours))
    table = np.array([[ref.get(k, 0) for k in keys], [ours.get(k, 0) for k in keys]])
    # Two-sample chi-square over the ordered picks (up to 60 outcomes); deterministic seeds. The
    # former rule (draws among the images not chosen yet) gives p < 1e-90 on both tables.
    _, p_value, _, _ = chi2_contingency(table)
    total_variation = 0.5 * np.abs(table[0] - table[1]).sum() / runs
    assert p_value > 1e-3, (p_value, total_variation)


def test_rcs_exact_properties():
    counts = np.array([[50, 30, 0, 0], [40, 0, 5, 0], [0, 0, 0, 0], [20, 20, 20, 0], [70, 0, 0, 0],
                       [0, 0, 0, 0]])
    first = buffers.rare_class_sample(counts, 3, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(first, buffers.rare_class_sample(counts, 3, rng=np.random.default_rng(7)))
    assert len(first) == 3 and len(set(first.tolist())) == 3
    # A class without pixels changes nothing: the same picks as without its column.
    np.testing.assert_array_equal(first, buffers.rare_class_sample(counts[:, :3], 3, rng=np.random.default_rng(7)))
    # The rejection loop reaches only the 4 images with a labelled pixel; beyond that our rule
    # takes all of them, then fills up uniformly with the unlabelled ones; capacity >= N: all.
    for seed in range(20):
        picks = buffers.rare_class_sample(counts, 5, rng=np.random.default_rng(seed))
        assert sorted(picks[:4].tolist()) == [0, 1, 3, 4] and picks[4] in (2, 5)
    np.testing.assert_array_equal(buffers.rare_class_sample(counts, 9, rng=np.random.default_rng(0)),
                                  np.arange(6))


def test_random_sample_distinct():
    picks = buffers.random_sample(50, 20, np.random.default_rng(0))
    assert len(set(picks.tolist())) == 20 and picks.max() < 50
    np.testing.assert_array_equal(buffers.random_sample(5, 9, np.random.default_rng(0)), np.arange(5))


# ---------------------------------------------------------------------------------------------
# Storage, validation, domain tags
# ---------------------------------------------------------------------------------------------


def test_nbytes_is_sum_of_allocated_arrays():
    per_item = 3 * H * W * 3 + 4 * 4 + H * W + H * W * 4
    assert buffers.item_nbytes(SPEC) == per_item
    src = SourceBuffer(SPEC, 5, seed=0)
    assert src.nbytes == 5 * per_item + 5 * 4  # items + int32 domain ids
    tgt = TargetBuffer(SPEC, 5, feature_dim=8)
    before = tgt.nbytes
    assert before == 5 * per_item + 5 * 4 + 6 * 8 * 8 + 6 * 6 * 8  # + features, similarity (cap + 1)
    tgt.maybe_add(make_item(0), np.ones(8))
    assert tgt.nbytes == before  # allocated once, independent of fill
    assert TargetBuffer(SPEC, 5, 8, strategy="random").nbytes == 5 * per_item + 5 * 4


def test_capacity_for_bytes_and_effective_capacity():
    per_item = buffers.item_nbytes(SPEC)
    assert buffers.capacity_for_bytes(SPEC, 10 * per_item + per_item - 1) == 10
    assert buffers.effective_capacity(300, SPEC, 10 * per_item) == 10
    assert buffers.effective_capacity(3, SPEC, 10 * per_item) == 3
    assert buffers.effective_capacity(300, SPEC) == 300
    with pytest.raises(ValueError):
        buffers.capacity_for_bytes(SPEC, -1)


@pytest.mark.parametrize("mutate, key", [
    (lambda it: it.pop("semantic"), "semantic"),
    (lambda it: it.update(extra=np.zeros(1)), "extra"),
    (lambda it: it.update(frames=np.zeros((2, H, W, 3), np.uint8)), "frames"),
    (lambda it: it.update(intrinsics=np.zeros(4, np.float64)), "intrinsics"),
    (lambda it: it.update(semantic_weights=np.full((H, W), np.nan, np.float32)), "semantic_weights"),
])
@pytest.mark.parametrize("make_buffer", [lambda: SourceBuffer(SPEC, 3),
                                         lambda: TargetBuffer(SPEC, 3, 4)])
def test_bad_items_raise_naming_the_key(mutate, key, make_buffer):
    buf = make_buffer()
    item = make_item(1)
    mutate(item)
    with pytest.raises(ValueError, match=key):
        if isinstance(buf, SourceBuffer):
            buf.add(item)
        else:
            buf.maybe_add(item, np.ones(4))
    assert len(buf) == 0


def test_source_add_until_full_and_get():
    buf = SourceBuffer(SPEC, 3, seed=0)
    for i in range(3):
        assert buf.add(make_item(i)) == i
    with pytest.raises(ValueError, match="full"):
        buf.add(make_item(3))
    out = buf.get([2, 0])
    assert out["frames"].shape == (2, 3, H, W, 3) and out["frames"].dtype == np.uint8
    np.testing.assert_array_equal(out["intrinsics"][:, 0], [2, 0])
    with pytest.raises(ValueError):
        buf.get([3])


def test_bad_features_raise():
    buf = TargetBuffer(ID_SPEC, 3, feature_dim=4)
    for bad in (None, np.zeros(4), np.ones(3), np.array([1, np.nan, 0, 0])):
        with pytest.raises(ValueError):
            buf.maybe_add(id_item(0), bad)


def test_domain_tags_survive_later_domains():
    buf = TargetBuffer(ID_SPEC, 4, feature_dim=3, threshold=0.95)
    for i, f in enumerate(np.eye(3)):
        assert buf.maybe_add(id_item(i), f, domain="kitti360")
    assert buf.maybe_add(id_item(3), unit([1, 1, 1]), domain="semkitti")
    assert buf.domains() == ["kitti360"] * 3 + ["semkitti"]
    assert buf.domain_counts() == {"kitti360": 3, "semkitti": 1}
    assert buf.domains([3, 0]) == ["semkitti", "kitti360"]


# ---------------------------------------------------------------------------------------------
# Target buffer: threshold, eviction, brute force
# ---------------------------------------------------------------------------------------------


def test_threshold_semantics():
    buf = TargetBuffer(ID_SPEC, 5, feature_dim=3, threshold=0.95)
    assert buf.maybe_add(id_item(0), [1.0, 0.0, 0.0])        # empty: always admitted
    assert not buf.maybe_add(id_item(1), [2.0, 0.0, 0.0])    # duplicate direction: cos = 1
    assert buf.maybe_add(id_item(2), [0.0, 3.0, 0.0])        # orthogonal: cos = 0
    assert not buf.maybe_add(id_item(3), [1.0, 0.1, 0.0])    # cos 0.995 >= 0.95
    assert buf.maybe_add(id_item(4), [1.0, 0.5, 0.0])        # cos 0.894 < 0.95
    assert stored_ids(buf) == [0, 2, 4]
    assert buf.num_offered == 5


def test_eviction_known_answer():
    buf = TargetBuffer(ID_SPEC, 3, feature_dim=3, threshold=0.95)
    for i, f in enumerate([[1, 0, 0], [0.8, 0.6, 0], [0, 1, 0]]):
        assert buf.maybe_add(id_item(i), f)
    # Row sums with the candidate [0, 0, 1]: 1.8, 2.4, 1.6, 1.0 -> slot 1 is the most redundant.
    assert buf.maybe_add(id_item(3), [0, 0, 1])
    assert stored_ids(buf) == [0, 3, 2]
    # Now a candidate close to (but below threshold of) slots 0 and 2 is itself the most redundant.
    assert not buf.maybe_add(id_item(4), unit([1, 1, 0]))
    assert stored_ids(buf) == [0, 3, 2]
    np.testing.assert_allclose(buf.similarity, buf.features @ buf.features.T, atol=1e-12)


def brute_gram(feats: list[np.ndarray]) -> np.ndarray:
    n = len(feats)
    return np.array([[math.fsum(feats[i] * feats[j]) for j in range(n)] for i in range(n)]).reshape(n, n)


def feature_stream(seed: int, length: int, dim: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(length):
        kind = rng.integers(4)
        if out and kind == 0:
            out.append(out[rng.integers(len(out))].copy())                          # exact duplicate
        elif out and kind == 1:
            out.append(out[rng.integers(len(out))] + 1e-3 * rng.standard_normal(dim))  # near-duplicate
        else:
            out.append(rng.standard_normal(dim) * rng.uniform(0.1, 10))
    return out


@HYPO
@given(seed=st.integers(0, 2**32 - 1), capacity=st.integers(0, 6), length=st.integers(1, 30),
       threshold=st.sampled_from([0.3, 0.9, 0.95, 0.999, 1.01]))
def test_similarity_and_evictions_match_brute_force(seed, capacity, length, threshold):
    dim = 4
    buf = TargetBuffer(ID_SPEC, capacity, dim, threshold=threshold, seed=seed)
    ref_feats: list[np.ndarray] = []
    ref_ids: list[int] = []
    for step, raw in enumerate(feature_stream(seed, length, dim)):
        f = unit(raw)
        max_sim = max((math.fsum(f * g) for g in ref_feats), default=-np.inf)
        stored = buf.maybe_add(id_item(step), raw)
        assert len(buf) <= capacity
        if abs(max_sim - threshold) < 1e-9:
            admitted = stored or len(ref_ids) == capacity  # on the boundary, follow the buffer
        else:
            admitted = max_sim < threshold
        ids = stored_ids(buf)
        if admitted and len(ref_ids) < capacity:
            assert stored
            ref_feats.append(f)
            ref_ids.append(step)
        elif admitted:
            sums = brute_gram(ref_feats + [f]).sum(axis=1)
            evicted = capacity if not stored else [i for i, (a, b) in enumerate(zip(ids, ref_ids)) if a != b]
            if stored:
                assert len(evicted) == 1 and ids[evicted[0]] == step
                evicted = evicted[0]
            assert sums[evicted] >= sums.max() - 1e-9, (sums, evicted)
            if stored:
                ref_feats[evicted] = f
                ref_ids[evicted] = step
        else:
            assert not stored
        assert ids == ref_ids
        np.testing.assert_allclose(buf.features, np.array(ref_feats).reshape(-1, dim), atol=1e-15)
        np.testing.assert_allclose(buf.similarity, brute_gram(ref_feats), atol=1e-12)


@HYPO
@given(seed=st.integers(0, 2**32 - 1), capacity=st.integers(0, 5), length=st.integers(1, 40),
       strategy=st.sampled_from(["diversity", "random"]), threshold=st.sampled_from([0.5, 0.95, 1.01]))
def test_capacity_never_exceeded(seed, capacity, length, strategy, threshold):
    buf = TargetBuffer(ID_SPEC, capacity, 3, threshold=threshold, strategy=strategy, seed=seed)
    for step, f in enumerate(feature_stream(seed, length, 3)):
        stored = buf.maybe_add(id_item(step), f)
        ids = stored_ids(buf)
        assert len(buf) <= capacity and len(ids) == len(set(ids))
        assert stored == (step in ids)
        drawn = buf.sample(capacity + 2)
        assert len(drawn) == (capacity + 2 if len(buf) else 0) and set(drawn.tolist()) <= set(range(len(buf)))


def test_random_strategy_is_a_uniform_reservoir():
    # Each of 20 offered frames should end up in a 5-slot reservoir with probability 5 / 20.
    hits = np.zeros(20)
    for seed in range(2000):
        buf = TargetBuffer(ID_SPEC, 5, 2, strategy="random", seed=seed)
        for i in range(20):
            buf.maybe_add(id_item(i))
        hits[stored_ids(buf)] += 1
    np.testing.assert_allclose(hits / 2000, 0.25, atol=0.04)


def release_target_draw_probabilities(size: int, n: int) -> dict:
    """Brute force of the release's draw of `n` replay items from `size` stored ones: uniform,
    without replacement when n <= size, with replacement otherwise; the probability of every
    ordered tuple of slots."""
    outcomes = list(itertools.product(range(size), repeat=n))
    if n <= size:
        outcomes = [o for o in outcomes if len(set(o)) == n]
    return {o: 1.0 / len(outcomes) for o in outcomes}


@pytest.mark.parametrize("size, n", [(1, 2), (2, 2), (3, 2), (2, 3), (4, 3)])
def test_target_sample_follows_the_release_rule(size, n):
    buf = TargetBuffer(ID_SPEC, 4, 4, seed=size * 10 + n)
    for i, f in enumerate(np.eye(4)[:size]):
        buf.maybe_add(id_item(i), f)
    runs = 6000
    counts: dict = {}
    for _ in range(runs):
        key = tuple(buf.sample(n).tolist())
        counts[key] = counts.get(key, 0) + 1
    expected = release_target_draw_probabilities(size, n)
    assert set(counts) <= set(expected)  # never a tuple the release cannot draw
    keys = sorted(expected)
    if len(keys) == 1:  # one stored item: it fills every slot
        assert counts == {keys[0]: runs}
        return
    _, p_value = chisquare([counts.get(k, 0) for k in keys], [runs * expected[k] for k in keys])
    assert p_value > 1e-3, p_value


def test_target_sample_of_an_empty_buffer_is_empty():
    buf = TargetBuffer(ID_SPEC, 4, 3, seed=0)
    assert buf.sample(2).shape == (0,) and buf.sample(0).shape == (0,)
    buf.maybe_add(id_item(5), np.ones(3))
    assert buf.sample(2).tolist() == [0, 0] and buf.sample(0).shape == (0,)
    with pytest.raises(ValueError):
        buf.sample(-1)


# ---------------------------------------------------------------------------------------------
# Source sampler
# ---------------------------------------------------------------------------------------------


@HYPO
@given(size=st.integers(1, 9), draws=st.lists(st.integers(0, 12), min_size=1, max_size=15),
       seed=st.integers(0, 1000))
def test_source_sampler_visits_every_item_once_per_cycle(size, draws, seed):
    buf = SourceBuffer(ID_SPEC, size, seed=seed)
    for i in range(size):
        buf.add(id_item(i))
    stream = []
    for n in draws:
        got = buf.sample(n)
        assert len(got) == n
        if n <= size:
            assert len(set(got.tolist())) == n
        stream.extend(got.tolist())
    for start in range(0, len(stream) - size + 1, size):
        assert sorted(stream[start:start + size]) == list(range(size))
    tail = stream[len(stream) - len(stream) % size:]
    assert len(set(tail)) == len(tail)


def test_source_cycles_are_reshuffled():
    buf = SourceBuffer(ID_SPEC, 8, seed=3)
    for i in range(8):
        buf.add(id_item(i))
    cycles = {tuple(buf.sample(8).tolist()) for _ in range(10)}
    assert len(cycles) > 1


def test_source_items_added_after_sampling_join_the_current_cycle():
    buf = SourceBuffer(ID_SPEC, 6, seed=0)
    for i in range(4):
        buf.add(id_item(i))
    first = set(buf.sample(3).tolist())
    buf.add(id_item(4))
    buf.add(id_item(5))
    rest = set(buf.sample(3).tolist())
    assert first | rest == set(range(6)) and not first & rest


def test_source_sample_empty_raises():
    with pytest.raises(ValueError):
        SourceBuffer(ID_SPEC, 2).sample(1)


# ---------------------------------------------------------------------------------------------
# Checkpointing
# ---------------------------------------------------------------------------------------------


def roundtrip(state):
    return pickle.loads(pickle.dumps(copy.deepcopy(state)))


def test_source_state_dict_roundtrip_gives_identical_future():
    buf = SourceBuffer(SPEC, 7, seed=11)
    for i in range(7):
        buf.add(make_item(i), domain="cityscapes")
    buf.sample(3)
    buf.sample(5)
    restored = SourceBuffer(SPEC, 7, seed=999)
    restored.load_state_dict(roundtrip(buf.state_dict()))
    for n in (2, 6, 7, 1, 9):
        np.testing.assert_array_equal(buf.sample(n), restored.sample(n))
    idx = np.arange(7)
    for key, value in buf.get(idx).items():
        np.testing.assert_array_equal(value, restored.get(idx)[key])
    assert restored.domains() == ["cityscapes"] * 7


@pytest.mark.parametrize("strategy", ["diversity", "random"])
def test_target_state_dict_roundtrip_gives_identical_future(strategy):
    stream = feature_stream(5, 60, 4)
    buf = TargetBuffer(SPEC, 4, 4, threshold=0.9, strategy=strategy, seed=1)
    for i, f in enumerate(stream[:30]):
        buf.maybe_add(make_item(i), f, domain="T1")
        buf.sample(2)
    restored = TargetBuffer(SPEC, 4, 4, threshold=0.9, strategy=strategy, seed=2)
    restored.load_state_dict(roundtrip(buf.state_dict()))
    for i, f in enumerate(stream[30:], start=30):
        assert buf.maybe_add(make_item(i), f, domain="T2") == restored.maybe_add(make_item(i), f, domain="T2")
        np.testing.assert_array_equal(buf.sample(3), restored.sample(3))
    idx = np.arange(len(buf))
    np.testing.assert_array_equal(buf.get(idx)["intrinsics"], restored.get(idx)["intrinsics"])
    np.testing.assert_array_equal(buf.similarity, restored.similarity)
    assert buf.domains() == restored.domains() and buf.num_offered == restored.num_offered == 60


def test_load_state_dict_rejects_misfits():
    buf = TargetBuffer(SPEC, 3, 4)
    buf.maybe_add(make_item(0), np.ones(4))
    state = buf.state_dict()
    with pytest.raises(CheckpointError, match="capacity"):
        TargetBuffer(SPEC, 4, 4).load_state_dict(state)
    with pytest.raises(CheckpointError, match="feature_dim"):
        TargetBuffer(SPEC, 3, 5).load_state_dict(state)
    with pytest.raises(CheckpointError, match="kind"):
        SourceBuffer(SPEC, 3).load_state_dict(state)
    bad = copy.deepcopy(state)
    bad["items"]["frames"] = bad["items"]["frames"][..., :2]
    fresh = TargetBuffer(SPEC, 3, 4)
    with pytest.raises(CheckpointError, match="frames"):
        fresh.load_state_dict(bad)
    assert len(fresh) == 0  # nothing half-restored
