"""The learners: DDPG and TD3, one code path with switches; the PE- variants are the same learners fed by a
prioritized buffer.

TD3 (Fujimoto et al., 2018) is DDPG with three changes, each a setting here:
twin critics whose smaller target value is bootstrapped (``twin_critics``),
an actor and targets updated every ``policy_delay`` critic updates, and
target policy smoothing, clipped Gaussian noise on the target action
(``target_noise``, ``target_noise_clip``). With one critic, a delay of 1 and no
smoothing, the update is DDPG's, operation for operation.

The critic's loss is one of three (``critic_loss``):

- ``mse``: mean_j w_j delta_j^2 with the batch's importance weights (Schaul et
  al., 2016; all weights are 1 from a uniform buffer);
- ``huber``: LAP's loss (Fujimoto et al., 2020), the Huber loss with kappa 1 and
  no importance weights, paired with a buffer that stores max(|delta|, 1)^alpha;
- ``pal``: PAL, their prioritized approximation loss for uniform sampling, which
  has LAP's expected gradient: per critic mean_j f(delta_j) with
  f(x) = x^2 / 2 where |x| < 1 and |x|^(1 + alpha) / (1 + alpha) elsewhere, the
  sum over critics divided by mean_j max(|delta_j|, 1)^alpha (not differentiated).

With twin critics each critic has its own TD error against the shared target;
the TD error returned (and so the new priority) is, per transition, the one of
larger magnitude, as in the LAP authors' code.
"""

from __future__ import annotations

import copy
import inspect
import io
import os
import sys
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Protocol, get_args

import numpy as np
import torch

from ._files import atomic_write
from .config import (
    Config,
    ConfigError,
    CriticLoss,
    Device,
    FinalLayerInit,
    WeightNormalization,
    check_non_negative,
    check_setting,
)
from .networks import Actor, Critic

__all__ = ["HYPERPARAMETERS", "Agent", "BatchLike", "UpdateResult"]


class BatchLike(Protocol):
    """What an update reads from a batch: a buffer's :class:`~pe_ddpg.buffers.Batch`, or one drawn from shards."""

    @property
    def obs(self) -> np.ndarray: ...
    @property
    def act(self) -> np.ndarray: ...
    @property
    def reward(self) -> np.ndarray: ...
    @property
    def next_obs(self) -> np.ndarray: ...
    @property
    def terminated(self) -> np.ndarray: ...
    @property
    def steps(self) -> np.ndarray: ...
    @property
    def weights(self) -> np.ndarray: ...


@dataclass(frozen=True)
class UpdateResult:
    """What one minibatch update measured."""

    td_errors: np.ndarray
    """delta_j = r_j + gamma^k_j (1 - terminated_j) Q'(s'_j, a'_j) - Q(s_j, a_j), before the update (float32), k_j the
    steps r_j sums (1 but for n-step returns); with twin critics the one of larger magnitude."""
    critic_loss: float
    """The critic's loss (mean_j w_j delta_j^2 for ``mse``), summed over twin critics."""
    actor_loss: float | None
    """-mean_j Q(s_j, mu(s_j)) after the critic's update; None when this update left the actor alone (TD3's delay)."""


