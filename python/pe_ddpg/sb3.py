"""Prioritized replay for Stable-Baselines3's DDPG, TD3 and SAC, on pe_ddpg's C++ engine.

For Stable-Baselines3 2.9.x: the ``train()`` of PERTD3 and PERSAC are edited copies of that version's, so
importing this module beside any other version raises ImportError.

``from pe_ddpg.sb3 import PERTD3`` and ``PERTD3("MlpPolicy", "Pendulum-v1")``: the
algorithm is SB3's own (its policies, rollouts, logging, callbacks, ``predict``,
``save``/``load``, ``save_replay_buffer``/``load_replay_buffer``); what changes is
the buffer, which samples transitions in proportion to ``(|delta| + eps) ** alpha``,
and ``train()``, which weights the critics' loss by the batch's importance weights
and writes ``|delta|`` back as the new priorities. docs/guide/sb3.md describes every
parameter and what is not supported. Needs ``pip install 'pe-ddpg[sb3]'``.
"""

from __future__ import annotations

import io
import pathlib
import re
import warnings
from collections.abc import Iterable
from typing import Any, TypeVar

import numpy as np

try:
    import stable_baselines3
except ModuleNotFoundError as _error:
    if (_error.name or "").partition(".")[0] != "stable_baselines3":
        raise
    raise ModuleNotFoundError("pe_ddpg.sb3 needs Stable-Baselines3: pip install 'pe-ddpg[sb3]'") from None
else:
    # PERTD3.train and PERSAC.train are edited copies of TD3.train and SAC.train in SB3 2.9.x; another version may
    # change what those do, and ours would silently stop following it. So any other version is refused here, before
    # SB3's modules are imported, rather than warned about: a warning is easy to miss (and pytest's
    # filterwarnings=error would fail on it anyway). pyproject.toml's sb3 extra carries the same bound.
    if re.match(r"2\.9(?![0-9])", stable_baselines3.__version__) is None:
        raise ImportError(
            "pe_ddpg.sb3 follows Stable-Baselines3 >=2.9,<2.10 (PERTD3 and PERSAC train with edited copies of its TD3 "
            f"and SAC train()), and Stable-Baselines3 {stable_baselines3.__version__} is installed: "
            "pip install 'stable-baselines3>=2.9,<2.10'")

import torch as th
from gymnasium import spaces
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim, get_obs_shape
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.common.vec_env import VecNormalize

from . import buffers
from .nstep import NStepReturns, Transition

__all__ = ["PERDDPG", "PERSAC", "PERTD3", "PrioritizedReplayBuffer", "PrioritizedReplayBufferSamples"]

_Algorithm = TypeVar("_Algorithm", bound="_Prioritized")
_MAX_STEPS = 2**16  # the most rewards one row of the engine can sum


class PrioritizedReplayBufferSamples(ReplayBufferSamples):
    """SB3's ``ReplayBufferSamples``, its fields unchanged, plus three attributes.

    Being a ``ReplayBufferSamples`` (the same tuple of observations, actions,
    next_observations, dones, rewards, discounts), it goes wherever SB3 code
    takes one. The additions, tensors on the buffer's device:

    - ``weights``: importance-sampling weights, shape (batch, 1), float32, in (0, 1];
    - ``indices``: the sampled slots, shape (batch,), int64;
    - ``generations``: how often each slot had been written when it was sampled,
      shape (batch,), int64; pass them back to ``update_priorities`` so that a
      slot overwritten since is not given a stale priority.
    """

    weights: th.Tensor
    indices: th.Tensor
    generations: th.Tensor


