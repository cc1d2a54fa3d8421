"""A fixed-rate control loop with ONNX Runtime and numpy alone: no torch, no pe_ddpg.

    pip install onnxruntime numpy gymnasium
    python examples/onnx_control_loop.py policy.onnx --hz 100 --seconds 10

policy.onnx comes from realtime_train_export.py (or `pe-ddpg export RUN --format onnx`): it takes a batch of
raw observations and returns the task's actions, so the loop needs no wrappers. Gymnasium's pendulum stands in
for the plant; on hardware, `read_sensors` and `drive_actuators` are your own I/O.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import onnxruntime

parser = argparse.ArgumentParser(description="run an exported policy at a fixed rate on a stand-in plant")
parser.add_argument("policy", help="the ONNX model (input 'observation', output 'action')")
parser.add_argument("--hz", type=float, default=100.0, help="control rate; the policy's training rate (default: 100)")
parser.add_argument("--seconds", type=float, default=10.0, help="how long to control (default: %(default)s)")
args = parser.parse_args()

# One thread: a controller is one sequential loop, and the plant computer has other work.
options = onnxruntime.SessionOptions()
options.intra_op_num_threads = options.inter_op_num_threads = 1
policy = onnxruntime.InferenceSession(args.policy, options, providers=["CPUExecutionProvider"])

# The stand-in: the bare pendulum (no time limit: a plant has no episodes), integrating over the control period as
# it did in training.
pendulum = gym.make("Pendulum-v1").unwrapped
pendulum.dt = 1.0 / args.hz  # type: ignore[attr-defined]
state, _ = pendulum.reset(seed=0)
rewards: list[float] = []


def read_sensors() -> np.ndarray:
    return np.asarray(state, dtype=np.float32)


def drive_actuators(action: np.ndarray) -> None:
    global state
    state, reward, _, _, _ = pendulum.step(action)
    rewards.append(float(reward))


period, steps = 1.0 / args.hz, round(args.seconds * args.hz)
late, worst = 0, 0.0
start = time.perf_counter()
for k in range(steps):
    # A batch of one observation in, one action out, already within the actuator's bounds.
    (action,) = policy.run(["action"], {"observation": read_sensors()[np.newaxis]})[0]
    drive_actuators(action)
    # Deadlines on a grid counted from the start, not a sleep of one period after the work: the loop cannot drift.
    slack = start + (k + 1) * period - time.perf_counter()
    if slack > 0:
        time.sleep(slack)
    else:
        late, worst = late + 1, max(worst, -slack)
elapsed = time.perf_counter() - start
print(f"{steps} steps at {args.hz:g} Hz in {elapsed:.3f} s: {late} past their deadline "
      f"(worst by {worst * 1e3:.2f} ms); mean reward {np.mean(rewards):.3f} per step")
