"""Exploration noise: Gaussian, or Ornstein-Uhlenbeck as in Lillicrap et al. (2016)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["ExplorationNoise"]


class ExplorationNoise:
    """Noise added to the policy's actions, in units of half the action range.

    ``gaussian``: sigma * N(0, 1), independent at every step.
    ``ou``: x <- x - theta * x + sigma * N(0, 1) (an Ornstein-Uhlenbeck
    process with time step 1 and mean 0), restarted at 0 each episode, so
    consecutive actions are pushed the same way for a while.
    """

    def __init__(self, kind: str, shape: tuple[int, ...], sigma: float, theta: float, seed: int) -> None:
        if kind not in ("gaussian", "ou"):
            raise ValueError(f"unknown noise kind {kind!r}")
        self.kind = kind
        self.sigma = sigma
        self.theta = theta
        self._rng = np.random.default_rng(seed)
        self._state: np.ndarray = np.zeros(shape)

    def reset(self) -> None:
        """Start a new episode."""
        self._state[:] = 0.0

    def sample(self) -> np.ndarray:
        draw: np.ndarray = self._rng.standard_normal(self._state.shape)
        if self.kind == "gaussian":
            scaled: np.ndarray = self.sigma * draw
            return scaled
        self._state += -self.theta * self._state + self.sigma * draw
        state: np.ndarray = self._state.copy()
        return state

    def state_dict(self) -> dict[str, Any]:
        return {"rng": self._rng.bit_generator.state, "state": self._state.tolist()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._rng.bit_generator.state = state["rng"]
        self._state[:] = np.asarray(state["state"], dtype=float).reshape(self._state.shape)
