"""pe-ddpg export: the exported policy gives the task's action the agent gives (its [-1, 1] action rescaled as
make_env's RescaleAction does), from raw observations, in ONNX Runtime and TorchScript; bad input gets one line
and writes nothing.

ONNX's tests are slow: torch's ONNX exporter takes seconds to import and trace.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from pe_ddpg import Agent, Config, load_agent, make_env, preset, train
from pe_ddpg.export import export_policy
from test_cli import one_line_error, run_cli, snapshot

ROOT = Path(__file__).resolve().parents[1]
OBSERVATIONS = 1000
TOLERANCE = 1e-5


class _Matrix(gym.Env[np.ndarray, np.ndarray]):
    """Observations that are 2 x 3 matrices, actions with bounds that are neither symmetric nor equal: what the
    exported model must flatten and rescale."""

    observation_space = gym.spaces.Box(-5.0, 5.0, (2, 3), np.float32)
    action_space = gym.spaces.Box(np.array([-2.0, 0.5], np.float32), np.array([3.0, 10.0], np.float32))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        return self.observation_space.sample(), 0.0, False, False, {}


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Pendulum run of two 20-step episodes whose updates have moved the actor away from its initial weights."""
    folder = tmp_path_factory.mktemp("export") / "run"
    train(preset("thesis", episodes=2, max_episode_steps=20, hidden_sizes=(8, 8), learning_starts=5,
                 checkpoint_every=1), out=folder, progress=False)
    return folder


@pytest.fixture(scope="module")
def matrix_task() -> Iterator[tuple[Agent, Config]]:
    """An untrained agent for _Matrix, its last layer initialized wide (fan_in) so that its actions spread over
    [-1, 1] and a wrong scale would show, not only a wrong offset."""
    gym.register("PeDdpgTest/Matrix-v0", entry_point=_Matrix, max_episode_steps=10)
    try:
        config = preset("default", env_id="PeDdpgTest/Matrix-v0", hidden_sizes=(16, 16), final_layer_init="fan_in")
        torch.manual_seed(0)
        yield Agent.from_config(config, 6, 2), config
    finally:
        gym.registry.pop("PeDdpgTest/Matrix-v0")


def observations(config: Config, count: int = OBSERVATIONS) -> np.ndarray:
    """``count`` raw observations of the task, uniform over its observation space (float32)."""
    env = gym.make(config.env_id)
    space = env.observation_space
    env.close()
    assert isinstance(space, gym.spaces.Box)
    return np.random.default_rng(0).uniform(space.low, space.high, (count, *space.shape)).astype(np.float32)


def task_actions(agent: Agent, config: Config, raw: np.ndarray) -> np.ndarray:
    """The agent's actions for raw observations, mapped to the task's bounds by make_env's own RescaleAction."""
    env = make_env(config)
    actions: np.ndarray = env.action(agent.act(raw.reshape(len(raw), -1)))
    env.close()
    return actions


