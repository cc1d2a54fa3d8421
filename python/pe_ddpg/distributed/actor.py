"""A rollout actor: its own environment and exploration noise, a copy of the networks, chunks handed to the driver.

Each call to :meth:`RolloutActor.rollout` steps the environment ``chunk_size``
times (an episode goes on across calls) and computes the chunk's initial
priorities with the actor's copy of the critic (Ape-X: new transitions enter
the replay with their own TD error, not the maximum). The chunk is the call's
second return value: the driver passes it on to a shard by reference
(:mod:`.routing`), so the data goes from the actor to the shard (through
the driver only when it is small enough for Ray to inline it) while the
driver learns of every insert, which is how it accounts for every transition.

Exploration: Ape-X gives each of its N actors a different epsilon,
0.4 ** (1 + 7 i / (N - 1)). For Gaussian or Ornstein-Uhlenbeck noise the same
idea is a spread of scales: actor i's sigma is noise_sigma * spread **
(2 i / (N - 1) - 1), geometric from noise_sigma / spread (i = 0) to
noise_sigma * spread (i = N - 1), whose geometric mean is noise_sigma.
"""

from __future__ import annotations

import time
import uuid
from dataclasses import dataclass
from typing import Any

import numpy as np
import ray
import torch
from ray.exceptions import GetTimeoutError

from ..agent import Agent
from ..config import Config
from ..envs import episode_step_limit, flat_sizes, make_env
from ..noise import ExplorationNoise
from ..nstep import NStepReturns
from .shard import TRANSITION_FIELDS, Chunk

__all__ = ["ACTOR_STREAM", "Episode", "RolloutActor", "RolloutReport", "Weights", "actor_sigma"]

#: The spawn key (ACTOR_STREAM, i) of the run's SeedSequence seeds actor i.
ACTOR_STREAM = 1


def actor_sigma(config: Config, index: int) -> float:
    """The exploration scale of actor ``index`` (see the module docstring)."""
    if config.actors is None or config.actors == 1:
        return config.noise_sigma
    exponent = 2.0 * index / (config.actors - 1) - 1.0
    return float(config.noise_sigma * config.actor_noise_spread ** exponent)


@dataclass(frozen=True)
class Weights:
    """A version of the networks in the object store: put once by the learner, read by every actor."""

    version: int
    ref: list[ray.ObjectRef[Any]]
    """One reference in a list: Ray passes it on as a reference instead of fetching it for every call."""


@dataclass(frozen=True)
class Episode:
    """A finished episode as its actor saw it."""

    actor: int
    episode_return: float
    steps: int
    wall_seconds: float


@dataclass(frozen=True)
class RolloutReport:
    """What one rollout call did."""

    actor: int
    incarnation: str
    """Drawn when this actor process started: a restarted actor reports a new one."""
    steps: int
    transitions: int
    """Transitions in the call's chunk (fewer than steps with n-step returns at an episode's start; 0: no chunk)."""
    episodes: list[Episode]
    weight_fetches_failed: int
    """Fetches of newer weights that timed out or found the object lost during this call (the actor acted with the
    ones it had)."""
    rng_states: dict[str, Any]
    """The environment's, the noise's and the random actions' RNG states after this call (for checkpoints)."""


