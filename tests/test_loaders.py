"""Round trips render -> write (Cityscapes, KITTI-360, SemKITTI-DVPS) -> load, label tables, errors."""

import json
import os

import cv2
import numpy as np
import pytest
from PIL import Image

from codeps_jax.classes import CLASS_NAMES, SKY
from codeps_jax.data import labels, loaders, synthetic, writers
from codeps_jax.data.sample import Sample, resize_sample
from codeps_jax.data.datasets import open_dataset
from codeps_jax.errors import BadFrameError, UserError


@pytest.fixture(scope="module")
def seq():
    return synthetic.render_sequence("source", 5, (32, 64), seed=5)


@pytest.fixture(scope="module")
def dusk():
    return synthetic.render_sequence("dusk", 5, (32, 96), seed=2)


# --- label tables ------------------------------------------------------------------------------

def test_cityscapes_table_matches_cityscapesscripts():
    cs = pytest.importorskip("cityscapesscripts.helpers.labels")
    for label in cs.labels:
        if label.id < 0:
            continue
        assert labels.CITYSCAPES_LABEL_NAMES[label.id] == label.name
        ours = labels.map_cityscapes(np.array([label.id]))[0]
        expected = {"wall": "building", "motorcycle": "two_wheeler", "bicycle": "two_wheeler",
                    "traffic sign": "traffic_sign"}.get(label.name, label.name)
        if expected in CLASS_NAMES:
            assert CLASS_NAMES[ours] == expected, label.name
        else:
            assert ours == 255, label.name


def test_kitti360_table_matches_kitti360scripts_and_the_releases_extra_classes():
    k360 = pytest.importorskip("kitti360scripts.helpers.labels")
    extra = {"wall": "building", "motorcycle": "two_wheeler", "bicycle": "two_wheeler",
             "traffic sign": "traffic_sign", "garage": "building", "gate": "fence",
             "smallpole": "pole"}
    seen = 0
    for label in k360.labels:
        if label.id < 0:
            continue
        assert labels.KITTI360_LABEL_NAMES[label.id] == label.name
        ours = labels.map_kitti360(np.array([label.id]))[0]
        expected = extra.get(label.name, label.name)
        if expected in CLASS_NAMES:
            assert CLASS_NAMES[ours] == expected, label.name
        else:
            assert ours == 255, label.name
        seen += 1
    assert seen == len(labels.KITTI360_LABEL_NAMES) == 45
    # Cityscapes has no ids above 33; on 0..33 the two tables agree.
    np.testing.assert_array_equal(labels.map_kitti360(np.arange(34)),
                                  labels.map_cityscapes(np.arange(34)))


def test_semkitti_table_and_inverses():
    m = labels.map_semkitti(np.arange(19))
    assert m[8] == m[9] == CLASS_NAMES.index("road")
    assert m[15] == m[14] == CLASS_NAMES.index("vegetation")
    assert m[6] == m[7] == CLASS_NAMES.index("rider") and m[1] == m[2] == 13
    assert m[4] == m[11] == 255 and labels.map_semkitti(np.array([255]))[0] == 255
    ours = np.arange(14)
    np.testing.assert_array_equal(labels.map_cityscapes(labels.to_cityscapes_ids(ours)), ours)
    back = labels.map_semkitti(labels.to_semkitti_ids(ours))
    np.testing.assert_array_equal(back[ours != SKY], ours[ours != SKY])
    assert back[SKY] == 255


def test_map_instances_keeps_k_and_separates_merged_classes():
    sem = labels.map_cityscapes(np.array([[32, 33, 26, 7]]))
    raw = np.array([[32001, 33001, 26005, 7]])
    out = labels.map_instances(sem, raw, np.where(raw >= 1000, raw % 1000, -1))
    assert out[0, 2] == 11005 and out[0, 3] == 0
    assert out[0, 0] // 1000 == out[0, 1] // 1000 == 13 and out[0, 0] != out[0, 1]


# --- round trips -------------------------------------------------------------------------------

