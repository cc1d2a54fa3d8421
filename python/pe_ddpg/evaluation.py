"""Evaluating a trained agent: its deterministic policy, without exploration noise."""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, BinaryIO

import gymnasium as gym
import numpy as np

from ._files import atomic_write
from .agent import Agent, torch_settings
from .checkpoint import read_agent_state
from .config import Config, ConfigError
from .envs import make_env, task_sizes
from .run_folder import RunFolder

__all__ = ["VIDEO_SUFFIXES", "Evaluation", "PeriodicEvaluation", "Recording", "evaluate", "load_agent", "record_video"]

VIDEO_SUFFIXES = (".gif", ".mp4")


@dataclass(frozen=True)
class Evaluation:
    """The returns of evaluation episodes, one per episode, of the policy without exploration noise."""

    returns: list[float]

    @property
    def mean(self) -> float:
        """The mean return over the episodes."""
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        """The standard deviation of the returns (numpy's, over the episodes)."""
        return float(np.std(self.returns))


def load_agent(path: str | os.PathLike[str]) -> tuple[Agent, Config]:
    """The agent and config of a checkpoint folder, or of a run folder's newest intact checkpoint.

    A checkpoint is intact when its files match their checksums and its agent is the one its config makes for its
    task (docs/design/hardening.md); a run folder's damaged newer ones are skipped with a warning on the ``pe_ddpg``
    logger, and CheckpointError says why when none is intact. The agent is on the CPU, whatever device trained
    it: acting one observation at a time is fastest there.
    """
    config, state = read_agent_state(Path(path), sizes=task_sizes)
    hyperparameters = state["hyperparameters"]
    agent = Agent.from_config(config.replace(device="cpu"), int(hyperparameters["obs_dim"]),
                              int(hyperparameters["act_dim"]))
    agent.load_state_dict(state)
    return agent, config


def evaluate(agent: Agent, config: Config, episodes: int = 10, seed: int = 0) -> Evaluation:
    """Run the policy mu(s) for ``episodes`` episodes of config's environment."""
    if episodes < 1:
        raise ValueError(f"episodes must be positive, got {episodes}")
    env = make_env(config)
    try:
        with torch_settings(config.torch_threads, None):
            return _episodes(env, agent.act, episodes, seed)
    finally:
        env.close()