class RolloutActor:
    """One Ape-X actor (run as a Ray actor; plain Python here)."""

    def __init__(self, index: int, config: Config, rng_states: dict[str, Any] | None) -> None:
        torch.set_num_threads(config.torch_threads)
        torch.set_flush_denormal(config.flush_denormals)
        self.index = index
        self.config = config
        self.incarnation = uuid.uuid4().hex
        self.env = make_env(config)
        self.step_limit = episode_step_limit(self.env, config)
        obs_dim, self.act_dim = flat_sizes(self.env)
        self.agent = Agent.from_config(config.replace(device="cpu"), obs_dim, self.act_dim)
        self.version = -1
        # The run's seed and this actor's index, nothing else: actor i of a run explores the same way each time.
        seeds = np.random.SeedSequence(config.seed, spawn_key=(ACTOR_STREAM, index))
        env_seed, noise_seed, action_seed = seeds.generate_state(3)
        self.noise = ExplorationNoise(config.noise, (self.act_dim,), actor_sigma(config, index), config.noise_theta,
                                      int(noise_seed))
        self.random_actions = np.random.default_rng(action_seed)
        self.returns = NStepReturns(config.n_step, config.gamma)  # an episode's steps span rollout calls
        self.env.reset(seed=int(env_seed))
        if rng_states is not None:
            self.noise.load_state_dict(rng_states["noise"])
            self.random_actions.bit_generator.state = rng_states["random_actions"]
            self.env.unwrapped.np_random.bit_generator.state = rng_states["env"]
        self.obs: np.ndarray | None = None
        self.episode_return, self.episode_steps, self.episode_started = 0.0, 0, 0.0

    def rollout(self, weights: Weights, random_actions: bool) -> tuple[RolloutReport, Chunk | None]:
        """Step chunk_size times (uniformly random actions if ``random_actions``): the report and the chunk (None
        when no transition completed). Called with ``num_returns=2``."""
        weight_fetches_failed = self._refresh(weights)
        rows: dict[str, list[Any]] = {name: [] for name in TRANSITION_FIELDS}
        episodes = []
        for _ in range(self.config.chunk_size):
            if self.obs is None:
                self.obs, _ = self.env.reset()
                self.noise.reset()
                self.episode_return, self.episode_steps, self.episode_started = 0.0, 0, time.perf_counter()
            if random_actions:
                action = self.random_actions.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)
            else:
                action = np.clip(self.agent.act(self.obs) + self.noise.sample(), -1.0, 1.0).astype(np.float32)
            next_obs, reward, terminated, truncated, _ = self.env.step(action)
            self.episode_return += float(reward)
            self.episode_steps += 1
            ends = bool(terminated or truncated or self.episode_steps == self.step_limit)
            for transition in self.returns.step(self.obs, action, float(reward), next_obs,
                                                terminated=bool(terminated), episode_ends=ends):
                for name, values in rows.items():
                    values.append(getattr(transition, name))
            self.obs = next_obs
            if ends:
                episodes.append(Episode(self.index, self.episode_return, self.episode_steps,
                                        time.perf_counter() - self.episode_started))
                self.obs = None
        arrays = {name: np.asarray(values, dtype=np.float32) for name, values in rows.items()}
        chunk = None
        if len(arrays["reward"]):  # with n-step returns the first steps of an episode may complete none yet
            td_errors = self.agent.td_errors(**arrays) if self.config.prioritized else None
            chunk = Chunk(**arrays, td_errors=td_errors)
        report = RolloutReport(self.index, self.incarnation, self.config.chunk_size, len(arrays["reward"]), episodes,
                               weight_fetches_failed, self._rng_states())
        return report, chunk

    def _refresh(self, weights: Weights) -> int:
        """Load ``weights`` if they are newer; how many fetches failed (0 or 1)."""
        if weights.version <= self.version:
            return 0
        try:
            state = ray.get(weights.ref[0], timeout=self.config.remote_timeout)
        except (GetTimeoutError, ray.exceptions.ObjectLostError):
            return 1  # act with the weights it has; the next call brings newer ones
        self.agent.load_network_state_dict(state)
        self.version = weights.version
        return 0

    def node_id(self) -> str:
        """The Ray node this actor runs on (where placement put it)."""
        return str(ray.get_runtime_context().get_node_id())

    def _rng_states(self) -> dict[str, Any]:
        return {"noise": self.noise.state_dict(), "random_actions": self.random_actions.bit_generator.state,
                "env": self.env.unwrapped.np_random.bit_generator.state}
