"""Label tables: Cityscapes and KITTI-360 label ids and SemanticKITTI-DVPS class ids to our 14 classes, and back.

The forward tables are numpy lookup tables with 256 entries (uint8 in, uint8 out, 255 = void); the
inverse tables say which dataset id the writers use for each of our classes. Instance maps are
re-encoded into ours: ``class * 1000 + k`` for thing pixels, 0 everywhere else.
"""

from __future__ import annotations

import numpy as np

from codeps_jax.classes import CLASS_NAMES, IGNORE_LABEL, LABEL_DIVISOR, THING_IDS

__all__ = [
    "CLASS_NAMES", "THING_IDS", "IGNORE", "CITYSCAPES_TO_OURS", "KITTI360_TO_OURS",
    "SEMKITTI_TO_OURS", "OURS_TO_CITYSCAPES", "OURS_TO_SEMKITTI", "CITYSCAPES_LABEL_NAMES",
    "KITTI360_LABEL_NAMES", "SEMKITTI_CLASS_NAMES", "map_cityscapes", "map_kitti360", "map_semkitti", "map_instances", "to_cityscapes_ids", "to_semkitti_ids",
]

IGNORE = IGNORE_LABEL

# Cityscapes label ids 0..33 (cityscapesscripts/helpers/labels.py, `id` and `name` fields);
# license plate (-1) is not in the label images.
CITYSCAPES_LABEL_NAMES: dict[int, str] = {
    0: "unlabeled", 1: "ego vehicle", 2: "rectification border", 3: "out of roi", 4: "static",
    5: "dynamic", 6: "ground", 7: "road", 8: "sidewalk", 9: "parking", 10: "rail track",
    11: "building", 12: "wall", 13: "fence", 14: "guard rail", 15: "bridge", 16: "tunnel",
    17: "pole", 18: "polegroup", 19: "traffic light", 20: "traffic sign", 21: "vegetation",
    22: "terrain", 23: "sky", 24: "person", 25: "rider", 26: "car", 27: "truck", 28: "bus",
    29: "caravan", 30: "trailer", 31: "train", 32: "motorcycle", 33: "bicycle",
}

# Which Cityscapes label becomes which of our classes (everything else is void).
_CITYSCAPES_NAME_TO_OURS: dict[str, str] = {
    "road": "road", "sidewalk": "sidewalk", "building": "building", "wall": "building",
    "fence": "fence", "pole": "pole", "traffic sign": "traffic_sign", "vegetation": "vegetation",
    "terrain": "terrain", "sky": "sky", "person": "person", "rider": "rider", "car": "car",
    "truck": "truck", "motorcycle": "two_wheeler", "bicycle": "two_wheeler",
}

# KITTI-360 label ids (kitti360scripts/helpers/labels.py): Cityscapes' 0..33 and its own 34..44.
KITTI360_LABEL_NAMES: dict[int, str] = {
    **CITYSCAPES_LABEL_NAMES, 34: "garage", 35: "gate", 36: "stop", 37: "smallpole", 38: "lamp",
    39: "trash bin", 40: "vending machine", 41: "box", 42: "unknown construction",
    43: "unknown vehicle", 44: "unknown object",
}
# The release maps KITTI-360's garage, gate and smallpole into our classes as well.
_KITTI360_NAME_TO_OURS: dict[str, str] = {
    **_CITYSCAPES_NAME_TO_OURS, "garage": "building", "gate": "fence", "smallpole": "pole",
}

# SemanticKITTI's 19 training classes shifted to 0..18 (the SemKITTI-DVPS class PNGs).
SEMKITTI_CLASS_NAMES: tuple[str, ...] = (
    "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
    "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence",
    "vegetation", "trunk", "terrain", "pole", "traffic-sign",
)
_SEMKITTI_NAME_TO_OURS: dict[str, str] = {
    "road": "road", "parking": "road", "sidewalk": "sidewalk", "building": "building",
    "fence": "fence", "pole": "pole", "traffic-sign": "traffic_sign", "vegetation": "vegetation",
    "trunk": "vegetation", "terrain": "terrain", "person": "person", "bicyclist": "rider",
    "motorcyclist": "rider", "car": "car", "truck": "truck", "bicycle": "two_wheeler",
    "motorcycle": "two_wheeler",
}

