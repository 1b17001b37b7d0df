"""Images: header checks before decoding (Pillow), EXIF orientation, decoding and encoding (OpenCV).

Every image is checked against the pixel limit from its header before a pixel is decoded, for
every format Pillow reads; the orientation a viewer shows is applied once, and recorded.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import logging
import os
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError
from .encoders import _png_grey_alpha, _tiff_with_alpha
from .files import MAX_FILE_BYTES, atomic_write_bytes

_log = logging.getLogger("homog")


# ----------------------------------------------------------------------------- images
#: zlib level of the PNGs homog writes: lossless at any level, and level 9 made encoding dominate a
#: stitch for a quarter fewer bytes (docs/benchmarks.md). Committed suites (``homog synth``) keep 9:
#: small, written once.
PNG_COMPRESSION = 1


SUITE_PNG_COMPRESSION = 9


#: At the fast levels (up to this one) every row is filtered by "up" (minus the row above) instead
#: of libpng's adaptive choice, which tries all five filters on every row: a third faster for 2-4%
#: more bytes. The suites' level 9 keeps the adaptive filters (smallest files).
PNG_FAST_LEVEL = 3


#: Formats without an alpha channel: a BGRA image loses its alpha when written to one.
_NO_ALPHA = (".jpg", ".jpeg", ".bmp", ".ppm", ".pgm")


def encode_image(path, image: np.ndarray, png_compression: int = PNG_COMPRESSION) -> bytes:
    """Encode ``image`` (uint8 or uint16, grey, grey + alpha, BGR or BGRA) by the extension of
    ``path``; the alpha channel is dropped for formats that have none (JPEG, BMP, PNM). Grey +
    alpha stays two channels in a PNG and a TIFF; other formats get it as BGRA. A TIFF with alpha
    tags it as alpha (:func:`_tiff_with_alpha`)."""
    import cv2

    ext = Path(path).suffix.lower() or ".png"
    if image.ndim == 3 and image.shape[2] == 2:
        if ext == ".png" and image.dtype in (np.uint8, np.uint16):
            return _png_grey_alpha(image, png_compression)
        if ext in (".tif", ".tiff") and image.dtype in (np.uint8, np.uint16):
            return _tiff_with_alpha(image)
        image = cv2.merge([image[..., 0]] * 3 + [image[..., 1]])
    if (ext in (".tif", ".tiff") and image.ndim == 3 and image.shape[2] == 4
            and image.dtype in (np.uint8, np.uint16)):
        return _tiff_with_alpha(image)
    if ext in _NO_ALPHA and image.ndim == 3 and image.shape[2] == 4:
        image = image[..., :3]
    params = []
    if ext == ".png":
        params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
        if png_compression <= PNG_FAST_LEVEL:
            params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
    try:
        ok, buf = cv2.imencode(ext, np.ascontiguousarray(image), params)
    except cv2.error as exc:
        raise InvalidInputError(f"{path}: cannot encode an image as {ext!r}") from exc
    if not ok:
        raise InvalidInputError(f"{path}: cannot encode an image as {ext!r}")
    return buf.tobytes()


def write_image(path, image: np.ndarray, png_compression: int = PNG_COMPRESSION) -> Path:
    """Write an image atomically; the format follows the extension (``.png``, ``.jpg``, ``.tif`` ...)."""
    return atomic_write_bytes(path, encode_image(path, image, png_compression))


def image_header(path) -> tuple[str, tuple[int, int], int, list[str]]:
    """What the file's header declares, read by Pillow without decoding any pixel.

    Returns ``(format, (width, height), orientation, warnings)``: Pillow's format name (``PNG``,
    ``JPEG``, ``TIFF``, ``WEBP``, ...), the largest page of a multi-page file (TIFF, GIF, WebP:
    OpenCV decodes the first, but none may exceed the limit), the EXIF Orientation tag (1 when
    absent) and the warnings met on the way (a corrupt EXIF block is ignored, never fatal).
    ``path`` may be the file's bytes (standard input).

    Pillow's own guard (``PIL.Image.MAX_IMAGE_PIXELS``, the host process's setting) is left as it
    is; a header above twice its limit makes Pillow raise, and is then read again with the guard
    lifted for that one read (under a lock, and restored), so that ``max_pixels`` decides, with
    the declared size in its message.

    Raises
    ------
    InvalidInputError
        When Pillow does not recognise the format: such a file cannot be checked against the pixel
        limit before decoding, so it is refused (see :data:`CHECKED_FORMATS`).
    """
    from PIL import Image

    name = "stdin" if isinstance(path, (bytes, bytearray)) else Path(path)
    try:
        return _read_header(path, name)
    except Image.DecompressionBombError:
        with _PILLOW_GUARD:
            saved, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
            try:
                return _read_header(path, name)
            finally:
                Image.MAX_IMAGE_PIXELS = saved


#: Held while Pillow's guard is lifted for one header (:func:`image_header`).
_PILLOW_GUARD = threading.Lock()
#: Held while one header is read (the warning filters it changes are the process's).
_HEADER_LOCK = threading.RLock()


def _read_header(path, name) -> tuple[str, tuple[int, int], int, list[str]]:
    import warnings

    from PIL import Image, UnidentifiedImageError

    source = io.BytesIO(path) if isinstance(path, (bytes, bytearray)) else Path(path)
    notes = []
    try:
        # Warning filters are the process's: one header at a time changes them (headers are read
        # without decoding, in milliseconds), so that two threads do not restore each other's.
        with _HEADER_LOCK, warnings.catch_warnings(record=True) as caught:
            # Pillow warns between its guard and twice it (the limit that matters is max_pixels),
            # and about corrupt EXIF data (reported below, in homog's words).
            warnings.simplefilter("always")
            with Image.open(source) as im:
                fmt = im.format or "unknown"
                w, h = im.size
                n_frames = getattr(im, "n_frames", 1) if fmt in _MULTI_PAGE else 1
                for k in range(1, min(n_frames, _MAX_PAGES_CHECKED)):
                    im.seek(k)
                    w, h = max(w, im.size[0]), max(h, im.size[1])
                orientation = 1
                try:
                    exif = _exif(im, fmt)
                    orientation = int(exif.get(_EXIF_ORIENTATION, 1) or 1)
                    raw = im.info.get("exif") or b""
                    corrupt = [w for w in caught if "EXIF" in str(w.message)]
                    if corrupt or (len(raw) > 14 and not len(exif)):
                        # Present but unreadable (random bytes, cut short): Pillow gives nothing.
                        notes.append(f"{name}: unreadable EXIF block ({len(raw)} bytes) ignored; orientation "
                                     "taken as stored")
                except Exception as exc:  # noqa: BLE001 - any corrupt EXIF block is ignored
                    notes.append(f"{name}: unreadable EXIF block ignored ({type(exc).__name__})")
                if orientation not in range(1, 9):
                    notes.append(f"{name}: EXIF orientation {orientation} is not 1-8; ignored")
                    orientation = 1
    except UnidentifiedImageError as exc:
        raise InvalidInputError(f"{name}: not an image that can be decoded (a format homog can check before "
                                f"decoding: {', '.join(CHECKED_FORMATS)})") from exc
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise InvalidInputError(f"{name}: not an image that can be decoded ({exc})") from exc
    return fmt, (int(w), int(h)), orientation, notes


def _exif(im, fmt: str):
    """The EXIF block without decoding pixels. For a PNG, Pillow's ``getexif`` decodes the whole
    image when no eXIf chunk precedes the image data, in case one follows it (0.7 s for 25 views
    of 640x480, a quarter of a stitch); only a chunk before IDAT is read here, where the PNG
    specification puts it."""
    from PIL import Image

    if fmt == "PNG":
        data = im.info.get("exif")
        exif = Image.Exif()
        if data:
            exif.load(data)
        return exif
    return im.getexif()


#: Formats whose header homog checks (through Pillow) before OpenCV decodes anything.
CHECKED_FORMATS = ("PNG", "JPEG", "TIFF (and BigTIFF)", "WebP", "BMP", "GIF", "PNM", "JPEG 2000", "TGA",
                   "Sun raster")


_MULTI_PAGE = ("TIFF", "GIF", "WEBP", "MPO")


_MAX_PAGES_CHECKED = 4096


_EXIF_ORIENTATION = 0x0112


#: The orientation that undoes each one (the quarter turns 6 and 8 undo each other; the rest are
#: their own inverse).
_INVERSE_ORIENTATION = {1: 1, 2: 2, 3: 3, 4: 4, 5: 5, 6: 8, 7: 7, 8: 6}


@functools.lru_cache(maxsize=1)
def _opencv_orients_tiff() -> bool:
    """Whether this OpenCV turns a TIFF by its Orientation tag while decoding (libtiff's oriented
    reading; OpenCV 4 and 5 do, whatever the flags): probed once on a 3x2 TIFF tagged 6."""
    import cv2
    from PIL import Image

    exif = Image.Exif()
    exif[_EXIF_ORIENTATION] = 6
    buf = io.BytesIO()
    Image.fromarray(np.arange(6, dtype=np.uint8).reshape(2, 3)).save(buf, format="TIFF", exif=exif.tobytes())
    with quiet_opencv():
        img = cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_UNCHANGED)
    return img is not None and img.shape[:2] == (3, 2)


def apply_orientation(image: np.ndarray, orientation: int) -> np.ndarray:
    """The stored pixels turned into the displayed frame by an EXIF Orientation value (1-8).

    The eight values are the four rotations and their mirrors (EXIF 2.3, tag 0x0112); 6, a
    phone held upright, is a quarter turn clockwise. Returns a view where possible.
    """
    o = int(orientation)
    if o == 2:
        return image[:, ::-1]
    if o == 3:
        return image[::-1, ::-1]
    if o == 4:
        return image[::-1]
    if o == 5:
        return np.swapaxes(image, 0, 1)
    if o == 6:
        return np.rot90(image, k=-1)
    if o == 7:
        return np.swapaxes(image[::-1, ::-1], 0, 1)
    if o == 8:
        return np.rot90(image, k=1)
    return image


def _looks_truncated(data: bytes) -> bool:
    """PNG without its IEND chunk or JPEG without its end-of-image marker: cut short."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return b"IEND" not in data[-64:]
    if data[:2] == b"\xff\xd8":
        return b"\xff\xd9" not in data[-64:]
    return False


