"""Background video sources for Natural Flickering Atari (dpfrl.envs.backgrounds)."""

import numpy as np
import pytest

from dpfrl.envs.backgrounds import _DEFAULT_IMAGES, BackgroundVideos, VideoSourceError, to_gray

iio = pytest.importorskip("imageio.v3")
pytest.importorskip("skimage")


def _videos(lengths, offset=0):
    """Videos whose frame j of video i is the constant 10*i + j + offset (uint8 84x84)."""
    return [np.stack([np.full((84, 84), 10 * i + j + offset, np.uint8) for j in range(n)])
            for i, n in enumerate(lengths)]


def _rgb_clip(n_frames, size=(48, 64)):
    """RGB uint8 frames with one constant colour per frame."""
    colours = np.linspace(20, 230, n_frames).astype(np.uint8)
    return np.stack([np.broadcast_to(np.array([c, 255 - c, 90], np.uint8), (*size, 3)) for c in colours])


def _assert_one_line(exc_info, *needles):
    message = str(exc_info.value)
    assert "\n" not in message
    for needle in needles:
        assert str(needle) in message


def test_advance_loops_to_first_frame_and_gather():
    bg = BackgroundVideos(_videos([3, 5]))
    video, pointer = np.array([0, 0, 1, 1]), np.array([1, 2, 2, 4])
    np.testing.assert_array_equal(bg.advance(video, pointer), [2, 0, 3, 0])
    frames = bg.frames_at(video, pointer)
    assert frames.shape == (4, 84, 84) and frames.dtype == np.uint8
    np.testing.assert_array_equal(frames[:, 0, 0], [1, 2, 12, 14])
    np.testing.assert_array_equal(bg.video(1)[:, 5, 5], [10, 11, 12, 13, 14])


def test_sample_starts_cover_videos_and_frames():
    bg = BackgroundVideos(_videos([3, 5, 7]))
    video, pointer = bg.sample_starts(np.random.default_rng(0), 3000)
    assert set(video.tolist()) == {0, 1, 2}
    assert np.all(pointer >= 0) and np.all(pointer < bg.lengths[video])
    for v in range(3):
        assert set(pointer[video == v].tolist()) == set(range(bg.lengths[v]))


def test_split_is_disjoint():
    bg = BackgroundVideos(_videos([2] * 10))
    train, val = bg.split(0.3, seed=1)
    assert len(train) == 7 and len(val) == 3
    ids_train, ids_val = ({int(b.video(i)[0, 0, 0]) for i in range(len(b))} for b in (train, val))
    assert ids_train.isdisjoint(ids_val) and len(ids_train | ids_val) == 10


def test_default_splits_are_disjoint_and_well_formed():
    assert set(_DEFAULT_IMAGES["train"]).isdisjoint(_DEFAULT_IMAGES["validation"])
    train, val = BackgroundVideos.default("train"), BackgroundVideos.default("validation")
    assert BackgroundVideos.default("train") is train  # cached
    for bg in (train, val):
        assert bg.frames.dtype == np.uint8 and bg.frames.shape[1:] == (84, 84) and len(bg) >= 8
        assert bg.frames.std() > 20  # real image content, not flat
        steps = np.abs(np.diff(bg.video(0).astype(np.int16), axis=0)).mean(axis=(1, 2))
        assert 0 < steps.mean() < 25  # smooth motion: frames change, but gently
    train_hashes = {f.tobytes() for f in train.frames}
    assert not any(f.tobytes() in train_hashes for f in val.frames)
    with pytest.raises(ValueError, match="split"):
        BackgroundVideos.default("test")