class Agent:
    """Actor, critic(s), their targets and optimizers: one DDPG or TD3 update at a time.

    Actions are in [-1, 1] per dimension: :func:`pe_ddpg.make_env` rescales the
    environment's action space to that range.
    """

    def __init__(self, obs_dim: int, act_dim: int, *, hidden_sizes: tuple[int, int] = (400, 300),
                 critic_action_layer: int = 2, final_layer_init: FinalLayerInit = "lillicrap",
                 actor_lr: float = 1e-3, critic_lr: float = 1e-3,
                 critic_weight_decay: float = 0.0,
                 gamma: float = 0.99, tau: float = 5e-3, weight_normalization: WeightNormalization = "buffer",
                 twin_critics: bool = False, policy_delay: int = 1, target_noise: float = 0.0,
                 target_noise_clip: float = 0.5, critic_loss: CriticLoss = "mse", loss_alpha: float = 0.4,
                 device: Device = "cpu") -> None:
        # The keyword parameters above are the agent's hyperparameters, declared once: its state records them
        # (HYPERPARAMETERS, read from this signature) and from_config fills them from a Config by the same names.
        given = locals()
        # The settings' own checks, the ones Config runs (an Agent is also made without one); critic_loss and
        # loss_alpha are the agent's own, derived from the algorithm and alpha.
        for name, value in (("weight_normalization", weight_normalization), ("device", device),
                            ("policy_delay", policy_delay), ("target_noise", target_noise),
                            ("target_noise_clip", target_noise_clip)):
            check_setting(name, value)
        if critic_loss not in get_args(CriticLoss):
            raise ValueError(f"critic_loss must be one of {', '.join(get_args(CriticLoss))}; got {critic_loss!r}")
        check_non_negative("loss_alpha", loss_alpha)
        if device == "cuda" and not torch.cuda.is_available():
            raise ConfigError(f"device='cuda', but torch {torch.__version__} finds no CUDA device "
                              f"(built with CUDA {torch.version.cuda})")
        self.hyperparameters: dict[str, Any] = {"obs_dim": obs_dim, "act_dim": act_dim,
                                                **{name: given[name] for name in HYPERPARAMETERS if name != "device"}}
        self.hyperparameters["hidden_sizes"] = tuple(hidden_sizes)
        self.gamma = gamma
        self.tau = tau
        self.weight_normalization = weight_normalization
        self.policy_delay = policy_delay
        self.target_noise, self.target_noise_clip = target_noise, target_noise_clip
        self.critic_loss_kind: CriticLoss = critic_loss
        self.loss_alpha = loss_alpha
        self.updates = 0  # critic updates so far: the actor's delay counts them
        self.device = torch.device(device)
        self.actor = Actor(obs_dim, act_dim, hidden_sizes, final_layer_init).to(self.device)
        self.critic = Critic(obs_dim, act_dim, hidden_sizes, critic_action_layer, final_layer_init).to(self.device)
        # The second critic is made after the first, so one critic draws the
        # same initial weights from torch's RNG as DDPG always has.
        self.critic_2 = (Critic(obs_dim, act_dim, hidden_sizes, critic_action_layer, final_layer_init).to(self.device)
                         if twin_critics else None)
        self.actor_target = _frozen_copy(self.actor)
        self.critic_target = _frozen_copy(self.critic)
        self.critic_2_target = _frozen_copy(self.critic_2) if self.critic_2 is not None else None
        critic_parameters = [*self.critic.parameters(), *(self.critic_2.parameters() if self.critic_2 else ())]
        # Fused Adam: one kernel for all parameters instead of several per tensor.
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=actor_lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(critic_parameters, lr=critic_lr,
                                                 weight_decay=critic_weight_decay, fused=True)
        self._actor_parameters: list[torch.Tensor] = list(self.actor.parameters())
        self._online: list[torch.Tensor] = [*self.actor.parameters(), *critic_parameters]
        self._targets: list[torch.Tensor] = [
            *self.actor_target.parameters(), *self.critic_target.parameters(),
            *(self.critic_2_target.parameters() if self.critic_2_target is not None else ())]

    @classmethod
    def from_config(cls, config: Config, obs_dim: int, act_dim: int) -> Agent:
        """The agent ``config`` describes: each hyperparameter from the setting of its name, but for those below."""
        td3 = config.twin_delayed
        derived: dict[str, Any] = {"twin_critics": td3, "policy_delay": config.policy_delay if td3 else 1,
                                   "target_noise": config.target_noise if td3 else 0.0, "loss_alpha": config.alpha}
        return cls(obs_dim, act_dim, **{name: derived[name] if name in derived else getattr(config, name)
                                        for name in HYPERPARAMETERS})

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic policy's action mu(obs), float32 in [-1, 1]."""
        with torch.inference_mode():
            action: np.ndarray = self.actor(torch.as_tensor(obs, dtype=torch.float32, device=self.device)).cpu().numpy()
        return action

    def critic_loss(self, batch: BatchLike) -> tuple[torch.Tensor, torch.Tensor]:
        """The critic's loss (with its graph) and the TD errors delta_j (see the module docstring).

        delta_j = r_j + gamma^k_j (1 - terminated_j) Q'(s'_j, a'_j) - Q(s_j, a_j), with k_j = batch.steps[j], the
        environment steps r_j sums (1 for one-step transitions): only termination stops the bootstrap, a time
        limit (truncation) does not.
        """
        return self._critic_loss(*_tensors(batch, self.device, self.gamma))

    def td_errors(self, obs: np.ndarray, act: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
                  terminated: np.ndarray, steps: np.ndarray | None = None) -> np.ndarray:
        """delta_j of transitions not sampled from a buffer (float32; with twin critics the one of larger magnitude):
        what an Ape-X actor gives as their initial priorities. steps: each reward's step count (None: 1 each)."""
        counts = np.ones(len(reward), dtype=np.float32) if steps is None else steps
        arrays = (obs, act, reward, next_obs, terminated, discounts(self.gamma, counts), np.ones(len(reward)))
        with torch.inference_mode():
            _, td_errors = self._critic_loss(*(torch.as_tensor(a, dtype=torch.float32, device=self.device)
                                               for a in arrays))
        result: np.ndarray = td_errors.cpu().numpy()
        return result

    def update(self, batch: BatchLike) -> UpdateResult:
        """One step of Algorithm 1 on a minibatch: the critic(s), then, every policy_delay-th time, the actor and
        the targets.

        The TD errors it returns are the new priorities of the batch's transitions.
        """
        tensors = _tensors(batch, self.device, self.gamma)
        critic_loss, td_errors = self._critic_loss(*tensors)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()  # type: ignore[no-untyped-call]
        self.critic_optimizer.step()
        self.updates += 1
        if self.updates % self.policy_delay:
            return UpdateResult(td_errors.detach().cpu().numpy(), critic_loss.item(), None)

        obs = tensors[0]
        actor_loss = -self.critic(obs, self.actor(obs)).mean()
        # Gradients for the actor only: the critic's own would be thrown away.
        gradients = torch.autograd.grad(actor_loss, self._actor_parameters)
        for parameter, gradient in zip(self._actor_parameters, gradients, strict=True):
            parameter.grad = gradient
        self.actor_optimizer.step()

        with torch.no_grad():
            torch._foreach_lerp_(self._targets, self._online, self.tau)
        return UpdateResult(td_errors.detach().cpu().numpy(), critic_loss.item(), actor_loss.item())

    def _critic_loss(self, obs: torch.Tensor, act: torch.Tensor, reward: torch.Tensor, next_obs: torch.Tensor,
                     terminated: torch.Tensor, discount: torch.Tensor,
                     weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            next_act = self.actor_target(next_obs)
            if self.target_noise > 0.0:
                smoothing = (torch.randn_like(next_act) * self.target_noise).clamp_(-self.target_noise_clip,
                                                                                     self.target_noise_clip)
                next_act = (next_act + smoothing).clamp_(-1.0, 1.0)
            next_q = self.critic_target(next_obs, next_act)
            if self.critic_2_target is not None:
                next_q = torch.minimum(next_q, self.critic_2_target(next_obs, next_act))
            target = reward + discount * (1.0 - terminated) * next_q
        td_errors = [target - self.critic(obs, act)]
        if self.critic_2 is not None:
            td_errors.append(target - self.critic_2(obs, act))
        if self.critic_loss_kind == "mse":
            if self.weight_normalization == "batch":
                weights = weights / weights.max()
            loss = _sum_of((weights * delta.square()).mean() for delta in td_errors)
        elif self.critic_loss_kind == "huber":
            loss = _sum_of(torch.nn.functional.huber_loss(delta, torch.zeros_like(delta), delta=1.0)
                          for delta in td_errors)
        else:
            with torch.no_grad():
                largest = torch.stack(td_errors).abs().amax(dim=0)
                normalizer = largest.clamp(min=1.0).pow(self.loss_alpha).mean()
            loss = _sum_of(_pal(delta, self.loss_alpha) for delta in td_errors) / normalizer
        if len(td_errors) == 1:
            return loss, td_errors[0]
        first, second = td_errors
        return loss, torch.where(first.abs() >= second.abs(), first, second)

    def state_dict(self) -> dict[str, Any]:
        """Everything that changes during training (for checkpoints)."""
        return {
            "hyperparameters": dict(self.hyperparameters),
            "updates": self.updates,
            **{name: getattr(self, name).state_dict() for name in self._module_names()},
        }

    def network_state_dict(self) -> dict[str, Any]:
        """The networks' weights, on the CPU: what acting and initial priorities need, without the optimizers."""
        return {name: {key: value.detach().cpu() for key, value in getattr(self, name).state_dict().items()}
                for name in self._module_names() if not name.endswith("_optimizer")}

    def load_network_state_dict(self, state: dict[str, Any]) -> None:
        for name, weights in state.items():
            getattr(self, name).load_state_dict(weights)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        mine, theirs = self.hyperparameters, state["hyperparameters"]
        shape_keys = ("obs_dim", "act_dim", "hidden_sizes")
        if any(_as_tuple(mine[k]) != _as_tuple(theirs[k]) for k in shape_keys):
            raise ValueError("the saved networks have other shapes: "
                             + ", ".join(f"{k} {theirs[k]} (here {mine[k]})" for k in shape_keys))
        # Agents saved before the setting existed took the action at layer 2.
        if mine.get("critic_action_layer", 2) != theirs.get("critic_action_layer", 2):
            raise ValueError(f"the saved critic takes the action at layer {theirs.get('critic_action_layer', 2)}, "
                             f"this one at layer {mine.get('critic_action_layer', 2)}")
        if bool(mine.get("twin_critics")) != bool(theirs.get("twin_critics")):
            raise ValueError(f"the saved agent has {'two critics' if theirs.get('twin_critics') else 'one critic'}, "
                             f"this one {'two' if mine.get('twin_critics') else 'one'}")
        for name in self._module_names():
            getattr(self, name).load_state_dict(state[name])
        self.updates = int(state.get("updates", 0))

    def _module_names(self) -> tuple[str, ...]:
        twins = ("critic_2", "critic_2_target") if self.critic_2 is not None else ()
        return ("actor", "critic", "actor_target", "critic_target", *twins, "actor_optimizer", "critic_optimizer")

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the agent (networks, targets, optimizers) to ``path``, atomically."""
        payload = io.BytesIO()
        torch.save(self.state_dict(), payload)
        atomic_write(path, lambda handle: handle.write(payload.getbuffer()))

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Agent:
        """Read an agent written by :meth:`save`; never runs code from the file."""
        state = _load_tensors(path)
        hyperparameters = dict(state["hyperparameters"])
        hyperparameters["hidden_sizes"] = tuple(hyperparameters["hidden_sizes"])
        obs_dim, act_dim = hyperparameters.pop("obs_dim"), hyperparameters.pop("act_dim")
        agent = cls(obs_dim, act_dim, **hyperparameters)
        agent.load_state_dict(state)
        return agent


def _sum_of(losses: Iterable[torch.Tensor]) -> torch.Tensor:
    """The sum of one or two scalar losses (for one critic exactly the loss itself, not 0 + loss)."""
    total: torch.Tensor | None = None
    for loss in losses:
        total = loss if total is None else total + loss
    assert total is not None
    return total


def _pal(delta: torch.Tensor, alpha: float) -> torch.Tensor:
    """PAL's per-critic loss (Fujimoto et al., 2020) with their minimum priority 1."""
    magnitude = delta.abs()
    return torch.where(magnitude < 1.0, 0.5 * delta.square(), magnitude.pow(1.0 + alpha) / (1.0 + alpha)).mean()


def discounts(gamma: float, steps: np.ndarray) -> np.ndarray:
    """gamma ** k for each step count k, float32, each rounded once from Python's double: a one-step batch gets
    float32(gamma), the very factor ``gamma * tensor`` multiplies by, so its targets are those of the one-step
    formula bit for bit."""
    counts, where = np.unique(steps, return_inverse=True)
    factors: np.ndarray = np.array([gamma ** int(k) for k in counts], dtype=np.float32)[where.reshape(-1)]
    return factors


def _tensors(batch: BatchLike, device: torch.device, gamma: float) -> tuple[torch.Tensor, ...]:
    """The batch's arrays as tensors on ``device`` (on the CPU sharing their memory): obs, act, reward, next_obs,
    terminated, the bootstrap's discount gamma ** steps, weights."""
    return tuple(torch.from_numpy(array).to(device) for array in
                 (batch.obs, batch.act, batch.reward, batch.next_obs, batch.terminated,
                  discounts(gamma, batch.steps), batch.weights))


def _as_tuple(value: Any) -> tuple[Any, ...]:
    return tuple(value) if isinstance(value, list | tuple) else (value,)



HYPERPARAMETERS = tuple(name for name, parameter in inspect.signature(Agent.__init__).parameters.items()
                        if parameter.kind is inspect.Parameter.KEYWORD_ONLY)
"""The agent's hyperparameters: the keyword parameters of :class:`Agent`, in order (its state records all but
``device``, where it trains, which a checkpoint does not fix)."""


def _frozen_copy(network: torch.nn.Module) -> torch.nn.Module:
    target = copy.deepcopy(network)
    target.requires_grad_(False)
    return target


def _load_tensors(path: str | os.PathLike[str]) -> dict[str, Any]:
    """torch.load restricted to tensors and plain containers (weights_only): no pickled code runs."""
    try:
        state: dict[str, Any] = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as error:
        raise ValueError(f"{path}: not a readable pe_ddpg agent file ({type(error).__name__}: {error})") from None
    return state


@contextmanager
def torch_settings(threads: int, flush_denormals: bool | None) -> Iterator[None]:
    """torch's process-wide settings for a run (its threads; flushing subnormals to zero unless None), put back as
    they were when it ends: a library call must not leave the caller's floating-point state changed."""
    threads_before, flushing_before = torch.get_num_threads(), _flushes_subnormals()
    torch.set_num_threads(threads)
    if flush_denormals is not None:
        torch.set_flush_denormal(flush_denormals)
    try:
        yield
    finally:
        torch.set_num_threads(threads_before)
        if flush_denormals is not None:
            torch.set_flush_denormal(flushing_before)


def _flushes_subnormals() -> bool:
    """Whether this thread's floating-point unit flushes subnormal results to zero (torch.set_flush_denormal sets
    the flag that Python's own float arithmetic obeys too; torch has no getter)."""
    smallest_normal = sys.float_info.min
    return smallest_normal / 2.0 == 0.0
