"""pipeline.viz.video: the per-capture video, drawn from a real track.npz (a real run of the pipeline)."""

from __future__ import annotations

import json
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from dsmc_testutil import SAMPLES, dsmc

from pipeline.canonical import load_npz_safe
from pipeline.config import VideoConfig
from pipeline.errors import ConfigError, InputError
from pipeline.viz.encode import to_yuv420p
from pipeline.viz.video import load_track, render_frame, render_video

SMALL = VideoConfig(width=640, height=360)


@pytest.fixture(scope="module")
def capture_folder(tmp_path_factory) -> Path:
    """``dsmc run`` on the short pyomeca TRC capture (0.92 s), without its own video."""
    tmp = tmp_path_factory.mktemp("video_run")
    res = dsmc("run", str(SAMPLES / "pyomeca_markers.trc"), "--out", str(tmp), "--models", str(tmp / "models"),
               "--set", "learn.samples=1500", "--set", "video.enabled=false", "--no-progress", timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    folder = tmp / "pyomeca_markers"
    assert (folder / "track.npz").is_file()
    return folder


def _expected_frames(folder: Path, s: VideoConfig) -> int:
    """The capture's duration in frames: the video lasts as long as the capture."""
    ct = load_npz_safe(folder / "track.npz")["capture/time"]
    return max(1, int(round((ct[-1] - ct[0]) * s.fps)))


def _read_all(path: Path) -> tuple[list[np.ndarray], cv2.VideoCapture]:
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    return frames, cap


def test_render_video_writes_both_readable_files(capture_folder):
    calls: list[tuple[int, int]] = []
    out = render_video(capture_folder, SMALL, progress=lambda done, total: calls.append((done, total)))
    assert set(out) == {"webm", "mp4"}
    assert out["webm"] == capture_folder / "video.webm" and out["mp4"] == capture_folder / "video.mp4"
    n = _expected_frames(capture_folder, SMALL)
    assert n > 20
    assert calls and calls[-1] == (n, n)
    for fmt, path in out.items():
        assert path.is_file() and path.stat().st_size > 10_000, (fmt, path.stat().st_size)
        frames, cap = _read_all(path)
        assert abs(len(frames) - n) <= 1, (fmt, len(frames), n)
        with av.open(str(path)) as f:  # BT.601, limited range, as converted
            cc = f.streams.video[0].codec_context
            assert (cc.colorspace, cc.color_range) == (6, 1), fmt
        assert int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)) == SMALL.width
        assert int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == SMALL.height
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(SMALL.fps, abs=0.5)
        cap.release()
        first, last = frames[0], frames[-1]
        assert first.shape == (SMALL.height, SMALL.width, 3)
        assert float(first.std()) > 15.0, fmt  # not a blank frame
        assert float(np.abs(first.astype(int) - last.astype(int)).mean()) > 0.5, fmt  # it moves
    assert not [p.name for p in capture_folder.iterdir() if p.name.startswith(".video")]


