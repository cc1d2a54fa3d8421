"""Prioritized replay in a DDPG loop of your own: pe_ddpg's buffer, your networks, your update.

    python examples/own_ddpg_loop.py --steps 20000

Only the buffer comes from pe_ddpg (its C++ sum tree); the rest is plain torch and gymnasium.
"""

from __future__ import annotations

import argparse
import copy

import gymnasium as gym
import numpy as np
import torch
from pe_ddpg import PrioritizedReplayBuffer
from torch import nn

parser = argparse.ArgumentParser(description="DDPG with pe_ddpg's prioritized replay on Pendulum-v1")
parser.add_argument("--steps", type=int, default=20_000, help="environment steps (default: %(default)s)")
parser.add_argument("--learning-starts", type=int, default=1_000, help="random steps before the first update")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()

env = gym.make("Pendulum-v1")
assert isinstance(env.action_space, gym.spaces.Box)  # DDPG's actor gives continuous actions
obs_dim, act_dim = gym.spaces.flatdim(env.observation_space), gym.spaces.flatdim(env.action_space)
max_action = float(env.action_space.high[0])
torch.manual_seed(args.seed)
rng = np.random.default_rng(args.seed)
env.action_space.seed(args.seed)  # the random steps at the start, reproducible too

actor = nn.Sequential(nn.Linear(obs_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, act_dim),
                      nn.Tanh())
critic = nn.Sequential(nn.Linear(obs_dim + act_dim, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 1))
actor_target, critic_target = copy.deepcopy(actor), copy.deepcopy(critic)
actor_optimizer = torch.optim.Adam(actor.parameters(), lr=1e-3)
critic_optimizer = torch.optim.Adam(critic.parameters(), lr=1e-3)
gamma, tau, batch_size = 0.99, 0.005, 256

# P(i) in proportion to (|delta_i| + eps) ** alpha; a new transition gets the largest priority so far.
buffer = PrioritizedReplayBuffer(100_000, obs_dim, act_dim, alpha=0.6, seed=args.seed)

obs, _ = env.reset(seed=args.seed)
returns, episode_return, updates = [], 0.0, 0
for step in range(args.steps):
    if step < args.learning_starts:
        action = env.action_space.sample()
    else:
        with torch.no_grad():
            action = actor(torch.as_tensor(obs)).numpy() * max_action
        action = np.clip(action + rng.normal(0.0, 0.1 * max_action, act_dim), -max_action, max_action)
    next_obs, reward, terminated, truncated, _ = env.step(action)
    # The action in the actor's units, [-1, 1]; only a termination (not Pendulum's time limit) stops the bootstrap.
    buffer.add(obs, action / max_action, float(reward), next_obs, terminated)
    obs, episode_return = next_obs, episode_return + float(reward)
    if terminated or truncated:
        returns.append(episode_return)
        (obs, _), episode_return = env.reset(), 0.0
    if step + 1 < args.learning_starts:
        continue

    # beta anneals from 0.4 to 1 (Schaul et al., 2016): the importance weights correct fully by the end.
    batch = buffer.sample(batch_size, beta=0.4 + 0.6 * step / args.steps)
    o, a, r, o2, done, weights = (torch.from_numpy(x) for x in (batch.obs, batch.act, batch.reward, batch.next_obs,
                                                                batch.terminated, batch.weights))
    with torch.no_grad():
        target = r + gamma * (1.0 - done) * critic_target(torch.cat([o2, actor_target(o2)], 1)).squeeze(1)
    td_error = target - critic(torch.cat([o, a], 1)).squeeze(1)
    critic_loss = (weights * td_error.pow(2)).mean()  # the weights undo the bias of sampling by priority
    critic_optimizer.zero_grad()
    critic_loss.backward()
    critic_optimizer.step()
    # The generations let the buffer skip slots overwritten since the batch was drawn.
    buffer.update_priorities(batch.indices, td_error.detach().numpy(), batch.generations)

    actor_loss = -critic(torch.cat([o, actor(o)], 1)).mean()
    actor_optimizer.zero_grad()
    actor_loss.backward()
    actor_optimizer.step()
    with torch.no_grad():
        for net, target_net in ((actor, actor_target), (critic, critic_target)):
            for p, target_p in zip(net.parameters(), target_net.parameters(), strict=True):
                target_p.lerp_(p, tau)
    updates += 1

recent = returns[-10:]
print(f"{len(returns)} episodes, {updates} updates, {len(buffer)} transitions stored; "
      f"mean return of the last {len(recent)}: {np.mean(recent):.1f}; largest |TD error|: {buffer.max_priority:.3g}")
