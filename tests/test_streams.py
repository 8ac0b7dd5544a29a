"""Folder and video streams: triplets, resizing, and bad frames that are reported, not fatal."""

import os

import cv2
import numpy as np
import pytest
from PIL import Image

from codeps_jax.data import synthetic
from codeps_jax.data.datasets import open_dataset
from codeps_jax.data.streams import FolderStream, VideoStream
from codeps_jax.errors import BadFrameError, UserError

K = (70.0, 70.0, 31.5, 15.5)


@pytest.fixture(scope="module")
def frames():
    return synthetic.render_sequence("target", 7, (32, 64), seed=1)["rgb"]


def _write_folder(path, frames, ext=".png"):
    os.makedirs(path, exist_ok=True)
    for t, f in enumerate(frames):
        cv2.imwrite(os.path.join(path, f"frame_{t:04d}{ext}"), f[..., ::-1])


def test_folder_stream_triplets_and_resize(tmp_path, frames):
    _write_folder(tmp_path, frames)
    (tmp_path / "notes.txt").write_text("not an image")
    ds = FolderStream(str(tmp_path), K)
    assert len(ds) == 5
    for i in range(5):
        np.testing.assert_array_equal(ds[i].frames, frames[i:i + 3])
        assert ds[i].intrinsics == K and ds[i].semantic is None
    small = open_dataset("folder", root=str(tmp_path), intrinsics=K, hw=(16, 32))[2]
    assert small.frames.shape == (3, 16, 32, 3)
    assert small.intrinsics == (35.0, 35.0, 15.75, 7.75)
    for t in range(3):   # every frame of the triplet with Pillow's Lanczos filter (the release)
        ref = Image.fromarray(frames[2 + t]).resize((32, 16), Image.Resampling.LANCZOS)
        np.testing.assert_array_equal(small.frames[t], np.asarray(ref))


@pytest.mark.parametrize("corruption", ["garbage", "zero_bytes", "truncated_png", "truncated_jpg"])
def test_corrupt_file_in_the_middle_only_breaks_items_that_need_it(tmp_path, frames, corruption):
    ext = ".jpg" if corruption == "truncated_jpg" else ".png"
    _write_folder(tmp_path, frames, ext)
    bad = tmp_path / f"frame_0003{ext}"
    data = bad.read_bytes()
    bad.write_bytes({"garbage": b"this is not an image" * 10, "zero_bytes": b""}.get(
        corruption, data[: len(data) // 2]))
    ds = FolderStream(str(tmp_path), K)
    ok, failed = [], []
    for i in range(len(ds)):
        try:
            ds[i]
            ok.append(i)
        except BadFrameError as err:
            assert "frame_0003" in str(err)
            failed.append(i)
    assert failed == [1, 2, 3] and ok == [0, 4]   # items of frames 2, 3, 4 need frame 3


def test_folder_errors(tmp_path, frames):
    with pytest.raises(UserError, match="does not exist"):
        FolderStream(str(tmp_path / "missing"), K)
    _write_folder(tmp_path, frames[:2])
    with pytest.raises(UserError, match="at least 3"):
        FolderStream(str(tmp_path), K)
    _write_folder(tmp_path, frames)
    with pytest.raises(UserError, match="intrinsics"):
        FolderStream(str(tmp_path), (0.0, 1.0, 2.0, 3.0))
    with pytest.raises(UserError, match="needs intrinsics"):
        open_dataset("folder", root=str(tmp_path))
    cv2.imwrite(str(tmp_path / "frame_0005.png"), np.zeros((20, 20, 3), np.uint8))
    ds = FolderStream(str(tmp_path), K)
    with pytest.raises(BadFrameError, match="frame_0005.png.*size"):
        ds[4]


def _write_video(path, frames):
    h, w = frames.shape[1:3]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (w, h))
    if not writer.isOpened():
        pytest.skip("cv2 cannot write MJPG video here")
    for f in frames:
        writer.write(f[..., ::-1].copy())
    writer.release()


def test_video_stream_sequential_and_random_access(tmp_path, frames):
    path = tmp_path / "drive.avi"
    _write_video(path, frames)
    ds = VideoStream(str(path), K)
    assert len(ds) == 5
    items = [ds[i].frames for i in range(5)]
    for i, f in enumerate(items):   # lossy codec: close to the source frames, in the right order
        err = np.abs(f.astype(int) - frames[i:i + 3].astype(int)).mean()
        shifted = np.abs(f.astype(int) - frames[i + 1:i + 4].astype(int)).mean() if i < 4 else 99
        assert err < 12.0 and err < shifted, (err, shifted)
    np.testing.assert_array_equal(ds[1].frames, items[1])   # backwards: re-open and decode
    small = open_dataset("video", root=str(path), intrinsics=K, hw=(16, 32))[0]
    assert small.frames.shape == (3, 16, 32, 3)


def test_video_errors(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        VideoStream(str(tmp_path / "none.mp4"), K)
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(UserError, match="empty.mp4.*0 bytes"):
        VideoStream(str(empty), K)
    junk = tmp_path / "junk.avi"
    junk.write_bytes(os.urandom(2000))
    with pytest.raises(UserError, match="junk.avi"):
        VideoStream(str(junk), K)