def test_cityscapes_round_trip(tmp_path, seq):
    writers.write_cityscapes(seq, str(tmp_path), split="val")
    ds = loaders.CityscapesDataset(str(tmp_path), "val")
    assert len(ds) == 3
    fx = float(seq["intrinsics"][0])
    for i in range(3):
        t = i + 1
        item = ds[i]
        np.testing.assert_array_equal(item.frames, seq["rgb"][t - 1:t + 2])
        np.testing.assert_array_equal(item.semantic, seq["semantic"][t])
        np.testing.assert_array_equal(item.instance, seq["instance"][t])
        assert item.intrinsics == tuple(float(v) for v in seq["intrinsics"])
        gt = seq["depth"][t]
        valid = gt > 0
        np.testing.assert_array_equal(item.depth > 0, valid)
        # disparity quantisation: |1/z' - 1/z| <= 0.5 / 256 / (baseline fx)
        err = np.abs(1 / item.depth[valid] - 1 / gt[valid])
        assert err.max() <= 0.5 / 256 / (writers.CITYSCAPES_BASELINE * fx) * 1.001
    counts = ds.class_pixel_counts()
    np.testing.assert_array_equal(counts[0], np.bincount(seq["semantic"][1].ravel(),
                                                         minlength=256)[:14])


def test_cityscapes_resize_rescales_intrinsics(tmp_path, seq):
    writers.write_cityscapes(seq, str(tmp_path))
    item = loaders.CityscapesDataset(str(tmp_path), "train", hw=(16, 32))[0]
    assert item.frames.shape == (3, 16, 32, 3) and item.semantic.shape == (16, 32)
    fx, fy, cx, cy = seq["intrinsics"]
    np.testing.assert_allclose(item.intrinsics, (fx / 2, fy / 2, cx / 2, cy / 2))
    # the release's cv2.INTER_NEAREST: the top-left pixel of each 2x2 block
    np.testing.assert_array_equal(item.semantic, seq["semantic"][1][::2, ::2])
    np.testing.assert_array_equal(item.instance, seq["instance"][1][::2, ::2])
    for t in range(3):   # every frame of the triplet with Pillow's Lanczos filter
        ref = Image.fromarray(seq["rgb"][t]).resize((32, 16), Image.Resampling.LANCZOS)
        np.testing.assert_array_equal(item.frames[t], np.asarray(ref))


def test_kitti360_round_trip(tmp_path, seq):
    drive = "2013_05_28_drive_0003_sync"
    writers.write_kitti360(seq, str(tmp_path), drive=drive, first_frame=250,
                           label_frames=[1, 3], lidar_stride=2)
    ds = loaders.Kitti360Stream(str(tmp_path), drive, small_instance_area=0)   # keep all
    assert len(ds) == 3 and ds.frame_numbers == [251, 252, 253]
    assert [ds.is_labelled(i) for i in range(3)] == [True, False, True]
    for i in range(3):
        t = i + 1
        item = ds[i]
        np.testing.assert_array_equal(item.frames, seq["rgb"][t - 1:t + 2])
        np.testing.assert_allclose(item.intrinsics, seq["intrinsics"], rtol=1e-9)
        if t in (1, 3):
            np.testing.assert_array_equal(item.semantic, seq["semantic"][t])
            np.testing.assert_array_equal(item.instance, seq["instance"][t])
        else:
            assert item.semantic is None and item.instance is None
        sub = np.zeros((32, 64), bool)
        sub[::2, ::2] = True
        gt = seq["depth"][t]
        expect = sub & (gt > 0) & (gt < 80)   # the release keeps LiDAR points under 80 m
        assert (sub & (gt >= 80)).any()
        np.testing.assert_array_equal(item.depth > 0, expect)
        np.testing.assert_allclose(item.depth[expect], gt[expect], rtol=1e-5)
    listing = tmp_path / "data_2d_semantics" / "train" / "2013_05_28_drive_train_frames.txt"
    assert len(listing.read_text().splitlines()) == 2
    small = loaders.Kitti360Stream(str(tmp_path), drive, hw=(16, 32))[0]
    assert small.depth.shape == (16, 32) and (small.depth > 0).any()
    counts = ds.class_pixel_counts()
    assert counts[1].sum() == 0 and counts[0].sum() == 32 * 64


# --- KITTI-360 evaluation labels ----------------------------------------------------------------

