"""Checkpoints: everything a run needs to continue as if it had never stopped.

A checkpoint is a folder ``checkpoints/episode-NNNNNN`` of the run folder:

- ``agent.pt``: networks, targets and both optimizers, plus torch's RNG state,
  as tensors in containers (read back with ``torch.load(weights_only=True)``,
  which refuses anything else, so loading never runs code from the file);
- ``buffer.bin``: the replay buffer in its own format (docs/design/buffer-format.md);
  a distributed run writes one file per replay shard instead,
  ``buffer-shard00.bin``, ``buffer-shard01.bin``, ...;
- ``state.json``: the config, the step and episode counters (a distributed run
  adds the learner's), the numpy RNG states (environment, exploration noise,
  random actions; a distributed run's learner and actors) and the size and
  SHA-256 of every other file.

It is written under a temporary name and renamed when complete, so a crash
while writing leaves the previous checkpoints as they were; a file that was
truncated or altered afterwards fails its checksum, and resuming or evaluating
falls back to the newest checkpoint that is intact (:func:`read_newest_intact`).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import torch

from ._files import atomic_write, set_default_mode
from .buffers import (
    AnyBuffer,
    BufferFileError,
    PrioritizedReplayBuffer,
    RankPrioritizedReplayBuffer,
    ReplayBuffer,
    load_buffer,
)
from .config import Config

__all__ = ["Checkpoint", "CheckpointError", "CheckpointHeader", "latest_checkpoint", "newest_header",
           "read_agent_state", "read_checkpoint", "read_newest_intact", "set_aside_after", "shard_file",
           "write_checkpoint"]

FORMAT_VERSION = 1
_NAME = re.compile(r"^episode-(\d{6,})$")
_SKIPPED_PREFIX = "skipped-"
_TEMPORARY_PREFIX = ".partial-"
_log = logging.getLogger("pe_ddpg")
_Read = TypeVar("_Read")


@dataclass(frozen=True)
class CheckpointHeader:
    """What a checkpoint's state.json says of the run that wrote it, read without its other files."""

    path: Path
    config: Config
    episodes_done: int
    total_steps: int


def newest_header(folder: Path) -> CheckpointHeader | None:
    """The header of the newest complete checkpoint in ``folder`` whose state.json reads (its files unverified: a
    resume that finds them corrupt falls back to an older checkpoint); None when there is none."""
    for path in _complete_newest_first(folder):
        try:
            manifest = json.loads((path / "state.json").read_text())
            return CheckpointHeader(path, Config.from_dict(manifest["config"]), int(manifest["episodes_done"]),
                                    int(manifest["total_steps"]))
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return None


def shard_file(index: int) -> str:
    """The name of replay shard ``index``'s buffer in a distributed run's checkpoint."""
    return f"buffer-shard{index:02d}.bin"


class CheckpointError(ValueError):
    """A checkpoint that is incomplete, corrupt, or of another kind of run."""


@dataclass
class Checkpoint:
    """A checkpoint read back; see the module docstring for what each part is."""

    path: Path
    config: Config
    episodes_done: int
    total_steps: int
    agent_state: dict[str, Any]
    torch_rng: torch.Tensor
    rng_states: dict[str, Any]
    buffers: list[AnyBuffer]
    """The replay buffer; a distributed run's shards, in order."""
    counters: dict[str, int] = field(default_factory=dict)
    """A distributed run's learner counters (updates, samples, inserts); empty for a single-process run."""

    @property
    def buffer(self) -> AnyBuffer:
        """The replay buffer of a single-process run."""
        if len(self.buffers) != 1:
            raise CheckpointError(f"{self.path}: holds {len(self.buffers)} replay shards, not one buffer")
        return self.buffers[0]


