"""pe_ddpg: Prioritized-Experience DDPG with a C++ prioritized replay engine."""

from .buffers import Batch, BufferFileError, PrioritizedReplayBuffer, ReplayBuffer

__version__ = "0.1.0"

__all__ = [
    "Batch",
    "BufferFileError",
    "PrioritizedReplayBuffer",
    "ReplayBuffer",
    "__version__",
]