class PrioritizedReplayBuffer(ReplayBuffer):
    """SB3's ``ReplayBuffer`` with proportional prioritized sampling, stored in pe_ddpg's C++ engine.

    :param buffer_size: transitions it holds, over all environments (as in SB3:
        ``buffer_size // n_envs`` steps of ``n_envs`` transitions each)
    :param observation_space: a ``spaces.Box``
    :param action_space: a ``spaces.Box``
    :param device: where ``sample`` puts its tensors
    :param n_envs: environments whose steps ``add`` stores at once
    :param optimize_memory_usage: only ``False`` (the engine stores the next observation in each row)
    :param handle_timeout_termination: store a time-limit truncation
        (``infos[i]["TimeLimit.truncated"]``) as not terminal, so that its target bootstraps
    :param n_steps: rewards summed into each stored transition (n-step returns; 1: one-step)
    :param gamma: the discount of those sums and of the bootstrap (``discounts`` of the samples)
    :param alpha: prioritization exponent: ``P(i)`` is proportional to ``(|delta_i| + eps) ** alpha``
        (0 samples uniformly)
    :param eps: added to ``|delta|`` so that no transition's probability is 0
    :param seed: seed of the engine's own random generator (None: from the operating system)

    With ``n_steps`` = n > 1 each environment's steps are summed as they come
    (:class:`pe_ddpg.nstep.NStepReturns`, one per environment) and a transition
    is stored once its n rewards are in: ``r_t + gamma r_(t+1) + ... +
    gamma^(k-1) r_(t+k-1)`` with the observation k steps on, ``k = n`` inside an
    episode and fewer for its last n - 1 steps. A termination cuts the sum and
    the bootstrap; a truncation (with ``handle_timeout_termination``) cuts the
    sum but bootstraps from the last observation. ``sample`` then returns
    ``discounts = gamma ** k`` per transition, which SB3's algorithms (and
    ours) use in the target; with n = 1 ``discounts`` is None, as in SB3's own
    ReplayBuffer (unless the buffer was loaded holding longer sums). Up to
    n - 1 steps per environment wait in the buffer unstored; they are pickled
    with it, and :meth:`cut_episodes` stores them (the algorithms call it when
    ``learn`` resets the environments).

    A new transition gets the priority of the largest ``|delta|`` seen so far
    (at least 1). ``sample(batch_size, env, beta)`` draws one transition from each
    of ``batch_size`` equal slices of the total priority and returns
    :class:`PrioritizedReplayBufferSamples`. SB3's arrays (``observations``,
    ``actions``, ...) do not exist: the transitions live in :attr:`engine`, a
    :class:`pe_ddpg.PrioritizedReplayBuffer`, stored as float32. Pickling
    (``save_replay_buffer``) keeps the transitions, priorities and the random
    generator's state, so that a loaded buffer samples what this one would have.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space[Any],
        action_space: spaces.Space[Any],
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        *,
        n_steps: int = 1,
        gamma: float = 0.99,
        alpha: float = 0.6,
        eps: float = 1e-6,
        seed: int | None = None,
    ) -> None:
        for name, space in (("observation_space", observation_space), ("action_space", action_space)):
            if not isinstance(space, spaces.Box):
                raise ValueError(f"PrioritizedReplayBuffer needs a Box {name}, got {space}")
        if optimize_memory_usage:
            raise ValueError("PrioritizedReplayBuffer does not support optimize_memory_usage=True")
        if not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
        if not isinstance(n_steps, int) or not 1 <= n_steps <= _MAX_STEPS:
            raise ValueError(f"n_steps must be an integer from 1 to {_MAX_STEPS}, got {n_steps!r}")
        # SB3's ReplayBuffer.__init__ would allocate its numpy arrays: the engine is the storage instead.
        BaseBuffer.__init__(self, buffer_size, observation_space, action_space, device, n_envs=n_envs)
        self.buffer_size = max(buffer_size // n_envs, 1)
        self.optimize_memory_usage = False
        self.handle_timeout_termination = handle_timeout_termination
        self._engine_arguments: dict[str, Any] = {
            "capacity": self.buffer_size * n_envs, "obs_shape": get_obs_shape(observation_space),
            "act_shape": (get_action_dim(action_space),), "alpha": alpha, "eps": eps, "seed": seed}
        self._engine = buffers.PrioritizedReplayBuffer(**self._engine_arguments)
        self.n_steps = n_steps
        self.gamma = gamma
        self._returns = [NStepReturns(n_steps, gamma) for _ in range(n_envs)]  # checks n_steps and gamma
        self._last_next_obs: np.ndarray | None = None  # where each environment's episode stands
        self._holds_sums = False  # whether a stored row sums several rewards, discounted by self.gamma

    def __setstate__(self, state: dict[str, Any]) -> None:
        # A buffer pickled before n-step returns existed: one-step, nothing pending.
        if "_returns" not in state:
            state.update(n_steps=1, gamma=0.99, _last_next_obs=None,
                         _returns=[NStepReturns(1, 0.99) for _ in range(state["n_envs"])])
        # Pickled before the flag: an n-step buffer may hold sums.
        state.setdefault("_holds_sums", state["n_steps"] > 1)
        self.__dict__.update(state)

    @property
    def engine(self) -> buffers.PrioritizedReplayBuffer:
        """The C++ buffer holding the transitions: ``priorities()``, ``max_priority``, ``save``, ..."""
        return self._engine

    @property
    def alpha(self) -> float:
        return self._engine.alpha

    @property
    def eps(self) -> float:
        return self._engine.eps

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store one step of every environment: arrays with a leading dimension of ``n_envs``."""
        n = self.n_envs
        if len(infos) != n:
            raise ValueError(f"add: {len(infos)} infos for {n} environments")
        ends = np.asarray(done, dtype=np.float32).reshape(n)
        terminated = ends
        if self.handle_timeout_termination:
            truncated = np.array([info.get("TimeLimit.truncated", False) for info in infos], dtype=np.float32)
            terminated = ends * (1.0 - truncated)
        obs, action = np.reshape(obs, (n, *self.obs_shape)), np.reshape(action, (n, self.action_dim))
        reward, next_obs = np.reshape(reward, n), np.reshape(next_obs, (n, *self.obs_shape))
        if self.n_steps == 1:
            self._engine.extend(obs, action, reward, next_obs, terminated)
        else:
            ready: list[Transition] = []
            for env, returns in enumerate(self._returns):
                ready += returns.step(obs[env], action[env], float(reward[env]), next_obs[env],
                                      terminated=bool(terminated[env]), episode_ends=bool(ends[env]))
            self._store(ready)
            self._last_next_obs = next_obs.copy()
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True
            self.pos = 0

    def cut_episodes(self) -> None:
        """Store the steps still waiting for their n rewards, cut short where each episode stands: for when
        the environments are reset before their episodes ended (a time limit of the caller's). n = 1: nothing."""
        if self._last_next_obs is not None:
            for returns, next_obs in zip(self._returns, self._last_next_obs, strict=True):
                self._store(returns.cut(next_obs))

    def continue_with(self, *, n_steps: int, gamma: float, alpha: float, eps: float, source: str) -> None:
        """Make a loaded buffer go on as a model with these settings stores: its n-step sums from now on are
        ``n_steps`` long, discounted by ``gamma``.

        ValueError, the buffer unchanged, where what it holds cannot serve that model: priorities made with
        another ``alpha`` or ``eps``, or sums of more than one reward discounted by another ``gamma`` (one-step
        rows, each with its own step count, serve any gamma and any n_steps). Steps waiting for their n rewards
        are stored cut short first when n_steps changes.
        """
        for name, mine, theirs in (("alpha", self.alpha, alpha), ("eps", self.eps, eps)):
            if mine != theirs:
                raise ValueError(f"{source} holds priorities made with {name}={mine!r}; the model has "
                                 f"{name}={theirs!r}")
        waiting_sums = any(len(returns) > 1 for returns in self._returns)  # stored below, summed with self.gamma
        if gamma != self.gamma and (self._holds_sums or waiting_sums):
            raise ValueError(f"{source} holds sums of several rewards discounted with gamma={self.gamma!r}; the "
                             f"model has gamma={gamma!r} (load the model with gamma={self.gamma!r})")
        if (n_steps, gamma) != (self.n_steps, self.gamma):
            self.cut_episodes()
            self.n_steps, self.gamma = n_steps, gamma
            self._returns = [NStepReturns(n_steps, gamma) for _ in range(self.n_envs)]
            self._last_next_obs = None

    def _store(self, transitions: list[Transition]) -> None:
        if transitions:
            self._engine.extend(*(np.array(field) for field in zip(*transitions, strict=True)))
            self._holds_sums = self._holds_sums or any(transition.steps > 1 for transition in transitions)

    def sample(
        self, batch_size: int, env: VecNormalize | None = None, beta: float = 0.4
    ) -> PrioritizedReplayBufferSamples:
        """Draw ``batch_size`` transitions by priority, with importance weights for ``beta``.

        With ``env`` (a VecNormalize), observations and rewards are normalized
        through it, as SB3's buffers do. beta = 0 gives weights of 1, beta = 1
        corrects the sampling bias fully.
        """
        batch = self._engine.sample(batch_size, beta)
        # gamma ** k in float32, as SB3's NStepReplayBuffer computes it; None for one-step returns, as SB3's
        # ReplayBuffer gives (a buffer loaded into a one-step model may still hold longer sums).
        longer = self.n_steps > 1 or self._holds_sums
        discounts = self.to_torch((self.gamma ** batch.steps).reshape(-1, 1), copy=False) if longer else None
        samples = PrioritizedReplayBufferSamples(
            self.to_torch(self._normalize_obs(batch.obs, env), copy=False),  # type: ignore[arg-type]
            self.to_torch(batch.act, copy=False),
            self.to_torch(self._normalize_obs(batch.next_obs, env), copy=False),  # type: ignore[arg-type]
            self.to_torch(batch.terminated.reshape(-1, 1), copy=False),
            self.to_torch(self._normalize_reward(batch.reward.reshape(-1, 1), env), copy=False),
            discounts,
        )
        samples.weights = self.to_torch(batch.weights.reshape(-1, 1), copy=False)
        samples.indices = self.to_torch(batch.indices, copy=False)
        samples.generations = self.to_torch(batch.generations, copy=False)
        return samples

    def update_priorities(self, indices: th.Tensor | np.ndarray, td_errors: th.Tensor | np.ndarray,
                          generations: th.Tensor | np.ndarray | None = None) -> None:
        """Set the sampled slots' priorities to ``(|td_errors| + eps) ** alpha``.

        With ``generations`` (from the same samples), slots overwritten since they
        were sampled are skipped.
        """
        self._engine.update_priorities(_numpy(indices), _numpy(td_errors).reshape(-1),
                                       None if generations is None else _numpy(generations))

    def reset(self) -> None:
        """Empty the buffer (a fresh engine, seeded as at construction)."""
        super().reset()
        self._engine = buffers.PrioritizedReplayBuffer(**self._engine_arguments)
        for returns in self._returns:
            returns.clear()
        self._last_next_obs = None
        self._holds_sums = False

    def seed(self, seed: int) -> None:
        """Reseed the engine's random generator, keeping the transitions and priorities."""
        state = self._engine._export_state()
        state["rng_state"] = buffers.PrioritizedReplayBuffer(1, 1, 1, seed=seed)._export_state()["rng_state"]
        self._engine._restore_state(state)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        raise NotImplementedError("PrioritizedReplayBuffer draws by priority: use sample(), not _get_samples()")


