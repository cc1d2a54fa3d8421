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
  random actions; a distributed run's learner and actors), the size and
  SHA-256 of every other file, and the SHA-256 of all of that (``sha256``).

It is written under a temporary name and renamed when complete, so a crash
while writing leaves the previous checkpoints as they were; a file that was
truncated or altered afterwards fails its checksum, and resuming or evaluating
falls back to the newest checkpoint that is intact (:func:`read_newest_intact`).
What a checksum cannot catch, a file rewritten with one that matches it, is
checked against what the writer writes: state.json field by field, agent.pt's
networks and optimizers against the networks its config makes, and the
buffers against that config and the networks. A checkpoint of format 1
(written before state.json had a checksum of its own) is read with the same
checks but that one.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import os
import pickle
import re
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch

from ._files import atomic_write, set_default_mode
from ._text import one_line
from .agent import Agent
from .buffers import (
    AnyBuffer,
    BufferFileError,
    PrioritizedReplayBuffer,
    RankPrioritizedReplayBuffer,
    ReplayBuffer,
    load_buffer,
    make_buffer,
)
from .config import Config, ConfigError
from .networks import Actor, Critic

__all__ = ["Checkpoint", "CheckpointError", "CheckpointHeader", "latest_checkpoint", "newest_header",
           "read_agent_state", "read_checkpoint", "read_newest_intact", "set_aside_after", "shard_file",
           "write_checkpoint"]

FORMAT_VERSION = 2
# Format 1: the same state.json without its own checksum.
_READABLE_FORMATS = (1, FORMAT_VERSION)
# Far above what any run writes (its config and RNG states); a larger state.json is not read into memory.
_MANIFEST_LIMIT = 16 << 20
_FILE = re.compile(r"^(agent\.pt|buffer\.bin|buffer-shard\d{2}\.bin)$")
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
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
            manifest, config = _manifest(path)
        except CheckpointError:
            continue
        return CheckpointHeader(path, config, manifest["episodes_done"], manifest["total_steps"])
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
        manifest["sha256"] = _digest_of(manifest)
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


def read_checkpoint(path: Path, *, sizes: Callable[[Config], tuple[int, int] | None] | None = None) -> Checkpoint:
    """Read and verify a checkpoint folder; CheckpointError says, on one line, what is wrong with a bad one.

    sizes: the observation and action sizes of the task a config names (such as :func:`pe_ddpg.envs.task_sizes`),
    which the checkpoint's agent and buffers must have for its config's task; None from it, or no ``sizes``,
    leaves them to agree with each other only.
    """
    manifest, config = _manifest(path)
    _verify_files(path, manifest, list(manifest["files"]))
    tensors = _read_tensors(path)
    obs_dim, act_dim = _check_agent(path, config, tensors["agent"], None if sizes is None else sizes(config))
    try:
        buffers = [load_buffer(path / name) for name in _buffer_files(manifest)]
    except BufferFileError as error:  # named as the checkpoint's other files are: "<checkpoint>: buffer.bin: ..."
        raise CheckpointError(f"{path}: {one_line(str(error).removeprefix(f'{path}{os.sep}'))}") from None
    _check_buffers(path, config, buffers, obs_dim, act_dim)
    _check_rng_states(path, manifest["rng_states"], distributed="buffer.bin" not in manifest["files"],
                      act_dim=act_dim)
    return Checkpoint(path=path, config=config, episodes_done=manifest["episodes_done"],
                      total_steps=manifest["total_steps"], agent_state=tensors["agent"],
                      torch_rng=tensors["torch_rng"], rng_states=manifest["rng_states"], buffers=buffers,
                      counters=dict(manifest.get("counters", {})))


def _buffer_files(manifest: dict[str, Any]) -> list[str]:
    """buffer.bin, or the shard files in shard order (the schema has checked that it lists one or the other)."""
    names = set(manifest["files"])
    return ["buffer.bin"] if "buffer.bin" in names else sorted(names - {"agent.pt"})


def read_agent_state(path: Path, *, sizes: Callable[[Config], tuple[int, int] | None] | None = None,
                     ) -> tuple[Config, dict[str, Any]]:
    """The config and agent state of a checkpoint, or of a run folder's newest intact one, without the buffer.

    sizes: as for :func:`read_checkpoint`.
    """
    if (path / "state.json").is_file():
        return _read_agent_state(path, sizes)
    found = read_newest_intact(path / "checkpoints", lambda checkpoint: _read_agent_state(checkpoint, sizes))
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


def _read_agent_state(path: Path, sizes: Callable[[Config], tuple[int, int] | None] | None,
                      ) -> tuple[Config, dict[str, Any]]:
    manifest, config = _manifest(path)
    _verify_files(path, manifest, ["agent.pt"])
    agent_state: dict[str, Any] = _read_tensors(path)["agent"]
    _check_agent(path, config, agent_state, None if sizes is None else sizes(config))
    return config, agent_state


