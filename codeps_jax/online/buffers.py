"""Host-side replay buffers: rare class sampling of the source buffer, the diversity-gated target buffer."""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from codeps_jax.classes import IGNORE_LABEL, NUM_CLASSES
from codeps_jax.errors import CheckpointError

# name -> (per-item shape, dtype), e.g. {"frames": ((3, H, W, 3), np.uint8), "intrinsics": ((4,), np.float32)}
ItemSpec = Mapping[str, tuple[Sequence[int], Any]]

# Features whose norm is below this cannot be normalised; they are rejected instead of dividing by ~0.
_MIN_FEATURE_NORM = 1e-12


# ----------------------------------------------------------------------------------------------
# Rare class sampling
# ----------------------------------------------------------------------------------------------


def count_class_pixels(semantic: np.ndarray, num_classes: int = NUM_CLASSES) -> np.ndarray:
    """Pixel count of every class in one label map (the per-image row of RCS statistics).

    Args:
      semantic: integer label map [H, W]; values in [0, num_classes) or IGNORE_LABEL (255, not counted).
    Returns:
      int64 [num_classes] counts.
    Raises:
      ValueError: a label that is neither a class id nor IGNORE_LABEL.
    """
    semantic = np.asarray(semantic)
    if semantic.ndim != 2 or not np.issubdtype(semantic.dtype, np.integer):
        raise ValueError(f"semantic must be an integer [H, W] map, got {semantic.dtype} {semantic.shape}")
    labels = semantic[semantic != IGNORE_LABEL].astype(np.int64)
    if labels.size and (labels.min() < 0 or labels.max() >= num_classes):
        raise ValueError(f"semantic holds labels outside [0, {num_classes}) and {IGNORE_LABEL}")
    return np.bincount(labels, minlength=num_classes).astype(np.int64)


def _check_counts(class_pixel_counts: np.ndarray) -> np.ndarray:
    counts = np.asarray(class_pixel_counts)
    if counts.ndim != 2:
        raise ValueError(f"class_pixel_counts must be [N, C], got shape {counts.shape}")
    if not np.issubdtype(counts.dtype, np.integer):
        raise ValueError(f"class_pixel_counts must be integer pixel counts, got {counts.dtype}")
    if (counts < 0).any():
        raise ValueError("class_pixel_counts must be non-negative")
    return counts.astype(np.int64)


def class_frequencies(class_pixel_counts: np.ndarray, *, pixels_per_image: int | None = None) -> np.ndarray:
    """Class frequencies f_c of the source set (paper, "Replay Buffer and Batch Generation").

    Args:
      class_pixel_counts: int [N, C], pixels of class c in image n (see `count_class_pixels`).
      pixels_per_image: H*W. Given, f_c = sum_n counts[n, c] / (N * H * W) exactly as in the paper
        (void pixels count in the denominator). None (default), the denominator is the number of
        labelled pixels, as in DAFormer's RCS, so that the frequencies sum to one.
    Returns:
      float64 [C] in [0, 1]; all zeros when there is no labelled pixel.
    """
    counts = _check_counts(class_pixel_counts)
    per_class = counts.sum(axis=0).astype(np.float64)
    if pixels_per_image is None:
        total = per_class.sum()
    else:
        if pixels_per_image <= 0:
            raise ValueError(f"pixels_per_image must be positive, got {pixels_per_image}")
        total = float(counts.shape[0]) * float(pixels_per_image)
        if (counts.sum(axis=1) > pixels_per_image).any():
            raise ValueError("an image has more labelled pixels than pixels_per_image")
    if total == 0:
        return np.zeros_like(per_class)
    return per_class / total


def _class_logits(frequencies: np.ndarray, temperature: float) -> np.ndarray:
    if not temperature > 0 or not np.isfinite(temperature):
        raise ValueError(f"temperature must be a positive finite number, got {temperature}")
    return (1.0 - np.asarray(frequencies, dtype=np.float64)) / temperature


