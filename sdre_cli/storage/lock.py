"""One writer per directory: an ``fcntl.flock`` on ``DIR/.sdre.lock``, and signals held for a commit.

Only :mod:`sdre_cli.storage.directory` (the door every write goes through) and the
readers of a study use this module.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

from sdre_cli.errors import StorageError

LOCK = ".sdre.lock"


class DirectoryLock:
    """An ``fcntl.flock`` on ``DIR/.sdre.lock``: exclusive for a writer (its PID inside), shared for a reader.

    Never waits: a held lock is refused at once with a one-line
    :class:`StorageError`. A reader of a directory it cannot write (read-only
    results) proceeds without a lock. The lock file is opened with
    ``O_NOFOLLOW``: a symbolic link in its place is refused, never followed
    (truncating the PID would otherwise truncate whatever the link points to).
    """

    def __init__(self, path: Path, exclusive: bool, what: str):
        self.path = Path(path)
        self.exclusive = exclusive
        self.what = what
        self.fd: int | None = None
        self.created = False

    def __enter__(self) -> DirectoryLock:
        lock = self.path / LOCK
        self.created = not lock.exists() and not lock.is_symlink()
        if lock.is_symlink() or (lock.exists() and not lock.is_file()):
            raise StorageError(f"{lock}: is not sdre's lock file (a link or not a regular file); refusing to use it")
        try:
            self.fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise StorageError(f"{lock}: is a symbolic link, not sdre's lock file; refusing to use it") from None
            if self.exclusive:
                raise StorageError(f"{self.path}: cannot write here: {exc.strerror}") from None
            try:  # a read-only study: lock if a lock file is there, else go on without
                self.fd = os.open(lock, os.O_RDONLY | os.O_NOFOLLOW)
            except OSError:
                return self
        try:
            fcntl.flock(self.fd, (fcntl.LOCK_EX if self.exclusive else fcntl.LOCK_SH) | fcntl.LOCK_NB)
        except OSError as exc:
            holder = self._holder()
            os.close(self.fd)
            self.fd = None
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise StorageError(f"{self.path}: cannot lock {LOCK}: {exc.strerror}") from None
            who = f"sdre process {holder}" if holder else "another sdre process (a report reading it)"
            raise StorageError(f"{self.path}: in use by {who}; wait for it to finish, {self.what}") from None
        try:
            same = os.fstat(self.fd).st_ino == os.stat(lock, follow_symlinks=False).st_ino
        except OSError:
            same = False
        if not same:  # the lock file was removed (with its directory) while we opened it
            os.close(self.fd)
            self.fd = None
            raise StorageError(f"{self.path}: in use by another sdre process; wait for it to finish, {self.what}")
        if self.exclusive:
            os.ftruncate(self.fd, 0)
            os.pwrite(self.fd, f"{os.getpid()}\n".encode(), 0)
        return self

    def _holder(self) -> str:
        try:
            text = os.pread(self.fd, 32, 0).decode().strip()
        except (OSError, UnicodeDecodeError):
            return ""
        if not text.isdigit():
            return ""
        return text if pid_alive(int(text)) else ""  # a writer killed outright leaves its PID behind

    def __exit__(self, *exc) -> None:
        if self.fd is None:
            return
        with contextlib.suppress(OSError):
            if self.exclusive:
                os.ftruncate(self.fd, 0)
            if exc and exc[0] is not None and self.created:
                # A refused or failed command leaves the directory as it found it: the lock file it
                # made goes again, once no one else holds it (then no one can be waiting on it).
                fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                os.unlink(self.path / LOCK)
        os.close(self.fd)
        self.fd = None


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists (another user's counts as alive)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


@contextlib.contextmanager
def signals_held() -> Iterator[None]:
    """Defer SIGINT and SIGTERM until the block ends (main thread only).

    A handler records the signal and it is raised again after the block. (A
    thread signal mask would not do: the signal goes to any thread that does
    not block it, and Python then interrupts the main thread anyway.)
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    held = (signal.SIGINT, signal.SIGTERM)
    old = {sig: signal.signal(sig, lambda signum, frame: pending.append(signum)) for sig in held}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        for sig in pending:
            signal.raise_signal(sig)
