"""Files replaced whole: a reader sees the previous version or the new one, never half of one.

The new bytes go to a temporary file next to the target (same directory, so the same file
system, which ``os.replace`` needs to be atomic), are fsynced, and the temporary file is then
renamed over the target. A crash or an exception mid-write leaves the previous file as it was;
an exception also removes the temporary file. The temporary name carries the process id, so
two processes writing the same target do not write into each other's temporary file.

Permissions: the file is created by ``open`` as any other (mode 0666 less the umask) and keeps
that mode through the rename. Files that must be private from their first byte (the secure
profile's keys, the endpoint file) are not written here: they are created with ``os.open``
and mode 0600 by the launcher.
"""
from __future__ import annotations

import contextlib
import os
from typing import IO, Iterator


def temporary_name(path: str) -> str:
    return f"{path}.tmp-{os.getpid()}"


@contextlib.contextmanager
def atomic_path(path: str) -> Iterator[str]:
    """A temporary path for a writer that wants a file name, not a file object (``torch.save``
    names the records of its archive after the file it is given). Whatever was written there
    replaces ``path`` when the block ends without an exception."""
    tmp = temporary_name(path)
    try:
        yield tmp
        with open(tmp, "rb") as f:  # fsync through any descriptor flushes the file's data
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


@contextlib.contextmanager
def atomic_write(path: str, mode: str = "wb") -> Iterator[IO]:
    """A file opened with ``mode`` (``"wb"`` or ``"w"``) whose contents replace ``path`` when
    the block ends without an exception."""
    with atomic_path(path) as tmp:
        with open(tmp, mode) as f:
            yield f
