"""Environments the tests' Ray workers can make too: ``gym.make("toy_envs:PeDdpgTest/Target-v0")`` imports this
module (the tests put their folder on the workers' PYTHONPATH), which registers them."""

from __future__ import annotations

import os
import signal
import time
from typing import Any

import gymnasium as gym
import numpy as np


class Target(gym.Env[np.ndarray, np.ndarray]):
    """Each step shows a target in [-1, 1]; the reward is -(action - target)^2. A random policy scores about
    -2/3 per step, the policy mu(s) = s scores 0: a few hundred updates learn it."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._target = self.np_random.uniform(-1.0, 1.0, (1,)).astype(np.float32)
        return self._target.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        reward = -float(np.square(np.asarray(action, dtype=np.float64) - self._target).sum())
        self._target = self.np_random.uniform(-1.0, 1.0, (1,)).astype(np.float32)
        return self._target.copy(), reward, False, False, {}


gym.register("PeDdpgTest/Target-v0", entry_point=Target, max_episode_steps=25)


class SlowStart(Target):
    """Target whose making takes ``seconds`` inside a Ray actor (at once elsewhere): an actor slow to start, as on
    a busy node."""

    def __init__(self, seconds: float = 20.0) -> None:
        super().__init__()
        import ray

        if ray.is_initialized() and ray.get_runtime_context().get_actor_id() is not None:
            time.sleep(seconds)


gym.register("PeDdpgTest/SlowStart-v0", entry_point=SlowStart, max_episode_steps=25)


class Unmakeable(Target):
    """Target that cannot be made inside a Ray actor: a plant reachable from the driver's machine only."""

    def __init__(self) -> None:
        super().__init__()
        import ray

        if ray.is_initialized() and ray.get_runtime_context().get_actor_id() is not None:
            raise RuntimeError("no plant on this node")


gym.register("PeDdpgTest/Unmakeable-v0", entry_point=Unmakeable, max_episode_steps=25)


class Count(gym.Env[np.ndarray, np.ndarray]):
    """The state is the step within the episode, t; the reward of step t is t + 1, whatever the action. Terminates
    after ``terminate_after`` steps if that is set: every return and bootstrap can be written out by hand."""

    observation_space = gym.spaces.Box(0.0, 1e6, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, terminate_after: int | None = None) -> None:
        self.terminate_after = terminate_after

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._t = 0
        return np.array([0.0], np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._t += 1
        terminated = self.terminate_after is not None and self._t == self.terminate_after
        return np.array([self._t], np.float32), float(self._t), terminated, False, {}


gym.register("PeDdpgTest/Count-v0", entry_point=Count, max_episode_steps=10)
gym.register("PeDdpgTest/CountTo7-v0", entry_point=Count, max_episode_steps=10, kwargs={"terminate_after": 7})


class Broken(Target):
    """Target that raises at its 30th step: an environment with a bug; with ``killed``, its process is killed
    there instead, as the out-of-memory killer would kill it."""

    def __init__(self, killed: bool = False) -> None:
        super().__init__()
        self._killed = killed

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        self._steps = 0
        return super().reset(seed=seed, options=options)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._steps += 1
        if self._steps == 30:
            if self._killed:
                os.kill(os.getpid(), signal.SIGKILL)
            raise RuntimeError("the plant's sensor failed")
        return super().step(action)


gym.register("PeDdpgTest/Broken-v0", entry_point=Broken, max_episode_steps=50)
gym.register("PeDdpgTest/Killed-v0", entry_point=Broken, max_episode_steps=50, kwargs={"killed": True})



class Interrupting(Target):
    """Target that signals its own process at the environment steps listed in PE_DDPG_TEST_SIGNALS, counted over
    the instance's life (``60:SIGTERM,61:SIGINT``): an interrupt that comes in the middle of an episode, at a step
    known beforehand. Without the variable, Target."""

    def __init__(self) -> None:
        super().__init__()
        self._steps = 0
        self._signals = {int(step): getattr(signal, name) for step, name in
                         (item.split(":") for item in os.environ.get("PE_DDPG_TEST_SIGNALS", "").split(",") if item)}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._steps += 1
        if self._steps in self._signals:
            os.kill(os.getpid(), self._signals[self._steps])
        return super().step(action)


gym.register("PeDdpgTest/Interrupting-v0", entry_point=Interrupting, max_episode_steps=25)