def class_sampling_probabilities(frequencies: np.ndarray, temperature: float = 0.01) -> np.ndarray:
    """P(c) = softmax((1 - f_c) / T), computed with the max subtracted so small T cannot overflow.

    Args:
      frequencies: float [C] class frequencies in [0, 1].
      temperature: T > 0; small T favours rare classes, T -> inf tends to uniform 1/C.
    Returns:
      float64 [C], sums to one.
    """
    logits = _class_logits(frequencies, temperature)
    weights = np.exp(logits - logits.max())
    return weights / weights.sum()


def rcs_log_weights(class_pixel_counts: np.ndarray, *, temperature: float = 0.01,
                    pixels_per_image: int | None = None) -> np.ndarray:
    """Log of each image's chance to come out of one draw of rare class sampling, up to a constant.

    One draw takes a class c ~ P(c) (see `class_sampling_probabilities`), then an image n among
    all images that contain c, with probability counts[n, c] / sum_m counts[m, c]; image n comes
    out with probability q_n = sum_c P(c) counts[n, c] / sum_m counts[m, c]. Classes without any
    pixel contribute nothing (they have no image to offer).

    Returns:
      float64 [N], log q_n + const; -inf for an image without a labelled pixel.
    """
    counts = _check_counts(class_pixel_counts)
    logits = _class_logits(class_frequencies(counts, pixels_per_image=pixels_per_image), temperature)
    column = counts.sum(axis=0)
    with np.errstate(divide="ignore"):
        terms = np.where(counts > 0, np.log(counts) - np.log(np.maximum(column, 1)) + logits, -np.inf)
    top = terms.max(axis=1, initial=-np.inf)
    finite = np.isfinite(top)
    out = np.full(counts.shape[0], -np.inf)
    out[finite] = top[finite] + np.log(np.exp(terms[finite] - top[finite, None]).sum(axis=1))
    return out


def rare_class_sample(
    class_pixel_counts: np.ndarray,
    capacity: int,
    *,
    temperature: float = 0.01,
    rng: np.random.Generator,
    pixels_per_image: int | None = None,
) -> np.ndarray:
    """Chooses the images of the source buffer by the paper's refined rare class sampling.

    The rule: repeat one draw (a class c ~ P(c), then an image among *all* images that contain c,
    with probability proportional to its pixel count of c) and keep the image unless it was chosen
    already, until `capacity` distinct images are chosen. Rejecting repeats makes this sampling
    without replacement with the fixed per-draw weights q_n of `rcs_log_weights`; we draw it in
    one go by the Gumbel-top-k trick (the `capacity` largest log q_n + Gumbel noise, in order),
    which has the same distribution and always terminates.

    The repeat-and-reject loop can only ever reach images with a labelled pixel, so it never ends
    when `capacity` exceeds their number R. Our rule there: all R of them, then the rest drawn
    uniformly from the images without a labelled pixel; with capacity >= N, every image.

    Args:
      class_pixel_counts: int [N, C], pixels of class c in image n.
      capacity: number of images to choose (>= 0).
      temperature: RCS temperature T (the paper uses 0.01).
      rng: the generator all draws come from.
      pixels_per_image: passed to `class_frequencies`.
    Returns:
      int64 [min(capacity, N)] distinct image indices in the order they were chosen;
      `arange(N)` when capacity >= N.
    """
    counts = _check_counts(class_pixel_counts)
    num_images = counts.shape[0]
    if capacity < 0:
        raise ValueError(f"capacity must be >= 0, got {capacity}")
    log_weights = rcs_log_weights(counts, temperature=temperature, pixels_per_image=pixels_per_image)
    if capacity >= num_images:
        return np.arange(num_images, dtype=np.int64)
    reachable = np.flatnonzero(np.isfinite(log_weights))
    keys = log_weights[reachable] + rng.gumbel(size=reachable.size)
    picks = reachable[np.argsort(-keys, kind="stable")[:capacity]]
    if picks.size < capacity:
        rest = np.flatnonzero(~np.isfinite(log_weights))
        picks = np.concatenate([picks, rng.choice(rest, size=capacity - picks.size, replace=False)])
    return picks.astype(np.int64)