# The dataset id the writers use for each of our classes (the first, most typical source label).
_OURS_TO_CITYSCAPES_NAME: dict[str, str] = {
    "road": "road", "sidewalk": "sidewalk", "building": "building", "fence": "fence",
    "pole": "pole", "traffic_sign": "traffic sign", "vegetation": "vegetation",
    "terrain": "terrain", "sky": "sky", "person": "person", "rider": "rider", "car": "car",
    "truck": "truck", "two_wheeler": "bicycle",
}
_OURS_TO_SEMKITTI_NAME: dict[str, str | None] = {
    "road": "road", "sidewalk": "sidewalk", "building": "building", "fence": "fence",
    "pole": "pole", "traffic_sign": "traffic-sign", "vegetation": "vegetation",
    "terrain": "terrain", "sky": None, "person": "person", "rider": "bicyclist", "car": "car",
    "truck": "truck", "two_wheeler": "bicycle",
}


def _build_forward(names_by_id: dict[int, str], name_map: dict[str, str]) -> np.ndarray:
    table = np.full(256, IGNORE, np.uint8)
    for dataset_id, name in names_by_id.items():
        if name in name_map:
            table[dataset_id] = CLASS_NAMES.index(name_map[name])
    table.setflags(write=False)
    return table


def _build_inverse(name_to_id: dict[str, int], ours_to_name: dict[str, str | None],
                   void_id: int) -> np.ndarray:
    table = np.full(256, void_id, np.uint8)
    for ours, name in ours_to_name.items():
        table[CLASS_NAMES.index(ours)] = void_id if name is None else name_to_id[name]
    table.setflags(write=False)
    return table


CITYSCAPES_TO_OURS: np.ndarray = _build_forward(CITYSCAPES_LABEL_NAMES, _CITYSCAPES_NAME_TO_OURS)
KITTI360_TO_OURS: np.ndarray = _build_forward(KITTI360_LABEL_NAMES, _KITTI360_NAME_TO_OURS)
SEMKITTI_TO_OURS: np.ndarray = _build_forward(dict(enumerate(SEMKITTI_CLASS_NAMES)),
                                              _SEMKITTI_NAME_TO_OURS)
# Ours -> Cityscapes label id (void -> 0 "unlabeled"), ours -> SemKITTI class id (void/sky -> 255).
OURS_TO_CITYSCAPES: np.ndarray = _build_inverse(
    {n: i for i, n in CITYSCAPES_LABEL_NAMES.items()}, _OURS_TO_CITYSCAPES_NAME, void_id=0)
OURS_TO_SEMKITTI: np.ndarray = _build_inverse(
    {n: i for i, n in enumerate(SEMKITTI_CLASS_NAMES)}, _OURS_TO_SEMKITTI_NAME, void_id=255)

_IS_THING = np.zeros(256, bool)
_IS_THING[list(THING_IDS)] = True


def _lookup(table: np.ndarray, ids: np.ndarray, what: str) -> np.ndarray:
    ids = np.asarray(ids)
    if not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"{what} ids must be integers, got {ids.dtype}")
    if ids.dtype != np.uint8:
        if ids.size and (ids.min() < 0 or ids.max() > 255):
            raise ValueError(f"{what} ids must lie in 0..255, got {ids.min()}..{ids.max()}")
        ids = ids.astype(np.uint8)
    return table[ids]


def map_cityscapes(label_ids: np.ndarray) -> np.ndarray:
    """Maps Cityscapes label ids (``*_gtFine_labelIds.png``) to ours.

    Args:
      label_ids: integer array of any shape, values 0..255.
    Returns:
      uint8 array of the same shape, our classes 0..13, 255 for void/ignored labels.
    """
    return _lookup(CITYSCAPES_TO_OURS, label_ids, "Cityscapes label")