def torchscript_actions(path: Path, raw: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch 2.13 marks TorchScript deprecated
        policy = torch.jit.load(str(path))
    with torch.inference_mode():
        actions: np.ndarray = policy(torch.from_numpy(raw)).numpy()
    return actions


def onnx_actions(path: Path, raw: np.ndarray) -> np.ndarray:
    import onnxruntime

    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (actions,) = session.run(["action"], {"observation": raw})
    return np.asarray(actions)


def test_torchscript_policy_gives_the_agents_task_action(trained_run: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "policy.pt"
    code, printed, err = run_cli(["export", str(trained_run), "--format", "torchscript", "--out", str(out)], capsys)
    assert code == 0, err
    assert f"as torchscript in {out}" in printed
    agent, config = load_agent(trained_run)
    raw = observations(config)
    expected = task_actions(agent, config, raw)
    assert expected.shape == (OBSERVATIONS, 1)
    assert np.abs(torchscript_actions(out, raw) - expected).max() <= TOLERANCE
    assert np.abs(torchscript_actions(out, raw[:1]) - expected[:1]).max() <= TOLERANCE


def test_the_exported_policy_flattens_observations_and_rescales_to_the_tasks_bounds(
        matrix_task: tuple[Agent, Config], tmp_path: Path) -> None:
    agent, config = matrix_task
    raw = observations(config)
    expected = task_actions(agent, config, raw)
    # The reference itself: beyond [-1, 1], and spread over most of each bound, so that the scaling is tested.
    assert expected[:, 1].min() > 0.5 and expected[:, 1].max() > 1.0
    assert np.ptp(expected, axis=0).min() > 1.0
    export_policy(agent, config, tmp_path / "policy.pt", format="torchscript")
    assert np.abs(torchscript_actions(tmp_path / "policy.pt", raw) - expected).max() <= TOLERANCE
    assert [path.name for path in tmp_path.iterdir()] == ["policy.pt"]  # no temporary file left beside it


@pytest.mark.slow
def test_onnx_policy_gives_the_agents_task_action_at_any_batch_size(trained_run: Path, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    import onnx

    out = tmp_path / "policy.onnx"
    code, printed, err = run_cli(["export", str(trained_run), "--out", str(out)], capsys)  # onnx: the default
    assert code == 0, err
    assert f"as onnx in {out}" in printed
    model = onnx.load(str(out))
    (observation,) = model.graph.input
    assert observation.name == "observation"
    assert observation.type.tensor_type.shape.dim[0].dim_param  # the batch dimension is a symbol, not a number
    agent, config = load_agent(trained_run)
    raw = observations(config)
    expected = task_actions(agent, config, raw)
    for batch in (1, 7, OBSERVATIONS):
        assert np.abs(onnx_actions(out, raw[:batch]) - expected[:batch]).max() <= TOLERANCE


@pytest.mark.slow
def test_onnx_policy_flattens_and_rescales(matrix_task: tuple[Agent, Config], tmp_path: Path) -> None:
    agent, config = matrix_task
    raw = observations(config)
    export_policy(agent, config, tmp_path / "policy.onnx")
    assert np.abs(onnx_actions(tmp_path / "policy.onnx", raw) - task_actions(agent, config, raw)).max() <= TOLERANCE


@pytest.mark.parametrize("missing", ["onnx", "onnxscript"])
def test_a_missing_export_extra_is_one_line_naming_it(trained_run: Path, tmp_path: Path, missing: str,
                                                      monkeypatch: pytest.MonkeyPatch,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, missing, None)  # what an import finds when the package is not installed
    before = snapshot(tmp_path)
    code, _, err = run_cli(["export", str(trained_run), "--format", "onnx", "--out", str(tmp_path / "p.onnx")],
                           capsys)
    one_line_error(code, err, 2, "pip install 'pe-ddpg[export]'")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(("case", "message"), [
    ("no run", "is neither a checkpoint nor a run folder"),
    ("unknown format", "--format: unknown keras; choose from onnx, torchscript"),
    ("out under a file", "which is a file, not a folder"),
    ("out is a folder", "is a folder; name the file to write"),
    ("out in no folder", "make it first"),
])
def test_bad_input_is_one_line_and_writes_nothing(case: str, message: str, trained_run: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "a_file").write_text("not a folder")
    run, out, export_format = str(trained_run), str(tmp_path / "policy.pt"), "torchscript"
    if case == "no run":
        run = str(tmp_path / "empty")
    elif case == "unknown format":
        export_format = "keras"
    elif case == "out under a file":
        out = str(tmp_path / "a_file" / "policy.pt")
    elif case == "out is a folder":
        out = str(tmp_path / "empty")
    else:
        out = str(tmp_path / "missing" / "policy.pt")
    before, run_before = snapshot(tmp_path), snapshot(trained_run)
    code, _, err = run_cli(["export", run, "--format", export_format, "--out", out], capsys)
    one_line_error(code, err, 2, message)
    assert snapshot(tmp_path) == before and snapshot(trained_run) == run_before


def _deploy_example() -> str:
    page = (ROOT / "docs" / "guide" / "evaluation.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", page, flags=re.DOTALL)
    (code,) = [code for code in blocks if "import onnxruntime" in code]
    return code


@pytest.mark.slow
def test_the_deploy_example_runs_with_onnxruntime_and_numpy_alone(trained_run: Path, tmp_path: Path) -> None:
    agent, config = load_agent(trained_run)
    export_policy(agent, config, tmp_path / "policy.onnx")
    # pe_ddpg and torch made unimportable in the example's process: it must need neither.
    blocked = "import sys\nsys.modules['pe_ddpg'] = None\nsys.modules['torch'] = None\n"
    done = subprocess.run([sys.executable, "-c", blocked + _deploy_example()], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stderr[-3000:]
    assert re.search(r"60 steps at 20 Hz, mean reward -?\d+\.\d+ per step, worst overrun \d+\.\d+ ms",
                     done.stdout), done.stdout


@pytest.mark.slow
def test_export_bench_times_the_three_ways_to_act(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, str(ROOT / "bench" / "export_bench.py"), "--rounds", "2", "--calls", "20",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=300, cwd=tmp_path,
                          stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads((tmp_path / "export.json").read_text())
    assert set(result["median_us"]) == {"agent", "torchscript", "onnxruntime"}
    assert all(len(times) == 2 for times in result["us_per_action"].values())
    assert all(value > 0 for value in result["median_us"].values())
    assert set(result["ratios"]) == {"torchscript / agent", "onnxruntime / agent"}
    assert "| onnxruntime |" in done.stdout
