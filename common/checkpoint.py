"""Checkpoints: written atomically, read back without unpickling code.

A checkpoint is a dict of tensors, plain numbers and strings saved with ``torch.save`` to a
temporary file that is then renamed over the target, so a crash never leaves half a file.
They are loaded with ``torch.load(weights_only=True)``, which refuses anything but tensors
and plain containers. A saved file is a zip archive with a CRC-32 per record, which
``torch.load`` does not check (a bit flipped on disk inside a tensor loads as another number,
silently): ``load`` checks them first.
"""
from __future__ import annotations

import glob
import os
import re
import zipfile

import torch

from common.files import atomic_path

PATTERN = "learner-{:09d}.pt"


def save_atomic(path: str, state: dict) -> None:
    with atomic_path(path) as tmp:  # a file name, not a file object: torch names the archive's records after it
        torch.save(state, tmp)


class DamagedFile(Exception):
    """A saved file whose bytes changed after it was written."""


def _check_records(path: str) -> None:
    """Every record of a saved file (a zip archive, as ``torch.save`` writes) against its
    CRC-32; a file that is no zip archive at all is left to ``torch.load`` to refuse."""
    if not zipfile.is_zipfile(path):
        return
    with zipfile.ZipFile(path) as archive:
        bad = archive.testzip()
    if bad is not None:
        raise DamagedFile(f"its record {bad!r} does not match its checksum (bytes changed on disk)")


def load(path: str, device="cpu") -> dict:
    """A saved state; ValueError when the file is not one (damaged, cut short, or something
    else: torch's own message would advise loading it with code execution allowed, which a
    file of unknown origin must never be)."""
    try:
        _check_records(path)
        return torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise
    except DamagedFile as error:
        raise ValueError(f"{path} is damaged: {error}") from None
    except Exception as error:
        raise ValueError(f"{path} is not a saved agent or checkpoint of this project (torch cannot read it as "
                         f"plain tensors: {type(error).__name__})") from None


def save_checkpoint(directory: str, updates: int, state: dict, keep: int = 3) -> str:
    os.makedirs(directory, exist_ok=True)
    path = os.path.join(directory, PATTERN.format(updates))
    save_atomic(path, state)
    for old in list_checkpoints(directory)[:-keep]:
        os.remove(old)
    return path


def list_checkpoints(directory: str) -> list[str]:
    paths = glob.glob(os.path.join(directory, "learner-*.pt"))
    return sorted(p for p in paths if re.fullmatch(r"learner-\d{9}\.pt", os.path.basename(p)))


def newest_checkpoint(directory: str) -> str | None:
    paths = list_checkpoints(directory)
    return paths[-1] if paths else None


def newest_readable(directory: str, device="cpu", log=None) -> tuple[str | None, dict | None, list[str]]:
    """The newest checkpoint that loads: (its path, its state, the newer ones that did not).
    A checkpoint cut short or damaged on disk is passed over (and named through ``log``, a
    logger), so a learner resumes from the one before instead of failing at every restart."""
    unreadable = []
    for path in reversed(list_checkpoints(directory)):
        try:
            return path, load(path, device), unreadable
        except Exception as error:  # torch raises several types for a damaged file
            unreadable.append(path)
            if log is not None:
                log.warning("checkpoint %s is unreadable (%s: %s); trying the one before",
                            path, type(error).__name__, str(error)[:200])
    return None, None, unreadable


def load_initial_weights(path: str, net) -> None:
    """Start ``net`` from the online network of a saved agent (``best.pt``, ``final.pt`` or a
    learner checkpoint): the ``init_weights`` of a run. ValueError naming the file and what is
    wrong with it: missing, not a saved agent of this project, or another network."""
    if not os.path.isfile(path):
        raise ValueError(f"init_weights {path!r}: no such file (give a best.pt, final.pt or learner checkpoint)")
    try:
        state = load(path)
    except Exception as error:  # anything torch refuses to read as plain tensors
        raise ValueError(f"init_weights {path!r}: {error}") from None
    if not isinstance(state, dict) or not isinstance(state.get("online"), dict):
        raise ValueError(f"init_weights {path!r} is not a saved agent: it holds no 'online' network")
    if state.get("arch") != net.arch:
        raise ValueError(f"init_weights {path!r} holds a {state.get('arch')} network, this run builds a {net.arch} "
                         "(agent, network, hidden, pool, egocentric, remaining_goal and image size must match)")
    net.load_state_dict(state["online"])