def _release_eval_labels(sem_png, inst_png, hw, area_full_res):
    """The release's KITTI-360 evaluation labels, step by step in numpy/cv2 (uint16 arithmetic).

    Returns (semantic_eval, void): labels resized with cv2.INTER_NEAREST, mapped to ours, and the
    pixels of thing segments under 0.1 x the small-instance area scaled to the feed size voided.
    """
    semantic = cv2.imread(str(sem_png), cv2.IMREAD_GRAYSCALE)
    instance = cv2.imread(str(inst_png), cv2.IMREAD_ANYDEPTH)
    full_h, full_w = semantic.shape
    h, w = hw
    semantic = cv2.resize(semantic, (w, h), interpolation=cv2.INTER_NEAREST)
    instance = cv2.resize(instance, (w, h), interpolation=cv2.INTER_NEAREST)
    semantic_city = labels.map_cityscapes(semantic)
    class_instance = instance.astype(np.uint16) - (semantic.astype(np.uint16) * np.uint16(1000))
    thing = np.isin(semantic_city, labels.THING_IDS)
    instance_city = np.zeros(instance.shape, np.uint16)
    instance_city[thing] = (semantic_city[thing].astype(np.uint16) * np.uint16(1000)
                            + class_instance[thing])
    small_area = area_full_res * (h / full_h) * (w / full_w)
    semantic_eval = semantic_city.copy()
    ids, areas = np.unique(instance_city, return_counts=True)
    for instance_id, area in zip(ids, areas):
        if instance_id != 0 and area < small_area * .1:
            semantic_eval[instance_city == instance_id] = 255
    return semantic_eval, semantic_eval != semantic_city


def _hand_labels():
    """KITTI-360 semantic/instance PNG contents (32x64) with small, merged and unindexed things."""
    sem = np.full((32, 64), 7, np.uint8)                      # road
    sem[:6] = 23                                              # sky
    sem[6:12, 40:64] = 11                                     # building
    inst = sem.astype(np.uint16).copy()                       # stuff: the label id
    def put(label, k, rows, cols):
        sem[rows, cols] = label
        inst[rows, cols] = label * 1000 + k if k is not None else label
    put(26, 1, slice(14, 26), slice(2, 14))                   # car, 144 px
    put(26, 2, slice(14, 17), slice(20, 23))                  # car, 9 px
    put(24, 3, slice(20, 22), slice(26, 29))                  # person, 6 px
    put(24, 4, slice(20, 24), slice(20, 25))                  # person, 20 px (25 at 44 rows)
    put(27, 8, slice(26, 29), slice(44, 50))                  # truck, 18 px (24 at 44 rows)
    put(33, 5, slice(26, 30), slice(30, 33))                  # bicycle k=5, 12 px ...
    put(32, 5, slice(26, 30), slice(33, 36))                  # ... motorcycle k=5: one 24 px segment
    put(32, 6, slice(26, 30), slice(40, 43))                  # motorcycle k=6, 12 px
    put(26, None, slice(14, 18), slice(48, 52))               # car without instance, 16 px
    put(25, 7, slice(18, 30), slice(54, 62))                  # rider, 96 px
    return sem, inst


@pytest.mark.parametrize("case", ["hand_made_upscaled", "rendered_default_area"])
def test_kitti360_eval_labels_void_small_instances_as_the_release(tmp_path, seq, case):
    drive = "2013_05_28_drive_0000_sync"
    if case == "rendered_default_area":   # a KITTI-like frame with one car over 409.6 px
        seq = synthetic.render_sequence("target", 3, (64, 224), seed=1)
    writers.write_kitti360(seq, str(tmp_path), drive=drive, label_frames=[1])
    base = tmp_path / "data_2d_semantics" / "train" / drive / "image_00"
    sem_png, inst_png = base / "semantic" / "0000000001.png", base / "instance" / "0000000001.png"
    if case == "hand_made_upscaled":   # 376 -> 384 rows in KITTI-360; here 32 -> 44
        sem, inst = _hand_labels()
        cv2.imwrite(str(sem_png), sem)
        cv2.imwrite(str(inst_png), inst)
        hw, kwargs, area = (44, 64), {"small_instance_area": 180}, 180
    else:                              # the release's 4096 at native size: 409.6 px voids
        hw, kwargs, area = None, {}, 4096
    ds = loaders.Kitti360Stream(str(tmp_path), drive, hw, **kwargs)
    item, kept = ds[0], loaders.Kitti360Stream(str(tmp_path), drive, hw, small_instance_area=0)[0]
    expected, void = _release_eval_labels(sem_png, inst_png, item.hw, area)
    np.testing.assert_array_equal(item.semantic, expected)
    assert void.any() and (kept.instance[~void] >= 1000).any()  # some voided, some kept
    assert np.isin(kept.semantic[void], labels.THING_IDS).all()  # things only, never stuff
    np.testing.assert_array_equal(item.instance, np.where(void, 0, kept.instance))
    np.testing.assert_array_equal(kept.semantic, labels.map_cityscapes(
        cv2.resize(cv2.imread(str(sem_png), cv2.IMREAD_GRAYSCALE), item.hw[::-1],
                   interpolation=cv2.INTER_NEAREST)))
    np.testing.assert_array_equal(ds.semantic(0), item.semantic)   # class statistics alike
    if case == "hand_made_upscaled":
        # threshold 0.1 * 180 * 44/32 = 24.75 px at the feed size; areas scale by 44/32 too
        two_wheeler = kept.semantic == CLASS_NAMES.index("two_wheeler")
        assert not void[two_wheeler & (kept.instance == kept.instance[37, 31])].any()  # merged 33
        assert void[two_wheeler & (kept.instance == kept.instance[37, 41])].all()      # alone 16.5
        person = kept.instance == kept.instance[28, 22]
        assert person.sum() == 25 and not void[person].any()   # just over the threshold
        truck = kept.instance == kept.instance[37, 45]
        assert truck.sum() == 24 and void[truck].all()          # just under it
        car = kept.semantic == CLASS_NAMES.index("car")
        assert void[car & (kept.instance == 0)].all()       # the unindexed car pixels, 22 px
        assert not void[car & (kept.instance == 11001)].any()


