"""pe_ddpg: Prioritized-Experience DDPG with a C++ prioritized replay engine."""

from importlib.metadata import version as _installed_version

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