def random_sample(num_images: int, capacity: int, rng: np.random.Generator) -> np.ndarray:
    """Chooses the source buffer uniformly at random (the ablation baseline of RCS).

    Returns:
      int64 [min(capacity, num_images)] distinct indices; `arange(num_images)` when capacity >= N.
    """
    if num_images < 0 or capacity < 0:
        raise ValueError(f"num_images and capacity must be >= 0, got {num_images}, {capacity}")
    if capacity >= num_images:
        return np.arange(num_images, dtype=np.int64)
    return rng.choice(num_images, size=capacity, replace=False).astype(np.int64)


# ----------------------------------------------------------------------------------------------
# Storage bounds
# ----------------------------------------------------------------------------------------------


def _normalise_spec(spec: ItemSpec) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    if not isinstance(spec, Mapping) or not spec:
        raise ValueError("an item spec must be a non-empty mapping name -> (shape, dtype)")
    out = {}
    for name, entry in spec.items():
        if not isinstance(name, str):
            raise ValueError(f"item spec names must be strings, got {name!r}")
        try:
            shape, dtype = entry
            shape = tuple(int(s) for s in shape)
            dtype = np.dtype(dtype)
        except (TypeError, ValueError) as err:
            raise ValueError(f"item spec entry {name!r} must be (shape, dtype), got {entry!r}") from err
        if any(s < 0 for s in shape) or dtype.hasobject:
            raise ValueError(f"item spec entry {name!r}: bad shape {shape} or dtype {dtype}")
        out[name] = (shape, dtype)
    return out


def item_nbytes(spec: ItemSpec) -> int:
    """Bytes one item of `spec` occupies (what a storage bound on the buffer counts)."""
    return sum(int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
               for shape, dtype in _normalise_spec(spec).values())


def capacity_for_bytes(spec: ItemSpec, max_bytes: int) -> int:
    """The number of items of `spec` that fit in `max_bytes` (floor; may be 0).

    Only the items count (frames, labels, ...): they are what a robot stores on disk. The target
    buffer's feature and similarity bookkeeping is not counted (see `ReplayBuffer.nbytes`).
    """
    if max_bytes < 0:
        raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
    per_item = item_nbytes(spec)
    if per_item == 0:
        raise ValueError("the item spec has zero bytes per item; a storage bound cannot limit it")
    return int(max_bytes) // per_item


def effective_capacity(capacity: int, spec: ItemSpec, max_bytes: int | None = None) -> int:
    """The smaller of the configured capacity and what the storage bound `max_bytes` allows."""
    if capacity < 0:
        raise ValueError(f"capacity must be >= 0, got {capacity}")
    if max_bytes is None:
        return int(capacity)
    return min(int(capacity), capacity_for_bytes(spec, max_bytes))


# ----------------------------------------------------------------------------------------------
# Buffers
# ----------------------------------------------------------------------------------------------


