"""Video files, through OpenCV's FFmpeg backend: frames read one at a time, frames written one at
a time (no clip is ever held whole), the output written to a temporary name and renamed into
place when it is complete."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError
from .files import default_mode
from .images import quiet_opencv

__all__ = ["VIDEO_SUFFIXES", "is_video", "VideoReader", "VideoWriter"]

#: Extensions read and written as video.
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm")
#: FourCC codes by output extension (what OpenCV's bundled FFmpeg writes without extra codecs).
_FOURCC = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "mp4v", ".webm": "VP80"}


def is_video(path) -> bool:
    """Whether ``path`` names a video by its extension."""
    return Path(str(path)).suffix.lower() in VIDEO_SUFFIXES


class VideoReader:
    """The frames of a video file, in order: ``for frame in reader``; ``fps``, ``size``,
    ``count`` (as the container declares it, 0 when it does not).

    Raises
    ------
    InvalidInputError
        A file that is missing or that no decoder opens, or frames above ``max_pixels``; and,
        when the iteration ends, a decoder that stopped well short of the declared count.
    """

    def __init__(self, path, max_pixels: int = 100_000_000):
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise InvalidInputError(f"{path}: no such video file")
        # FFmpeg's own lines ("overread 8", "moov atom not found") would reach the user's stderr
        # beside homog's one line; what they mean is said by the errors below. OpenCV reads the
        # level once, when its backend first opens a file: set for that open, a user's own setting
        # standing, and the environment left as it was found.
        quiet = "OPENCV_FFMPEG_LOGLEVEL" not in os.environ
        if quiet:
            os.environ["OPENCV_FFMPEG_LOGLEVEL"] = "-8"
        try:
            with quiet_opencv():
                self._cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        finally:
            if quiet:
                os.environ.pop("OPENCV_FFMPEG_LOGLEVEL", None)
        if not self._cap.isOpened():
            raise InvalidInputError(f"{path}: not a video OpenCV's FFmpeg can decode")
        w = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if w <= 0 or h <= 0 or w * h > max_pixels:
            self.close()
            raise InvalidInputError(f"{path}: frames of {w}x{h} px (expected 1 to --max-pixels {max_pixels:.3g})")
        self.size = (w, h)
        self.fps = float(self._cap.get(cv2.CAP_PROP_FPS)) or 30.0
        self.count = max(0, int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT)))

    def __iter__(self):
        n = 0
        while True:
            ok, frame = self._cap.read()
            if not ok:
                break
            n += 1
            yield frame
        # A decoder that stops well short of the declared count met a damaged or cut file: the
        # frames after it are lost, and a shorter clip must not pass for the whole one. (Some
        # containers declare an estimate from the duration: a few frames' slack.)
        if self.count and n < self.count - max(2, self.count // 50):
            raise InvalidInputError(f"{self.path}: decoding stopped after {n} of the {self.count} frames the file "
                                    "declares (the file is damaged or cut short)")

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._cap.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class VideoWriter:
    """Frames into a video file of ``size`` at ``fps``, codec by extension (MPEG-4 Part 2 for
    ``.mp4``, Motion JPEG for ``.avi``); written to a temporary name beside ``path`` and renamed
    into place when the ``with`` block ends without an error (nothing is left otherwise).

    Raises
    ------
    InvalidInputError
        An extension that is not a video's, or a codec OpenCV cannot open here.
    """

    def __init__(self, path, fps: float, size: tuple[int, int]):
        self.path, self.fps, self.size = Path(path), float(fps), (int(size[0]), int(size[1]))
        if self.path.suffix.lower() not in _FOURCC:
            raise InvalidInputError(f"{path}: expected a video name ({', '.join(VIDEO_SUFFIXES)})")
        self._tmp = None
        self._out = None
        self._queue = self._thread = None
        self._error: BaseException | None = None

    def __enter__(self):
        import cv2

        folder = self.path.parent if str(self.path.parent) else Path(".")
        fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=self.path.suffix, dir=folder)
        os.close(fd)
        code = _FOURCC[self.path.suffix.lower()]
        self._out = cv2.VideoWriter(self._tmp, cv2.VideoWriter_fourcc(*code), self.fps, self.size)
        if not self._out.isOpened():
            self._cleanup()
            raise InvalidInputError(f"{self.path}: OpenCV cannot write {code} video here")
        # Encoding on a thread of its own (OpenCV releases the GIL): it overlaps the caller's
        # work on the next frame, a third of a stabilised frame's time.
        import queue
        import threading

        self._queue = queue.Queue(maxsize=8)
        self._thread = threading.Thread(target=self._encode, name="homog-video-writer", daemon=True)
        self._thread.start()
        return self

    def _encode(self) -> None:
        while True:
            frame = self._queue.get()
            if frame is None:
                return
            if self._error is None:
                try:
                    self._out.write(frame)
                except BaseException as exc:  # handed to the caller at its next write or the end
                    self._error = exc

    def write(self, frame: np.ndarray) -> None:
        """One BGR uint8 frame of ``size`` (encoded in order on the writer's thread)."""
        if self._error is not None:
            raise self._error
        self._queue.put(np.ascontiguousarray(frame))

    def _finish_thread(self) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None

    def _cleanup(self) -> None:
        self._finish_thread()
        if self._out is not None:
            with contextlib.suppress(Exception):
                self._out.release()
            self._out = None
        if self._tmp:
            with contextlib.suppress(OSError):
                os.unlink(self._tmp)
            self._tmp = None

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self._cleanup()
            return False
        self._finish_thread()
        if self._error is not None:
            self._cleanup()
            raise self._error
        self._out.release()
        self._out = None
        if os.path.getsize(self._tmp) == 0:
            self._cleanup()
            raise OSError(5, "the video encoder wrote nothing", str(self.path))
        default_mode(self._tmp)
        os.replace(self._tmp, self.path)
        self._tmp = None
        return False
