"""Checkpoints: written atomically, read back without unpickling code.

A checkpoint is a dict of tensors, plain numbers and strings saved with ``torch.save`` to a
temporary file that is then renamed over the target, so a crash never leaves half a file.
They are loaded with ``torch.load(weights_only=True)``, which refuses anything but tensors
and plain containers. A saved file is a zip archive with a CRC-32 per record, which
``torch.load`` does not check (a bit flipped on disk inside a tensor loads as another number,
silently): ``load`` checks them first.

A saved agent (``SavedAgent``: the evaluator's ``best.pt`` and ``final.pt``) is written with
``save_agent`` and read with ``load_agent``, which also reads the agent in a learner checkpoint.
"""
from __future__ import annotations

import dataclasses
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


@dataclasses.dataclass(frozen=True)
class SavedAgent:
    """An agent as saved to act again: the evaluator keeps the best tested one in
    ``<run-dir>/best.pt`` and the final epoch's in ``final.pt``. A learner checkpoint
    (``checkpoints/learner-*.pt``) holds one too, untested (no ``epoch``, ``SR``, ``OR``),
    beside the learner's own state (target network, optimizer, update count)."""

    online: dict  # the Q network's weights, its state_dict (parameter name -> tensor)
    arch: str  # the network's architecture (``net.arch``): only a network of the same one loads them
    config: str | None  # the TrainConfig it trained with (TrainConfig.to_json()); None where not saved
    version: int = 0  # the learner's weight version these weights are
    epoch: int | None = None  # the test epoch that tested them (None: never tested)
    env_steps: int = 0  # the run's environment steps at that test epoch (0 where not recorded)
    SR: float | None = None  # that test epoch's strict SR (common/results.py)
    OR: float | None = None  # its overlap ratio (0.0 where the task measures none)

    _TYPES = {"version": int, "epoch": (int, type(None)), "env_steps": int, "SR": (float, int, type(None)),
              "OR": (float, int, type(None)), "config": (str, type(None))}

    def to_state(self) -> dict:
        """The dict ``torch.save`` writes (plain tensors, numbers and strings; no field left None)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) is not None}

    @classmethod
    def from_state(cls, state, path: str) -> "SavedAgent":
        """The saved agent in a loaded file's dict; ValueError naming ``path`` when it holds none."""
        if not isinstance(state, dict) or not isinstance(state.get("online"), dict) or not state["online"]:
            raise ValueError(f"{path} is not a saved agent (it holds no 'online' network)")
        if not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state["online"].items()):
            raise ValueError(f"{path} is not a saved agent (its 'online' network is not a map of names to tensors)")
        if not isinstance(state.get("arch"), str):
            raise ValueError(f"{path} is not a saved agent (it names no network architecture, 'arch')")
        fields = {f.name: state[f.name] for f in dataclasses.fields(cls) if f.name in state}
        for name, types in cls._TYPES.items():
            if name in fields and (isinstance(fields[name], bool) or not isinstance(fields[name], types)):
                raise ValueError(f"{path} is not a saved agent (its {name!r} is a {type(fields[name]).__name__})")
        fields.setdefault("config", None)
        return cls(**fields)


def save_agent(path: str, agent: SavedAgent) -> None:
    """Write ``agent`` to ``path`` atomically (a reader sees the previous file or this one)."""
    save_atomic(path, agent.to_state())


def load_agent(path: str, device="cpu") -> SavedAgent:
    """The saved agent in ``path`` (``best.pt``, ``final.pt`` or a learner checkpoint).
    FileNotFoundError when there is no such file; ValueError naming the file when it is damaged
    or holds no saved agent of this project."""
    return SavedAgent.from_state(load(path, device), path)


def load_initial_weights(path: str, net) -> None:
    """Start ``net`` from the online network of a saved agent (``best.pt``, ``final.pt`` or a
    learner checkpoint): the ``init_weights`` of a run. ValueError naming the file and what is
    wrong with it: missing, not a saved agent of this project, or another network."""
    if not os.path.isfile(path):
        raise ValueError(f"init_weights {path!r}: no such file (give a best.pt, final.pt or learner checkpoint)")
    try:
        agent = load_agent(path)
    except Exception as error:  # anything torch refuses to read as plain tensors
        raise ValueError(f"init_weights {path!r}: {error}") from None
    if agent.arch != net.arch:
        raise ValueError(f"init_weights {path!r} holds a {agent.arch} network, this run builds a {net.arch} "
                         "(agent, network, hidden, pool, egocentric, remaining_goal and image size must match)")
    net.load_state_dict(agent.online)