class ReplayBuffer:
    """Fixed-capacity item storage shared by the source and target buffers.

    Arrays are allocated once, `[capacity, *shape]` per spec entry; the first `len(self)` slots are
    filled. Every item carries a domain tag (e.g. "cityscapes", "kitti360") so that multi-domain runs
    (S -> T1 -> T2) keep knowing where a replayed item came from.

    Attributes:
      spec: name -> (shape, dtype) of one item.
      capacity: maximum number of items.
    """

    def __init__(self, spec: ItemSpec, capacity: int, seed: int):
        if capacity < 0:
            raise ValueError(f"capacity must be >= 0, got {capacity}")
        self.spec = _normalise_spec(spec)
        self.capacity = int(capacity)
        self._items = {name: np.zeros((self.capacity, *shape), dtype)
                       for name, (shape, dtype) in self.spec.items()}
        self._domain_ids = np.zeros(self.capacity, np.int32)
        self._domain_names: list[str] = []
        self._size = 0
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self._size

    def _arrays(self) -> list[np.ndarray]:
        return [*self._items.values(), self._domain_ids]

    @property
    def nbytes(self) -> int:
        """Bytes of every array this buffer allocated (items and bookkeeping), independent of fill."""
        return sum(a.nbytes for a in self._arrays())

    @property
    def full(self) -> bool:
        return self._size >= self.capacity

    def _validate_item(self, item: Mapping[str, Any]) -> dict[str, np.ndarray]:
        missing = [k for k in self.spec if k not in item]
        if missing:
            raise ValueError(f"item is missing key {missing[0]!r} (expected keys {sorted(self.spec)})")
        extra = [k for k in item if k not in self.spec]
        if extra:
            raise ValueError(f"item has unexpected key {extra[0]!r} (expected keys {sorted(self.spec)})")
        out = {}
        for name, (shape, dtype) in self.spec.items():
            value = np.asarray(item[name])
            if value.shape != shape:
                raise ValueError(f"item key {name!r}: expected shape {shape}, got {value.shape}")
            if value.dtype != dtype:
                raise ValueError(f"item key {name!r}: expected dtype {dtype}, got {value.dtype}")
            if np.issubdtype(dtype, np.inexact) and not np.isfinite(value).all():
                raise ValueError(f"item key {name!r} holds NaN or Inf")
            out[name] = value
        return out

    def _domain_id(self, domain: str) -> int:
        if not isinstance(domain, str) or not domain:
            raise ValueError(f"domain must be a non-empty string, got {domain!r}")
        if domain not in self._domain_names:
            self._domain_names.append(domain)
        return self._domain_names.index(domain)

    def _write(self, slot: int, item: dict[str, np.ndarray], domain: str) -> None:
        for name, value in item.items():
            self._items[name][slot] = value
        self._domain_ids[slot] = self._domain_id(domain)

    def _check_indices(self, indices: Any) -> np.ndarray:
        idx = np.asarray(indices)
        if idx.ndim != 1 or not (np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
            raise ValueError(f"indices must be a 1-D integer array, got {idx.dtype} {idx.shape}")
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self._size):
            raise ValueError(f"indices must lie in [0, {self._size}), got {idx.min()}..{idx.max()}")
        return idx

    def get(self, indices: Any) -> dict[str, np.ndarray]:
        """Stacked copies of the items at `indices`: name -> [len(indices), *shape] of the spec's dtype."""
        idx = self._check_indices(indices)
        return {name: array[idx] for name, array in self._items.items()}

    def domains(self, indices: Any = None) -> list[str]:
        """The domain tag of each item at `indices` (all stored items when None)."""
        idx = np.arange(self._size) if indices is None else self._check_indices(indices)
        return [self._domain_names[i] for i in self._domain_ids[idx]]

    def domain_counts(self) -> dict[str, int]:
        """Number of stored items per domain tag (for progress reports)."""
        ids = np.bincount(self._domain_ids[:self._size], minlength=len(self._domain_names))
        return {name: int(n) for name, n in zip(self._domain_names, ids) if n}

    # -- checkpointing ------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume: numpy arrays (copies of the filled part) and JSON-able values.

        The RNG state is `rng.bit_generator.state` (a dict with Python ints of up to 128 bits).
        """
        return {
            "kind": type(self).__name__,
            "capacity": self.capacity,
            "size": self._size,
            "items": {name: array[:self._size].copy() for name, array in self._items.items()},
            "domain_ids": self._domain_ids[:self._size].copy(),
            "domain_names": list(self._domain_names),
            "rng": copy.deepcopy(self._rng.bit_generator.state),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores `state_dict()` output exactly; raises CheckpointError (naming the key) on misfit."""
        self._expect(state, "kind", type(self).__name__)
        self._expect(state, "capacity", self.capacity)
        size = int(self._get(state, "size"))
        if not 0 <= size <= self.capacity:
            raise CheckpointError(f"buffer state: size {size} outside [0, {self.capacity}]")
        items = self._get(state, "items")
        if set(items) != set(self.spec):
            raise CheckpointError(f"buffer state: item keys {sorted(items)} != spec {sorted(self.spec)}")
        for name, (shape, dtype) in self.spec.items():
            self._check_array(f"items.{name}", items[name], (size, *shape), dtype)
        domain_ids = self._check_array("domain_ids", self._get(state, "domain_ids"), (size,), None)
        names = [str(n) for n in self._get(state, "domain_names")]
        if size and (domain_ids.min() < 0 or domain_ids.max() >= len(names)):
            raise CheckpointError("buffer state: domain_ids refer to unknown domain_names")
        rng = np.random.default_rng()
        try:
            rng.bit_generator.state = copy.deepcopy(dict(self._get(state, "rng")))
        except (TypeError, ValueError, KeyError) as err:
            raise CheckpointError(f"buffer state: bad key 'rng': {err}") from err
        for name in self.spec:
            self._items[name][:size] = items[name]
            self._items[name][size:] = 0
        self._domain_ids[:] = 0
        self._domain_ids[:size] = domain_ids
        self._domain_names = names
        self._size = size
        self._rng = rng

    @staticmethod
    def _get(state: Mapping[str, Any], key: str) -> Any:
        if key not in state:
            raise CheckpointError(f"buffer state is missing key {key!r}")
        return state[key]

    @classmethod
    def _expect(cls, state: Mapping[str, Any], key: str, value: Any) -> None:
        got = cls._get(state, key)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            got = type(value)(got)
        if got != value:
            raise CheckpointError(f"buffer state key {key!r} is {got!r}, this buffer has {value!r}")

    @staticmethod
    def _check_array(key: str, value: Any, shape: tuple[int, ...], dtype: np.dtype | None) -> np.ndarray:
        array = np.asarray(value)
        if array.shape != shape or (dtype is not None and array.dtype != dtype):
            raise CheckpointError(
                f"buffer state key {key!r}: expected {shape} {dtype or ''}, got {array.shape} {array.dtype}")
        return array


