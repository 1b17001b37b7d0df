"""Everything that touches files: images, homographies, JSON, manifests, atomic writes.

No other module of homog opens a file. Every output is written to a temporary name in the
destination folder and renamed into place (``os.replace``), so a failure never leaves a partial
file behind.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import InvalidInputError

_log = logging.getLogger("homog")

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output_dir",
    "check_output_file",
    "write_image",
    "write_json",
    "read_json",
    "read_homography",
    "write_result",
    "check_result_path",
    "format_homography",
    "read_matches",
    "write_matches",
    "read_points",
    "read_image",
    "load_image",
    "load_images",
    "LoadedImage",
    "image_header",
    "apply_orientation",
    "write_manifest",
    "read_manifest",
    "write_synthetic_pair",
]


# ----------------------------------------------------------------------------- atomic writes
def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename.

    Raises
    ------
    InvalidInputError
        If the folder does not exist or cannot be written (nothing is left behind).
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InvalidInputError(f"{path}: the folder {folder} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot write in {folder} ({exc.strerror or exc})") from exc
    try:
        # mkstemp creates 0600; give the file the mode a plain open() would (umask applies).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise InvalidInputError(f"{path}: cannot write ({exc.strerror or exc})") from exc
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path, text: str) -> Path:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def check_output_dir(path, *, create: bool = True) -> Path:
    """Make sure ``path`` is (or can be made) a writable folder.

    Raises
    ------
    InvalidInputError
        If it is a file, cannot be created, or is not writable.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InvalidInputError(f"{path}: exists and is not a folder")
    if not path.exists():
        if not create:
            raise InvalidInputError(f"{path}: no such folder")
        try:
            path.mkdir(parents=True)
        except OSError as exc:
            raise InvalidInputError(f"{path}: cannot create the folder ({exc.strerror or exc})") from exc
    try:  # os.access is not enough for root or for read-only mounts: try it
        fd, tmp = tempfile.mkstemp(prefix=".homog-write-test.", dir=path)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise InvalidInputError(f"{path}: the folder is not writable ({exc.strerror or exc})") from exc
    return path


def check_output_file(path) -> Path:
    """Check before any work that ``path`` can be written: its folder exists and is writable."""
    path = Path(path)
    if path.is_dir():
        raise InvalidInputError(f"{path}: is a folder, expected a file name")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InvalidInputError(f"{path}: the folder {folder} does not exist")
    check_output_dir(folder, create=False)
    return path


