"""pe_ddpg.train, the public entry point: a config goes to the single-process loop (:mod:`pe_ddpg.loop`,
Algorithm 1 of the thesis) or, with ``actors`` set, to the Ape-X driver on Ray (:mod:`pe_ddpg.distributed`).

Both sit below this module and keep their run's life through the same
:class:`pe_ddpg.lifecycle.RunLifecycle`; neither imports this module.
"""

from __future__ import annotations

from pathlib import Path

from .agent import torch_settings
from .config import Config
from .lifecycle import RunLifecycle
from .loop import train_in_process
from .run_folder import EpisodeCallback, TrainResult, saved_config

__all__ = ["train"]


def train(config: Config | None = None, *, out: str | Path | None = None, resume: bool = False,
          progress: bool | None = None, stop_after: int | None = None,
          on_episode: EpisodeCallback | None = None) -> TrainResult:
    """Train DDPG or PE-DDPG as ``config`` says; return the agent and the per-episode records.

    Args:
        config: the settings; None is the defaults, or with ``resume``, the settings of the run in ``out`` (its
            config.json), so that a run continues as it was made.
        out: the run folder (default ``runs/<env>__<algo>__seed<seed>__<time>``).
        resume: continue from the newest checkpoint in ``out`` (or start afresh if there is none); a config that
            computes otherwise than the one the checkpoint was made with is refused, naming the settings that
            differ (the budget, ``episodes`` or ``steps``, may be larger).
        progress: False for silence; otherwise a progress line on standard error, rewritten after every episode on a
            terminal (or always, with True), and in a log (None, standard error not a terminal) a plain line every
            10 episodes or 30 seconds, whichever comes later.
        stop_after: stop, with a checkpoint, after this many episodes of this call.
        on_episode: called with each episode's record (the row of episodes.csv) as it ends; returning False ends the
            run there, with a checkpoint, as ``stop_after`` does (SB3's callbacks have the same rule), and raising
            KeyboardInterrupt writes that checkpoint before the exception goes on.

    SIGINT and SIGTERM end the run with a checkpoint of every finished episode, within ``interrupt_grace`` and a
    checkpoint's writing (:mod:`pe_ddpg.lifecycle`), and then act as they would have.
    """
    if config is None:
        config = (saved_config(Path(out)) if resume and out is not None else None) or Config()
    with torch_settings(config.torch_threads, config.flush_denormals):
        if config.actors is not None:
            from .distributed import import_ray

            import_ray(f"actors={config.actors}")  # before anything imports Ray: it reads its settings on import
        life = RunLifecycle(config, out=out, resume=resume, progress=progress, stop_after=stop_after,
                            on_episode=on_episode)
        if config.actors is not None:
            from .distributed.run import train_distributed

            return train_distributed(config, life)
        return train_in_process(config, life)
