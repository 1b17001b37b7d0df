"""Tables: correspondences and points (CSV, TSV, whitespace text, NPY) and manifests (CSV).

Every row that cannot be used is named by its line; ``.npy`` files load without pickles.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from ..errors import InvalidInputError
from .files import _np_load, _npy_bytes, atomic_write_bytes, atomic_write_text, is_sink, read_stdin_text, read_text


# ----------------------------------------------------------------------------- manifests
MANIFEST_COLUMNS = ("id", "a", "b", "truth")
#: Longest manifest field accepted (characters): the longest path a file system takes.
MAX_FIELD_CHARS = 4096


def write_manifest(path, rows: list[dict]) -> Path:
    """Write a manifest CSV (``id,a,b,truth``; paths relative to the manifest's folder), atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=MANIFEST_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: row.get(k, "") for k in MANIFEST_COLUMNS})
    return atomic_write_text(path, buf.getvalue())


def append_manifest(path, rows: list[dict]) -> Path:
    """Add ``rows`` to the manifest at ``path`` (written anew, atomically; created when missing).

    Raises
    ------
    InvalidInputError
        An existing manifest that cannot be read, or a row whose id it already holds.
    """
    path = Path(path)
    old = []
    if path.exists():
        base = path.parent
        for row in read_manifest(path):
            old.append({k: (str(Path(row[k]).relative_to(base)) if k in ("a", "b", "truth") and row.get(k) else
                            row.get(k) or "") for k in MANIFEST_COLUMNS})
    known = {r["id"] for r in old}
    clash = [r["id"] for r in rows if r["id"] in known]
    if clash:
        raise InvalidInputError(f"{path}: already holds pair {clash[0]!r}; start the new pairs after the last "
                                f"(--first)")
    return write_manifest(path, old + list(rows))


def read_manifest(path) -> list[dict]:
    """Read a manifest CSV into dicts whose ``a``, ``b`` (and ``truth``, ``points``) are paths
    resolved against the manifest's folder (``-``: standard input, paths against the current
    folder).

    Raises
    ------
    InvalidInputError
        If the file is missing, holds a NUL byte, lacks the ``id,a,b`` columns, lists no pair, has a
        row without ``a`` or ``b``, with more fields than the header or a field longer than
        :data:`MAX_FIELD_CHARS`, or repeats an id. A byte-order mark is ignored.
    """
    if str(path) == "-":  # standard input: paths are relative to the current folder
        text, path = read_stdin_text("manifest"), Path("stdin")
        folder = Path(".")
    else:
        path = Path(path)
        text = read_text(path, "manifest")
        folder = path.parent
    if text.startswith("\ufeff"):  # a byte-order mark (spreadsheets write one) is not part of "id"
        text = text[1:]
    if "\x00" in text:
        line = text[:text.index("\x00")].count("\n") + 1
        raise InvalidInputError(f"{path}:{line}: a NUL byte; expected a CSV text file (id,a,b[,truth])")
    # Lines end at LF or CRLF; a lone CR (old Mac files) ends a line too.
    text = text.replace("\r\n", "\n").replace("\r", "\n")
    # csv's own field limit (131 072) raises csv.Error; ours is far below it and checked per field.
    reader = csv.DictReader(io.StringIO(text, newline=""))
    try:
        fieldnames = reader.fieldnames or []
    except csv.Error as exc:
        raise InvalidInputError(f"{path}:1: not a CSV header ({exc})") from exc
    missing = [c for c in ("id", "a", "b") if c not in fieldnames]
    if missing:
        raise InvalidInputError(f"{path}: the manifest lacks the column(s) {', '.join(missing)} (header id,a,b[,truth])")
    twice = sorted({c for c in fieldnames if fieldnames.count(c) > 1})
    if twice:
        raise InvalidInputError(f"{path}:1: the header names {', '.join(map(repr, twice))} twice")
    base = folder
    rows, seen = [], set()
    lineno = 1
    it = iter(reader)
    while True:
        try:
            row = next(it)
        except StopIteration:
            break
        except csv.Error as exc:
            raise InvalidInputError(f"{path}:{max(reader.line_num, lineno + 1)}: not a CSV row ({exc}; fields are at most "
                                    f"{MAX_FIELD_CHARS} characters)") from exc
        lineno = reader.line_num
        pid = (row.get("id") or "").strip()
        if not pid:
            raise InvalidInputError(f"{path}:{lineno}: empty id")
        if any(ord(ch) < 32 or ord(ch) == 127 for ch in pid):
            # An id goes into stderr lines, file names and XML: a newline in it would forge a line.
            raise InvalidInputError(f"{path}:{lineno}: the id {pid!r} holds a control character (a newline, a tab)")
        for key in ("a", "b"):
            if not (row.get(key) or "").strip():
                raise InvalidInputError(f"{path}:{lineno}: pair {pid!r} has no {key!r} (expected id,a,b[,truth])")
        for key, val in row.items():
            if isinstance(val, list) or key is None:
                raise InvalidInputError(f"{path}:{lineno}: more fields than the header's {len(reader.fieldnames)}")
            if val is not None and len(val) > MAX_FIELD_CHARS:
                raise InvalidInputError(f"{path}:{lineno}: field {key!r} is {len(val)} characters long; at most "
                                        f"{MAX_FIELD_CHARS} (a path)")
        if pid in seen:
            raise InvalidInputError(f"{path}:{lineno}: id {pid!r} appears twice")
        seen.add(pid)
        out = dict(row)
        out["id"] = pid
        for key in ("a", "b", "truth", "points"):
            if key == "points" and key not in row:
                continue
            val = (row.get(key) or "").strip()
            out[key] = (base / val) if val else None
        rows.append(out)
    if not rows:
        raise InvalidInputError(f"{path}: the manifest lists no pairs (a header and no rows)")
    return rows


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
        arr, lines = parse_table(read_stdin_text("points"), "stdin", (2,))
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
        return parse_matches(read_stdin_text("matches"), "stdin")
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
    """Write correspondences by the extension: ``.csv``, ``.tsv`` (with header) or ``.npy``; a sink
    without one (``/dev/null``) takes CSV."""
    ext = Path(path).suffix.lower()
    if not ext and is_sink(path):
        ext = ".csv"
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