def write_checkpoint(folder: Path, *, config: Config, episodes_done: int, total_steps: int,
                     agent_state: dict[str, Any], buffer: AnyBuffer | Sequence[AnyBuffer],
                     rng_states: dict[str, Any], keep: int, counters: dict[str, int] | None = None) -> Path:
    """Write a checkpoint into ``folder`` and keep only the newest ``keep``.

    buffer: the replay buffer, or a distributed run's shards (a list, written one file each).
    """
    files: dict[str, AnyBuffer]
    if isinstance(buffer, PrioritizedReplayBuffer | RankPrioritizedReplayBuffer | ReplayBuffer):
        files = {"buffer.bin": buffer}
    else:
        files = {shard_file(index): shard for index, shard in enumerate(buffer)}
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / f"episode-{episodes_done:06d}"
    partial = Path(tempfile.mkdtemp(prefix=f"{_TEMPORARY_PREFIX}{final.name}-", dir=folder))
    try:
        set_default_mode(partial)
        payload = io.BytesIO()
        torch.save({"agent": agent_state, "torch_rng": torch.get_rng_state()}, payload)
        atomic_write(partial / "agent.pt", lambda handle: handle.write(payload.getbuffer()))
        for name, one in files.items():
            one.save(partial / name)
        manifest = {
            "format": FORMAT_VERSION,
            "config": config.to_dict(),
            "episodes_done": episodes_done,
            "total_steps": total_steps,
            "rng_states": rng_states,
            "files": {name: _describe(partial / name) for name in ("agent.pt", *files)},
        }
        if counters is not None:
            manifest["counters"] = counters
        atomic_write(partial / "state.json", lambda handle: handle.write(json.dumps(manifest, indent=1).encode()))
        if final.exists():
            shutil.rmtree(final)
        os.replace(partial, final)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    _prune(folder, keep)
    return final


def latest_checkpoint(folder: Path) -> Path | None:
    """The newest complete checkpoint in ``folder``, or None (complete: written to the end; not yet verified)."""
    return next(iter(_complete_newest_first(folder)), None)


def read_newest_intact(folder: Path, read: Callable[[Path], _Read]) -> _Read | None:
    """``read`` of the newest checkpoint in ``folder`` that reads back intact; None when there is none at all.

    A newer checkpoint that fails its checks (a truncated or altered file) is
    skipped for the one before it, and a warning on the ``pe_ddpg`` logger
    says, in one line, which were skipped and why. CheckpointError when every
    checkpoint fails.
    """
    skipped: list[str] = []
    for path in _complete_newest_first(folder):
        try:
            found = read(path)
        except CheckpointError as error:
            skipped.append(f"{path.name}: {str(error).removeprefix(f'{path}: ')}")
            continue
        if skipped:
            _log.warning("skipped checkpoint %s; using %s", "; ".join(skipped), path.name)
        return found
    if skipped:
        raise CheckpointError(f"no intact checkpoint in {folder}: " + "; ".join(skipped))
    return None


def read_checkpoint(path: Path) -> Checkpoint:
    """Read and verify a checkpoint folder; CheckpointError says what is wrong with a bad one."""
    manifest = _verified_manifest(path, None)
    tensors = _read_tensors(path / "agent.pt")
    try:
        buffers = [load_buffer(path / name) for name in _buffer_files(manifest)]
    except BufferFileError as error:
        raise CheckpointError(str(error)) from None
    return Checkpoint(path=path, config=Config.from_dict(manifest["config"]),
                      episodes_done=int(manifest["episodes_done"]), total_steps=int(manifest["total_steps"]),
                      agent_state=tensors["agent"], torch_rng=tensors["torch_rng"],
                      rng_states=manifest["rng_states"], buffers=buffers,
                      counters={key: int(value) for key, value in manifest.get("counters", {}).items()})


def _buffer_files(manifest: dict[str, Any]) -> list[str]:
    """buffer.bin, or the shard files in shard order; CheckpointError when the manifest lists neither."""
    names = set(manifest["files"])
    if "buffer.bin" in names:
        return ["buffer.bin"]
    shards = [shard_file(index) for index in range(len(names))]
    found = [name for name in shards if name in names]
    if not found or found != shards[:len(found)]:
        raise CheckpointError(f"state.json lists no replay buffer (files: {', '.join(sorted(names))})")
    return found