def _episodes(env: gym.Env, act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int) -> Evaluation:
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed if episode == 0 else None)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(act(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return Evaluation(returns)


EVALUATION_STREAM = 1
"""The spawn key of the evaluations' seeds under the run's seed: SeedSequence(seed, spawn_key=(1, k)) seeds the k-th
evaluation, a stream apart from the four that training draws from SeedSequence(seed)."""


class PeriodicEvaluation:
    """A run's evaluation episodes (Config.eval_every, eval_episodes), on an instance of the task of its own, written
    to the run folder's evaluations.csv.

    An evaluation is due at the first episode end at or after each multiple of eval_every steps, and at the end of
    the run. The k-th evaluation of a run seeds its first reset from a stream of its own, so a resumed run
    evaluates as one never stopped, and nothing here touches what training draws. Training loops ask :meth:`due`
    after each episode and then call :meth:`run` (with their learner still, so that one policy plays every episode).
    """

    def __init__(self, config: Config, folder: RunFolder) -> None:
        if config.eval_every is None:
            raise ValueError("eval_every is not set")
        self.every, self.episodes, self.seed = config.eval_every, config.eval_episodes, config.seed
        self.folder = folder
        done = folder.read_evaluations()  # on resume, those up to the checkpoint
        self.count = len(done)
        self.last_steps = int(done[-1]["total_steps"]) if done else 0
        self.env = make_env(config)

    def due(self, total_steps: int, *, ending: bool) -> bool:
        """Whether a multiple of eval_every lies in (the last evaluation's step, total_steps], or the run is ending
        past its last evaluation."""
        crossed = total_steps // self.every > self.last_steps // self.every
        return crossed or (ending and total_steps != self.last_steps)

    def run(self, act: Callable[[np.ndarray], np.ndarray], episode: int, total_steps: int) -> dict[str, float]:
        """Evaluate ``act`` after episode ``episode`` (at total_steps) and append its row to evaluations.csv."""
        sequence = np.random.SeedSequence(self.seed, spawn_key=(EVALUATION_STREAM, self.count))
        result = _episodes(self.env, act, self.episodes, int(sequence.generate_state(1)[0]))
        row = {"episode": episode, "total_steps": total_steps, "mean_return": result.mean,
               "std_return": result.std, "min_return": min(result.returns), "max_return": max(result.returns)}
        self.folder.append_evaluation(row)
        self.count, self.last_steps = self.count + 1, total_steps
        return row

    def close(self) -> None:
        self.env.close()


@dataclass(frozen=True)
class Recording:
    """What :func:`record_video` recorded."""

    episode_return: float
    frames: int
    """One per step of the episode."""


def record_video(agent: Agent, config: Config, path: str | os.PathLike[str], seed: int = 0) -> Recording:
    """One episode of mu(s) rendered to a GIF or MP4 file (by its suffix), at the task's own frame rate.

    The episode is seeded as the first of ``evaluate(agent, config, seed=seed)``, so it is that episode, with
    its return. Each frame shows the state an action was chosen in, one per step. The file is written
    atomically: an error midway leaves whatever ``path`` held before. ConfigError for another suffix or a
    missing extra (``pe-ddpg[video]``), before anything is written.
    """
    target = Path(path)
    suffix = target.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ConfigError(f"--video {target}: the file name must end in {' or '.join(VIDEO_SUFFIXES)}")
    imageio = _import_for_video("imageio.v2", "imageio")
    if suffix == ".mp4":
        _import_for_video("imageio_ffmpeg", "imageio-ffmpeg")
    # Frames are drawn off screen (render_mode rgb_array): pygame then needs no display, and SDL's dummy driver
    # lets it start on a machine that has none.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    env = make_env(config, render_mode="rgb_array")
    try:
        with torch_settings(config.torch_threads, None):
            obs, _ = env.reset(seed=seed)
            first_frame = _frame(env, config)
            fps = float(env.metadata.get("render_fps") or 30)
            # A GIF counts each frame's duration in milliseconds; an MP4's size is rounded up to even numbers
            # (what its yuv420p pixels need), not imageio's default multiple of 16, which would rescale most frames.
            options = {"duration": 1000.0 / fps, "loop": 0} if suffix == ".gif" else {"fps": fps,
                                                                                       "macro_block_size": 2}
            recordings: list[Recording] = []

            def write(handle: BinaryIO) -> None:
                with imageio.get_writer(handle, format=suffix, mode="I", **options) as writer:
                    recordings.append(_play(agent, env, config, obs, first_frame, writer))

            atomic_write(target, write)
    finally:
        env.close()
    return recordings[0]


def _play(agent: Agent, env: gym.Env, config: Config, obs: np.ndarray, frame: np.ndarray, writer: Any) -> Recording:
    """The episode from ``obs`` on, each step's frame (``frame`` the first) handed to ``writer``."""
    total, steps, done = 0.0, 0, False
    while not done:
        writer.append_data(frame)
        obs, reward, terminated, truncated, _ = env.step(agent.act(obs))
        total += float(reward)
        steps += 1
        done = terminated or truncated
        if not done:
            frame = _frame(env, config)
    return Recording(total, steps)


def _frame(env: gym.Env, config: Config) -> np.ndarray:
    try:
        frame = env.render()
    except gym.error.DependencyNotInstalled as error:
        raise ConfigError(f"--video: {config.env_id} cannot render here ({error}); "
                          "pip install 'pe-ddpg[video]'") from None
    if not isinstance(frame, np.ndarray):
        raise ConfigError(f"--video: {config.env_id} renders no rgb_array frames")
    return frame


def _import_for_video(module: str, package: str) -> ModuleType:
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ConfigError(f"--video needs {package}, an optional dependency: pip install 'pe-ddpg[video]'") from None