# --- resizing -----------------------------------------------------------------------------------

@pytest.mark.parametrize("src,dst", [((32, 64), (16, 32)), ((37, 53), (20, 71)),
                                     ((30, 40), (45, 40)), ((7, 9), (64, 3))])
def test_resize_image_is_pillow_lanczos(src, dst):
    img = np.random.default_rng(sum(src)).integers(0, 256, src + (3,), dtype=np.uint8)
    out = loaders.resize_image(img, dst)
    ref = np.asarray(Image.fromarray(img).resize(dst[::-1], Image.Resampling.LANCZOS))
    assert out.dtype == np.uint8 and out.shape == dst + (3,)
    np.testing.assert_array_equal(out, ref)
    assert loaders.resize_image(img, src) is img


@pytest.mark.parametrize("src,dst", [((376, 1408), (384, 1408)), ((1024, 16), (512, 8)),
                                     ((2, 3), (98, 147)), ((50, 60), (17, 23))])
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int32, np.float32, np.int64])
def test_resize_labels_is_cv2_inter_nearest(src, dst, dtype):
    rng = np.random.default_rng(src[0] * dst[0])
    lab = rng.integers(0, 30000, src).astype(dtype)
    out = loaders.resize_labels(lab, dst)
    # cv2 maps int64 to int32; the labels fit, and ours keeps the dtype
    ref = cv2.resize(lab.astype(np.int32) if dtype == np.int64 else lab, dst[::-1],
                     interpolation=cv2.INTER_NEAREST)
    assert out.dtype == dtype and out.shape == dst
    np.testing.assert_array_equal(out, ref)


def test_resize_sample_keeps_labels_intrinsics_and_triplet_consistent():
    h, w = 40, 64
    img = np.zeros((h, w, 3), np.uint8)
    img[:, 23:] = 255                         # a vertical edge between columns 22 and 23
    img[27:] = 0                              # a horizontal edge between rows 26 and 27
    lab = (img[..., 0] > 127).astype(np.uint8)
    frames = np.stack([img, img[:, ::-1], img])
    k = (50.0, 51.0, 31.5, 19.5)
    s = Sample(frames=frames, intrinsics=k, semantic=lab, instance=lab.astype(np.int32) * 9001,
               depth=lab.astype(np.float32) * 7)
    for hw in [(20, 32), (30, 48), (60, 100), (40, 48)]:
        r = resize_sample(s, hw)
        sy, sx = hw[0] / h, hw[1] / w
        np.testing.assert_allclose(r.intrinsics, (50 * sx, 51 * sy, 31.5 * sx, 19.5 * sy))
        for t in range(3):   # each frame resized alone, with the one RGB resize
            np.testing.assert_array_equal(r.frames[t], loaders.resize_image(frames[t], hw))
        np.testing.assert_array_equal(r.frames[0], r.frames[2])
        np.testing.assert_array_equal(r.instance, r.semantic.astype(np.int32) * 9001)
        np.testing.assert_array_equal(r.depth, r.semantic.astype(np.float32) * 7)
        # the label edges sit where the image's edges do, within one pixel of the feed size
        bright = r.frames[1][..., 0][:, ::-1] > 127
        edge_col, edge_row = 23 * sx, 27 * sy
        near = (np.abs(np.arange(hw[1]) + 0.5 - edge_col)[None, :] <= 1.0) | \
            (np.abs(np.arange(hw[0]) + 0.5 - edge_row)[:, None] <= 1.0)
        np.testing.assert_array_equal(r.semantic.astype(bool)[~near], bright[~near])


