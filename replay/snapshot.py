"""Replay snapshots: the buffer and the run's counters, on disk, to survive a restart.

What a snapshot holds. Every stored transition and frame, the buffer's counters (transitions
and frames ever written, episodes completed, environment steps) and the rate limiter's
inserts and samples: the counters are the run's clock (budget, epoch boundaries and epsilon
follow ``env_steps``), so a restarted replay server carries the run on from where the
snapshot left it instead of from zero. Open episodes are not kept: after a restart, the next
chunks of an episode in progress are refused as orphans and that actor's next episode goes
in as usual.

What can be lost. What was inserted after the last snapshot: at most ``replay_snapshot_every``
seconds of transitions (the clock steps back by as much, and the actors redo those steps).
A snapshot is written every ``replay_snapshot_every`` seconds and when the server stops.

Format. One uncompressed ``.npz`` of plain arrays (no pickle: loaded with
``allow_pickle=False``), written to a temporary file, fsynced and renamed over the previous
one, so a crash mid-write leaves the previous snapshot intact (as Reverb's checkpoints and
this project's learner checkpoints do). ``contract`` records the data contract the
transitions were made under; a snapshot of another contract is refused, not mixed in.
``members`` names every array the file holds (format 2): a zip archive's own directory can
lose entries to a flipped bit in its count and still read, and the zip's CRC-32s catch
changed bytes only in the entries that remain. A file that is damaged, cut short or lacks an
array is refused with ``ValueError`` naming it (the replay server then stops for good: a
restart would meet the same file).
"""
from __future__ import annotations

import os

import numpy as np

from common.files import atomic_write

FILE = "replay-snapshot.npz"
FORMAT = 2  # 1: without ``members`` (still read)
READABLE_FORMATS = (1, 2)


def save(path: str, arrays: dict[str, np.ndarray], contract: str) -> int:
    """Write a snapshot atomically; returns its size in bytes."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with atomic_write(path) as f:  # on an exception, the previous snapshot stays as it was
        members = np.array(sorted(["format", "contract", *arrays]))
        np.savez(f, format=np.int64(FORMAT), contract=np.array(contract), members=members, **arrays)
    return os.path.getsize(path)


def load(path: str, contract: str) -> dict[str, np.ndarray] | None:
    """The arrays of a snapshot, or None if there is none. Raises ValueError when the file
    is unreadable or was made under another data contract or format."""
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except Exception as error:  # zipfile and numpy raise many types for a damaged file (even RuntimeError)
        raise ValueError(f"replay snapshot {path} cannot be read ({type(error).__name__}: {error})") from None
    try:
        fmt = int(arrays.pop("format", -1))
        members = [str(name) for name in arrays.pop("members", np.array([], str)).reshape(-1)]
        found = str(arrays.pop("contract", ""))
    except (TypeError, ValueError) as error:
        raise ValueError(f"replay snapshot {path} cannot be read ({type(error).__name__}: {error})") from None
    if fmt not in READABLE_FORMATS:
        raise ValueError(f"replay snapshot {path} has another format")
    missing = sorted(set(members) - {"format", "contract"} - set(arrays))
    if fmt >= 2 and (not members or missing):
        raise ValueError(f"replay snapshot {path} is damaged: it lacks {', '.join(missing) or 'its list of arrays'}")
    if found != contract:
        raise ValueError(f"replay snapshot {path} holds transitions of contract {found!r}, this run's is {contract!r}")
    return arrays
