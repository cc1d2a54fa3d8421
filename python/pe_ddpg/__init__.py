"""pe_ddpg: Prioritized-Experience DDPG with a C++ prioritized replay engine."""

from __future__ import annotations

from importlib import import_module
from importlib.metadata import version as _installed_version
from typing import TYPE_CHECKING, Any

from .buffers import (
    Batch,
    BufferFileError,
    PrioritizedReplayBuffer,
    RankPrioritizedReplayBuffer,
    ReplayBuffer,
    load_buffer,
    make_buffer,
)
from .config import PRESETS, Config, ConfigError, preset
from .errors import RunError

if TYPE_CHECKING:
    from .agent import Agent, UpdateResult
    from .checkpoint import CheckpointError
    from .envs import make_env
    from .evaluation import Evaluation, evaluate, load_agent
    from .run_folder import TrainResult
    from .training import train

# pyproject.toml holds the one version; the installed metadata carries it here.
__version__ = _installed_version("pe-ddpg")

# The names whose modules load torch (or gymnasium), each imported from its module when it is first used (PEP 562):
# the replay buffers and the settings need numpy and the engine alone, so `from pe_ddpg import
# PrioritizedReplayBuffer` (a user's own learner, a distributed run's replay shards) does not pay torch's import.
_LAZY = {
    "Agent": "agent", "UpdateResult": "agent",
    "CheckpointError": "checkpoint",
    "make_env": "envs",
    "Evaluation": "evaluation", "evaluate": "evaluation", "load_agent": "evaluation",
    "TrainResult": "run_folder",
    "train": "training",
}

if not TYPE_CHECKING:  # type checkers see the imports above, and flag a name the package does not have

    def __getattr__(name: str) -> Any:
        home = _LAZY.get(name)
        if home is None:
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
        value = getattr(import_module(f".{home}", __name__), name)
        globals()[name] = value  # once imported, a plain attribute
        return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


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
    "RunError",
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