def test_to_gray_uses_luminance_weights():
    rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255]]], np.uint8)
    np.testing.assert_allclose(to_gray(rgb)[0], [0.299 * 255, 0.587 * 255, 0.114 * 255], rtol=1e-5)


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_from_paths_file_and_folder(tmp_path, suffix):
    clip = _rgb_clip(20)
    kwargs = {"fps": 10, "codec": "libx264"} if suffix == ".mp4" else {"duration": 100, "loop": 0}
    plugin = "pyav" if suffix == ".mp4" else "pillow"
    iio.imwrite(tmp_path / f"a{suffix}", clip, plugin=plugin, **kwargs)
    iio.imwrite(tmp_path / f"b{suffix}", clip[:18], plugin=plugin, **kwargs)
    single = BackgroundVideos.from_paths(tmp_path / f"a{suffix}")
    assert len(single) == 1 and single.video(0).shape == (20, 84, 84)
    expected = np.rint(to_gray(clip)[:, 0, 0])
    np.testing.assert_allclose(single.video(0)[:, 42, 42], expected, atol=4)  # codec rounding
    folder = BackgroundVideos.from_paths([tmp_path], min_frames=18)
    np.testing.assert_array_equal(folder.lengths, [20, 18])


def test_from_array_file_gray_and_rgb(tmp_path):
    gray = np.random.default_rng(0).integers(0, 256, (2, 20, 1, 84, 84)).astype(np.uint8)
    rgb = np.zeros((1, 16, 3, 84, 84), np.uint8)
    rgb[:, :, 1] = 200
    np.save(tmp_path / "gray.npy", gray)
    np.savez(tmp_path / "both.npz", a=gray, b=rgb)
    bg = BackgroundVideos.from_array_file(tmp_path / "gray.npy")
    np.testing.assert_array_equal(bg.video(1), gray[1, :, 0])
    both = BackgroundVideos.from_array_file(tmp_path / "both.npz")
    np.testing.assert_array_equal(both.lengths, [20, 20, 16])
    assert np.all(both.video(2) == round(0.587 * 200))


def test_errors_missing_empty_unreadable(tmp_path):
    with pytest.raises(VideoSourceError) as err:
        BackgroundVideos.from_paths(tmp_path / "nope.mp4")
    _assert_one_line(err, "nope.mp4", "does not exist")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no videos here")
    with pytest.raises(VideoSourceError) as err:
        BackgroundVideos.from_paths(tmp_path / "empty")
    _assert_one_line(err, "empty", "no video files")
    (tmp_path / "broken.mp4").write_bytes(b"this is not a video" * 50)
    with pytest.raises(VideoSourceError) as err:
        BackgroundVideos.from_paths(tmp_path / "broken.mp4")
    _assert_one_line(err, "broken.mp4", "cannot read video")
    (tmp_path / "broken.npy").write_bytes(b"garbage")
    with pytest.raises(VideoSourceError) as err:
        BackgroundVideos.from_array_file(tmp_path / "broken.npy")
    _assert_one_line(err, "broken.npy", "cannot read array file")
    with pytest.raises(VideoSourceError) as err:
        BackgroundVideos.from_array_file(tmp_path / "missing.npz")
    _assert_one_line(err, "missing.npz", "does not exist")
    assert issubclass(VideoSourceError, ValueError)


@pytest.mark.parametrize("shape", [(2, 20, 84, 84), (2, 20, 1, 64, 64), (2, 20, 2, 84, 84)])
def test_error_wrong_array_shape(tmp_path, shape):
    np.save(tmp_path / "bad.npy", np.zeros(shape, np.uint8))
    with pytest.raises(VideoSourceError) as err:
        BackgroundVideos.from_array_file(tmp_path / "bad.npy")
    _assert_one_line(err, "bad.npy", "expected uint8 [video, frame, channel")


def test_error_video_too_short(tmp_path):
    iio.imwrite(tmp_path / "short.gif", _rgb_clip(5), plugin="pillow", duration=100, loop=0)
    with pytest.raises(VideoSourceError) as err:
        BackgroundVideos.from_paths(tmp_path / "short.gif", min_frames=16)
    _assert_one_line(err, "short.gif", "5 frames", "min_frames=16")
    np.save(tmp_path / "short.npy", np.zeros((1, 4, 1, 84, 84), np.uint8))
    with pytest.raises(VideoSourceError) as err:
        BackgroundVideos.from_array_file(tmp_path / "short.npy", min_frames=8)
    _assert_one_line(err, "short.npy", "4 frames", "min_frames=8")
    with pytest.raises(VideoSourceError, match="expected uint8"):
        BackgroundVideos([np.zeros((3, 84, 84), np.float32)])