def test_render_frame_shows_motion_in_the_simulated_panel(capture_folder):
    data = load_track(capture_folder)
    s = VideoConfig()
    times = data.frame_times(s)
    a = render_frame(data, s, float(times[0]))
    b = render_frame(data, s, float(times[len(times) // 2]))
    assert a.shape == (720, 1280, 3) and a.dtype == np.uint8
    sim = slice(40, 720), slice(0, int(0.6 * 1280))
    diff = np.abs(a[sim].astype(int) - b[sim].astype(int))
    assert (diff.max(axis=2) > 30).sum() > 200  # the arm moved, the trail grew
    # the same time renders the same frame (the drawing is deterministic)
    assert np.array_equal(a, render_frame(data, s, float(times[0])))


def test_missing_or_bad_track_is_an_input_error(tmp_path):
    with pytest.raises(InputError) as exc:
        render_video(tmp_path, SMALL)
    assert str(tmp_path) in str(exc.value)
    (tmp_path / "track.npz").write_bytes(b"not a zip archive")
    with pytest.raises(InputError) as exc:
        load_track(tmp_path)
    assert str(tmp_path) in str(exc.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["track.npz"]


def test_a_method_the_run_did_not_track_is_an_input_error(capture_folder, tmp_path):
    # The same recording with the DSMC's arrays taken out, as a run with run.methods = [jacobian] writes it.
    arrays = dict(load_npz_safe(capture_folder / "track.npz"))
    meta = json.loads(bytes(arrays.pop("meta")).decode())
    del meta["methods"]["dsmc"]
    arrays = {k: v for k, v in arrays.items() if not k.startswith("dsmc/")}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(tmp_path / "track.npz", **arrays)
    with pytest.raises(InputError, match="no method 'dsmc'"):
        render_video(tmp_path, VideoConfig(width=320, height=180, method="dsmc"))


def test_a_failed_render_leaves_no_temporary_file(tmp_path, capture_folder):
    folder = tmp_path / "cap"
    folder.mkdir()
    (folder / "track.npz").write_bytes((capture_folder / "track.npz").read_bytes())

    def stop(done, total):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        render_video(folder, VideoConfig(width=320, height=180), progress=stop)
    assert sorted(p.name for p in folder.iterdir()) == ["track.npz"]


def test_settings_are_checked():
    with pytest.raises(ConfigError, match="video.fps"):
        VideoConfig(fps=0)
    with pytest.raises(ConfigError, match="video.formats"):
        VideoConfig(formats=("avi",))
    with pytest.raises(ConfigError, match="video.width"):
        VideoConfig(width=641)


def test_the_capture_panel_draws_a_skeletons_bones(capture_folder):
    """A figure with point bones (a BVH's whole skeleton) gets them drawn in the capture panel only."""
    import dataclasses

    from pipeline.viz.video import _SKELETON

    data = load_track(capture_folder)
    assert data.point_bones == []  # markers: no skeleton
    s = VideoConfig()
    t = float(data.frame_times(s)[0])
    n = data.capture_points.shape[1]
    chain = dataclasses.replace(data, point_bones=[(i, i + 1) for i in range(n - 1)], _renderers={})
    a, b = render_frame(data, s, t), render_frame(chain, s, t)
    sim = slice(40, 720), slice(0, int(0.6 * 1280))
    cap = slice(40, 720), slice(int(0.6 * 1280) + 2, 1280)
    assert np.array_equal(a[sim], b[sim])
    changed = np.abs(a[cap].astype(int) - b[cap].astype(int)).max(axis=2) > 30
    assert changed.sum() > 300
    assert (np.abs(b[cap].astype(int) - np.array(_SKELETON)).max(axis=2) < 12).sum() > 100


def test_the_yuv420p_conversion_is_swscales_with_each_chroma_sample_the_mean_of_its_pixels(capture_folder):
    """A drawn frame (and a height whose chroma planes do not fill whole rows of the I420 layout) as
    FFmpeg's swscale converts it, within 2 levels; one red pixel in a white 2×2 block moves its chroma a
    quarter of the way (OpenCV's own I420 conversion takes the block's top-left pixel's)."""
    data = load_track(capture_folder)
    frame = render_frame(data, VideoConfig(), float(data.frame_times(VideoConfig())[5]))
    for bgr in (frame, np.ascontiguousarray(frame[:182, :320])):
        h = bgr.shape[0]
        ours = to_yuv420p(bgr).astype(int)
        ffmpeg = av.VideoFrame.from_ndarray(bgr, format="bgr24").reformat(format="yuv420p").to_ndarray().astype(int)
        assert ours.shape == ffmpeg.shape == (h * 3 // 2, bgr.shape[1])
        assert np.abs(ours - ffmpeg).max() <= 2
        assert np.abs(ours[h:] - ffmpeg[h:]).mean() < 0.3
    white = np.full((4, 4, 3), 255, np.uint8)
    for y, x in ((2, 2), (3, 3)):
        one = white.copy()
        one[y, x] = (0, 0, 255)
        v = to_yuv420p(one)[4 + 1:].reshape(2, 2)[1, 1]  # V of the bottom-right block
        assert abs(int(v) - (128 + (240 - 128) / 4)) <= 2
