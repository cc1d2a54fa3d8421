"""Agent.update as plain torch code: zero_grad, backward, ``optimizer.step()``, ``np.unique`` for the discounts.

The package's update changes only the Python around the same arithmetic (pe_ddpg.agent says how); this one is
what it is held to, bit for bit (tests/test_update_equality.py), and what bench/update_bench.py measures it
against, with each of the package's changes switched on alone.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from pe_ddpg import Agent
from pe_ddpg.agent import _FusedAdamStep, discounts


class ReferenceUpdate:
    """One agent's update, the plain way unless a switch says otherwise.

    fused_adam: the gradients from torch.autograd.grad straight to Adam's fused kernel on cached lists;
    one_step_discounts: the package's ``discounts`` (no sort when every step count is 1);
    no_copy_on_cpu: ``torch.from_numpy`` without ``.to(device)`` on the CPU.
    """

    def __init__(self, agent: Agent, *, fused_adam: bool = False, one_step_discounts: bool = False,
                 no_copy_on_cpu: bool = False) -> None:
        self.agent = agent
        self.one_step_discounts, self.no_copy_on_cpu = one_step_discounts, no_copy_on_cpu
        self.critic_step = _FusedAdamStep(agent.critic_optimizer) if fused_adam else None
        self.actor_step = _FusedAdamStep(agent.actor_optimizer) if fused_adam else None
        self.critic_parameters = [parameter for group in agent.critic_optimizer.param_groups
                                  for parameter in group["params"]]
        self.actor_parameters = list(agent.actor.parameters())

    def __call__(self, batch: Any) -> tuple[np.ndarray, float, float | None]:
        """td_errors, critic_loss, actor_loss (None when TD3's delay leaves the actor alone)."""
        agent = self.agent
        if self.one_step_discounts:
            discount = discounts(agent.gamma, batch.steps)
        else:
            counts, where = np.unique(batch.steps, return_inverse=True)
            discount = np.array([agent.gamma ** int(k) for k in counts], dtype=np.float32)[where.reshape(-1)]
        arrays = (batch.obs, batch.act, batch.reward, batch.next_obs, batch.terminated, discount, batch.weights)
        tensors = tuple(torch.from_numpy(array) if self.no_copy_on_cpu else torch.from_numpy(array).to(agent.device)
                        for array in arrays)
        critic_loss, td_errors = agent._critic_loss(*tensors)
        if self.critic_step is not None:
            self.critic_step(torch.autograd.grad(critic_loss, self.critic_parameters))
        else:
            agent.critic_optimizer.zero_grad(set_to_none=True)
            critic_loss.backward()  # type: ignore[no-untyped-call]
            agent.critic_optimizer.step()
        agent.updates += 1
        if agent.updates % agent.policy_delay:
            return td_errors.detach().cpu().numpy(), critic_loss.item(), None
        obs = tensors[0]
        actor_loss = -agent.critic(obs, agent.actor(obs)).mean()
        gradients = torch.autograd.grad(actor_loss, self.actor_parameters)
        if self.actor_step is not None:
            self.actor_step(gradients)
        else:
            for parameter, gradient in zip(self.actor_parameters, gradients, strict=True):
                parameter.grad = gradient
            agent.actor_optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(agent._targets, agent._online, agent.tau)
        return td_errors.detach().cpu().numpy(), critic_loss.item(), actor_loss.item()
