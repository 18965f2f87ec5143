"""One job per output folder: an advisory lock held while a command writes into a folder.

Contract: ``with folder_lock(path):`` holds an exclusive ``flock`` on the folder itself (its
directory descriptor, so no file is added to it) until the block ends. A second process that
asks for the same folder gets :class:`FolderBusyError` at once, instead of both writing
checkpoints and trajectories into it: a resumable job rerun while the first is still running
(a second terminal, a job that did not die on Ctrl-C) would otherwise resume from the same
checkpoint and overwrite the other's files. The lock dies with its process (``kill -9``
included), so a crashed run never leaves a stale lock. Where ``fcntl`` is missing
(Windows), no lock is taken.
"""

from __future__ import annotations

import contextlib
import os

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None


class FolderBusyError(FileExistsError):
    """Another process holds the output folder's lock."""


@contextlib.contextmanager
def folder_lock(path):
    """Hold the lock of the existing folder ``path`` for the duration of the block."""
    if fcntl is None:
        yield
        return
    fd = os.open(os.fspath(path), os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderBusyError(
                f"output folder '{os.fspath(path)}' is in use by another jaxdem process "
                "(it holds the folder's lock): wait for it to finish or stop it, then rerun to resume"
            ) from None
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


__all__ = ["FolderBusyError", "folder_lock"]