def _complete_newest_first(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    complete = [path for path in folder.iterdir() if _NAME.match(path.name) and (path / "state.json").is_file()]
    return sorted(complete, key=lambda path: int(_NAME.match(path.name).group(1)), reverse=True)  # type: ignore[union-attr]


class _FieldError(Exception):
    """A part of state.json that is not as write_checkpoint writes it; the message names the part."""


def _manifest(path: Path) -> tuple[dict[str, Any], Config]:
    """The checkpoint ``path``'s state.json and its config, after checking its checksum (format 2) and that every
    field is what write_checkpoint writes; its other files unverified."""
    file = path / "state.json"
    try:
        size = file.stat().st_size
        if size > _MANIFEST_LIMIT:
            raise CheckpointError(f"{path}: state.json is {size:,} bytes, more than any checkpoint writes")
        manifest = json.loads(file.read_bytes())
        if not isinstance(manifest, dict):
            raise _FieldError(f"it holds a {type(manifest).__name__}, not a mapping")
        if type(manifest.get("format")) is not int or manifest["format"] not in _READABLE_FORMATS:
            raise CheckpointError(f"{path}: checkpoint format {one_line(repr(manifest.get('format')))}, expected "
                                  f"one of {', '.join(map(str, _READABLE_FORMATS))}")
        if manifest["format"] != 1 and manifest.get("sha256") != _digest_of(manifest):
            raise CheckpointError(f"{path}: state.json is corrupt (it does not match its own checksum)")
        _check_fields(manifest, "", _MANIFEST_FIELDS, {"counters": _counters, "sha256": _sha256}
                      if manifest["format"] != 1 else {"counters": _counters})
        config = Config.from_dict(manifest["config"])
    except CheckpointError:
        raise
    except RecursionError:
        raise CheckpointError(f"{path}: state.json is not one pe_ddpg wrote (nested too deeply)") from None
    except _FieldError as error:
        raise CheckpointError(f"{path}: state.json is not one pe_ddpg wrote ({error})") from None
    except (ConfigError, TypeError) as error:
        raise CheckpointError(f"{path}: state.json's config is not valid ({one_line(error)})") from None
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{path}: cannot read state.json ({one_line(error)})") from None
    return manifest, config


def _digest_of(manifest: dict[str, Any]) -> str:
    """The SHA-256 of state.json's content but its own checksum, in a canonical encoding (keys sorted, no spaces),
    which a read and a write of the same content give alike."""
    content = {key: value for key, value in manifest.items() if key != "sha256"}
    return hashlib.sha256(json.dumps(content, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


_Check = Callable[[Any, str], None]


def _check_fields(value: Any, where: str, required: Mapping[str, _Check], optional: Mapping[str, _Check]) -> None:
    """``value`` is a mapping with every key of ``required``, no key but those and ``optional``'s, and each value
    passing its check; ``where`` names it in the message."""
    if not isinstance(value, dict):
        raise _FieldError(f"{where or 'the document'} is a {type(value).__name__}, not a mapping")
    missing = [key for key in required if key not in value]
    unknown = [key for key in value if key not in required and key not in optional]
    if missing or unknown:
        raise _FieldError(f"{where or 'the document'} " + "; ".join(
            ([f"lacks {', '.join(map(repr, missing))}"] if missing else [])
            + ([f"has unknown {', '.join(one_line(repr(key), 60) for key in unknown)}"] if unknown else [])))
    for key, check in {**required, **optional}.items():
        if key in value:
            check(value[key], f"{where}.{key}" if where else key)


def _count(value: Any, where: str) -> None:
    if type(value) is not int or value < 0:
        raise _FieldError(f"{where} is {one_line(repr(value), 60)}, not a whole number >= 0")


def _sha256(value: Any, where: str) -> None:
    if not isinstance(value, str) or not _SHA256.match(value):
        raise _FieldError(f"{where} is not a SHA-256 in hex")


def _mapping(value: Any, where: str) -> None:
    if not isinstance(value, dict):
        raise _FieldError(f"{where} is a {type(value).__name__}, not a mapping")


def _format(value: Any, where: str) -> None:
    if type(value) is not int or value not in _READABLE_FORMATS:
        raise _FieldError(f"{where} is {one_line(repr(value), 60)}")


def _counters(value: Any, where: str) -> None:
    _mapping(value, where)
    for key, count in value.items():
        _count(count, f"{where}.{one_line(key, 60)}")


def _files(value: Any, where: str) -> None:
    """agent.pt and either buffer.bin or the shards 00, 01, ... in order, each with its size and SHA-256."""
    _mapping(value, where)
    for name, description in value.items():
        if not _FILE.match(name):
            raise _FieldError(f"{where} names {one_line(repr(name), 60)}, not a file a checkpoint holds")
        _check_fields(description, f"{where}[{name!r}]", {"bytes": _count, "sha256": _sha256}, {})
    shards = sorted(name for name in value if name.startswith("buffer-shard"))
    buffers = ["buffer.bin"] if "buffer.bin" in value else shards
    if ("agent.pt" not in value or not buffers or (shards and "buffer.bin" in value)
            or shards != [shard_file(index) for index in range(len(shards))]):
        raise _FieldError(f"{where} lists {', '.join(sorted(value)) or 'nothing'}, not agent.pt and buffer.bin or the "
                       "replay shards from 00 on")


_MANIFEST_FIELDS: dict[str, _Check] = {"format": _format, "config": _mapping, "episodes_done": _count,
                                       "total_steps": _count, "rng_states": _mapping, "files": _files}


def _verify_files(path: Path, manifest: dict[str, Any], names: list[str]) -> None:
    """CheckpointError unless each of ``names`` has the size and checksum state.json records for it."""
    for name in names:
        expected = manifest["files"][name]
        if not (path / name).is_file():
            raise CheckpointError(f"{path}: {name} is missing")
        try:
            found = _describe(path / name)
        except OSError as error:
            raise CheckpointError(f"{path}: cannot read {name} ({one_line(error)})") from None
        if found != expected:
            raise CheckpointError(f"{path}: {name} is truncated or corrupt ({found['bytes']} bytes, "
                                  f"checksum {'matches' if found['sha256'] == expected['sha256'] else 'differs'}; "
                                  f"expected {expected['bytes']} bytes)")


def _read_tensors(path: Path) -> dict[str, Any]:
    """The checkpoint ``path``'s agent.pt: its agent state and torch's RNG state, as write_checkpoint saves them."""
    try:
        tensors = torch.load(path / "agent.pt", map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # torch's own message advises loading the file without weights_only, which would run its code.
        raise CheckpointError(f"{path}: agent.pt is not a checkpoint pe_ddpg wrote (it holds objects other than "
                              "tensors and plain containers, which are never loaded)") from None
    except Exception as error:
        raise CheckpointError(f"{path}: agent.pt is not a checkpoint pe_ddpg wrote (torch cannot read it: "
                              f"{type(error).__name__})") from None
    rng = tensors.get("torch_rng") if isinstance(tensors, dict) else None
    if (not isinstance(tensors, dict) or set(tensors) != {"agent", "torch_rng"}
            or not isinstance(tensors["agent"], dict) or not isinstance(rng, torch.Tensor)
            or rng.dtype != torch.uint8 or rng.shape != torch.get_rng_state().shape):
        raise CheckpointError(f"{path}: agent.pt is not a checkpoint pe_ddpg wrote (it does not hold an agent's state "
                              "and torch's RNG state)")
    try:
        torch.Generator().set_state(rng)
    except RuntimeError:
        raise CheckpointError(f"{path}: agent.pt's torch RNG state is not one torch can take") from None
    return tensors


def _check_agent(path: Path, config: Config, state: dict[str, Any], sizes: tuple[int, int] | None,
                 ) -> tuple[int, int]:
    """The observation and action sizes of the agent ``state`` (which must be ``sizes`` where given), after
    checking that it loads into the agent ``config`` makes and leaves it able to train: every network and
    optimizer of the shapes that agent has."""
    hyperparameters = state.get("hyperparameters")
    dims = [hyperparameters.get(key) for key in ("obs_dim", "act_dim")] if isinstance(hyperparameters, dict) else []
    found_sizes = [dim for dim in dims if type(dim) is int and dim > 0]
    if len(found_sizes) != 2:
        raise CheckpointError(f"{path}: agent.pt does not say the observation and action sizes of its networks")
    obs_dim, act_dim = found_sizes
    if sizes is not None and (obs_dim, act_dim) != sizes:
        raise CheckpointError(f"{path}: agent.pt's networks take {obs_dim} observations and give {act_dim} "
                              f"actions; {config.env_id} has {sizes[0]} and {sizes[1]}")
    # Built without memory first: the networks config describes could be far larger than those in the file.
    try:
        with torch.device("meta"):
            shapes = {"actor": Actor(obs_dim, act_dim, config.hidden_sizes, config.final_layer_init),
                      "critic": Critic(obs_dim, act_dim, config.hidden_sizes, config.critic_action_layer,
                                       config.final_layer_init)}
    except (TypeError, ValueError, RuntimeError, OverflowError) as error:
        raise CheckpointError(f"{path}: its config's networks cannot be made ({type(error).__name__}: "
                              f"{one_line(str(error).splitlines()[0] if str(error) else '', 200)})") from None
    for name, network in shapes.items():
        expected = {key: tuple(value.shape) for key, value in network.state_dict().items()}
        saved = state.get(name)
        found = ({key: tuple(value.shape) if isinstance(value, torch.Tensor) else None for key, value in saved.items()}
                 if isinstance(saved, dict) else None)
        if found != expected:
            raise CheckpointError(f"{path}: agent.pt's {name} is not the network its config makes (hidden_sizes "
                                  f"{config.hidden_sizes}, {obs_dim} observations, {act_dim} actions)")
    probe = Agent.from_config(config.replace(device="cpu"), obs_dim, act_dim)
    fresh = {id(optimizer): [dict(group) for group in optimizer.param_groups] for optimizer in _optimizers(probe)}
    try:
        probe.load_state_dict(state)
    except (ValueError, TypeError, KeyError, IndexError, RuntimeError, AttributeError) as error:
        raise CheckpointError(f"{path}: agent.pt does not fit the agent its config makes ({one_line(error)})") from None
    for optimizer in _optimizers(probe):
        for group, before in zip(optimizer.param_groups, fresh[id(optimizer)], strict=True):
            if any(_kind(group[key]) != _kind(value) for key, value in before.items() if key in group):
                raise CheckpointError(f"{path}: agent.pt's optimizer settings are not those of its config's agent")
            for parameter in group["params"]:
                for value in optimizer.state.get(parameter, {}).values():
                    if not isinstance(value, torch.Tensor) or (value.dim() > 0 and value.shape != parameter.shape):
                        raise CheckpointError(f"{path}: agent.pt's optimizer state does not fit its networks")
    return obs_dim, act_dim


def _optimizers(agent: Agent) -> list[torch.optim.Optimizer]:
    return [value for value in vars(agent).values() if isinstance(value, torch.optim.Optimizer)]


def _kind(value: Any) -> Any:
    """What an optimizer setting is, not its value: a number, another type, or a tuple of kinds (Adam's betas)."""
    if isinstance(value, tuple):
        return tuple(_kind(item) for item in value)
    return "number" if type(value) in (int, float) else type(value)


def _check_buffers(path: Path, config: Config, buffers: list[AnyBuffer], obs_dim: int, act_dim: int) -> None:
    """CheckpointError unless the buffers are of the kind and settings ``config`` makes, for the agent's sizes,
    and share config's buffer_size."""
    made = make_buffer(config, obs_dim, act_dim, seed=0, capacity=1)
    settings = {key: value for key, value in made._arguments().items() if key != "capacity"}
    for buffer in buffers:
        found = {key: value for key, value in buffer._arguments().items() if key != "capacity"}
        if type(buffer) is not type(made) or found != settings:
            raise CheckpointError(f"{path}: its replay buffer is not the one its config and agent make (a "
                                  f"{type(buffer).__name__} with {found}, expected a {type(made).__name__} "
                                  f"with {settings})")
    capacity = sum(buffer.capacity for buffer in buffers)
    if capacity != config.buffer_size:
        raise CheckpointError(f"{path}: its replay buffer holds {capacity} slots, its config's buffer_size "
                              f"{config.buffer_size}")


def _check_rng_states(path: Path, states: dict[str, Any], *, distributed: bool, act_dim: int) -> None:
    """CheckpointError unless state.json's RNG states are those the loop (or the distributed driver and its
    actors) restores: numpy PCG64 states, and exploration noise of ``act_dim`` numbers."""

    def bit_generator(value: Any, where: str) -> None:
        try:
            np.random.PCG64().state = value
        except (TypeError, ValueError, KeyError, OverflowError):
            raise _FieldError(f"{where} is not a numpy PCG64 state") from None

    def noise(value: Any, where: str) -> None:
        _check_fields(value, where, {"rng": bit_generator, "state": numbers}, {})

    def numbers(value: Any, where: str) -> None:
        if (not isinstance(value, list) or len(value) != act_dim
                or not all(type(number) in (int, float) and math.isfinite(number) for number in value)):
            raise _FieldError(f"{where} is not {act_dim} finite numbers")

    actor = {"noise": noise, "random_actions": bit_generator, "env": bit_generator}

    def actors(value: Any, where: str) -> None:
        if not isinstance(value, list):
            raise _FieldError(f"{where} is a {type(value).__name__}, not a list")
        for index, one in enumerate(value):
            if one is not None:
                _check_fields(one, f"{where}[{index}]", actor, {})

    try:
        if distributed:
            _check_fields(states, "rng_states", {}, {"learner": bit_generator, "actors": actors})
        else:
            _check_fields(states, "rng_states", actor, {})
    except _FieldError as error:
        raise CheckpointError(f"{path}: state.json is not one pe_ddpg wrote ({error})") from None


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