class SourceBuffer(ReplayBuffer):
    """The fixed, offline-built source buffer (items chosen by `rare_class_sample`).

    `sample` visits every stored item exactly once per cycle before any repeats (the paper: "all
    available source samples have to be selected once before repetition is allowed"); each cycle is
    a fresh permutation from the buffer's own generator.
    """

    def __init__(self, spec: ItemSpec, capacity: int, seed: int = 0):
        super().__init__(spec, capacity, seed)
        self._cycle = np.zeros(0, np.int64)  # the current cycle's order of slots
        self._position = 0                    # how many of `_cycle` were handed out

    def add(self, item: Mapping[str, Any], *, domain: str = "source") -> int:
        """Stores `item` (a dict matching the spec exactly) and returns its slot.

        Raises:
          ValueError: the buffer is full, or a key is missing/unexpected, or a shape/dtype is wrong
            (the message names the key).
        """
        if self.full:
            raise ValueError(f"source buffer is full (capacity {self.capacity})")
        values = self._validate_item(item)
        slot = self._size
        self._write(slot, values, domain)
        self._size += 1
        if self._cycle.size:
            # Items added after sampling started join the rest of the current cycle, so that the
            # once-per-cycle guarantee still holds for every item.
            rest = np.concatenate([self._cycle[self._position:], [slot]])
            self._cycle = self._rng.permutation(rest)
            self._position = 0
        return slot

    def _new_cycle(self, taken: np.ndarray) -> None:
        order = self._rng.permutation(self._size)
        # Slots already handed out in the current draw go last, so a draw that spans two cycles
        # holds no duplicate (as long as it asks for at most len(self) items).
        last = np.isin(order, taken)
        self._cycle = np.concatenate([order[~last], order[last]])
        self._position = 0

    def sample(self, n: int) -> np.ndarray:
        """Next `n` slots of the cycling order.

        A draw that reaches the end of a cycle takes the rest of it, then starts the next one.
        No slot repeats within one draw when n <= len(self); with n > len(self) the draw wraps
        around whole cycles.

        Returns:
          int64 [n] slot indices for `get`.
        Raises:
          ValueError: the buffer is empty (and n > 0), or n < 0.
        """
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        if n and not self._size:
            raise ValueError("cannot sample from an empty source buffer")
        out: list[np.ndarray] = []
        need = n
        while need:
            if self._position >= self._cycle.size:
                self._new_cycle(np.concatenate(out) if out else np.zeros(0, np.int64))
            take = self._cycle[self._position:self._position + need]
            self._position += take.size
            out.append(take)
            need -= take.size
        return np.concatenate(out).astype(np.int64) if out else np.zeros(0, np.int64)

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state["cycle"] = self._cycle.copy()
        state["cycle_position"] = self._position
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self._expect(state, "kind", type(self).__name__)
        size = int(self._get(state, "size"))
        cycle = np.asarray(self._get(state, "cycle")).astype(np.int64).reshape(-1)
        position = int(self._get(state, "cycle_position"))
        if (cycle.size and (cycle.min() < 0 or cycle.max() >= size)) or not 0 <= position <= cycle.size:
            raise CheckpointError("buffer state: 'cycle' / 'cycle_position' do not fit the stored items")
        super().load_state_dict(state)
        self._cycle = cycle
        self._position = position


