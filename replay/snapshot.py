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
"""
from __future__ import annotations

import os
import zipfile

import numpy as np

FILE = "replay-snapshot.npz"
FORMAT = 1


def save(path: str, arrays: dict[str, np.ndarray], contract: str) -> int:
    """Write a snapshot atomically; returns its size in bytes."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            np.savez(f, format=np.int64(FORMAT), contract=np.array(contract), **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)  # the previous snapshot stays as it was
        raise
    return os.path.getsize(path)


def load(path: str, contract: str) -> dict[str, np.ndarray] | None:
    """The arrays of a snapshot, or None if there is none. Raises ValueError when the file
    is unreadable or was made under another data contract or format."""
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise ValueError(f"replay snapshot {path} cannot be read: {error}") from None
    if int(arrays.pop("format", -1)) != FORMAT:
        raise ValueError(f"replay snapshot {path} has another format")
    found = str(arrays.pop("contract", ""))
    if found != contract:
        raise ValueError(f"replay snapshot {path} holds transitions of contract {found!r}, this run's is {contract!r}")
    return arrays