def _discounts(model: OffPolicyAlgorithm, samples: ReplayBufferSamples) -> th.Tensor | float:
    """The bootstrap's discount per sample, gamma ** k for a k-step return, as SB3's algorithms take it."""
    return samples.discounts if samples.discounts is not None else model.gamma


def _numpy(values: th.Tensor | np.ndarray) -> np.ndarray:
    return values.detach().cpu().numpy() if isinstance(values, th.Tensor) else np.asarray(values)


class _Prioritized(OffPolicyAlgorithm):
    """What PERDDPG, PERTD3 and PERSAC add to SB3's algorithm: the buffer, beta, the weighted loss, priorities."""

    replay_buffer: PrioritizedReplayBuffer | None

    def __init__(self, policy: str | type[BasePolicy], env: GymEnv | str, *args: Any, alpha: float = 0.6,
                 beta_start: float = 0.4, eps: float = 1e-6, **kwargs: Any) -> None:
        if not 0.0 <= beta_start <= 1.0:
            raise ValueError(f"beta_start must be in [0, 1], got {beta_start!r}")
        # The engine checks alpha and eps; these are kept for save/load and for _setup_model.
        self.alpha = alpha
        self.beta_start = beta_start
        self.eps = eps
        super().__init__(policy, env, *args, **kwargs)

    @property
    def beta(self) -> float:
        """The importance-sampling exponent now: beta_start at the start of ``learn``, 1 at its end.

        Linear in SB3's progress: ``beta_start + (1 - beta_start) * (1 - progress_remaining)``
        with ``progress_remaining = 1 - num_timesteps / total_timesteps`` (the
        schedule SB3 gives the learning rate).
        """
        progress = min(max(1.0 - self._current_progress_remaining, 0.0), 1.0)
        return self.beta_start + (1.0 - self.beta_start) * progress

    def _setup_model(self) -> None:
        name = type(self).__name__
        if self.replay_buffer_class is None:
            self.replay_buffer_class = PrioritizedReplayBuffer
        elif not issubclass(self.replay_buffer_class, PrioritizedReplayBuffer):
            raise ValueError(f"{name} needs replay_buffer_class=pe_ddpg.sb3.PrioritizedReplayBuffer (or a subclass), "
                             f"got {self.replay_buffer_class.__name__}")
        given = self.replay_buffer_kwargs
        for key in ("alpha", "eps", "n_steps", "gamma"):
            if key in given and given[key] != getattr(self, key):
                raise ValueError(f"replay_buffer_kwargs has {key}={given[key]!r} but {name} has "
                                 f"{key}={getattr(self, key)!r}: pass {key}= to {name} only")
        # The buffer is built from the model's own values, which stay out of the saved replay_buffer_kwargs:
        # load(path, gamma=...) then changes the buffer's gamma with the model's (SB3 saves its n-step buffer's
        # gamma in replay_buffer_kwargs, so there the buffer keeps the old one).
        self.replay_buffer_kwargs = {"seed": self.seed, **given, "alpha": self.alpha, "eps": self.eps,
                                     "n_steps": self.n_steps, "gamma": self.gamma}
        try:
            with warnings.catch_warnings():
                # SB3 warns that n_steps is ignored with a replay_buffer_class of one's own: ours reads it above.
                warnings.filterwarnings("ignore", message=r"`n_steps=\d+` is ignored because a custom")
                super()._setup_model()
        finally:
            self.replay_buffer_kwargs = given

    def set_random_seed(self, seed: int | None = None) -> None:
        """SB3's seeding (python, numpy, torch, the action space, the env), and the buffer's generator too."""
        super().set_random_seed(seed)
        if seed is not None and self.replay_buffer is not None:
            self.replay_buffer.seed(seed)

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer``; the buffer then stores with the model's ``n_steps`` and ``gamma``
        (:meth:`PrioritizedReplayBuffer.continue_with`). Refused, the current buffer kept: a file that holds another
        kind of buffer (TypeError), or one that cannot serve this model's settings (ValueError)."""
        current = self.replay_buffer
        super().load_replay_buffer(path, truncate_last_traj)
        loaded = self.replay_buffer
        try:
            if not isinstance(loaded, PrioritizedReplayBuffer):
                raise TypeError(f"{type(self).__name__} needs a pe_ddpg.sb3.PrioritizedReplayBuffer; "
                                f"{path} holds a {type(loaded).__name__}")
            loaded.continue_with(n_steps=self.n_steps, gamma=self.gamma, alpha=self.alpha, eps=self.eps,
                                 source=str(path))
        except (TypeError, ValueError):
            self.replay_buffer = current
            raise

    def _setup_learn(self, total_timesteps: int, callback: MaybeCallback = None, reset_num_timesteps: bool = True,
                     tb_log_name: str = "run", progress_bar: bool = False) -> Any:
        # SB3 resets the environments here (a new learn, or a loaded model): the episodes under way end, and the
        # n-step sums waiting on them are stored cut short instead of running on into the next episodes.
        if (reset_num_timesteps or self._last_obs is None) and self.replay_buffer is not None:
            self.replay_buffer.cut_episodes()
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    def _ready(self) -> bool:
        """Whether the buffer holds a transition to sample: with n-step returns the first ones come n steps in."""
        return self.replay_buffer is not None and len(self.replay_buffer.engine) > 0

    def learn(self: _Algorithm, total_timesteps: int, callback: MaybeCallback = None, log_interval: int = 4,
              tb_log_name: str = "", reset_num_timesteps: bool = True, progress_bar: bool = False) -> _Algorithm:
        """SB3's ``learn``; TensorBoard runs are named after the class (PERTD3, ...) unless ``tb_log_name`` says."""
        return super().learn(total_timesteps, callback=callback, log_interval=log_interval,
                             tb_log_name=tb_log_name or type(self).__name__, reset_num_timesteps=reset_num_timesteps,
                             progress_bar=progress_bar)

    def _sample(self, batch_size: int) -> PrioritizedReplayBufferSamples:
        assert self.replay_buffer is not None
        return self.replay_buffer.sample(batch_size, env=self._vec_normalize_env, beta=self.beta)

    def _critic_loss(self, replay_data: PrioritizedReplayBufferSamples, current_q_values: Iterable[th.Tensor],
                     target_q_values: th.Tensor) -> th.Tensor:
        """``sum_k mean_j w_j (y_j - Q_k(s_j, a_j)) ** 2``; writes ``max_k |delta_jk|`` back as priorities.

        With every weight 1 this is SB3's ``sum_k mse_loss(Q_k, y)``, to the bit.
        """
        current = list(current_q_values)
        deltas = [target_q_values - q for q in current]
        with th.no_grad():
            td_abs = th.stack(deltas).abs().amax(dim=0)
        assert self.replay_buffer is not None
        self.replay_buffer.update_priorities(replay_data.indices, td_abs, replay_data.generations)
        loss = sum((replay_data.weights * delta.square()).mean() for delta in deltas)
        assert isinstance(loss, th.Tensor)
        return loss


