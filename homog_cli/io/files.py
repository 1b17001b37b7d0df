"""Files: atomic writes, output checks, capped reads. The only module of homog that opens, creates,
renames or deletes a file (the rest of :mod:`homog_cli.io` goes through it).

Every output is written to a temporary name in the destination folder and renamed into place
(``os.replace``), so a failure never leaves a partial file behind. Every read is capped
(:data:`MAX_FILE_BYTES`) before any byte is read.
"""

from __future__ import annotations

import contextlib
import errno
import os
import stat
import tempfile
from pathlib import Path

from ..errors import InvalidInputError

#: Refuse files larger than this before reading them at all.
MAX_FILE_BYTES = 2 * 1024**3


#: errno values that are the machine's (a full disk, a quota, a size limit, a failing device), not
#: the command's: they pass as OSError, which the CLI reports as exit 1.
_RESOURCE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EIO})


# ----------------------------------------------------------------------------- atomic writes
def is_sink(path) -> bool:
    """Whether ``path`` is an existing character device or FIFO (``/dev/null``, ``/dev/stdout`` on
    a pipe): an output that is written straight through, since it cannot be renamed into place."""
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return False
    return stat.S_ISCHR(mode) or stat.S_ISFIFO(mode)


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename; a sink
    (:func:`is_sink`: ``/dev/null``, a FIFO) is written straight through.

    Raises
    ------
    InvalidInputError
        If the folder does not exist or cannot be written (nothing is left behind).
    OSError
        A full disk, a quota or a file-size limit (the machine's, exit 1; nothing left behind).
    """
    path = Path(path)
    if is_sink(path):
        with open(path, "wb") as fh:
            fh.write(data)
        return path
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InvalidInputError(f"{path}: the folder {folder} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot write in {folder} ({exc.strerror or exc})") from exc
    try:
        default_mode(tmp)  # mkstemp creates 0600
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if exc.errno in _RESOURCE_ERRNOS:
            raise
        raise InvalidInputError(f"{path}: cannot write ({exc.strerror or exc})") from exc
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def default_mode(path) -> None:
    """Give a file made by ``mkstemp`` (0600) the mode a plain ``open()`` would (umask applies)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)


def atomic_write_text(path, text: str) -> Path:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def check_not_an_input(output, inputs) -> None:
    """Refuse an output path that names one of the input files (the same file by another name
    too): writing it would destroy the input before, or while, it is read.

    Raises
    ------
    InvalidInputError
        Naming both.
    """
    if not output or str(output) == "-":
        return
    out = Path(output)
    for given in inputs:
        if not given or str(given) == "-":
            continue
        src = Path(given)
        try:
            same = out.exists() and src.exists() and os.path.samefile(out, src)
        except OSError:
            same = False
        if same or os.path.realpath(out) == os.path.realpath(src):
            raise InvalidInputError(f"{output}: is the input {given}; writing it would destroy that input "
                                    "(choose another output name)")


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
    """Check before any work that ``path`` can be written: its folder exists and is writable, or it
    is a sink (:func:`is_sink`)."""
    path = Path(path)
    if is_sink(path):
        return path
    if path.is_dir():
        raise InvalidInputError(f"{path}: is a folder, expected a file name")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InvalidInputError(f"{path}: the folder {folder} does not exist")
    check_output_dir(folder, create=False)
    return path


def read_bytes(path, what: str = "file", limit: int | None = None, *, regular: bool = False,
               text: bool = False) -> bytes:
    """The bytes of a file (or of a pipe or device), at most ``limit`` (default
    :data:`MAX_FILE_BYTES`): a regular file's size is checked before a byte is read, anything else
    is read in 1 MiB blocks up to one byte past the limit.

    ``regular`` refuses anything but a regular file (a FIFO would block, a device never end):
    for the files homog keeps itself and those a manifest lists. ``text`` stops at the first
    block holding a NUL byte, which no text homog reads contains (``/dev/zero`` is refused at
    once, not after the limit).

    Raises
    ------
    InvalidInputError
        Naming the file: missing, a folder, unreadable, larger than the limit, not a regular file
        (``regular``), or holding a NUL byte (``text``).
    """
    import stat

    limit = MAX_FILE_BYTES if limit is None else int(limit)
    path = Path(path)
    try:
        st = path.stat()
        if stat.S_ISDIR(st.st_mode):
            raise InvalidInputError(f"{path}: is a folder, expected a {what}")
        if regular and not stat.S_ISREG(st.st_mode):
            raise InvalidInputError(f"{path}: is not a regular file (a FIFO or a device?), expected a {what}")
        if stat.S_ISREG(st.st_mode) and st.st_size > limit:
            raise InvalidInputError(f"{path}: {st.st_size} bytes is more than the {limit} bytes homog reads at most")
        parts, n = [], 0
        with open(path, "rb") as fh:
            while n <= limit:
                block = fh.read(min(1 << 20, limit + 1 - n))
                if not block:
                    break
                if text and b"\0" in block:
                    raise InvalidInputError(f"{path}: holds a NUL byte; expected a {what} (text)")
                parts.append(block)
                n += len(block)
        data = b"".join(parts)
    except FileNotFoundError as exc:
        raise InvalidInputError(f"{path}: no such {what}") from exc
    except IsADirectoryError as exc:
        raise InvalidInputError(f"{path}: is a folder, expected a {what}") from exc
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from exc
    if len(data) > limit:
        raise InvalidInputError(f"{path}: more than the {limit} bytes homog reads at most")
    return data


