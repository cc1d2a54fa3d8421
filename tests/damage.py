"""Checkpoints damaged as a disk, a copy or an attacker would damage them, each with the words its refusal must
contain: what every reader of checkpoints (resume, evaluate, export, the distributed driver) must skip."""

from __future__ import annotations

import hashlib
import json
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from pe_ddpg import Config
from pe_ddpg.agent import Agent

_PREAMBLE = struct.Struct("<8sII")  # docs/design/buffer-format.md: magic, format version, header length
DEEP = "[" * 100_000 + "]" * 100_000


def tree_hash(folder: Path) -> str:
    """One digest of every path under ``folder`` with its mode and bytes: equal digests, nothing changed."""
    digest = hashlib.sha256()
    for path in sorted(folder.rglob("*")):
        digest.update(f"{path.relative_to(folder)}\0{path.stat().st_mode}\0".encode())
        if path.is_file():
            digest.update(hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()


def read_manifest(checkpoint: Path) -> dict[str, Any]:
    manifest: dict[str, Any] = json.loads((checkpoint / "state.json").read_text())
    return manifest


def write_manifest(checkpoint: Path, manifest: dict[str, Any]) -> None:
    """state.json as ``manifest``, with its own checksum made to agree (format 2: SHA-256 of the content but the
    checksum, keys sorted, no spaces)."""
    if manifest.get("format") == 2:
        content = {key: value for key, value in manifest.items() if key != "sha256"}
        manifest = {**content, "sha256": hashlib.sha256(
            json.dumps(content, sort_keys=True, separators=(",", ":")).encode()).hexdigest()}
    (checkpoint / "state.json").write_text(json.dumps(manifest, indent=1))


def resign(checkpoint: Path) -> None:
    """Make state.json agree with the checkpoint's files as they now are: a forgery that only checks of the
    content can catch."""
    manifest = read_manifest(checkpoint)
    for name in manifest["files"]:
        data = (checkpoint / name).read_bytes()
        manifest["files"][name] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    write_manifest(checkpoint, manifest)


def as_format_1(checkpoint: Path) -> None:
    """The checkpoint as pe_ddpg wrote it before state.json had a checksum of its own."""
    manifest = read_manifest(checkpoint)
    del manifest["sha256"]
    (checkpoint / "state.json").write_text(json.dumps({**manifest, "format": 1}, indent=1))


def rewrite_buffer_header(path: Path, change: Callable[[dict[str, Any]], bytes]) -> None:
    """The buffer file with the header ``change`` encodes from the old one, and a checksum that matches."""
    data = path.read_bytes()
    _, _, length = _PREAMBLE.unpack_from(data)
    header = json.loads(data[_PREAMBLE.size:_PREAMBLE.size + length])
    encoded = change(header)
    encoded += b" " * (-(_PREAMBLE.size + len(encoded)) % 64)
    out = _PREAMBLE.pack(b"PEDDPGRB", 1, len(encoded)) + encoded + data[_PREAMBLE.size + length:-4]
    path.write_bytes(out + struct.pack("<I", zlib.crc32(out)))


def _config(checkpoint: Path) -> Config:
    return Config.from_dict(read_manifest(checkpoint)["config"])


def _save_agent(checkpoint: Path, state: Any) -> None:
    torch.save({"agent": state, "torch_rng": torch.get_rng_state()}, checkpoint / "agent.pt")
    resign(checkpoint)


def _flip_files_key(checkpoint: Path) -> None:
    data = (checkpoint / "state.json").read_bytes()
    assert data.count(b'"files"') == 1
    (checkpoint / "state.json").write_bytes(data.replace(b'"files"', b'"fhles"'))  # i (0x69) to h (0x68)


def _old_with_flipped_files_key(checkpoint: Path) -> None:
    as_format_1(checkpoint)
    _flip_files_key(checkpoint)


def _files_as_a_list(checkpoint: Path) -> None:
    manifest = read_manifest(checkpoint)
    write_manifest(checkpoint, {**manifest, "files": list(manifest["files"])})


def _nested_deep(checkpoint: Path) -> None:
    text = (checkpoint / "state.json").read_text()
    assert text.count('"seed": 0,') == 1
    (checkpoint / "state.json").write_text(text.replace('"seed": 0,', f'"seed": {DEEP},'))


def _setting_changed(checkpoint: Path) -> None:
    manifest = read_manifest(checkpoint)
    manifest["config"]["seed"] = 1
    (checkpoint / "state.json").write_text(json.dumps(manifest, indent=1))


def _rng_state_of_another_generator(checkpoint: Path) -> None:
    import numpy as np

    manifest = read_manifest(checkpoint)
    manifest["rng_states"]["env"] = np.random.MT19937(0).state
    manifest["rng_states"]["env"]["state"]["key"] = manifest["rng_states"]["env"]["state"]["key"].tolist()
    write_manifest(checkpoint, manifest)


def _agent_of_other_shapes(checkpoint: Path) -> None:
    config = _config(checkpoint)
    _save_agent(checkpoint, Agent.from_config(config.replace(hidden_sizes=(32, 32)), 3, 1).state_dict())


def _agent_of_another_task(checkpoint: Path) -> None:
    _save_agent(checkpoint, Agent.from_config(_config(checkpoint), 5, 1).state_dict())


def _optimizer_state_of_other_shapes(checkpoint: Path) -> None:
    state = torch.load(checkpoint / "agent.pt", weights_only=True)["agent"]
    moments = state["actor_optimizer"]["state"][0]
    moments["exp_avg"] = torch.zeros(7)
    _save_agent(checkpoint, state)


def _learning_rate_as_text(checkpoint: Path) -> None:
    state = torch.load(checkpoint / "agent.pt", weights_only=True)["agent"]
    state["critic_optimizer"]["param_groups"][0]["lr"] = "fast"
    _save_agent(checkpoint, state)


def _torch_rng_state_of_noise(checkpoint: Path) -> None:
    tensors = torch.load(checkpoint / "agent.pt", weights_only=True)
    torch.save({**tensors, "torch_rng": torch.full_like(tensors["torch_rng"], 7)}, checkpoint / "agent.pt")
    resign(checkpoint)


class _RunsCode:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        import os

        return (os.system, ("touch pwned",))


def _crafted_pickle(checkpoint: Path) -> None:
    _save_agent(checkpoint, _RunsCode())


def _huge_capacity(checkpoint: Path) -> None:
    def change(header: dict[str, Any]) -> bytes:
        header["arguments"]["capacity"] = 10**15
        return json.dumps(header).encode()

    rewrite_buffer_header(checkpoint / "buffer.bin", change)
    resign(checkpoint)


def _deep_buffer_header(checkpoint: Path) -> None:
    rewrite_buffer_header(checkpoint / "buffer.bin", lambda header: DEEP.encode())
    resign(checkpoint)


@dataclass(frozen=True)
class Damage:
    """One way to damage a checkpoint, the words its refusal contains, and whether a reader of the agent alone
    (evaluate, export) sees it."""

    name: str
    damage: Callable[[Path], None]
    message: str
    agent: bool = True

    def __str__(self) -> str:
        return self.name


DAMAGES = [
    Damage("flipped bit in state.json", _flip_files_key,
           "state.json is corrupt (it does not match its own checksum)"),
    Damage("flipped bit in a format-1 state.json", _old_with_flipped_files_key,
           "state.json is not one pe_ddpg wrote (the document lacks 'files'; has unknown 'fhles')"),
    Damage("files as a list", _files_as_a_list,
           "state.json is not one pe_ddpg wrote (files is a list, not a mapping)"),
    Damage("state.json nested 100,000 deep", _nested_deep,
           "state.json is not one pe_ddpg wrote (nested too deeply)"),
    Damage("a setting changed in state.json", _setting_changed,
           "state.json is corrupt (it does not match its own checksum)"),
    Damage("an RNG state of another generator", _rng_state_of_another_generator,
           "state.json is not one pe_ddpg wrote (rng_states.env is not a numpy PCG64 state)", agent=False),
    Damage("agent.pt of other shapes", _agent_of_other_shapes,
           "agent.pt's actor is not the network its config makes (hidden_sizes ("),
    Damage("agent.pt of another task", _agent_of_another_task,
           "agent.pt's networks take 5 observations and give 1 actions; Pendulum-v1 has 3 and 1"),
    Damage("optimizer state of other shapes", _optimizer_state_of_other_shapes,
           "agent.pt's optimizer state does not fit its networks"),
    Damage("a learning rate as text", _learning_rate_as_text,
           "agent.pt's optimizer settings are not those of its config's agent"),
    Damage("a torch RNG state of noise", _torch_rng_state_of_noise,
           "agent.pt's torch RNG state is not one torch can take"),
    Damage("crafted pickle as agent.pt", _crafted_pickle,
           "agent.pt is not a checkpoint pe_ddpg wrote (it holds objects other than tensors and plain containers"),
    Damage("buffer.bin of capacity 1e15", _huge_capacity,
           "buffer.bin: describes a buffer too large for memory (a buffer of capacity 1000000000000000",
           agent=False),
    Damage("buffer header nested 100,000 deep", _deep_buffer_header,
           "buffer.bin: not a valid buffer file (its header is nested too deeply)", agent=False),
]


def named(*names: str) -> list[Damage]:
    """The cases of these names, for a test that runs a few of them."""
    by_name = {case.name: case for case in DAMAGES}
    return [by_name[name] for name in names]
