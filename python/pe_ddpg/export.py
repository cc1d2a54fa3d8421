"""A trained policy for deployment: the actor alone, between the task's raw observations and its own actions.

Training sees the task through :func:`pe_ddpg.make_env`: observations flattened to one row, actions rescaled
to [-1, 1] by gymnasium's RescaleAction. A controller on a plant has neither wrapper, so the exported model
carries both: it takes a batch of observations as the task gives them (float32, shape ``(batch, *obs_shape)``)
and returns the task's actions (float32, ``(batch, act_dim)``, within the action space's bounds). The agent
has no observation normalization of its own, so there is nothing else to carry.

Two formats: ONNX, for ONNX Runtime (or any other ONNX runtime) without Python's torch, and TorchScript, for
libtorch in C++ or ``torch.jit.load``.
"""

from __future__ import annotations

import contextlib
import copy
import importlib.util
import io
import logging
import os
import warnings
from collections.abc import Iterator
from typing import Literal, get_args

import numpy as np
import torch

from ._files import atomic_write
from .agent import Agent
from .config import Config, ConfigError
from .envs import make_env, task_spaces
from .networks import Actor

__all__ = ["EXPORT_FORMATS", "DeployedPolicy", "ExportFormat", "deployed_policy", "export_policy",
           "require_onnx_exporter"]

#: The file formats :func:`export_policy` writes.
ExportFormat = Literal["onnx", "torchscript"]
#: :data:`ExportFormat`'s values, the choices of ``pe-ddpg export --format``.
EXPORT_FORMATS: tuple[str, ...] = get_args(ExportFormat)
ONNX_INPUT, ONNX_OUTPUT = "observation", "action"


class DeployedPolicy(torch.nn.Module):
    """mu(s) in the task's own units: flatten each observation, the actor, then [-1, 1] mapped onto [low, high]."""

    def __init__(self, actor: Actor, action_low: np.ndarray, action_high: np.ndarray) -> None:
        super().__init__()
        self.actor = copy.deepcopy(actor).cpu().eval().requires_grad_(False)
        low, high = (np.asarray(bound, dtype=np.float64).reshape(-1) for bound in (action_low, action_high))
        # RescaleAction's affine map from [-1, 1] onto [low, high], its factors computed in float64 and rounded
        # once to float32, the precision the actor computes in.
        self.register_buffer("action_scale", torch.as_tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_offset", torch.as_tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        action: torch.Tensor = self.actor(observation.flatten(1)) * self.action_scale + self.action_offset
        return action


def deployed_policy(agent: Agent, config: Config) -> tuple[DeployedPolicy, tuple[int, ...]]:
    """The agent's actor wrapped for ``config``'s task, and the shape of one raw observation of that task."""
    env = make_env(config)
    try:
        observation_space, action_space = task_spaces(env)
    finally:
        env.close()
    return DeployedPolicy(agent.actor, action_space.low, action_space.high), tuple(observation_space.shape)


def require_onnx_exporter() -> None:
    """ConfigError naming the extra when what torch's ONNX exporter needs is not installed: looked up, not imported
    (that takes seconds, which the export itself pays), so that the check can come before any work."""
    missing = [name for name in ("onnx", "onnxscript") if importlib.util.find_spec(name) is None]
    if missing:
        raise ConfigError(f"--format onnx needs {' and '.join(missing)}, optional "
                          f"dependenc{'ies' if len(missing) > 1 else 'y'}: pip install 'pe-ddpg[export]'")


def export_policy(agent: Agent, config: Config, path: str | os.PathLike[str],
                  format: ExportFormat = "onnx") -> None:
    """Write the agent's policy for ``config``'s task to ``path`` as ONNX or TorchScript, atomically: ``path``
    holds the whole model or what it held before, never part of one.

    ONNX: one input ``observation`` and one output ``action``, the batch dimension dynamic. ConfigError for an
    unknown format or a missing extra.
    """
    if format not in EXPORT_FORMATS:
        raise ConfigError(f"--format: unknown {format!r}; choose from {', '.join(EXPORT_FORMATS)}")
    if format == "onnx":
        require_onnx_exporter()
    policy, observation_shape = deployed_policy(agent, config)
    payload = _onnx_bytes(policy, observation_shape) if format == "onnx" else _torchscript_bytes(policy)
    atomic_write(path, lambda handle: handle.write(payload))


def _onnx_bytes(policy: DeployedPolicy, observation_shape: tuple[int, ...]) -> bytes:
    # torch.export's exporter (dynamo=True), not the TorchScript-based one: the latter is deprecated since torch
    # 2.9 (it warns that it will be removed), while this one is torch's default and the one it maintains; it needs
    # onnxscript, which the export extra brings. Two rows trace the batch dimension as a symbol: an example of
    # one row would let torch.export specialize it to 1.
    example = torch.zeros((2, *observation_shape), dtype=torch.float32)
    with _quiet_exporter():
        program = torch.onnx.export(policy, (example,), input_names=[ONNX_INPUT], output_names=[ONNX_OUTPUT],
                                    dynamic_shapes=({0: torch.export.Dim("batch")},), dynamo=True, verbose=False)
    assert program is not None
    serialized: bytes = program.model_proto.SerializeToString()
    return serialized


def _torchscript_bytes(policy: DeployedPolicy) -> bytes:
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        # torch 2.13 marks TorchScript deprecated in favour of torch.export; it is still what libtorch's
        # torch::jit::load runs in C++ without a compile step, which is why the format is offered.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(torch.jit.script(policy), buffer)
    return buffer.getvalue()


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """The exporter's internal notices silenced: its deprecation warnings of torch's own internals and its log
    lines about torchvision operators that a policy does not use are nothing the caller can act on."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)
