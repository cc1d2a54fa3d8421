"""An exclusive lock on an open file, on every platform: flock on POSIX, msvcrt.locking on Windows.

Both locks belong to the open file, not to the process: a second open of the
same file, in this process or another, is refused while the first holds it,
and closing the file (or the process ending, however it ends) releases it.
"""

from __future__ import annotations

import errno
import sys
from typing import IO

__all__ = ["release", "try_lock"]

if sys.platform == "win32":
    import msvcrt

    def try_lock(handle: IO[bytes]) -> bool:
        """Lock the file open in ``handle`` without waiting: True when this handle now holds it, False when another
        does. OSError where the file system cannot lock."""
        handle.seek(0)  # every holder locks the same byte: the first (a lock may lie past the end of a file)
        try:
            msvcrt.locking(handle.fileno(), msvcrt.LK_NBLCK, 1)
        except OSError as error:
            if error.errno in (errno.EACCES, errno.EDEADLOCK):
                return False
            raise
        return True

    def release(handle: IO[bytes]) -> None:
        """Unlock and close ``handle`` (Windows asks for the unlock before the close: a lock left to the close is
        released only when the system gets round to it)."""
        handle.seek(0)
        msvcrt.locking(handle.fileno(), msvcrt.LK_UNLCK, 1)
        handle.close()

else:
    import fcntl

    def try_lock(handle: IO[bytes]) -> bool:
        """Lock the file open in ``handle`` without waiting: True when this handle now holds it, False when another
        does. OSError where the file system cannot lock (ENOLCK: NFS without a lock daemon; some FUSE systems)."""
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        return True

    def release(handle: IO[bytes]) -> None:
        """Unlock and close ``handle`` (closing the file releases its flock)."""
        handle.close()
