"""What a job keeps in its folder while it runs: an append-only log of whole lines (a batch's
results) and the folder's lock, neither opened through a symbolic link."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from ..errors import InvalidInputError

__all__ = ["AppendLog", "FolderLock"]


def _open_own(path: Path, flags: int, not_regular: str) -> int:
    """A descriptor of ``path`` (created 0o644 when missing), never through a symbolic link (a
    link planted in homog's place would have it write to a user's file) and only of a regular
    file (a FIFO or a device under the name): ``InvalidInputError`` saying ``not_regular``
    otherwise; ``OSError`` (ELOOP for a link) for the caller to word."""
    fd = os.open(path, flags | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise InvalidInputError(f"{path}: {not_regular}")
    return fd


class AppendLog:
    """A text file that grows by whole lines: each :meth:`write` appends one line, flushed and
    synced to disk before it returns, so that an interrupted run leaves only complete lines.

    Raises
    ------
    InvalidInputError
        The file cannot be opened for appending (on construction).
    """

    def __init__(self, path):
        self.path = Path(path)
        try:
            # Unbuffered bytes: a line goes to the file in one write, and a failed one can be cut
            # back (below) without a buffer that would try to write it again at close.
            self._fd = _open_own(self.path, os.O_WRONLY | os.O_APPEND,
                                 "is not a regular file; homog keeps its results in one (remove it)")
        except OSError as exc:
            raise InvalidInputError(f"{self.path}: cannot open for writing ({exc.strerror or exc}; a symbolic link "
                                    "or a FIFO in homog's place?)") from exc

    def write(self, line: str) -> None:
        """Append ``line`` (without its newline), whole or not at all: when the disk refuses part
        of it (full, a quota, ``ulimit -f``), what was written of it is cut off again.

        Raises
        ------
        OSError
            From the disk (full, gone): the caller decides what it means; the file then ends on
            the last complete line.
        """
        data = (line + "\n").encode("utf-8")
        start = os.lseek(self._fd, 0, os.SEEK_END)
        try:
            view = memoryview(data)
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
            os.fsync(self._fd)
        except OSError:
            try:
                os.ftruncate(self._fd, start)
            except OSError:  # pragma: no cover - a device that refuses even that
                pass
            raise

    def close(self) -> None:
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError:  # every line written before is already synced
                pass
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class FolderLock:
    """An exclusive lock on a folder for the life of a job (``flock`` on ``folder/.homog.lock``,
    which records the holder's pid): a second job on the same folder is refused at once, and the
    lock goes with the process however it ends (the kernel releases it).

    Raises
    ------
    InvalidInputError
        On entry, when another process holds it (naming its pid) or the lock file cannot be made.
    """

    NAME = ".homog.lock"

    def __init__(self, folder, what: str = "a homog job"):
        self.path = Path(folder) / self.NAME
        self.what = what
        self._fd = None

    def __enter__(self):
        import fcntl

        import errno

        try:
            fd = _open_own(self.path, os.O_RDWR, "is not a regular file, not homog's lock file; remove it")
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise InvalidInputError(f"{self.path}: is a symbolic link, not homog's lock file; remove it") from exc
            raise InvalidInputError(f"{self.path}: cannot create the lock file ({exc.strerror or exc})") from exc
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            try:
                holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            except OSError:
                holder = "unknown"
            os.close(fd)
            raise InvalidInputError(f"{self.path.parent}: {self.what} (pid {holder}) is writing here; wait for it to "
                                    "finish or use another folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc):
        if self._fd is not None:
            try:
                os.ftruncate(self._fd, 0)
                os.close(self._fd)
            except OSError:
                pass
            self._fd = None
