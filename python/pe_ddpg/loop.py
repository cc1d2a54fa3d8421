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
"""

from __future__ import annotations

import sys
import time
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from .agent import Agent
from .buffers import make_buffer
from .checkpoint import read_checkpoint, read_newest_intact, write_checkpoint
from .config import Config
from .envs import episode_step_limit, flat_sizes, make_env, task_sizes
from .evaluate import PeriodicEvaluation
from .loop_learner import make_learner
from .noise import ExplorationNoise
from .nstep import NStepReturns
from .progress import RunProgress, progress_style
from .realtime import RealTime, realtime_metrics, realtime_record
from .run_folder import EpisodeCallback, RunFolder, TrainResult, default_run_path, require_resumable
from .scheduling import ControlThread
from .stats import BetaSchedule, episode_record

__all__ = ["train_in_process"]


def train_in_process(config: Config, *, out: str | Path | None, resume: bool, progress: bool | None,
                      stop_after: int | None, on_episode: EpisodeCallback | None) -> TrainResult:
    """pe_ddpg.train's single-process loop (see :func:`pe_ddpg.train` for the arguments)."""
    env: gym.Env = make_env(config)
    evaluation: PeriodicEvaluation | None = None
    try:
        # Everything that can refuse (environment, networks, buffer, checkpoint)
        # is made before the run folder is written, so a refusal leaves nothing behind.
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
        episodes_done = total_steps = 0

        path = Path(out) if out is not None else default_run_path(config)
        checkpoint = read_newest_intact(path / "checkpoints", partial(read_checkpoint, sizes=task_sizes)
                                        ) if resume else None
        if resume:
            require_resumable(path, config, checkpoint)
        if checkpoint is not None:
            agent.load_state_dict(checkpoint.agent_state)
            buffer = checkpoint.buffer
            torch.set_rng_state(checkpoint.torch_rng)
            noise.load_state_dict(checkpoint.rng_states["noise"])
            random_actions.bit_generator.state = checkpoint.rng_states["random_actions"]
            env.unwrapped.np_random.bit_generator.state = checkpoint.rng_states["env"]
            episodes_done, total_steps = checkpoint.episodes_done, checkpoint.total_steps
        if config.realtime is not None:
            env = RealTime(env, config.realtime)
        control = ControlThread.for_run(config)  # refuses a real-time priority the process may not take
        # On resume, episodes after the checkpoint (or all, without one) are done again.
        run = RunFolder.create(path, config, resume=resume, episodes_done=episodes_done)
        try:
            evaluation = PeriodicEvaluation(config, run) if config.eval_every is not None else None
        except BaseException:
            run.discard()
            raise
    except BaseException:
        env.close()
        raise

    def save_checkpoint() -> None:
        write_checkpoint(run.checkpoints, config=config, episodes_done=episodes_done, total_steps=total_steps,
                         agent_state=agent.state_dict(), buffer=buffer, keep=config.keep_checkpoints,
                         rng_states={"noise": noise.state_dict(),
                                     "random_actions": random_actions.bit_generator.state,
                                     "env": env.unwrapped.np_random.bit_generator.state})

    beta_at = BetaSchedule.of_run(config, steps_per_episode)
    display = RunProgress(config.episodes if config.steps is None else None, config.steps, progress_style(progress))
    episode_budget = config.episodes if config.steps is None else sys.maxsize
    stop_at = episode_budget if stop_after is None else min(episode_budget, episodes_done + stop_after)
    first_episode = episodes_done

    def steps_spent() -> bool:
        return config.steps is not None and total_steps >= config.steps

    learner = make_learner(config, agent, buffer, beta_at)
    try:
        with learner.running(), control.running():  # the learner's thread first: it inherits no priority
            while episodes_done < stop_at and not steps_spent():
                started = time.perf_counter()
                episode_return, episode_steps = 0.0, 0
                steps_before = env.timing.steps if isinstance(env, RealTime) else 0
                obs, _ = env.reset()
                noise.reset()
                for step in range(steps_per_episode):
                    if total_steps < config.random_steps:
                        action = random_actions.uniform(-1.0, 1.0, act_dim).astype(np.float32)
                    else:
                        action = np.clip(learner.act(obs) + noise.sample(), -1.0, 1.0).astype(np.float32)
                    next_obs, reward, terminated, truncated, _ = env.step(action)
                    total_steps += 1
                    episode_return += float(reward)
                    episode_steps += 1
                    ends = bool(terminated or truncated or steps_spent() or step == steps_per_episode - 1)
                    for transition in returns.step(obs, action, float(reward), next_obs,
                                                   terminated=bool(terminated), episode_ends=ends):
                        buffer.add(*transition)
                    learner.step_taken(total_steps)  # Algorithm 1's update every replay_period steps, or none
                    obs = next_obs
                    if ends:
                        break

                episodes_done += 1
                seconds = time.perf_counter() - started
                stats = learner.take_stats()
                control.between_episodes()
                record = episode_record(episodes_done, episode_return, episode_steps, total_steps, seconds, stats)
                if isinstance(env, RealTime):
                    record.update(realtime_record(env.timing.summary(since=steps_before), stats.updates / seconds,
                                                  control.scheduling))
                run.append_episode(record)
                display.show(record, run.returns)
                if on_episode is not None and on_episode(record) is False:
                    stop_at = episodes_done
                ending = episodes_done == episode_budget or steps_spent()
                evaluating = evaluation is not None and evaluation.due(total_steps, ending=ending)
                checkpointing = episodes_done % config.checkpoint_every == 0 or episodes_done == stop_at or ending
                if evaluating or checkpointing:
                    with learner.paused():  # one policy for the whole evaluation; a consistent checkpoint
                        if evaluation is not None and evaluating:
                            evaluation.run(learner.act, episodes_done, total_steps)
                        if checkpointing:
                            save_checkpoint()
    except BaseException:
        if episodes_done == first_episode:
            run.discard()  # a run that failed before its first episode leaves no folder behind
        raise
    finally:
        display.close()
        env.close()
        if evaluation is not None:
            evaluation.close()
        run.close()
    metrics = realtime_metrics(env.timing.summary(), learner, control.scheduling) if isinstance(env, RealTime) else {}
    return TrainResult(run_dir=run.path, config=config, agent=agent, episodes=run.read_episodes(), metrics=metrics)
