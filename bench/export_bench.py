"""The latency of one action at batch 1: the agent, its TorchScript export and its ONNX export in ONNX Runtime.

What a controller pays per control period to turn one raw observation into the task's action:

- agent: ``Agent.act`` and make_env's RescaleAction mapping, what ``pe-ddpg evaluate`` does per step;
- torchscript: the exported file (``pe-ddpg export --format torchscript``) in ``torch.jit.load``;
- onnxruntime: the exported file (``pe-ddpg export --format onnx``) in an ONNX Runtime CPU session.

The thesis preset's networks (400-300) on Pendulum-v1, untrained unless ``--run`` names a run (the latency does
not depend on the weights), one thread each (torch's intra-op threads, ONNX Runtime's intra- and inter-op
threads). Each round times ``--calls`` actions of each way in turn, the order rotating round by round, so that
drift on a shared machine hits them alike, after untimed warm-up calls; the table shows the median over rounds of
the time per action, its quartiles, and each way's median over the agent's.

    python bench/export_bench.py [--quick] [--rounds 15] [--calls 2000] [--run RUN] [--out runs/bench]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from gymnasium.wrappers import RescaleAction
from pe_ddpg import Agent, Config, load_agent, make_env, preset
from pe_ddpg.envs import flat_sizes
from pe_ddpg.export import export_policy

WARMUP_CALLS = 200
Act = Callable[[np.ndarray], np.ndarray]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 rounds of 500 actions")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--calls", type=int, default=2000, help="timed actions per way and round")
    parser.add_argument("--run", help="a run or checkpoint folder whose agent to time (default: the thesis "
                                      "preset's networks, untrained, on Pendulum-v1)")
    parser.add_argument("--out", default="runs/bench")
    # Known options only: bench/run.sh hands every suite the same ones.
    options, _ = parser.parse_known_args()
    if options.quick:
        options.rounds, options.calls = 5, 500
    torch.set_num_threads(1)

    if options.run:
        agent, config = load_agent(options.run)
    else:
        config = preset("thesis")
        env = make_env(config)
        agent = Agent.from_config(config, *flat_sizes(env))
        env.close()
    env = make_env(config)
    assert isinstance(env, RescaleAction)  # make_env's outermost wrapper: its action() maps [-1, 1] to the task's
    space = env.observation_space
    observations = np.random.default_rng(0).uniform(space.low, space.high, (options.calls, *space.shape))
    observations = observations.astype(np.float32)

    with tempfile.TemporaryDirectory() as folder:
        ways = _ways(agent, config, env.action, Path(folder))
        names = list(ways)
        times: dict[str, list[float]] = {name: [] for name in names}
        for act in ways.values():
            for observation in observations[:WARMUP_CALLS]:
                act(observation)
        for round_ in range(options.rounds):
            for name in names[round_ % len(names):] + names[:round_ % len(names)]:
                act = ways[name]
                started = time.perf_counter()
                for observation in observations:
                    act(observation)
                times[name].append(1e6 * (time.perf_counter() - started) / options.calls)
    env.close()

    median = {name: statistics.median(values) for name, values in times.items()}
    quartiles = {name: [float(q) for q in np.percentile(values, [25, 75])] for name, values in times.items()}
    ratios = {f"{name} / agent": median[name] / median["agent"] for name in names if name != "agent"}
    hidden = "-".join(str(size) for size in config.hidden_sizes)
    header = (f"One action at batch 1, {config.env_id}, {hidden} networks, 1 thread, {options.rounds} rounds of "
              f"{options.calls} actions; torch {torch.__version__}{_onnxruntime_version()}; "
              f"{platform.processor() or platform.machine()}, {time.strftime('%Y-%m-%d')}")
    rows = ["| way | µs per action (median) | quartiles | / agent |", "| --- | --- | --- | --- |"]
    rows += [f"| {name} | {median[name]:.1f} | {quartiles[name][0]:.1f} - {quartiles[name][1]:.1f} | "
             f"{median[name] / median['agent']:.2f} |" for name in names]
    table = header + "\n\n" + "\n".join(rows)
    print(table)
    out = Path(options.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "export.json").write_text(json.dumps({"header": header, "us_per_action": times, "median_us": median,
                                                 "quartiles_us": quartiles, "ratios": ratios}, indent=1))
    (out / "export.md").write_text(table + "\n")


def _ways(agent: Agent, config: Config, rescale: Act, folder: Path) -> dict[str, Act]:
    """Each way to act, as a function from one raw observation to the task's action; ``rescale`` is make_env's
    mapping of the agent's [-1, 1] actions onto the task's bounds."""

    def with_agent(observation: np.ndarray) -> np.ndarray:
        return rescale(agent.act(observation))

    export_policy(agent, config, folder / "policy.pt", format="torchscript")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch 2.13 marks TorchScript deprecated
        scripted = torch.jit.load(str(folder / "policy.pt"))

    def with_torchscript(observation: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            action: np.ndarray = scripted(torch.from_numpy(observation[np.newaxis]))[0].numpy()
        return action

    ways: dict[str, Act] = {"agent": with_agent, "torchscript": with_torchscript}
    try:
        import onnxruntime
    except ImportError:
        print("onnxruntime is not installed: skipped (pip install 'pe-ddpg[export]')", file=sys.stderr)
        return ways
    export_policy(agent, config, folder / "policy.onnx")
    settings = onnxruntime.SessionOptions()
    settings.intra_op_num_threads = settings.inter_op_num_threads = 1
    session = onnxruntime.InferenceSession(str(folder / "policy.onnx"), settings,
                                           providers=["CPUExecutionProvider"])

    def with_onnxruntime(observation: np.ndarray) -> np.ndarray:
        action: np.ndarray = session.run(["action"], {"observation": observation[np.newaxis]})[0][0]
        return action

    ways["onnxruntime"] = with_onnxruntime
    return ways


def _onnxruntime_version() -> str:
    try:
        import onnxruntime
    except ImportError:
        return ""
    return f", onnxruntime {onnxruntime.__version__}"


if __name__ == "__main__":
    main()
