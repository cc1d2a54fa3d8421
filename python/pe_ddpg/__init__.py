"""pe_ddpg: Prioritized-Experience DDPG with a C++ prioritized replay engine."""

from __future__ import annotations

import sys
from importlib import import_module
from importlib.metadata import version as _installed_version
from types import ModuleType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .agent import Agent, UpdateResult
    from .buffers import (
        Batch,
        BufferFileError,
        PrioritizedReplayBuffer,
        RankPrioritizedReplayBuffer,
        ReplayBuffer,
        load_buffer,
        make_buffer,
    )
    from .checkpoint import CheckpointError
    from .config import PRESETS, Config, ConfigError, preset
    from .envs import make_env
    from .evaluate import Evaluation, evaluate, load_agent
    from .run_folder import TrainResult
    from .train import train

# pyproject.toml holds the one version; the installed metadata carries it here.
__version__ = _installed_version("pe-ddpg")

# The module each public name comes from, imported when the name is first used: the replay buffers need numpy and
# the engine, not torch, so `from pe_ddpg import PrioritizedReplayBuffer` (a user's own learner, the distributed
# replay shards) does not pay for torch's import, which takes seconds in every shard process
# (bench/results/replay.md).
_HOMES = {
    "Agent": "agent", "UpdateResult": "agent",
    "Batch": "buffers", "BufferFileError": "buffers", "PrioritizedReplayBuffer": "buffers",
    "RankPrioritizedReplayBuffer": "buffers", "ReplayBuffer": "buffers", "load_buffer": "buffers",
    "make_buffer": "buffers",
    "CheckpointError": "checkpoint",
    "PRESETS": "config", "Config": "config", "ConfigError": "config", "preset": "config",
    "make_env": "envs",
    "Evaluation": "evaluate", "evaluate": "evaluate", "load_agent": "evaluate",
    "TrainResult": "run_folder",
    "train": "train",
}


if not TYPE_CHECKING:  # type checkers see the imports above, and flag a name the package does not have

    def __getattr__(name: str) -> Any:
        home = _HOMES.get(name)
        if home is None:
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
        value = getattr(import_module(f".{home}", __name__), name)
        globals()[name] = value  # once imported, a plain attribute
        return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_HOMES})


class _Package(ModuleType):
    """pe_ddpg itself. `train` and `evaluate` name both a submodule and the function the package exports from it;
    importing the submodule sets it as the package's attribute, which would hide the function. The function stays."""

    def __setattr__(self, name: str, value: Any) -> None:
        if isinstance(value, ModuleType) and _HOMES.get(name) == name:
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


__all__ = [
    "PRESETS",
    "Agent",
    "Batch",
    "BufferFileError",
    "CheckpointError",
    "Config",
    "ConfigError",
    "Evaluation",
    "PrioritizedReplayBuffer",
    "RankPrioritizedReplayBuffer",
    "ReplayBuffer",
    "TrainResult",
    "UpdateResult",
    "__version__",
    "evaluate",
    "load_agent",
    "load_buffer",
    "make_buffer",
    "make_env",
    "preset",
    "train",
]