def read_text(path, what: str = "file", *, errors: str = "strict", limit: int | None = None,
              regular: bool = False) -> str:
    """A UTF-8 text file (:func:`read_bytes` with ``text``, capped), or InvalidInputError naming it.

    Raises
    ------
    InvalidInputError
        As :func:`read_bytes`, or text that is not UTF-8 (with ``errors="strict"``).
    """
    data = read_bytes(path, what, limit, regular=regular, text=True)
    try:
        # A byte-order mark (Windows editors, spreadsheets) is not part of the text.
        return data.decode("utf-8-sig", errors=errors)
    except UnicodeDecodeError as exc:
        raise InvalidInputError(f"{path}: the {what} is not UTF-8 text ({exc})") from exc


def make_dir(path) -> Path:
    """Create the folder ``path`` (and its parents) if it is missing; return it.

    Raises
    ------
    InvalidInputError
        If it cannot be created, or a file of that name is in the way.
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError as exc:
        raise InvalidInputError(f"{path}: exists and is not a folder") from exc
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot create the folder ({exc.strerror or exc})") from exc
    return path


def own_dir(path, what: str = "folder") -> Path:
    """A folder homog writes into and deletes its own files from: created if missing, refused when
    the name is a symbolic link (whose target, a user's folder, homog would write into) or a file.

    Raises
    ------
    InvalidInputError
        A link, a file in the way, or a folder that cannot be created.
    """
    path = Path(path)
    if path.is_symlink():
        raise InvalidInputError(f"{path}: is a symbolic link; homog writes its {what} only into a folder of its own "
                                "(remove the link, or choose another output name)")
    return make_dir(path)


def file_digest(path) -> str:
    """SHA-256 of a file's bytes, read in 1 MiB blocks; ``"unreadable"`` when it cannot be read."""
    import hashlib

    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except OSError:
        return "unreadable"
    return h.hexdigest()


def tree_digest(folder, suffixes: tuple[str, ...]) -> str:
    """SHA-256 over the relative paths and bytes of the files under ``folder`` whose names end in
    one of ``suffixes``, in sorted order: a digest that changes when any of them does."""
    import hashlib

    root = Path(folder)
    h = hashlib.sha256()
    for p in sorted(q for q in root.rglob("*") if q.is_file() and q.name.endswith(suffixes)
                    and "__pycache__" not in q.parts):
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        h.update(p.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


def remove_file(path) -> None:
    """Delete a file if it exists.

    Raises
    ------
    InvalidInputError
        If it exists and cannot be deleted.
    """
    try:
        Path(path).unlink(missing_ok=True)
    except OSError as exc:
        raise InvalidInputError(f"{path}: cannot delete ({exc.strerror or exc})") from exc


def read_stdin_text(what: str = "input") -> str:
    """Standard input as UTF-8 text, read in chunks up to :data:`MAX_FILE_BYTES`, and refused as
    soon as a chunk shows binary data (a NUL byte: ``< /dev/zero``, an image piped by mistake).

    Raises
    ------
    InvalidInputError
        More than the limit, binary data, or text that is not UTF-8.
    """
    import sys

    chunks, total = [], 0
    stream = sys.stdin.buffer
    while True:
        chunk = stream.read(1 << 20)
        if not chunk:
            break
        nul = chunk.find(b"\x00")
        if nul >= 0:
            raise InvalidInputError(f"stdin: binary data (a NUL byte after {total + nul} bytes); "
                                    f"expected the {what} as text")
        total += len(chunk)
        if total > MAX_FILE_BYTES:
            raise InvalidInputError(f"stdin: more than the {MAX_FILE_BYTES} bytes homog reads at most")
        chunks.append(chunk)
    try:
        return b"".join(chunks).decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidInputError(f"stdin: the {what} is not UTF-8 text ({exc})") from exc


def _np_load(path, what: str = "file"):
    """``numpy.load`` without pickles, its failures as InvalidInputError naming the file; the
    header's shape is checked against the file's size before anything is allocated."""
    import numpy as np

    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            else:  # a later format: np.load checks it
                shape, dtype = (), np.dtype(np.uint8)
            offset = fh.tell()
        size = os.path.getsize(path)
    except FileNotFoundError as exc:
        raise InvalidInputError(f"{path}: no such {what}") from exc
    except (OSError, ValueError) as exc:
        raise InvalidInputError(f"{path}: not a readable .npy array without pickles ({exc})") from exc
    declared = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if declared > size - offset:
        raise InvalidInputError(f"{path}: the header declares an array of shape {tuple(shape)} ({declared} bytes) "
                                f"but the file holds {size - offset} bytes after it: truncated or corrupt")
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError as exc:
        raise InvalidInputError(f"{path}: no such {what}") from exc
    except (OSError, ValueError) as exc:
        raise InvalidInputError(f"{path}: not a readable .npy array without pickles ({exc})") from exc


def _npy_bytes(arr) -> bytes:
    """An array as the bytes of a ``.npy`` file (no pickles)."""
    import io

    import numpy as np

    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()