def test_kitti360_lidar_depth_at_native_size_then_nearest_as_the_release(tmp_path, seq):
    drive = "d"
    writers.write_kitti360(seq, str(tmp_path), drive=drive, lidar_stride=3)
    scan = tmp_path / "data_3d_raw" / drive / "velodyne_points" / "data" / "0000000002.bin"
    pts = np.fromfile(scan, np.float32).reshape(-1, 4)
    # points behind the first ones of their pixels (farther along the same rays), later in the scan
    c2v = np.vstack([np.loadtxt(tmp_path / "calibration" / "calib_cam_to_velo.txt").reshape(3, 4),
                     [0, 0, 0, 1]])
    origin = c2v[:3, 3]
    extra = pts[::5].copy()
    extra[:, :3] = origin + (extra[:, :3] - origin) * 1.5
    np.concatenate([pts, extra]).astype(np.float32).tofile(scan)
    # the release's rule, point by point: native-size projection with K, 0 < z < 80, last wins
    calib = {}
    for line in (tmp_path / "calibration" / "perspective.txt").read_text().splitlines():
        key, _, vals = line.partition(":")
        calib[key] = np.array(vals.split(), float)
    rect = np.eye(4)
    rect[:3, :3] = calib["R_rect_00"].reshape(3, 3)
    k = calib["P_rect_00"].reshape(3, 4)[:, :3]
    cloud = np.fromfile(scan, np.float32).reshape(-1, 4).astype(np.float64)
    cloud[:, 3] = 1
    cam = (rect @ np.linalg.inv(c2v) @ cloud.T)[:3]
    native = np.zeros((32, 64))
    for x, y, z in (k @ cam).T:
        u, v = int(np.round(x / abs(z))), int(np.round(y / abs(z)))
        if 0 <= u < 64 and 0 <= v < 32 and 0 < z < 80:
            native[v, u] = z
    for hw in [None, (44, 64), (16, 48)]:
        depth = loaders.Kitti360Stream(str(tmp_path), drive, hw)[1].depth
        expect = native if hw is None else cv2.resize(native, hw[::-1],
                                                      interpolation=cv2.INTER_NEAREST)
        np.testing.assert_allclose(depth, expect, rtol=1e-6)
    first = loaders.Kitti360Stream(str(tmp_path), drive)[1].depth
    gt = seq["depth"][2]
    farther = (first > 0) & (first > gt * 1.2)      # the later, farther points won their pixels
    assert farther.sum() >= 10


@pytest.mark.parametrize("layout", ["vip", "release"])
def test_semkitti_dvps_round_trip(tmp_path, dusk, layout):
    writers.write_semkitti_dvps(dusk, str(tmp_path), split="val", sequence=8, layout=layout)
    ds = open_dataset("semkitti_dvps", root=str(tmp_path), split="val")
    assert len(ds) == 3
    for i in range(3):
        t = i + 1
        item = ds[i]
        np.testing.assert_array_equal(item.frames, dusk["rgb"][t - 1:t + 2])
        expected = np.where(dusk["semantic"][t] == SKY, 255, dusk["semantic"][t])
        np.testing.assert_array_equal(item.semantic, expected)
        np.testing.assert_array_equal(item.instance, dusk["instance"][t])
        # the dusk camera has its principal point at the centre, which the ViP layout assumes
        np.testing.assert_allclose(item.intrinsics, dusk["intrinsics"], rtol=1e-6)
        gt = dusk["depth"][t]
        assert np.abs(item.depth - gt).max() <= 0.5 / 256 + 1e-6


# --- errors ------------------------------------------------------------------------------------

