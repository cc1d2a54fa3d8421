"""Actor and critic networks of DDPG (Lillicrap et al., 2016), as used by the thesis."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from .config import FinalLayerInit

__all__ = ["Actor", "Critic"]

# Lillicrap et al.: the final layers start near zero (uniform in +-3e-3), so
# that the first actions and Q-values are near zero ("lillicrap"); the hidden
# layers, and with "fan_in" the final ones too, use fan-in uniform
# initialization, the bounds of PyTorch's default for nn.Linear.
_FINAL_LAYER_SCALE = {"lillicrap": 3e-3, "fan_in": None}


def _fan_in_uniform(layer: nn.Linear, bound: float | None = None) -> nn.Linear:
    limit = 1.0 / math.sqrt(layer.in_features) if bound is None else bound
    nn.init.uniform_(layer.weight, -limit, limit)
    nn.init.uniform_(layer.bias, -limit, limit)
    return layer


def _final_layer(in_features: int, out_features: int, init: FinalLayerInit) -> nn.Linear:
    if init not in _FINAL_LAYER_SCALE:
        raise ValueError(f"final_layer_init must be one of {', '.join(_FINAL_LAYER_SCALE)}; got {init!r}")
    return _fan_in_uniform(nn.Linear(in_features, out_features), _FINAL_LAYER_SCALE[init])


class Actor(nn.Module):
    """mu(s): obs -> hidden -> hidden -> tanh, an action in [-1, 1]^act_dim."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, int],
                 final_layer_init: FinalLayerInit = "lillicrap") -> None:
        super().__init__()
        self.hidden1 = _fan_in_uniform(nn.Linear(obs_dim, hidden[0]))
        self.hidden2 = _fan_in_uniform(nn.Linear(hidden[0], hidden[1]))
        self.output = _final_layer(hidden[1], act_dim, final_layer_init)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = torch.relu(self.hidden1(obs))
        x = torch.relu(self.hidden2(x))
        return torch.tanh(self.output(x))

    def numpy_weights(self) -> list[np.ndarray]:
        """Copies of the weights and biases, layer by layer, as float32 arrays on the CPU: what
        :meth:`numpy_forward` computes with."""
        return [parameter.detach().cpu().numpy().astype(np.float32, copy=True) for parameter in self.parameters()]

    @staticmethod
    def numpy_forward(weights: Sequence[np.ndarray], obs: np.ndarray) -> np.ndarray:
        """mu(obs) for one observation, in numpy, from :meth:`numpy_weights`: the same function as
        :meth:`forward` (to float32 rounding), for a control loop that acts beside a learner. At batch 1 a module
        call is mostly Python, which holds the GIL the learner's thread waits for; this is a few matrix products
        (docs/guide/realtime.md compares the two)."""
        w1, b1, w2, b2, w3, b3 = weights
        x = np.maximum(w1 @ np.asarray(obs, dtype=np.float32) + b1, 0.0)
        x = np.maximum(w2 @ x + b2, 0.0)
        action: np.ndarray = np.tanh(w3 @ x + b3)
        return action


class Critic(nn.Module):
    """Q(s, a): obs -> hidden, then [hidden, action] -> hidden -> one value per row (action_layer 2, Lillicrap et
    al.), or [obs, action] -> hidden -> hidden -> one value (action_layer 1, Fujimoto et al.'s TD3)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, int], action_layer: int = 2,
                 final_layer_init: FinalLayerInit = "lillicrap") -> None:
        super().__init__()
        if action_layer not in (1, 2):
            raise ValueError(f"action_layer must be 1 or 2, got {action_layer!r}")
        self.action_layer = action_layer
        first, second = (obs_dim + act_dim, hidden[0]) if action_layer == 1 else (obs_dim, hidden[0] + act_dim)
        self.hidden1 = _fan_in_uniform(nn.Linear(first, hidden[0]))
        self.hidden2 = _fan_in_uniform(nn.Linear(second, hidden[1]))
        self.output = _final_layer(hidden[1], 1, final_layer_init)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        if self.action_layer == 1:
            x = torch.relu(self.hidden2(torch.relu(self.hidden1(torch.cat((obs, act), dim=-1)))))
        else:
            x = torch.relu(self.hidden1(obs))
            x = torch.relu(self.hidden2(torch.cat((x, act), dim=-1)))
        # (batch,) rather than (batch, 1): a column would broadcast against the
        # rewards into a (batch, batch) matrix without any error.
        value: torch.Tensor = self.output(x).squeeze(-1)
        return value