class PERTD3(_Prioritized, TD3):
    """SB3's TD3 with prioritized replay; every TD3 argument, plus ``alpha``, ``beta_start`` and ``eps``.

    :param alpha: prioritization exponent (0: uniform; default 0.6)
    :param beta_start: importance-sampling exponent at the start of training,
        raised linearly to 1 over ``total_timesteps`` (default 0.4)
    :param eps: added to ``|delta|`` in every priority (default 1e-6)

    The critics' loss is ``sum_k mean_j w_j delta_jk ** 2`` with
    ``delta_jk = y_j - Q_k(s_j, a_j)``; the new priority of transition j is
    ``max_k |delta_jk|``, the larger of the twin critics' errors.
    """

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        # TD3.train with two changes: the weighted loss (and priorities) of _critic_loss, and beta logged.
        if not self._ready():
            return
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])

        actor_losses, critic_losses = [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            replay_data = self._sample(batch_size)
            with th.no_grad():
                noise = replay_data.actions.clone().data.normal_(0, self.target_policy_noise)
                noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
                next_actions = (self.actor_target(replay_data.next_observations) + noise).clamp(-1, 1)
                next_q_values = th.cat(self.critic_target(replay_data.next_observations, next_actions), dim=1)
                next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * _discounts(self, replay_data) \
                    * next_q_values

            current_q_values = self.critic(replay_data.observations, replay_data.actions)
            critic_loss = self._critic_loss(replay_data, current_q_values, target_q_values)
            critic_losses.append(critic_loss.item())
            self.critic.optimizer.zero_grad()
            critic_loss.backward()  # type: ignore[no-untyped-call]
            self.critic.optimizer.step()

            if self._n_updates % self.policy_delay == 0:
                actor_loss = -self.critic.q1_forward(replay_data.observations,
                                                     self.actor(replay_data.observations)).mean()
                actor_losses.append(actor_loss.item())
                self.actor.optimizer.zero_grad()
                actor_loss.backward()  # type: ignore[no-untyped-call]
                self.actor.optimizer.step()

                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
                polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
                polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        if len(actor_losses) > 0:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        self.logger.record("train/beta", self.beta)


class PERDDPG(PERTD3, DDPG):
    """SB3's DDPG (TD3 with one critic, no target smoothing, no policy delay) with prioritized replay.

    Every DDPG argument, plus ``alpha``, ``beta_start`` and ``eps`` as in
    :class:`PERTD3`; with one critic the new priority is ``|delta_j|``.
    """


class PERSAC(_Prioritized, SAC):
    """SB3's SAC with prioritized replay; every SAC argument, plus ``alpha``, ``beta_start`` and ``eps``.

    ``alpha`` is the prioritization exponent (SAC's entropy coefficient stays
    ``ent_coef``); ``beta_start`` and ``eps`` as in :class:`PERTD3`. The critics'
    loss is ``0.5 * sum_k mean_j w_j delta_jk ** 2`` (SB3's 0.5, weighted), the
    new priority ``max_k |delta_jk|``; the actor and the entropy coefficient
    learn as in SAC, unweighted.
    """

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        # SAC.train with two changes: the weighted loss (and priorities) of _critic_loss, and beta logged.
        if not self._ready():
            return
        self.policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, self.critic.optimizer]
        if self.ent_coef_optimizer is not None:
            optimizers += [self.ent_coef_optimizer]
        self._update_learning_rate(optimizers)

        ent_coef_losses, ent_coefs = [], []
        actor_losses, critic_losses = [], []
        for gradient_step in range(gradient_steps):
            replay_data = self._sample(batch_size)
            if self.use_sde:
                self.actor.reset_noise()
            actions_pi, log_prob = self.actor.action_log_prob(replay_data.observations)
            log_prob = log_prob.reshape(-1, 1)

            ent_coef_loss = None
            if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
                ent_coef = th.exp(self.log_ent_coef.detach())
                assert isinstance(self.target_entropy, float)
                ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
                ent_coef_losses.append(ent_coef_loss.item())
            else:
                ent_coef = self.ent_coef_tensor
            ent_coefs.append(ent_coef.item())
            if ent_coef_loss is not None and self.ent_coef_optimizer is not None:
                self.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()  # type: ignore[no-untyped-call]
                self.ent_coef_optimizer.step()

            with th.no_grad():
                next_actions, next_log_prob = self.actor.action_log_prob(replay_data.next_observations)
                next_q_values = th.cat(self.critic_target(replay_data.next_observations, next_actions), dim=1)
                next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
                next_q_values = next_q_values - ent_coef * next_log_prob.reshape(-1, 1)
                target_q_values = replay_data.rewards + (1 - replay_data.dones) * _discounts(self, replay_data) \
                    * next_q_values

            current_q_values = self.critic(replay_data.observations, replay_data.actions)
            critic_loss = 0.5 * self._critic_loss(replay_data, current_q_values, target_q_values)
            critic_losses.append(critic_loss.item())
            self.critic.optimizer.zero_grad()
            critic_loss.backward()  # type: ignore[no-untyped-call]
            self.critic.optimizer.step()

            q_values_pi = th.cat(self.critic(replay_data.observations, actions_pi), dim=1)
            min_qf_pi, _ = th.min(q_values_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_qf_pi).mean()
            actor_losses.append(actor_loss.item())
            self.actor.optimizer.zero_grad()
            actor_loss.backward()  # type: ignore[no-untyped-call]
            self.actor.optimizer.step()

            if gradient_step % self.target_update_interval == 0:
                polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
                polyak_update(self.batch_norm_stats, self.batch_norm_stats_target, 1.0)

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/ent_coef", np.mean(ent_coefs))
        self.logger.record("train/actor_loss", np.mean(actor_losses))
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        if len(ent_coef_losses) > 0:
            self.logger.record("train/ent_coef_loss", np.mean(ent_coef_losses))
        self.logger.record("train/beta", self.beta)
