"""The exception of a run that cannot start or go on for a reason other than its settings."""

from __future__ import annotations

__all__ = ["RunError"]


class RunError(RuntimeError):
    """A run that cannot start or go on, though its settings are valid: a plant slower than its real-time period, a
    run folder another process is writing or whose episodes.csv was damaged, a Ray cluster that cannot be reached
    or whose actors and shards do not start. ConfigError is for the settings alone; ``pe-ddpg`` reports either in
    one line."""
