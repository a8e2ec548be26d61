"""Video encoding through PyAV (FFmpeg's libx264 and libvpx-vp9): browser-playable H.264 MP4 and VP9 WebM.

Why PyAV and not OpenCV's writer: opencv-python-headless has no H.264 encoder, and the MPEG-4 Part 2
(mp4v) MP4 it writes plays in no browser; its VP9 writer takes about 130 ms a 1280×720 frame and accepts
no speed setting. PyAV's wheels bundle FFmpeg with both encoders; this module is the project's only
importer of ``av``.

Frames are ``(height, width, 3)`` uint8 BGR (OpenCV's drawing order), converted once to yuv420p (the pixel
format every browser decodes; BT.601, limited range, and the files say so) and given to every file's
encoder. The conversion is OpenCV's (:func:`to_yuv420p`): FFmpeg's swscale took 3 to 3.5 ms a 1280×720
frame, OpenCV about 1.5.
"""

from __future__ import annotations

from collections.abc import Mapping
from fractions import Fraction
from pathlib import Path

import numpy as np

FORMATS = {
    # container -> (FFmpeg muxer, encoder, its options, the codec's name for messages)
    "mp4": ("mp4", "libx264", {"preset": "superfast", "crf": "28", "threads": "1",
                               "x264-params": "mbtree=1:rc-lookahead=20"}, "H.264"),
    "webm": ("webm", "libvpx-vp9", {"deadline": "realtime", "cpu-used": "8", "tune-content": "screen", "crf": "44",
                                    "b": "0", "threads": "1", "tile-columns": "0"}, "VP9"),
}
"""Per container its encoder and settings, both at a constant quality, one thread each (``dsmc run`` renders
captures in parallel processes, one a core; an encoder's own threads only add work). On one core a
1280×720 frame of the wave takes x264 about 4.5 ms and VP9 about 6 ms alone, some 2 ms more each between
drawings (and 3.8 and 3.5 ms for a frame that did not change). x264's macroblock tree over a
20-frame look-ahead (``superfast`` has neither) spends the bits where later frames refer to them: at the
same PSNR a third fewer. VP9's realtime mode at ``cpu-used=8`` leaves faint remnants where a thin line
was; its screen-content tuning leaves a third fewer for the same bits. The qualities keep the six bundled
samples' videos at about 15 MB (they were 37 MB at x264 CRF 23 and VP9 CRF 36) with no loss visible
at 1× (data/bench/NOTES.md, "The video's cost and bit rates")."""

# BT.601 (the matrix of OpenCV's and swscale's YUV), limited range, BT.709's primaries (sRGB's, which the
# drawing is in) and transfer curve: FFmpeg's AVColorSpace, AVColorRange, AVColorPrimaries, AVColorTransferCharacteristic.
_COLOUR = {"colorspace": 6, "color_range": 1, "color_primaries": 1, "color_trc": 1}

# Full-range (JPEG) chroma, which OpenCV's YCrCb gives, to limited range: 128 + (c - 128) * 224 / 255.
_CHROMA_LUT = np.clip(np.round(128 + (np.arange(256) - 128) * (224 / 255)), 0, 255).astype(np.uint8)