class TargetBuffer(ReplayBuffer):
    """The online target buffer, filled during deployment.

    strategy="diversity" (the paper): a frame is admitted iff the maximum cosine similarity of its
    feature to the stored features is below `threshold` (always when empty). When the buffer is full,
    the admitted frame is first added (capacity + 1 items) and then the item with the largest summed
    cosine similarity to all items, argmax_i sum_j cos(i, j) over the capacity + 1 items, is removed;
    that may be the new frame itself, in which case the buffer is unchanged. The cosine similarity
    matrix is kept exactly and incrementally: one row of dot products (O(N*D)) per admission, and the
    row sums for an eviction (O(N^2), cheaper than the row for N <= D); never a full recomputation.

    strategy="random" (ablation): reservoir sampling; every offered frame is stored with probability
    capacity / frames_offered_so_far, replacing a uniformly chosen item, so the buffer is a uniform
    sample of the whole stream. Features are neither needed nor stored.

    Attributes:
      feature_dim: D of the features given to `maybe_add`.
      threshold: cosine-similarity admission threshold (the paper uses 0.95).
      strategy: "diversity" or "random".
    """

    STRATEGIES = ("diversity", "random")

    def __init__(self, spec: ItemSpec, capacity: int, feature_dim: int, *, threshold: float = 0.95,
                 strategy: str = "diversity", seed: int = 0):
        if strategy not in self.STRATEGIES:
            raise ValueError(f"strategy must be one of {self.STRATEGIES}, got {strategy!r}")
        if feature_dim <= 0:
            raise ValueError(f"feature_dim must be positive, got {feature_dim}")
        super().__init__(spec, capacity, seed)
        self.feature_dim = int(feature_dim)
        self.threshold = float(threshold)
        self.strategy = strategy
        self._num_offered = 0
        rows = self.capacity + 1 if strategy == "diversity" else 0  # one spare row for the candidate
        self._features = np.zeros((rows, self.feature_dim), np.float64)
        self._similarity = np.zeros((rows, rows), np.float64)

    def _arrays(self) -> list[np.ndarray]:
        return [*super()._arrays(), self._features, self._similarity]

    @property
    def features(self) -> np.ndarray:
        """Read-only view of the stored unit-norm features, float64 [len, D] (slot order)."""
        view = self._features[:self._size]
        view.flags.writeable = False
        return view

    @property
    def similarity(self) -> np.ndarray:
        """Read-only view of the pairwise cosine similarities, float64 [len, len] (slot order)."""
        view = self._similarity[:self._size, :self._size]
        view.flags.writeable = False
        return view

    @property
    def num_offered(self) -> int:
        """How many frames `maybe_add` was called with (admitted or not)."""
        return self._num_offered

    def _unit_feature(self, feature: Any) -> np.ndarray:
        if feature is None:
            raise ValueError("the diversity strategy needs the frame's feature")
        f = np.asarray(feature, dtype=np.float64)
        if f.shape != (self.feature_dim,):
            raise ValueError(f"feature must have shape ({self.feature_dim},), got {f.shape}")
        if not np.isfinite(f).all():
            raise ValueError("feature holds NaN or Inf")
        norm = np.linalg.norm(f)
        if norm < _MIN_FEATURE_NORM:
            raise ValueError("feature has (near) zero norm; its cosine similarity is undefined")
        return f / norm

    def maybe_add(self, item: Mapping[str, Any], feature: Any = None, *, domain: str = "target") -> bool:
        """Offers one online frame to the buffer.

        Args:
          item: dict matching the spec exactly (ValueError naming the key otherwise).
          feature: [feature_dim] pooled encoder feature of the frame (required for "diversity",
            ignored for "random"); any float dtype, not necessarily normalised.
          domain: tag stored with the item.
        Returns:
          True iff the frame is stored in the buffer after the call (False when rejected by the
          threshold, evicted right away as the least diverse, or not kept by the reservoir).
        """
        values = self._validate_item(item)
        if self.strategy == "random":
            return self._reservoir_add(values, domain)
        f = self._unit_feature(feature)
        self._num_offered += 1
        n = self._size
        sims = self._features[:n] @ f
        if n and sims.max() >= self.threshold:
            return False
        row = np.empty(n + 1)
        row[:n] = sims
        row[n] = f @ f
        # The candidate lives in row n: a free slot, or the spare row when full.
        self._features[n] = f
        self._similarity[n, :n + 1] = row
        self._similarity[:n + 1, n] = row
        if n < self.capacity:
            self._write(n, values, domain)
            self._size += 1
            return True
        evict = int(np.argmax(self._similarity[:n + 1, :n + 1].sum(axis=1)))
        if evict != n:
            row[evict] = row[n]  # the candidate's self-similarity moves with it into slot `evict`
            self._features[evict] = f
            self._similarity[evict, :n] = row[:n]
            self._similarity[:n, evict] = row[:n]
            self._write(evict, values, domain)
        self._features[n] = 0.0
        self._similarity[n, :] = 0.0
        self._similarity[:, n] = 0.0
        return evict != n

    def _reservoir_add(self, values: dict[str, np.ndarray], domain: str) -> bool:
        self._num_offered += 1
        if self._size < self.capacity:
            self._write(self._size, values, domain)
            self._size += 1
            return True
        slot = int(self._rng.integers(self._num_offered))
        if slot >= self.capacity:
            return False
        self._write(slot, values, domain)
        return True

    def sample(self, n: int) -> np.ndarray:
        """`n` slots drawn uniformly at random: distinct while the buffer holds at least `n` items,
        with replacement once it holds fewer (one item fills every slot); an empty buffer gives an
        empty array and the caller fills the batch with zero-weight slots.

        Returns:
          int64 [n] slot indices for `get`; an empty array when the buffer is empty.
        """
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        if not self._size:
            return np.zeros(0, np.int64)
        return self._rng.choice(self._size, size=n, replace=n > self._size).astype(np.int64)

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        n = self._size if self.strategy == "diversity" else 0
        state.update(
            feature_dim=self.feature_dim, threshold=self.threshold, strategy=self.strategy,
            num_offered=self._num_offered,
            features=self._features[:n].copy(), similarity=self._similarity[:n, :n].copy())
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        for key, value in (("kind", type(self).__name__), ("strategy", self.strategy), ("feature_dim", self.feature_dim),
                           ("threshold", self.threshold)):
            self._expect(state, key, value)
        n = int(self._get(state, "size")) if self.strategy == "diversity" else 0
        features = self._check_array("features", self._get(state, "features"), (n, self.feature_dim),
                                     np.dtype(np.float64))
        similarity = self._check_array("similarity", self._get(state, "similarity"), (n, n),
                                       np.dtype(np.float64))
        num_offered = int(self._get(state, "num_offered"))
        super().load_state_dict(state)
        self._features[:] = 0.0
        self._similarity[:] = 0.0
        self._features[:n] = features
        self._similarity[:n, :n] = similarity
        self._num_offered = num_offered
