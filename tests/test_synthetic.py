"""Tests of the synthetic world: determinism, geometry (reprojection), domain gap, dataset API."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from codeps_jax.classes import NUM_CLASSES, SKY, THING_IDS
from codeps_jax.data import synthetic
from codeps_jax.data.sample import Sample
from codeps_jax.errors import UserError
from codeps_jax.method import losses
from codeps_jax.method.geometry import Intrinsics
from codeps_jax.report import pictures


@pytest.fixture(scope="module")
def source_seq():
    return synthetic.render_sequence("source", 12, (64, 128), seed=3)


def test_shapes_dtypes_and_label_invariants(source_seq):
    s = source_seq
    assert s["rgb"].shape == (12, 64, 128, 3) and s["rgb"].dtype == np.uint8
    assert s["depth"].dtype == np.float32 and s["semantic"].dtype == np.uint8
    assert s["instance"].dtype == np.int32 and s["poses"].shape == (12, 4, 4)
    np.testing.assert_allclose(s["intrinsics"], [1.1 * 128, 1.1 * 128, 63.5, 31.5])
    sky = s["semantic"] == SKY
    assert sky.any() and (s["depth"][sky] == 0).all() and (s["depth"][~sky] > 0).all()
    assert s["semantic"].max() < NUM_CLASSES
    things = np.isin(s["semantic"], THING_IDS)
    assert (s["instance"][~things] == 0).all() and (s["instance"][things] > 0).all()
    assert (s["instance"][things] // 1000 == s["semantic"][things]).all()
    for r in s["poses"]:   # rigid camera-to-world
        np.testing.assert_allclose(r[:3, :3] @ r[:3, :3].T, np.eye(3), atol=1e-5)


def test_deterministic_by_seed(source_seq):
    again = synthetic.render_sequence("source", 12, (64, 128), seed=3)
    for k in ("rgb", "depth", "semantic", "instance", "poses"):
        np.testing.assert_array_equal(again[k], source_seq[k])
    other = synthetic.render_sequence("source", 12, (64, 128), seed=4)
    assert not np.array_equal(other["rgb"], source_seq["rgb"])


def _warp_error(seq, t, s):
    """Mean |I_t - I_s<K T_{s<-t} D_t K^-1 p>| on static pixels visible in both frames."""
    fx, fy, cx, cy = seq["intrinsics"].astype(np.float64)
    depth = seq["depth"][t].astype(np.float64)
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth, np.ones_like(u)], -1)
    t_s_from_t = np.linalg.inv(seq["poses"][s].astype(np.float64)) @ seq["poses"][t]
    q = pts @ t_s_from_t.T
    us, vs = fx * q[..., 0] / q[..., 2] + cx, fy * q[..., 1] / q[..., 2] + cy
    ui, vi = np.floor(us).astype(int), np.floor(vs).astype(int)
    inside = (depth > 0) & (q[..., 2] > 0.1) & (ui >= 0) & (vi >= 0) & (ui < w - 1) & (vi < h - 1)
    ui, vi = np.clip(ui, 0, w - 2), np.clip(vi, 0, h - 2)
    a, b = us - ui, vs - vi
    img = seq["rgb"][s].astype(np.float64)

    def bil(x):
        return ((1 - a) * (1 - b))[..., None] * x[vi, ui] + (a * (1 - b))[..., None] * x[vi, ui + 1] \
            + ((1 - a) * b)[..., None] * x[vi + 1, ui] + (a * b)[..., None] * x[vi + 1, ui + 1]

    warped = bil(img)
    # Unoccluded: the depth of frame s at the projection agrees with the transformed depth
    # (all four bilinear taps, so that no tap straddles an occlusion edge).
    ds = seq["depth"][s].astype(np.float64)
    taps = np.stack([ds[vi, ui], ds[vi, ui + 1], ds[vi + 1, ui], ds[vi + 1, ui + 1]])
    visible = (np.abs(taps - q[..., 2]) < 0.03 * q[..., 2] + 0.05).all(0)
    static = ~seq["moving"][t]
    mask = inside & visible & static
    err = np.abs(warped - seq["rgb"][t].astype(np.float64)).mean(-1)
    return err[mask], mask, np.abs(seq["rgb"][t].astype(float) - img).mean(-1)[mask]


@pytest.mark.parametrize("domain", ["source", "target"])
def test_reprojection_with_true_depth_and_pose_is_photometrically_consistent(domain):
    seq = synthetic.render_sequence(domain, 4, (96, 192) if domain == "source" else (64, 240),
                                    seed=1)
    moved = [t for t in range(1, 4)
             if np.linalg.norm(seq["poses"][t][:3, 3] - seq["poses"][t - 1][:3, 3]) > 0.3]
    assert moved, "the camera should move"
    t = moved[0]
    err, mask, unwarped = _warp_error(seq, t, t - 1)
    assert mask.mean() > 0.35
    # Only resampling error is left (measured: median 0.4-1.5, mean 1.2-6.1 grey levels; the mean
    # comes from bilinear interpolation of high-frequency texture), and it is below the error of
    # a warp with a wrong depth.
    assert np.median(err) < 2.0, np.median(err)
    assert err.mean() < 8.0, err.mean()
    assert (err < 4.0).mean() > 0.6
    assert err.mean() < unwarped.mean()
    wrong = dict(seq, depth=seq["depth"] * 1.5)
    err_wrong, _, _ = _warp_error(wrong, t, t - 1)
    assert np.median(err) < 0.8 * np.median(err_wrong), (np.median(err), np.median(err_wrong))


def test_photometric_loss_is_lowest_at_the_true_depth_and_pose():
    """The self-supervised depth signal on this world: the JAX loss (codeps_jax.method.losses, not the
    numpy warp above) fed the renderer's depth and camera poses beats wrong depths and no motion."""
    seq = synthetic.render_sequence("source", 8, (64, 128), seed=2)
    poses = seq["poses"]
    ts = [t for t in range(1, 7) if np.linalg.norm(poses[t, :3, 3] - poses[t - 1, :3, 3]) > 0.2][:3]
    assert ts, "the camera should move"
    depth, T = synthetic.true_geometry(seq, ts)
    target = jnp.asarray(seq["rgb"][ts], jnp.float32) / 255
    neighbours = jnp.asarray(np.stack([seq["rgb"][[t - 1, t + 1]] for t in ts]), jnp.float32) / 255
    K = Intrinsics.from_values(*seq["intrinsics"])
    loss = jax.jit(lambda d, T: jnp.mean(losses.photometric_loss(
        target, neighbours, d, K, T, jax.random.PRNGKey(0))))
    true = float(loss(depth, T))
    wrong = {"depth x1.5": float(loss(depth * 1.5, T)), "depth /1.5": float(loss(depth / 1.5, T)),
             "a 10 m plane": float(loss(np.full_like(depth, 10.0), T)),
             "no motion": float(loss(depth, np.broadcast_to(np.eye(4, dtype=np.float32), T.shape)))}
    # measured (bilinear pyramid): true 0.016, the others 0.0215-0.0385 (area: 0.013, 0.019-0.035)
    for name, value in wrong.items():
        assert true < 0.85 * value, (name, true, value)