def map_kitti360(label_ids: np.ndarray) -> np.ndarray:
    """Maps KITTI-360 label ids (its semantic PNGs) to ours: Cityscapes' table, and garage ->
    building, gate -> fence, smallpole -> pole, as the release does.

    Args:
      label_ids: integer array of any shape, values 0..255.
    Returns:
      uint8 array of the same shape, our classes 0..13, 255 for void/ignored labels.
    """
    return _lookup(KITTI360_TO_OURS, label_ids, "KITTI-360 label")


def map_semkitti(class_ids: np.ndarray) -> np.ndarray:
    """Maps SemKITTI-DVPS class ids (0..18, 255 unlabeled) to ours.

    Args:
      class_ids: integer array of any shape, values 0..255.
    Returns:
      uint8 array of the same shape, our classes 0..13, 255 void (SemKITTI has no sky).
    """
    return _lookup(SEMKITTI_TO_OURS, class_ids, "SemKITTI class")


def to_cityscapes_ids(semantic: np.ndarray) -> np.ndarray:
    """Our classes -> one Cityscapes label id per class (the writers' inverse; void -> 0)."""
    return _lookup(OURS_TO_CITYSCAPES, semantic, "class")


def to_semkitti_ids(semantic: np.ndarray) -> np.ndarray:
    """Our classes -> SemKITTI-DVPS class ids (void and sky -> 255)."""
    return _lookup(OURS_TO_SEMKITTI, semantic, "class")


def map_instances(semantic: np.ndarray, instance_keys: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Re-encodes a dataset's instance map into ours: ``class * 1000 + k`` on things, 0 elsewhere.

    The per-class index ``k`` of the dataset is kept where it is unique; when several dataset
    instances land on the same (our class, k) -- two source labels merged into one class, e.g.
    Cityscapes motorcycle 32000 and bicycle 33000 both becoming two-wheeler 13000 -- the later ones
    (in order of their key) get the smallest unused k of that class, so distinct instances stay
    distinct.

    Args:
      semantic: uint8 [H, W], our classes (already mapped).
      instance_keys: integer [H, W], a key that identifies the dataset instance of each pixel
        (e.g. the raw instanceIds value); any value where ``k`` is invalid.
      k: integer [H, W], the dataset's per-class instance index; negative means "no instance"
        (stuff, crowd regions).
    Returns:
      int32 [H, W] in our encoding.
    """
    semantic = np.asarray(semantic)
    keys = np.asarray(instance_keys).astype(np.int64)
    k = np.asarray(k).astype(np.int64)
    if not (semantic.shape == keys.shape == k.shape):
        raise ValueError(f"shapes differ: semantic {semantic.shape}, keys {keys.shape}, k {k.shape}")
    out = np.zeros(semantic.shape, np.int32)
    has = _IS_THING[semantic.astype(np.int64) % 256] & (k >= 0) & (semantic != IGNORE)
    if not has.any():
        return out
    cls = semantic[has].astype(np.int64)
    # One entry per distinct (our class, dataset key) pair.
    pair = cls * (1 << 40) + (keys[has] & ((1 << 40) - 1))
    uniq, inverse = np.unique(pair, return_inverse=True)
    first = np.zeros(len(uniq), np.int64)
    first[inverse] = np.arange(inverse.size)   # some pixel of each pair (k is constant on a pair)
    u_cls = cls[first]
    u_k = k[has][first] % LABEL_DIVISOR
    taken: dict[int, set[int]] = {}
    new_k = np.empty_like(u_k)
    for j, (c, kk) in enumerate(zip(u_cls.tolist(), u_k.tolist())):
        used = taken.setdefault(c, set())
        if kk in used:
            kk = next(x for x in range(1, LABEL_DIVISOR) if x not in used)
        used.add(kk)
        new_k[j] = kk
    out[has] = (u_cls * LABEL_DIVISOR + new_k)[inverse].astype(np.int32)
    return out