def to_yuv420p(bgr: np.ndarray, out: np.ndarray | None = None, half: np.ndarray | None = None) -> np.ndarray:
    """A ``(h, w, 3)`` uint8 BGR frame (w, h even) as yuv420p: ``(h * 3 // 2, w)`` uint8, the Y plane then
    U then V (BT.601, limited range), into ``out`` if given (``half``: a ``(h // 2, w // 2, 3)`` uint8
    scratch buffer). Each chroma sample is that of its 2×2 pixels' mean, as swscale's (within 2 levels):
    OpenCV's own I420 conversion takes the top-left pixel's, which makes a thin coloured line's colour
    crawl as it moves."""
    import cv2

    h, w = bgr.shape[:2]
    out = np.empty((h * 3 // 2, w), np.uint8) if out is None else out
    half = np.empty((h // 2, w // 2, 3), np.uint8) if half is None else half
    cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420, dst=out)  # its Y plane; the chroma planes are replaced below
    cv2.resize(bgr, (w // 2, h // 2), dst=half, interpolation=cv2.INTER_AREA)  # the 2x2 means
    cv2.cvtColor(half, cv2.COLOR_BGR2YCrCb, dst=half)
    cv2.LUT(half, _CHROMA_LUT, dst=half)
    flat, n = out.reshape(-1), (h // 2) * (w // 2)  # the chroma planes follow each other after the Y plane
    cv2.extractChannel(half, 2, dst=flat[h * w:h * w + n].reshape(h // 2, w // 2))  # Cb: U
    cv2.extractChannel(half, 1, dst=flat[h * w + n:].reshape(h // 2, w // 2))  # Cr: V
    return out


class VideoWriters:
    """Video files being written from the same frames: ``write`` each frame, then ``close`` (or use it as a
    context manager; an exception aborts them, and the caller deletes the files).

    Args:
        paths: container (``"mp4"``: H.264 with ``+faststart``, playable while it downloads; ``"webm"``:
            VP9) -> the file to write (whatever its suffix: the caller renames it).
        fps: frames per second (a rational close to it is used).
        size: ``(width, height)`` pixels, both even (yuv420p).

    Raises:
        ValueError: an unknown container or an odd size. RuntimeError: FFmpeg cannot open an encoder.
    """

    def __init__(self, paths: Mapping[str, str | Path], fps: float, size: tuple[int, int]):
        import av

        width, height = int(size[0]), int(size[1])
        if width % 2 or height % 2:
            raise ValueError(f"video size must be even for yuv420p, got {width}x{height}")
        self._size = (height, width)
        self._yuv = np.empty((height * 3 // 2, width), np.uint8)
        self._half = np.empty((height // 2, width // 2, 3), np.uint8)
        self._files: list[tuple[object, object]] = []
        self.frames = 0
        try:
            for fmt, path in paths.items():
                if fmt not in FORMATS:
                    raise ValueError(f"video format must be one of {', '.join(FORMATS)}, got {fmt!r}")
                muxer, codec, options, name = FORMATS[fmt]
                container = av.open(str(path), mode="w", format=muxer,
                                    options={"movflags": "+faststart"} if fmt == "mp4" else {})
                self._files.append((container, None))
                try:
                    stream = container.add_stream(codec, rate=Fraction(float(fps)).limit_denominator(1001))
                except (av.error.FFmpegError, ValueError) as exc:
                    raise RuntimeError(f"FFmpeg cannot open its {name} encoder ({codec}) for video.{fmt}: {exc}") from exc
                stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
                for key, value in _COLOUR.items():
                    setattr(stream.codec_context, key, value)
                stream.options = dict(options)
                self._files[-1] = (container, stream)
        except Exception:
            self.abort()
            raise

    def write(self, bgr: np.ndarray) -> None:
        """Encode one ``(height, width, 3)`` uint8 BGR frame into every file."""
        import av

        if bgr.shape[:2] != self._size:
            raise ValueError(f"frame is {bgr.shape[1]}x{bgr.shape[0]}, the video {self._size[1]}x{self._size[0]}")
        frame = av.VideoFrame.from_ndarray(to_yuv420p(bgr, self._yuv, self._half), format="yuv420p")
        for container, stream in self._files:
            for packet in stream.encode(frame):
                container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        """Flush the encoders and finish the files (an error in one aborts the others, and is raised)."""
        files, self._files = self._files, []
        try:
            for container, stream in files:
                for packet in stream.encode(None):
                    container.mux(packet)
                container.close()
        except Exception:
            self._files = files
            self.abort()
            raise

    def abort(self) -> None:
        """Close the files without flushing (idempotent)."""
        files, self._files = self._files, []
        for container, _ in files:
            try:
                container.close()
            except Exception:  # noqa: BLE001 - a file being given up; the first error is the caller's
                pass

    def __enter__(self) -> VideoWriters:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
