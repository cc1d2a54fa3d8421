"""Making the environment: any gymnasium task with Box observations and a bounded Box action space."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import FlattenObservation, RescaleAction

from .config import Config, ConfigError
from .realtime import task_with_period

__all__ = ["episode_step_limit", "flat_sizes", "make_env", "task_sizes", "task_spaces"]


def make_env(config: Config, *, render_mode: str | None = None) -> gym.Env:
    """The environment of ``config``: observations flattened, actions rescaled to [-1, 1]; for a real-time run
    the task integrating over the control period (:func:`pe_ddpg.realtime.task_with_period`), which the loop then
    drives as a plant.

    render_mode: gymnasium's (``"rgb_array"`` for a video of the policy); None, as for training, renders nothing.
    Raises ConfigError, saying why, for an unknown id or spaces DDPG cannot use.
    """
    # Passed only when asked for: a task whose constructor takes no render_mode is still made for training.
    rendering: dict[str, Any] = {} if render_mode is None else {"render_mode": render_mode}
    try:
        if config.realtime is None:
            env = gym.make(config.env_id, max_episode_steps=config.max_episode_steps, **rendering)
        else:  # the task integrating over the control period (a task without a dt as it is)
            env = task_with_period(config.env_id, config.realtime, max_episode_steps=config.max_episode_steps,
                                   without_dt=True, **rendering)
    except gym.error.DependencyNotInstalled as error:
        if "mujoco" in str(getattr(gym.spec(config.env_id), "entry_point", "")):
            raise ConfigError(f"{config.env_id} needs MuJoCo: pip install 'pe-ddpg[mujoco]'") from None
        raise ConfigError(f"cannot make environment {config.env_id!r}: {error}") from None
    except gym.error.Error as error:
        raise ConfigError(f"cannot make environment {config.env_id!r}: {error}") from None
    observation_space, action_space = env.observation_space, env.action_space
    if not isinstance(observation_space, gym.spaces.Box):
        env.close()
        raise ConfigError(f"{config.env_id} has {type(observation_space).__name__} observations; "
                          "DDPG's networks need a Box observation space")
    if not isinstance(action_space, gym.spaces.Box):
        env.close()
        raise ConfigError(f"{config.env_id} has a {type(action_space).__name__} action space; DDPG needs a "
                          "continuous (Box) action space, since its actor outputs real-valued actions")
    if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
        env.close()
        raise ConfigError(f"{config.env_id}'s action space is unbounded; DDPG's tanh actor needs finite bounds")
    if len(observation_space.shape) != 1:
        env = FlattenObservation(env)
    unit = np.ones(action_space.shape, dtype=action_space.dtype)
    return RescaleAction(env, -unit, unit)


def task_spaces(env: gym.Env) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """The observation and action spaces of the task inside an environment from :func:`make_env`, before its
    flattening and rescaling: what a policy deployed without pe_ddpg reads from the plant and writes to it."""
    while isinstance(env, FlattenObservation | RescaleAction):
        env = env.env
    observation_space, action_space = env.observation_space, env.action_space
    # make_env refuses any other spaces.
    assert isinstance(observation_space, gym.spaces.Box) and isinstance(action_space, gym.spaces.Box)
    return observation_space, action_space


def episode_step_limit(env: gym.Env, config: Config) -> int:
    """The step at which episodes end at the latest (the beta schedule is spread over it)."""
    limit = config.max_episode_steps or (env.spec.max_episode_steps if env.spec else None)
    if not limit:
        raise ConfigError(f"{config.env_id} has no time limit; set max_episode_steps")
    return int(limit)


def flat_sizes(env: gym.Env) -> tuple[int, int]:
    """The number of floats in an observation and in an action (the networks and buffers see them flat)."""
    return int(np.prod(env.observation_space.shape or ())), int(np.prod(env.action_space.shape or ()))


def task_sizes(config: Config) -> tuple[int, int] | None:
    """:func:`flat_sizes` of config's task, or None where it cannot be made in this environment (an unknown id, a
    missing extra): what a checkpoint's networks must take and give to act in the task its config names."""
    try:
        env = make_env(config)
    except ConfigError:
        return None
    try:
        return flat_sizes(env)
    finally:
        env.close()