def test_missing_roots_and_bad_calibration_raise_user_error(tmp_path, seq):
    with pytest.raises(UserError, match="nowhere"):
        loaders.CityscapesDataset(str(tmp_path / "nowhere"))
    with pytest.raises(UserError, match="gtFine"):
        loaders.CityscapesDataset(str(tmp_path))
    writers.write_kitti360(seq, str(tmp_path / "k"), drive="d")
    persp = tmp_path / "k" / "calibration" / "perspective.txt"
    persp.write_text("P_rect_00: 1 2 3\n")
    with pytest.raises(UserError, match="perspective.txt.*P_rect_00"):
        loaders.Kitti360Stream(str(tmp_path / "k"), "d")
    persp.write_text("S_rect_00: 64 32\n")
    with pytest.raises(UserError, match="missing P_rect_00"):
        loaders.Kitti360Stream(str(tmp_path / "k"), "d")
    with pytest.raises(UserError, match="other_drive"):
        loaders.Kitti360Stream(str(tmp_path / "k"), "other_drive")
    with pytest.raises(UserError, match="neither video_sequence"):
        loaders.SemKittiDvpsDataset(str(tmp_path))
    with pytest.raises(UserError, match="unknown dataset kind 'imagenet'"):
        open_dataset("imagenet")


def test_per_frame_errors_name_the_file(tmp_path, seq):
    root = str(tmp_path)
    writers.write_cityscapes(seq, root)
    seq_dir = os.path.join(root, "leftImg8bit_sequence", "train", "synthcity")
    # missing neighbour
    os.remove(os.path.join(seq_dir, "synthcity_000000_000000_leftImg8bit.png"))
    ds = loaders.CityscapesDataset(root)
    with pytest.raises(BadFrameError, match="synthcity_000000_000000_leftImg8bit.png.*missing"):
        ds[0]
    # truncated image
    path = os.path.join(seq_dir, "synthcity_000000_000003_leftImg8bit.png")
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 2])
    with pytest.raises(BadFrameError, match="000003_leftImg8bit.png.*truncated"):
        ds[1]
    # label map of the wrong size
    lbl = os.path.join(root, "gtFine", "train", "synthcity", "synthcity_000000_000003_gtFine_labelIds.png")
    cv2.imwrite(lbl, np.zeros((10, 10), np.uint8))
    cv2.imwrite(path, seq["rgb"][3][..., ::-1])          # repair the truncated frame
    with pytest.raises(BadFrameError, match="labelIds.png.*size"):
        ds[2]
    # malformed camera file
    cam = os.path.join(root, "camera", "train", "synthcity", "synthcity_000000_000002_camera.json")
    with open(cam, "w") as f:
        json.dump({"intrinsic": {"fx": 1.0}}, f)
    with pytest.raises(BadFrameError, match="camera.json.*malformed"):
        ds[1]
    # truncated velodyne scan
    writers.write_kitti360(seq, os.path.join(root, "k"), drive="d")
    scan = os.path.join(root, "k", "data_3d_raw", "d", "velodyne_points", "data", "0000000001.bin")
    open(scan, "ab").write(b"\x00\x01")
    with pytest.raises(BadFrameError, match="0000000001.bin.*multiple of 16"):
        loaders.Kitti360Stream(os.path.join(root, "k"), "d")[0]
    # missing neighbour in KITTI-360 (a gap in the frame numbers)
    os.remove(os.path.join(root, "k", "data_2d_raw", "d", "image_00", "data_rect", "0000000002.png"))
    with pytest.raises(BadFrameError, match="0000000002.png.*missing neighbour"):
        loaders.Kitti360Stream(os.path.join(root, "k"), "d")[0]


def test_class_pixel_counts_cached(tmp_path, seq):
    writers.write_cityscapes(seq, str(tmp_path / "cs"))
    cache = tmp_path / "cache"
    ds = open_dataset("cityscapes", root=str(tmp_path / "cs"), cache_dir=str(cache))
    counts = ds.class_pixel_counts()
    files = list(cache.iterdir())
    assert len(files) == 1 and files[0].suffix == ".npz"
    # a fresh dataset reads the cache (prove it by corrupting the labels first)
    for p in (tmp_path / "cs" / "gtFine" / "train" / "synthcity").glob("*labelIds.png"):
        cv2.imwrite(str(p), np.zeros((32, 64), np.uint8))
    again = open_dataset("cityscapes", root=str(tmp_path / "cs"), cache_dir=str(cache))
    np.testing.assert_array_equal(again.class_pixel_counts(), counts)
    fresh = open_dataset("cityscapes", root=str(tmp_path / "cs"))
    assert fresh.class_pixel_counts()[:, 0].sum() == 0   # label id 0 -> void