def read_text(path, what: str = "file") -> str:
    """Read a UTF-8 text file, or raise InvalidInputError naming it."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise InvalidInputError(f"{path}: no such {what}") from exc
    except IsADirectoryError as exc:
        raise InvalidInputError(f"{path}: is a folder, expected a {what}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{path}: cannot read the {what} ({exc})") from exc


# ----------------------------------------------------------------------------- images
#: zlib level of the PNGs homog writes. Lossless at any level; measured on a 4000x3200 RGBA image
#: (one OpenCV thread): level 1 encodes in 0.75 s to 13.3 MB, 3 in 1.2 s to 12.3 MB, 6 in 3.4 s to
#: 10.7 MB, 9 in 34 s to 10.1 MB. Level 9 made encoding dominate a stitch (4.3 of 6-7 s on boat's
#: six); 1 costs a third more bytes. Committed suites (``homog synth``) keep 9: small, written once.
PNG_COMPRESSION = 1
SUITE_PNG_COMPRESSION = 9
#: At the fast levels (up to this one) every row is filtered by "up" (minus the row above) instead
#: of libpng's adaptive choice, which tries all five filters on every row: on a 4000x3200 photo
#: (the 12 MP copy of graf 1) 0.44 s to 14.4 MB against 0.70 s to 14.7 MB as BGR, 0.61 s to
#: 16.8 MB against 0.88 s to 17.4 MB as BGRA; boat's six-image mosaic 85 ms to 2.24 MB against
#: 150 ms to 2.18 MB. The suites' level 9 keeps the adaptive filters (smallest files).
PNG_FAST_LEVEL = 3


#: Formats without an alpha channel: a BGRA image loses its alpha when written to one.
_NO_ALPHA = (".jpg", ".jpeg", ".bmp", ".ppm", ".pgm")


def encode_image(path, image: np.ndarray, png_compression: int = PNG_COMPRESSION) -> bytes:
    """Encode ``image`` (uint8 or uint16, grey, BGR or BGRA) by the extension of ``path``; the
    alpha channel is dropped for formats that have none (JPEG, BMP, PNM)."""
    import cv2

    ext = Path(path).suffix.lower() or ".png"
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


# ----------------------------------------------------------------------------- JSON and homographies
def to_json_text(obj) -> str:
    """Stable, pretty JSON with a final newline (sorted keys: byte-identical reruns)."""
    return json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n"


def write_json(path, obj) -> Path:
    """Write ``obj`` as JSON, atomically."""
    return atomic_write_text(path, to_json_text(obj))


def read_json(path):
    """Read a JSON file.

    Raises
    ------
    InvalidInputError
        If the file is missing, unreadable or not JSON.
    """
    text = read_text(path, "JSON file")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidInputError(f"{path}: not valid JSON ({exc})") from exc


def read_homography(path) -> np.ndarray:
    """Read a homography: JSON with an ``"H"`` key (as homog writes), a plain 3x3 text file (as
    ``numpy.savetxt``, OpenCV's samples and the Oxford/HPatches ground truth), or a ``.npy`` 3x3.

    Raises
    ------
    InvalidInputError
        If the file is missing or does not hold a finite, invertible 3x3 matrix.
    """
    from .geometry import check_homography

    path = Path(path)
    if path.suffix.lower() == ".npy":
        return check_homography(_np_load(path, "homography file"), str(path))
    text = read_text(path, "homography file")
    stripped = text.lstrip()
    if stripped.startswith("{"):
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InvalidInputError(f"{path}: not valid JSON ({exc})") from exc
        if "H" not in obj:
            raise InvalidInputError(f"{path}: JSON without an 'H' key")
        H = obj["H"]
    else:
        try:
            H = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)
        except ValueError as exc:
            raise InvalidInputError(f"{path}: expected 3 rows of 3 numbers") from exc
    try:
        return check_homography(H, str(path))
    except InvalidInputError:
        raise
    except Exception as exc:  # ragged lists inside JSON
        raise InvalidInputError(f"{path}: expected a 3x3 matrix") from exc


#: What ``-o`` writes for a result that holds an H, by extension.
RESULT_FORMATS = (".json", ".txt", ".npy")


def check_result_path(path) -> Path | None:
    """Before any work: ``path`` (``-`` = standard output) names a format of :data:`RESULT_FORMATS`
    and can be written.

    Raises
    ------
    InvalidInputError
        Naming the formats, or the folder that cannot be written.
    """
    if path is None or str(path) == "-":
        return None
    _result_format(path)
    return check_output_file(path)


def _result_format(path) -> str:
    """The extension of a result path, one of :data:`RESULT_FORMATS`, or InvalidInputError."""
    ext = Path(path).suffix.lower()
    if ext not in RESULT_FORMATS:
        raise InvalidInputError(f"{path}: unknown output format {ext or '(no extension)'!r}; expected .json (the "
                                f"whole result), .txt (H as 3x3 text) or .npy (H as a 3x3 array), or - for JSON "
                                f"on standard output")
    return ext


def format_homography(H: np.ndarray) -> str:
    """H as three lines of three numbers (full precision), as ``numpy.loadtxt`` and ``homog warp --H`` read."""
    return "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in np.asarray(H, np.float64))


def write_result(path, obj: dict) -> Path:
    """Write a result by the extension of ``path``: ``.json`` the whole object, ``.txt`` or ``.npy``
    its ``H`` only.

    Raises
    ------
    InvalidInputError
        An unknown extension, or ``.txt``/``.npy`` for a result without an H (a failed one).
    """
    ext = _result_format(path)
    if ext == ".json":
        return write_json(path, obj)
    if obj.get("H") is None:
        raise InvalidInputError(f"{path}: the result holds no H (it failed), so there is no matrix to write")
    H = np.asarray(obj["H"], np.float64)
    if ext == ".txt":
        return atomic_write_text(path, format_homography(H))
    return atomic_write_bytes(path, _npy_bytes(H))


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


# ----------------------------------------------------------------------------- manifests
MANIFEST_COLUMNS = ("id", "a", "b", "truth")


def write_manifest(path, rows: list[dict]) -> Path:
    """Write a manifest CSV (``id,a,b,truth``; paths relative to the manifest's folder), atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=MANIFEST_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: row.get(k, "") for k in MANIFEST_COLUMNS})
    return atomic_write_text(path, buf.getvalue())


def read_manifest(path) -> list[dict]:
    """Read a manifest CSV into dicts whose ``a``, ``b`` (and ``truth``) are resolved paths.

    Raises
    ------
    InvalidInputError
        If the file is missing, lacks the ``id,a,b`` columns, or repeats an id.
    """
    path = Path(path)
    text = read_text(path, "manifest")
    reader = csv.DictReader(io.StringIO(text))
    missing = [c for c in ("id", "a", "b") if c not in (reader.fieldnames or [])]
    if missing:
        raise InvalidInputError(f"{path}: the manifest lacks the column(s) {', '.join(missing)} (header id,a,b[,truth])")
    base = path.parent
    rows, seen = [], set()
    for lineno, row in enumerate(reader, start=2):
        pid = (row.get("id") or "").strip()
        if not pid:
            raise InvalidInputError(f"{path}:{lineno}: empty id")
        if pid in seen:
            raise InvalidInputError(f"{path}:{lineno}: id {pid!r} appears twice")
        seen.add(pid)
        out = dict(row)
        out["id"] = pid
        for key in ("a", "b", "truth"):
            val = (row.get(key) or "").strip()
            out[key] = (base / val) if val else None
        rows.append(out)
    return rows


def write_synthetic_pair(out_dir, pair_id: str, scene) -> dict:
    """Write one synthetic pair as ``out_dir/pair_id/{a.png, b.png, truth.json}``.

    Returns the manifest row (paths relative to ``out_dir``).
    """
    folder = Path(out_dir) / pair_id
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidInputError(f"{folder}: cannot create the folder ({exc.strerror or exc})") from exc
    write_image(folder / "a.png", scene.image_a, SUITE_PNG_COMPRESSION)
    write_image(folder / "b.png", scene.image_b, SUITE_PNG_COMPRESSION)
    write_json(folder / "truth.json", scene.to_dict())
    return {"id": pair_id, "a": f"{pair_id}/a.png", "b": f"{pair_id}/b.png", "truth": f"{pair_id}/truth.json"}


# ----------------------------------------------------------------------------- text, configs, matches
def read_config(path):
    """Load a TOML preset (``--config FILE.toml``) over the built-in defaults."""
    from .config import load_config

    return load_config(read_text(path, "config file"), where=str(path))


MATCH_COLUMNS = ("x_a", "y_a", "x_b", "y_b")


def _split_line(line: str) -> list[str]:
    if "," in line:
        return [f.strip() for f in line.split(",")]
    if "\t" in line:
        return [f.strip() for f in line.split("\t")]
    return line.split()


def _is_number(field: str) -> bool:
    try:
        float(field)
    except ValueError:
        return False
    return True


def parse_table(text: str, where: str, columns: tuple[int, ...],
                names: tuple[str, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Rows of numbers from CSV, TSV or whitespace-separated text, with or without a header.

    A first line that is not all numbers is a header; when ``names`` are given it must start with
    them. Blank lines and lines starting with ``#`` are skipped.

    Returns
    -------
    rows : (N, C) float64 array
        With C one of ``columns``.
    lines : (N,) int array
        The line number of each row in ``text`` (1-based), to name bad rows.

    Raises
    ------
    InvalidInputError
        A wrong header, a row with another number of fields than the first or not in ``columns``,
        a field that is not a number (the line is named), or no rows.
    """
    lines = [(k, line) for k, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    expected = " or ".join(str(c) for c in columns)
    if not lines:
        raise InvalidInputError(f"{where}: empty; expected rows of {expected} numbers"
                                + (f" (header {','.join(names)} optional)" if names else ""))
    first = _split_line(lines[0][1])
    if not all(_is_number(f) for f in first):
        header = [h.lower() for h in first]
        if names and (tuple(header[:len(names)]) != names or len(header) not in columns
                      or (len(header) > len(names) and header[len(names):] != ["score"])):
            raise InvalidInputError(f"{where}: expected the header {','.join(names)}[,score] or none, "
                                    f"got {lines[0][1].strip()!r}")
        if len(header) not in columns:
            raise InvalidInputError(f"{where}: the header has {len(header)} columns, expected {expected}")
        lines = lines[1:]
    rows, linenos = [], []
    ncol = None
    for lineno, line in lines:
        fields = _split_line(line)
        ncol = ncol or len(fields)
        if len(fields) != ncol or ncol not in columns:
            raise InvalidInputError(f"{where}:{lineno}: expected {expected if len(fields) not in columns else ncol} "
                                    f"fields, got {len(fields)}")
        try:
            rows.append([float(f) for f in fields])
        except ValueError as exc:
            raise InvalidInputError(f"{where}:{lineno}: not a number ({line.strip()!r})") from exc
        linenos.append(lineno)
    if not rows:
        raise InvalidInputError(f"{where}: no rows after the header")
    return np.asarray(rows, dtype=np.float64), np.asarray(linenos)


def parse_matches(text: str, where: str = "matches") -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Parse correspondences ``x_a y_a x_b y_b [score]`` from CSV, TSV or whitespace text.

    The header ``x_a,y_a,x_b,y_b[,score]`` is optional. Returns ``(src, dst, scores)``;
    ``scores`` is None without a fifth column.

    Raises
    ------
    InvalidInputError
        On a wrong header, a row with the wrong number of fields or a non-number (the line is
        named), NaN or inf (the rows are named), or no rows at all.
    """
    arr, lines = parse_table(text, where, (4, 5), MATCH_COLUMNS)
    return _split_matches(arr, where, lines=lines)


def read_points(path) -> np.ndarray:
    """Points ``x y`` of one image, one per row: CSV/TSV/whitespace text (header optional) or ``.npy``
    of shape (N, 2); ``-`` is standard input.

    Raises
    ------
    InvalidInputError
        Not two numeric columns, NaN or inf (rows named), or unreadable.
    """
    lines = None
    if str(path) == "-":
        import sys

        arr, lines = parse_table(sys.stdin.read(), "stdin", (2,))
    elif Path(path).suffix.lower() == ".npy":
        arr = _load_npy(path, (2,))
    else:
        arr, lines = parse_table(read_text(path, "points file"), str(path), (2,))
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:
        label, nums = ("lines", lines[bad]) if lines is not None else ("rows", bad + 1)
        raise InvalidInputError(f"{path}: {bad.size} point(s) hold NaN or inf ({label} "
                                + ", ".join(str(i) for i in nums[:10]) + (", ..." if bad.size > 10 else "") + ")")
    return arr


def _np_load(path, what: str = "file") -> np.ndarray:
    """``numpy.load`` without pickles, its failures as InvalidInputError naming the file."""
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError as exc:
        raise InvalidInputError(f"{path}: no such {what}") from exc
    except (OSError, ValueError) as exc:
        raise InvalidInputError(f"{path}: not a readable .npy array without pickles ({exc})") from exc


def _load_npy(path, columns: tuple[int, ...]) -> np.ndarray:
    path = Path(path)
    arr = _np_load(path)
    if arr.ndim != 2 or arr.shape[1] not in columns or not np.issubdtype(arr.dtype, np.number):
        shape = " or ".join(f"(N, {c})" for c in columns)
        raise InvalidInputError(f"{path}: expected a numeric array of shape {shape}, got {arr.shape} {arr.dtype}")
    return arr.astype(np.float64)


def _split_matches(arr: np.ndarray, where: str, lines: np.ndarray | None = None):
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        idx = np.flatnonzero(bad)
        label, nums = ("lines", lines[idx]) if lines is not None else ("rows", idx + 1)
        shown = ", ".join(str(i) for i in nums[:10]) + (", ..." if idx.size > 10 else "")
        raise InvalidInputError(f"{where}: {idx.size} correspondence(s) hold NaN or inf ({label} {shown})")
    scores = arr[:, 4].copy() if arr.shape[1] == 5 else None
    return arr[:, 0:2].copy(), arr[:, 2:4].copy(), scores


def read_matches(path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read correspondences: text (see :func:`parse_matches`) or ``.npy`` of shape (N, 4) or (N, 5)
    (loaded with ``allow_pickle=False``); ``-`` is standard input."""
    if str(path) == "-":
        import sys

        return parse_matches(sys.stdin.read(), "stdin")
    path = Path(path)
    if path.suffix.lower() == ".npy":
        return _split_matches(_load_npy(path, (4, 5)), str(path))
    return parse_matches(read_text(path, "matches file"), str(path))


#: What ``homog match -o`` writes, by extension.
MATCH_FORMATS = (".csv", ".tsv", ".npy")


def matches_array(src: np.ndarray, dst: np.ndarray, scores: np.ndarray | None = None) -> np.ndarray:
    """``(N, 4)`` or ``(N, 5)`` float64: ``x_a, y_a, x_b, y_b[, score]``."""
    cols = [src, dst] + ([np.asarray(scores, np.float64).reshape(-1, 1)] if scores is not None else [])
    return np.hstack(cols).astype(np.float64) if len(src) else np.zeros((0, 4 + (scores is not None)))


def write_matches(path, src: np.ndarray, dst: np.ndarray, scores: np.ndarray | None = None) -> Path:
    """Write correspondences by the extension: ``.csv``, ``.tsv`` (with header) or ``.npy``."""
    ext = Path(path).suffix.lower()
    if ext == ".npy":
        return atomic_write_bytes(path, _npy_bytes(matches_array(src, dst, scores)))
    if ext in (".csv", ".tsv"):
        text = format_matches(src, dst, scores)
        return atomic_write_text(path, text.replace(",", "\t") if ext == ".tsv" else text)
    raise InvalidInputError(f"{path}: unknown matches format {ext or '(none)'!r}; expected one of "
                            f"{', '.join(MATCH_FORMATS)}, or - for CSV on standard output")


def format_matches(src: np.ndarray, dst: np.ndarray, scores: np.ndarray | None = None) -> str:
    """CSV text with the header that :func:`parse_matches` reads (full float precision)."""
    cols = [src[:, 0], src[:, 1], dst[:, 0], dst[:, 1]] + ([scores] if scores is not None else [])
    header = ",".join(MATCH_COLUMNS + (("score",) if scores is not None else ()))
    body = "\n".join(",".join(repr(float(v)) for v in row) for row in zip(*cols))
    return header + "\n" + body + ("\n" if body else "")


# ----------------------------------------------------------------------------- reading images
#: Refuse files larger than this before reading them at all.
MAX_FILE_BYTES = 2 * 1024**3


def image_header(path) -> tuple[str, tuple[int, int], int, list[str]]:
    """What the file's header declares, read by Pillow without decoding any pixel.

    Returns ``(format, (width, height), orientation, warnings)``: Pillow's format name (``PNG``,
    ``JPEG``, ``TIFF``, ``WEBP``, ...), the largest page of a multi-page file (TIFF, GIF, WebP:
    OpenCV decodes the first, but none may exceed the limit), the EXIF Orientation tag (1 when
    absent) and the warnings met on the way (a corrupt EXIF block is ignored, never fatal).

    Raises
    ------
    InvalidInputError
        When Pillow does not recognise the format: such a file cannot be checked against the pixel
        limit before decoding, so it is refused (see :data:`CHECKED_FORMATS`).
    """
    import warnings

    from PIL import Image, UnidentifiedImageError

    source = io.BytesIO(path) if isinstance(path, (bytes, bytearray)) else Path(path)
    path = "stdin" if isinstance(path, (bytes, bytearray)) else Path(path)
    # The pixel limit is ours (max_pixels): Pillow's own bomb guard would refuse on its limit.
    Image.MAX_IMAGE_PIXELS = None
    notes = []
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(source) as im:
                fmt = im.format or "unknown"
                w, h = im.size
                n_frames = getattr(im, "n_frames", 1) if fmt in _MULTI_PAGE else 1
                for k in range(1, min(n_frames, _MAX_PAGES_CHECKED)):
                    im.seek(k)
                    w, h = max(w, im.size[0]), max(h, im.size[1])
                orientation = 1
                try:
                    orientation = int(_exif(im, fmt).get(_EXIF_ORIENTATION, 1) or 1)
                except Exception as exc:  # noqa: BLE001 - any corrupt EXIF block is ignored
                    notes.append(f"{path}: unreadable EXIF block ignored ({type(exc).__name__})")
                if orientation not in range(1, 9):
                    notes.append(f"{path}: EXIF orientation {orientation} is not 1-8; ignored")
                    orientation = 1
    except UnidentifiedImageError as exc:
        raise InvalidInputError(f"{path}: not an image that can be decoded (a format homog can check before "
                                f"decoding: {', '.join(CHECKED_FORMATS)})") from exc
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise InvalidInputError(f"{path}: not an image that can be decoded ({exc})") from exc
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
        import sys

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
    _quiet_opencv()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    del data
    if img is None or img.size == 0:
        raise InvalidInputError(f"{path}: not an image that can be decoded")
    if img.shape[0] * img.shape[1] > max_pixels:  # belt and braces: the decoder disagreed with the header
        raise InvalidInputError(f"{path}: {img.shape[1]}x{img.shape[0]} pixels is more than the limit of {max_pixels}")
    stored = (int(img.shape[1]), int(img.shape[0]))
    applied = orientation != 1 and not ignore_orientation
    if applied:
        img = np.ascontiguousarray(apply_orientation(img, orientation))
    return LoadedImage(img, str(path), fmt, stored, orientation, applied)


def read_image(path, max_pixels: int = 100_000_000, *, ignore_orientation: bool = False) -> np.ndarray:
    """The pixels of :func:`load_image` (same checks, same orientation rule)."""
    return load_image(path, max_pixels, ignore_orientation=ignore_orientation).pixels


def _quiet_opencv() -> None:
    """Silence OpenCV's own log lines on stderr: homog reports problems in one line of its own."""
    import cv2

    try:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except AttributeError:  # pragma: no cover - older builds
        pass


def write_synthetic_views(out_dir, scene_id: str, views) -> list[dict]:
    """Write a strip or grid (:class:`~homog_cli.synthetic.SyntheticViews`) as
    ``out_dir/scene_id/view{k}.png``, ``views.json`` (``{"reference": k, "views": [{"image", "H"}]}``,
    each H mapping the view into the reference view) and one truth JSON per pair of neighbours in
    the layout, ``pair{i}-{j}.json``; returns the manifest rows of those pairs."""
    import numpy as np

    folder = Path(out_dir) / scene_id
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidInputError(f"{folder}: cannot create the folder ({exc.strerror or exc})") from exc
    names = views.names
    for name, img in zip(names, views.images):
        write_image(folder / name, img, SUITE_PNG_COMPRESSION)
    write_json(folder / "views.json", views.to_dict())
    rows = []
    for i, j in views.neighbours():
        # H(i -> j) = H(j -> ref)^-1 H(i -> ref)
        H = np.linalg.inv(views.H_to_ref[j]) @ views.H_to_ref[i]
        H = H / H[2, 2]
        write_json(folder / f"pair{i}-{j}.json", {"H": H.tolist(), "convention": "x_b ~ H @ [x_a, y_a, 1]",
                                                 "a": names[i], "b": names[j]})
        rows.append({"id": f"{scene_id}-{i}-{j}", "a": f"{scene_id}/{names[i]}", "b": f"{scene_id}/{names[j]}",
                     "truth": f"{scene_id}/pair{i}-{j}.json"})
    return rows


def read_views(path) -> dict:
    """A ``views.json``: ``{"reference": k, "views": [{"image", "H"}]}`` with each ``H`` as a
    (3, 3) float64 array (maps the view into the reference view) and ``image`` resolved against
    the file's folder.

    Raises
    ------
    InvalidInputError
        An unreadable file, or one without a reference index and a 3x3 H per view.
    """
    import numpy as np

    path = Path(path)
    d = read_json(path)
    try:
        views = [{"image": str(path.parent / v["image"]), "H": np.asarray(v["H"], dtype=np.float64)}
                 for v in d["views"]]
        ref = int(d["reference"])
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidInputError(f"{path}: expected {{'reference': k, 'views': [{{'image', 'H'}}, ...]}}") from exc
    if not 0 <= ref < len(views) or any(v["H"].shape != (3, 3) for v in views):
        raise InvalidInputError(f"{path}: expected a reference index below {len(views)} and a 3x3 H per view")
    return dict(d, reference=ref, views=views)
