"""Video encoding through PyAV (FFmpeg's libx264 and libvpx-vp9): browser-playable H.264 MP4 and VP9 WebM.

Why PyAV and not OpenCV's writer: opencv-python-headless has no H.264 encoder, and the MPEG-4 Part 2
(mp4v) MP4 it writes plays in no browser; its VP9 writer takes about 130 ms a 1280×720 frame and accepts
no speed setting. PyAV's wheels bundle FFmpeg with both encoders; this module is the project's only
importer of ``av``.

Frames are ``(height, width, 3)`` uint8 BGR (OpenCV's drawing order), converted once to yuv420p (the pixel
format every browser decodes) and given to every file's encoder.
"""

from __future__ import annotations

from collections.abc import Mapping
from fractions import Fraction
from pathlib import Path

import numpy as np

FORMATS = {
    # container -> (FFmpeg muxer, encoder, its options, the codec's name for messages)
    "mp4": ("mp4", "libx264", {"preset": "superfast", "crf": "23", "tune": "animation"}, "H.264"),
    "webm": ("webm", "libvpx-vp9", {"deadline": "realtime", "cpu-used": "8", "row-mt": "1", "crf": "36", "b": "0"},
             "VP9"),
}
"""Per container its encoder and settings, both at a constant quality. On one core a 1280×720 drawing takes
x264 ``superfast`` about 7 ms (``veryfast`` 15 ms) and VP9's realtime mode about 7 ms; flat-shaded drawings
compress well at these qualities."""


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
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(bgr), format="bgr24").reformat(format="yuv420p")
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