@dataclasses.dataclass(frozen=True)
class LoadedImage:
    """An image as read, with what was done to it.

    Attributes
    ----------
    pixels : array
        BGR/BGRA/grey, 8 or 16 bits, in the displayed frame unless orientation was ignored.
    path : str
    format : str
        Pillow's name of the file format.
    stored_size : (width, height)
        As stored in the file (before orientation).
    orientation : int
        The file's EXIF Orientation tag (1 = none).
    orientation_applied : bool
        Whether ``pixels`` were turned by it (False for 1 or with ``ignore_orientation``).
    """

    pixels: np.ndarray
    path: str
    format: str
    stored_size: tuple
    orientation: int
    orientation_applied: bool

    def to_dict(self) -> dict:
        return {"path": self.path, "format": self.format, "stored_size": list(self.stored_size),
                "size": [int(self.pixels.shape[1]), int(self.pixels.shape[0])],
                "orientation": self.orientation, "orientation_applied": self.orientation_applied}


def load_images(paths, max_pixels: int = 100_000_000, *, ignore_orientation: bool = False,
                threads: int | None = None) -> list[LoadedImage]:
    """:func:`load_image` for each path, in order, decoded on a few threads (OpenCV's decoders
    release the GIL: 25 PNGs of 640x480 in 0.15 s against 0.30 s); the first error is raised."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    paths = list(paths)
    n = min(len(paths), threads or min(4, os.cpu_count() or 1))
    if n <= 1 or any(str(p) == "-" for p in paths):
        return [load_image(p, max_pixels, ignore_orientation=ignore_orientation) for p in paths]
    with ThreadPoolExecutor(max_workers=n) as ex:
        return list(ex.map(lambda p: load_image(p, max_pixels, ignore_orientation=ignore_orientation), paths))


def load_image(path, max_pixels: int = 100_000_000, *, ignore_orientation: bool = False) -> LoadedImage:
    """Read an image file (``-``: standard input), checked first, in the orientation a viewer
    shows it.

    The header (read by Pillow, no pixel decoded) is checked against ``max_pixels`` for every
    format, every page of a multi-page file included; then OpenCV decodes the first page
    unchanged (8/16 bits, alpha kept) and the EXIF Orientation tag, as OpenCV's ``imread``
    honours it, turns it into the displayed frame (``ignore_orientation`` keeps the stored frame).

    Raises
    ------
    InvalidInputError
        Naming the file: missing, a folder, empty, larger than :data:`MAX_FILE_BYTES`, a format
        whose header cannot be checked, a header declaring more than ``max_pixels`` pixels
        (refused before decoding), cut short, or not an image OpenCV can decode.
    """
    import cv2

    data = None
    if str(path) == "-":  # standard input: read (at most the limit) first, then check as a file

        data = sys.stdin.buffer.read(MAX_FILE_BYTES + 1)
        if len(data) > MAX_FILE_BYTES:
            raise InvalidInputError(f"stdin: more than the {MAX_FILE_BYTES} bytes read at most")
        if not data:
            raise InvalidInputError("stdin: empty, expected an image")
        fmt, dims, orientation, notes = image_header(data)
        path = "stdin"
    else:
        path = Path(path)
        if not path.exists():
            raise InvalidInputError(f"{path}: no such file")
        if path.is_dir():
            raise InvalidInputError(f"{path}: is a folder, expected an image file")
        try:
            size = path.stat().st_size
            if size == 0:
                raise InvalidInputError(f"{path}: empty file (0 bytes), expected an image")
            if size > MAX_FILE_BYTES:
                raise InvalidInputError(f"{path}: {size} bytes is more than the {MAX_FILE_BYTES} bytes read at most")
        except OSError as exc:
            raise InvalidInputError(f"{path}: cannot read ({exc.strerror or exc})") from exc
        fmt, dims, orientation, notes = image_header(path)
    if dims[0] * dims[1] > max_pixels:
        raise InvalidInputError(f"{path}: the header declares {dims[0]}x{dims[1]} = {dims[0] * dims[1]} pixels, "
                                f"more than the limit of {max_pixels} (max_pixels)")
    if dims[0] == 0 or dims[1] == 0:
        raise InvalidInputError(f"{path}: the header declares an empty image ({dims[0]}x{dims[1]})")
    if data is None:
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise InvalidInputError(f"{path}: cannot read ({exc.strerror or exc})") from exc
    if _looks_truncated(data):
        raise InvalidInputError(f"{path}: the file is cut short (truncated image)")
    for note in notes:  # only for a file that is read: a refusal is its one line
        _log.warning("%s", note)
    if fmt == "JPEG" and len(data) * JPEG_MIN_PIXELS_PER_BYTE < dims[0] * dims[1]:
        # No JPEG codes a pixel in less than a hundredth of a byte: a header that declares many
        # more pixels than the data could hold is corrupt (and its decoding would take seconds
        # and gigabytes for nothing).
        raise InvalidInputError(f"{path}: the header declares {dims[0]}x{dims[1]} pixels but the file holds "
                                f"{len(data)} bytes: corrupt JPEG")
    with quiet_opencv():
        if fmt == "JPEG":
            img, complaints = _decode_listening(data)
        else:
            img, complaints = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED), []
    del data
    if complaints:
        # libjpeg decodes what it can of corrupt data and fills the rest, saying so only on the
        # process's stderr: an image with made-up pixels is refused.
        raise InvalidInputError(f"{path}: corrupt JPEG data ({complaints[0]})")
    if img is None or img.size == 0:
        raise InvalidInputError(f"{path}: not an image that can be decoded")
    if img.shape[0] * img.shape[1] > max_pixels:  # belt and braces: the decoder disagreed with the header
        raise InvalidInputError(f"{path}: {img.shape[1]}x{img.shape[0]} pixels is more than the limit of {max_pixels}")
    if orientation != 1 and fmt == "TIFF" and _opencv_orients_tiff():
        # OpenCV's TIFF decoder (libtiff's oriented reading) turns the pixels itself, whatever the
        # flags: take them back to the stored frame, so that the orientation is applied once.
        img = np.ascontiguousarray(apply_orientation(img, _INVERSE_ORIENTATION[orientation]))
    stored = (int(img.shape[1]), int(img.shape[0]))
    applied = orientation != 1 and not ignore_orientation
    if applied:
        img = np.ascontiguousarray(apply_orientation(img, orientation))
    return LoadedImage(img, str(path), fmt, stored, orientation, applied)


#: Pixels a JPEG's data may declare per byte at most (see :func:`load_image`): a flat image takes
#: about 0.01 byte a pixel, so 2000 pixels a byte is twenty times beyond any real file.
JPEG_MIN_PIXELS_PER_BYTE = 2000
#: What libjpeg writes on stderr when it decodes corrupt data (it fills what is missing and goes on).
_JPEG_COMPLAINTS = ("Corrupt JPEG data", "Premature end of JPEG file", "Bogus", "Invalid JPEG", "Unsupported marker")
_STDERR_LOCK = threading.Lock()


def _decode_listening(data: bytes):
    """OpenCV's decode of a JPEG with libjpeg's stderr lines caught: ``(image, complaints)``.

    libjpeg reports corrupt data (a file cut short and closed again, a damaged segment) only as a
    line on file descriptor 2, and decodes the rest with invented pixels. The descriptor is pointed
    at a temporary file for the decode (one decode at a time: the descriptor is the process's);
    lines that are not libjpeg's go back to stderr."""
    import cv2

    with _STDERR_LOCK:
        try:
            sys.stderr.flush()
        except (OSError, ValueError):
            pass
        saved = os.dup(2)
        with tempfile.TemporaryFile() as tmp:
            os.dup2(tmp.fileno(), 2)
            try:
                img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
            finally:
                os.dup2(saved, 2)
                os.close(saved)
            tmp.seek(0)
            text = tmp.read(65536).decode("utf-8", "replace")
    lines = [line for line in text.splitlines() if line.strip()]
    complaints = [line.strip() for line in lines if line.strip().startswith(_JPEG_COMPLAINTS)]
    others = [line for line in lines if line.strip() not in complaints]
    if others:
        try:
            sys.stderr.write("\n".join(others) + "\n")
        except (OSError, ValueError):
            pass
    return img, complaints


def read_image(path, max_pixels: int = 100_000_000, *, ignore_orientation: bool = False) -> np.ndarray:
    """The pixels of :func:`load_image` (same checks, same orientation rule)."""
    return load_image(path, max_pixels, ignore_orientation=ignore_orientation).pixels


_QUIET_LOCK = threading.Lock()
_quiet = {"depth": 0, "saved": None}


@contextlib.contextmanager
def quiet_opencv():
    """OpenCV's own log lines silenced while inside (homog reports problems in one line of its
    own), and its log level restored on the way out: a library call leaves the host's setting as
    it found it. Reentrant across threads (the first in saves the level, the last out restores it)."""
    import cv2

    logging_ = getattr(cv2.utils, "logging", None)
    if logging_ is None:  # pragma: no cover - builds without the logging module
        yield
        return
    with _QUIET_LOCK:
        if _quiet["depth"] == 0:
            _quiet["saved"] = logging_.getLogLevel()
            logging_.setLogLevel(logging_.LOG_LEVEL_SILENT)
        _quiet["depth"] += 1
    try:
        yield
    finally:
        with _QUIET_LOCK:
            _quiet["depth"] -= 1
            if _quiet["depth"] == 0:
                logging_.setLogLevel(_quiet["saved"])


class ImageSequence:
    """Image files as a sequence of frames, each read when it is asked for (:func:`load_image`:
    the header checked against ``max_pixels``, EXIF orientation applied): ``len(seq)``,
    ``seq[k]``; ``seq.loaded[k]`` is what reading frame k did (its :class:`LoadedImage` without
    pixels). The last ``keep`` frames read are held, so that a chained registration reading each
    frame twice decodes it once.

    Raises
    ------
    InvalidInputError
        On access: a file that cannot be read, or over the limit.
    """

    def __init__(self, paths, max_pixels: int = 100_000_000, *, ignore_orientation: bool = False, keep: int = 4):
        self.paths = [str(p) for p in paths]
        self.max_pixels, self.ignore_orientation, self.keep = max_pixels, ignore_orientation, keep
        self._cache: dict = {}
        self.loaded: dict = {}

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, k: int) -> np.ndarray:
        if k in self._cache:
            return self._cache[k]
        li = load_image(self.paths[k], self.max_pixels, ignore_orientation=self.ignore_orientation)
        self.loaded[k] = li.to_dict()
        self._cache[k] = li.pixels
        while len(self._cache) > self.keep:
            self._cache.pop(next(iter(self._cache)))
        return li.pixels