def test_supersampled_pixel_is_the_mean_of_its_sub_pixel_rays():
    """Independent of the fine-grid interleaving in `Scene.render`: nine renders at the image's
    own size, each with the principal point shifted by a sub-pixel offset, averaged."""
    s = 3
    fine = synthetic.Scene("target", 4, (16, 40), 0, "train", supersample=s)
    point = synthetic.Scene("target", 4, (16, 40), 0, "train", supersample=1)
    t = 2
    got = fine.render(t)
    fx, fy, cx, cy = (float(v) for v in point.intrinsics)
    offsets = (np.arange(s) - s // 2) / s
    imgs = [synthetic.render_frame(point.world, point.style, np.array([fx, fy, cx - du, cy - dv]),
                                   point.hw, point.poses[t], t, point.noise_seed)["rgb"]
            for dv in offsets for du in offsets]
    want = np.round(np.mean(imgs, 0) * 255.0)
    assert np.abs(got["rgb"].astype(float) - want).max() <= 1.0   # float summation order only
    assert (got["rgb"] == want).mean() > 0.99
    centre = point.render(t)    # labels and depth are the centre ray's, the point render's
    for k in ("depth", "semantic", "instance", "moving"):
        np.testing.assert_array_equal(got[k], centre[k])
    assert np.abs(got["rgb"].astype(float) - centre["rgb"]).mean() > 1.0   # it does filter
    with pytest.raises(UserError, match="odd"):
        synthetic.Scene("target", 4, (16, 40), 0, "train", supersample=2)


def test_supersampled_dataset_has_its_own_identity_and_the_same_labels(tmp_path):
    from codeps_jax.data.datasets import open_dataset

    plain = open_dataset("synthetic", domain="source", num_frames=4, hw=(16, 32), seed=2,
                         cache_dir=str(tmp_path))
    aa = open_dataset("synthetic", domain="source", num_frames=4, hw=(16, 32), seed=2,
                      supersample=3, cache_dir=str(tmp_path))
    assert aa.name == plain.name + "-aa3"   # cached apart: the frames differ
    a, b = plain[0], aa[0]
    np.testing.assert_array_equal(a.semantic, b.semantic)
    np.testing.assert_array_equal(a.depth, b.depth)
    assert not np.array_equal(a.frames, b.frames)
    again = open_dataset("synthetic", domain="source", num_frames=4, hw=(16, 32), seed=2,
                         supersample=3, cache_dir=str(tmp_path))[0]    # from the cache file
    np.testing.assert_array_equal(again.frames, b.frames)
    with pytest.raises(UserError, match="synthetic data only"):
        open_dataset("cityscapes", root=str(tmp_path), supersample=3)
    for bad in (0, 2, -1, 1.5, True):
        with pytest.raises(UserError, match="supersample"):
            open_dataset("synthetic", num_frames=4, hw=(16, 32), supersample=bad)


def test_supersampling_lowers_the_photometric_error_of_the_true_geometry():
    """The point of the box filter: at small sizes, point-sampled texture aliases into noise that
    changes from frame to frame; the filtered world warps onto itself better."""
    def errors(supersample):
        scene = synthetic.Scene("source", 8, (32, 64), 1, "train", supersample=supersample)
        frames = [scene.render(t) for t in range(8)]
        seq = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
        seq.update(intrinsics=scene.intrinsics, poses=scene.poses)
        errs = [_warp_error(seq, t, t - 1)[0] for t in range(1, 8)
                if np.linalg.norm(seq["poses"][t][:3, 3] - seq["poses"][t - 1][:3, 3]) > 0.3]
        assert errs, "the camera should move"
        return np.concatenate(errs)

    point, filtered = errors(1), errors(3)
    # measured: mean 3.6 -> 2.4 grey levels, 90th percentile 9.6 -> 6.0 (the median of the many
    # smooth pixels is ~0.7 either way)
    assert filtered.mean() < 0.8 * point.mean(), (filtered.mean(), point.mean())
    assert np.percentile(filtered, 90) < 0.8 * np.percentile(point, 90)


def test_stops_have_exactly_zero_motion_and_identical_frames():
    scene = synthetic.Scene("dusk", 300, (16, 48), 0, "train")
    steps = np.linalg.norm(np.diff(scene.poses[:, :3, 3], axis=0), axis=1)
    stopped = np.nonzero(steps == 0)[0]
    assert len(stopped) >= 3 and steps.max() < 2.5 and steps.mean() > 0.4
    assert (np.abs(np.diff(scene.poses[:, 2, 3])) <= 2.5).all()


def _stats(domain, seed=0):
    seq = synthetic.render_sequence(domain, 6, (48, 160), seed=seed)
    freq = np.bincount(seq["semantic"].ravel(), minlength=NUM_CLASSES)[:NUM_CLASSES]
    return seq["rgb"].reshape(-1, 3).mean(0), seq["rgb"].std(), freq / freq.sum()


def test_domain_gap_is_real():
    stats = {d: _stats(d) for d in synthetic.DOMAINS}
    src_mean, src_std, src_freq = stats["source"]
    tgt_mean, tgt_std, tgt_freq = stats["target"]
    dusk_mean, _, dusk_freq = stats["dusk"]
    # Colour: the target is warmer (R - B) and brighter than dusk; dusk is dark.
    assert (tgt_mean[0] - tgt_mean[2]) - (src_mean[0] - src_mean[2]) > 5.0
    assert dusk_mean.mean() < 0.6 * src_mean.mean()
    # Classes: the source is a street canyon (buildings), the target green (vegetation+terrain).
    veg = [synthetic.CLASS_ID["vegetation"], synthetic.CLASS_ID["terrain"]]
    assert src_freq[synthetic.CLASS_ID["building"]] > 1.5 * tgt_freq[synthetic.CLASS_ID["building"]]
    assert tgt_freq[veg].sum() > 3 * src_freq[veg].sum()
    # Total variation distance between class distributions.
    assert 0.5 * np.abs(src_freq - tgt_freq).sum() > 0.2
    assert 0.5 * np.abs(src_freq - dusk_freq).sum() > 0.1


def test_domain_cameras_differ():
    ks = {d: synthetic.domain_intrinsics(d, synthetic.default_hw(d)) for d in synthetic.DOMAINS}
    hw = {d: synthetic.default_hw(d) for d in synthetic.DOMAINS}
    assert hw["source"][1] / hw["source"][0] == 2.0
    assert 3.5 < hw["target"][1] / hw["target"][0] < 3.9
    assert ks["source"][0] / hw["source"][1] == pytest.approx(1.1, rel=1e-6)
    assert ks["target"][0] / hw["target"][1] == pytest.approx(0.39, rel=1e-6)


def test_sequence_dataset_items_and_counts(tmp_path):
    ds = synthetic.SyntheticSequence("target", 5, (32, 128), seed=2)
    assert len(ds) == 3
    item = ds[0]
    assert isinstance(item, Sample) and item.frames.shape == (3, 32, 128, 3)
    full = synthetic.render_sequence("target", 5, (32, 128), seed=2)
    np.testing.assert_array_equal(item.frames, full["rgb"][0:3])
    np.testing.assert_array_equal(ds[-1].semantic, full["semantic"][3])
    np.testing.assert_array_equal(ds[1].depth, full["depth"][2])
    with pytest.raises(IndexError):
        ds[3]
    counts = ds.class_pixel_counts()
    assert counts.shape == (3, NUM_CLASSES) and counts.dtype == np.int64
    assert (counts.sum(1) == 32 * 128).all()
    cached = synthetic.SyntheticSequence("target", 5, (32, 128), seed=2, cache_dir=str(tmp_path))
    np.testing.assert_array_equal(cached[1].frames, ds[1].frames)
    np.testing.assert_array_equal(cached.class_pixel_counts(), counts)
    assert any(p.suffix == ".npz" for p in tmp_path.iterdir())
    again = synthetic.SyntheticSequence("target", 5, (32, 128), seed=2, cache_dir=str(tmp_path))
    np.testing.assert_array_equal(again[2].instance, ds[2].instance)


def test_bad_arguments_raise_user_error():
    with pytest.raises(UserError, match="moon"):
        synthetic.render_sequence("moon", 3)
    with pytest.raises(UserError, match="at least 3"):
        synthetic.SyntheticSequence("source", 2)
    with pytest.raises(UserError, match="image size"):
        synthetic.render_sequence("source", 3, (4, 4))


def test_contact_sheet_lays_out_a_row_per_frame(source_seq):
    """Rows: the frames asked for; columns: RGB, depth, semantics, instances; 2-pixel white gaps."""
    sheet = pictures.contact_sheet(source_seq, (0, 5))
    assert sheet.dtype == np.uint8 and sheet.shape == (2 * 64 + 2, 4 * 128 + 6, 3)
    for row, t in enumerate((0, 5)):
        tile = lambda col, top=row * 66: sheet[top:top + 64, col * 130:col * 130 + 128]
        np.testing.assert_array_equal(tile(0), source_seq["rgb"][t])
        np.testing.assert_array_equal(tile(1), pictures.colorize_depth(source_seq["depth"][t]))
        np.testing.assert_array_equal(tile(2), pictures.colorize_semantic(source_seq["semantic"][t]))
        np.testing.assert_array_equal(tile(3), pictures.colorize_instance(source_seq["instance"][t]))
    assert np.all(sheet[64:66] == 255) and np.all(sheet[:, 128:130] == 255)


def test_interpolated_style_ends_and_middle():
    a, b = synthetic.STYLES["source"], synthetic.STYLES["target"]
    skip = {"default_hw", "fx_over_w"}
    for t, end in ((0.0, a), (1.0, b)):
        s = synthetic.interpolate_styles(a, b, t)
        for f in dataclasses.fields(synthetic.DomainStyle):
            if f.name not in skip:
                assert getattr(s, f.name) == pytest.approx(getattr(end, f.name)), f.name
        assert s.fx_over_w == pytest.approx(end.fx_over_w)
    mid = synthetic.STYLES["midway"]
    assert mid.aspect == pytest.approx(0.5 * (a.aspect + b.aspect))
    assert mid.sun == pytest.approx(tuple(0.5 * (x + y) for x, y in zip(a.sun, b.sun)))
    # The vertical field of view is halfway, not fx / W.
    fx_over_h = 0.5 * (a.fx_over_w * a.aspect + b.fx_over_w * b.aspect)
    assert mid.fx_over_w * mid.aspect == pytest.approx(fx_over_h)
    h, w = mid.default_hw
    assert h == 96 and w % 32 == 0 and abs(w / h - mid.aspect) < 32 / 96
    with pytest.raises(ValueError, match="t must be in"):
        synthetic.interpolate_styles(a, b, 1.5)


def test_midway_domain_lies_between_source_and_target():
    stats = {d: _stats(d) for d in ("source", "target", "midway")}
    veg = [synthetic.CLASS_ID["vegetation"], synthetic.CLASS_ID["terrain"]]
    share = {d: stats[d][2][veg].sum() for d in stats}
    assert share["source"] < share["midway"] < share["target"]
    warm = {d: stats[d][0][0] - stats[d][0][2] for d in stats}
    assert warm["source"] < warm["midway"] < warm["target"]


def test_style_groups_partition_the_style_fields():
    grouped = [f for fields in synthetic.STYLE_GROUPS.values() for f in fields]
    assert sorted(grouped) == sorted(f.name for f in dataclasses.fields(synthetic.DomainStyle))


def test_domain_expressions_resolve_to_interpolated_and_swapped_styles():
    s, t, d = (synthetic.STYLES[n] for n in ("source", "target", "dusk"))
    assert synthetic.domain_style("source~target:0.25") == synthetic.interpolate_styles(s, t, 0.25)
    assert synthetic.domain_style("source~target:1") == synthetic.interpolate_styles(s, t, 1.0)
    camera = synthetic.domain_style("source+target.camera")
    for f in dataclasses.fields(synthetic.DomainStyle):
        donor = t if f.name in synthetic.STYLE_GROUPS["camera"] else s
        assert getattr(camera, f.name) == getattr(donor, f.name), f.name
    # Swaps apply left to right on top of an interpolated base.
    both = synthetic.domain_style("source~target:0.5+dusk.light+source.camera")
    mid = synthetic.interpolate_styles(s, t, 0.5)
    assert both.sun == d.sun and both.aspect == s.aspect and both.tree_rate == mid.tree_rate
    assert synthetic.default_hw("source+target.camera") == t.default_hw


@pytest.mark.parametrize("expr, what", [
    ("nowhere", "unknown domain 'nowhere'"), ("source~target", "fraction T"),
    ("source~target:1.5", "fraction T"), ("source~target:half", "fraction T"),
    ("source~mars:0.5", "unknown domain 'mars'"), ("source+target", "is not B.GROUP"),
    ("source+target.sound", "is not B.GROUP"), ("source+mars.light", "unknown domain 'mars'"),
])
def test_bad_domain_expressions_name_the_problem(expr, what):
    with pytest.raises(UserError, match="bad synthetic domain") as err:
        synthetic.domain_style(expr)
    assert what in str(err.value) and "A~B:T" in str(err.value)


def test_derived_domains_render_their_own_worlds():
    """A derived domain is a world of its own: seeded apart from the built-in domains, stable."""
    hw = (32, 64)
    first = synthetic.render_sequence("source+target.texture", 3, hw)
    again = synthetic.render_sequence("source+target.texture", 3, hw)
    source = synthetic.render_sequence("source", 3, hw)
    np.testing.assert_array_equal(first["rgb"], again["rgb"])
    assert not np.array_equal(first["semantic"], source["semantic"])  # another world, not a restyle
    # The style is used: the target's camera gives the target's intrinsics.
    k = synthetic.SyntheticSequence("source+target.camera", 3, (32, 128)).intrinsics
    np.testing.assert_allclose(k, synthetic.domain_intrinsics("target", (32, 128)))


def test_sample_motion_is_the_true_relative_camera_motion():
    ds = synthetic.SyntheticSequence("source", 6, (32, 64), seed=3)
    seq = synthetic.render_sequence("source", 6, (32, 64), seed=3)
    for i in range(len(ds)):
        t, m = i + 1, ds[i].motion
        np.testing.assert_allclose(m, synthetic.true_geometry(seq, [t])[1][0], atol=1e-6)
        # the translations' lengths are the distances between the camera centres (closed form),
        # and camera t's origin lands, in camera t-1, where world-to-camera t-1 puts centre t
        c = seq["poses"][:, :3, 3].astype(np.float64)
        np.testing.assert_allclose(np.linalg.norm(m[:, :3, 3], axis=1),
                                   [np.linalg.norm(c[t] - c[t - 1]), np.linalg.norm(c[t] - c[t + 1])],
                                   rtol=1e-5)
        np.testing.assert_allclose(m[:, :3, :3] @ m[:, :3, :3].transpose(0, 2, 1),
                                   np.tile(np.eye(3), (2, 1, 1)), atol=1e-5)