def read_agent_state(path: Path) -> tuple[Config, dict[str, Any]]:
    """The config and agent state of a checkpoint, or of a run folder's newest intact one, without the buffer."""
    if (path / "state.json").is_file():
        return _read_agent_state(path)
    found = read_newest_intact(path / "checkpoints", _read_agent_state)
    if found is None:
        raise CheckpointError(f"{path} is neither a checkpoint nor a run folder with checkpoints")
    return found


def set_aside_after(folder: Path, episodes_done: int) -> None:
    """Rename the checkpoints in ``folder`` written after episode ``episodes_done`` to ``skipped-episode-N``: a run
    resumed from there redoes those episodes, and they were skipped as unreadable (a newer one would have been
    resumed). Left in place they would count as the newest in the rotation and push out intact ones; renamed,
    they are out of it and still there to look at, until the run writes a checkpoint at or after them."""
    if not folder.is_dir():
        return
    for path in folder.iterdir():
        match = _NAME.match(path.name)
        if match and int(match.group(1)) > episodes_done:
            aside = path.with_name(f"{_SKIPPED_PREFIX}{path.name}")
            shutil.rmtree(aside, ignore_errors=True)
            path.rename(aside)


def _read_agent_state(path: Path) -> tuple[Config, dict[str, Any]]:
    manifest = _verified_manifest(path, ("agent.pt",))
    return Config.from_dict(manifest["config"]), _read_tensors(path / "agent.pt")["agent"]


def _complete_newest_first(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    complete = [path for path in folder.iterdir() if _NAME.match(path.name) and (path / "state.json").is_file()]
    return sorted(complete, key=lambda path: int(_NAME.match(path.name).group(1)), reverse=True)  # type: ignore[union-attr]


def _verified_manifest(path: Path, names: tuple[str, ...] | None) -> dict[str, Any]:
    """state.json, after checking that the named files (None: every file it lists) have the recorded sizes and
    checksums."""
    try:
        manifest: dict[str, Any] = json.loads((path / "state.json").read_text())
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{path}: cannot read state.json ({error})") from None
    if manifest.get("format") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {manifest.get('format')!r}, expected {FORMAT_VERSION}")
    for name in manifest["files"] if names is None else names:
        expected = manifest["files"][name]
        if not (path / name).is_file():
            raise CheckpointError(f"{path}: {name} is missing")
        found = _describe(path / name)
        if found != expected:
            raise CheckpointError(f"{path}: {name} is truncated or corrupt ({found['bytes']} bytes, "
                                  f"checksum {'matches' if found['sha256'] == expected['sha256'] else 'differs'}; "
                                  f"expected {expected['bytes']} bytes)")
    return manifest


def _read_tensors(path: Path) -> dict[str, Any]:
    try:
        tensors: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise CheckpointError(f"{path}: cannot be read ({type(error).__name__}: {error})") from None
    return tensors


def _describe(path: Path) -> dict[str, Any]:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for chunk in iter(lambda: handle.read(1 << 20), b""):
            digest.update(chunk)
    return {"bytes": path.stat().st_size, "sha256": digest.hexdigest()}


def _prune(folder: Path, keep: int) -> None:
    """Delete all but the newest ``keep`` checkpoints, the set-aside ones of episodes that have a new checkpoint
    at or after them (set_aside_after), and leftovers of interrupted writes."""
    checkpoints = sorted((p for p in folder.iterdir() if _NAME.match(p.name)),
                         key=lambda p: int(_NAME.match(p.name).group(1)))  # type: ignore[union-attr]
    for old in checkpoints[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    newest = int(_NAME.match(checkpoints[-1].name).group(1)) if checkpoints else 0  # type: ignore[union-attr]
    for aside in folder.glob(f"{_SKIPPED_PREFIX}episode-*"):
        match = _NAME.match(aside.name.removeprefix(_SKIPPED_PREFIX))
        if match and int(match.group(1)) <= newest:
            shutil.rmtree(aside, ignore_errors=True)
    for leftover in folder.glob(f"{_TEMPORARY_PREFIX}*"):
        shutil.rmtree(leftover, ignore_errors=True)
