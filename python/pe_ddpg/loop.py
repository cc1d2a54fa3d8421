"""The training loop of DDPG and PE-DDPG: Algorithm 1 of the thesis.

The two algorithms share this loop line for line. PE-DDPG's buffer samples in
proportion to the TD errors and weights the batch; DDPG's samples uniformly,
weights every transition 1 and ignores the priority updates. TD3 and the other
prioritizations change the agent and the buffer, not the loop; n-step returns
change what each environment step stores (pe_ddpg.nstep).

A real-time run (``realtime``) drives the task as a plant that steps at its
period whether or not the agent has decided (pe_ddpg.realtime), and its
updates are made by a learner thread beside the control loop rather than
between its steps (pe_ddpg.loop_learner), its thread scheduled and its
garbage collected as pe_ddpg.scheduling says; the loop is the same, the
learner that it hands each step to differs.

What happens around the loop (the run folder, the record of each episode, the evaluation and checkpoint cadence,
the end on an interrupt) is the run's lifecycle (:mod:`pe_ddpg.lifecycle`), the same in every mode.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import torch

from .agent import Agent
from .buffers import make_buffer
from .config import Config
from .envs import episode_step_limit, flat_sizes, make_env
from .lifecycle import RunLifecycle, Snapshot
from .loop_learner import make_learner
from .noise import ExplorationNoise
from .nstep import NStepReturns
from .realtime import RealTime, realtime_metrics, realtime_record
from .run_folder import TrainResult
from .scheduling import ControlThread
from .stats import BetaSchedule, episode_record

__all__ = ["train_in_process"]


def train_in_process(config: Config, life: RunLifecycle) -> TrainResult:
    """pe_ddpg.train's single-process loop: Algorithm 1, its run's life kept by ``life``."""
    env: gym.Env = make_env(config)
    try:
        # Everything that can refuse (environment, networks, buffer) is made before the run folder is written,
        # so a refusal leaves nothing behind.
        steps_per_episode = episode_step_limit(env, config)
        obs_dim, act_dim = flat_sizes(env)

        # One seed, split into independent streams for everything random.
        env_seed, noise_seed, action_seed, buffer_seed = np.random.SeedSequence(config.seed).generate_state(4)
        torch.manual_seed(config.seed)
        agent = Agent.from_config(config, obs_dim, act_dim)
        buffer = make_buffer(config, obs_dim, act_dim, seed=int(buffer_seed))
        noise = ExplorationNoise(config.noise, (act_dim,), config.noise_sigma, config.noise_theta, int(noise_seed))
        random_actions = np.random.default_rng(action_seed)
        returns = NStepReturns(config.n_step, config.gamma)
        env.reset(seed=int(env_seed))  # seeds the environment's own RNG; every episode below resets from it
        checkpoint = life.checkpoint
        if checkpoint is not None:
            agent.load_state_dict(checkpoint.agent_state)
            buffer = checkpoint.buffer
            torch.set_rng_state(checkpoint.torch_rng)
            noise.load_state_dict(checkpoint.rng_states["noise"])
            random_actions.bit_generator.state = checkpoint.rng_states["random_actions"]
            env.unwrapped.np_random.bit_generator.state = checkpoint.rng_states["env"]
        if config.realtime is not None:
            env = RealTime(env, config.realtime)
        control = ControlThread.for_run(config)  # refuses a real-time priority the process may not take
    except BaseException:
        env.close()
        raise
    total_steps = life.total_steps

    def snapshot(final: bool) -> Snapshot:
        return Snapshot(total_steps, agent.state_dict(), buffer,
                        {"noise": noise.state_dict(), "random_actions": random_actions.bit_generator.state,
                         "env": env.unwrapped.np_random.bit_generator.state})

    beta_at = BetaSchedule.of_run(config, steps_per_episode)
    learner = make_learner(config, agent, buffer, beta_at)
    try:
        # The learner's thread starts before the control thread takes its priority: a new thread inherits it.
        with life.open(), life.collecting(act=learner.act, paused=learner.paused, snapshot=snapshot), \
                learner.running(), control.running():
            while life.going():
                started = time.perf_counter()
                episode_return, episode_steps = 0.0, 0
                steps_before = env.timing.steps if isinstance(env, RealTime) else 0
                obs, _ = env.reset()
                noise.reset()
                for step in range(steps_per_episode):
                    life.check_interrupt(episode_steps)
                    if total_steps < config.random_steps:
                        action = random_actions.uniform(-1.0, 1.0, act_dim).astype(np.float32)
                    else:
                        action = np.clip(learner.act(obs) + noise.sample(), -1.0, 1.0).astype(np.float32)
                    next_obs, reward, terminated, truncated, _ = env.step(action)
                    total_steps += 1
                    episode_return += float(reward)
                    episode_steps += 1
                    ends = bool(terminated or truncated or life.budget_spent(total_steps)
                                or step == steps_per_episode - 1)
                    for transition in returns.step(obs, action, float(reward), next_obs,
                                                   terminated=bool(terminated), episode_ends=ends):
                        buffer.add(*transition)
                    learner.step_taken(total_steps)  # Algorithm 1's update every replay_period steps, or none
                    obs = next_obs
                    if ends:
                        break

                seconds = time.perf_counter() - started
                stats = learner.take_stats()
                control.between_episodes()
                record = episode_record(life.episodes_done + 1, episode_return, episode_steps, total_steps, seconds,
                                        stats)
                if isinstance(env, RealTime):
                    record.update(realtime_record(env.timing.summary(since=steps_before), stats.updates / seconds,
                                                  control.scheduling))
                life.episode_ended(record)  # records it; evaluates and checkpoints when due
    finally:
        env.close()
    metrics = realtime_metrics(env.timing.summary(), learner, control.scheduling) if isinstance(env, RealTime) else {}
    return life.result(agent, metrics)
