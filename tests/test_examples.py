"""The scripts in examples/ run as a user runs them: each a process of its own, started from a folder of its own,
on a budget small enough for the fast tier (a few hundred steps), and what each says it did is checked against
what it wrote.

One class per script: pytest-xdist's loadscope hands each class to a worker, so the scripts run side by side.
"""

from __future__ import annotations

import contextlib
import csv
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from processes import alive, child_process, descendants

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
# The torch-free part of the real-time example runs with these made unimportable, as on a plant computer that
# has neither.
WITHOUT_TORCH = "import runpy, sys\nsys.modules['torch'] = None\nsys.modules['pe_ddpg'] = None\n"


@contextlib.contextmanager
def example(script: str, *args: str, cwd: Path, blocked: str = "",
            watch: Callable[[int], None] | None = None) -> Iterator[subprocess.Popen[str]]:
    """examples/``script`` started with ``args`` in ``cwd``, its output piped; its process group is ended when the
    block ends, however it ends.

    blocked: Python run first, in the same process (the script then runs as __main__ after it).
    watch: called with the script's pid every 0.2 s from a thread, while the block runs.
    """
    path = str(EXAMPLES / script)
    if blocked:
        command = [sys.executable, "-c", f"{blocked}sys.argv = {[path, *args]!r}\n"
                                         f"runpy.run_path({path!r}, run_name='__main__')"]
    else:
        command = [sys.executable, path, *args]
    with child_process(command, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE) as child:
        ending = threading.Event()
        watcher = None
        if watch is not None:
            def watching(report: Callable[[int], None]) -> None:
                while not ending.wait(0.2):
                    report(child.pid)

            watcher = threading.Thread(target=watching, args=(watch,), daemon=True)
            watcher.start()
        try:
            yield child
        finally:
            ending.set()
            if watcher is not None:
                watcher.join()


def run_example(script: str, *args: str, cwd: Path, timeout: float, record_property: Callable[[str, object], None],
                blocked: str = "", watch: Callable[[int], None] | None = None) -> str:
    """Run examples/``script`` to its end and return its standard output; fail with its standard error unless it
    exits with 0 within ``timeout`` seconds. Its run time goes into the test's report (junit XML's properties)."""
    started = time.monotonic()
    with example(script, *args, cwd=cwd, blocked=blocked, watch=watch) as child:
        try:
            out, err = child.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"{script} {' '.join(args)} did not end within {timeout:g} s")
    record_property(f"{script} seconds", round(time.monotonic() - started, 1))
    assert child.returncode == 0, f"{script} exited with {child.returncode}:\n{err}"
    return out


def rows(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


class TestOwnDDPGLoop:
    def test_the_buffer_serves_a_loop_of_ones_own(self, tmp_path: Path, record_property: Callable[..., None]) -> None:
        out = run_example("own_ddpg_loop.py", "--steps", "250", "--learning-starts", "200", cwd=tmp_path,
                          timeout=120, record_property=record_property)
        found = re.search(r"^(\d+) episodes, (\d+) updates, (\d+) transitions stored; mean return of the last (\d+): "
                          r"(\S+); largest \|TD error\|: (\S+)$", out, flags=re.MULTILINE)
        assert found, out
        episodes, updates, stored, last = (int(found[i]) for i in range(1, 5))
        # Pendulum's episodes are 200 steps; an update after every step from the 200th on.
        assert (episodes, updates, stored, last) == (1, 51, 250, 1)
        assert -3300 < float(found[5]) < 0  # Pendulum's cost is at most about 16.3 a step
        # Every update wrote priorities back: a TD error of at least the initial priority, 1, was seen.
        assert float(found[6]) >= 1.0


class TestSB3Callbacks:
    def test_pertd3_runs_under_sb3s_callbacks(self, tmp_path: Path, record_property: Callable[..., None]) -> None:
        out = run_example("sb3_callbacks.py", "--steps", "200", "--eval-every", "100", "--eval-episodes", "1",
                          cwd=tmp_path, timeout=150, record_property=record_property)
        folder = tmp_path / "runs" / "pertd3"  # the script's default, under the folder it was started in
        assert re.search(r"^best model: mean return -?\d+\.\d \+- 0\.0 over 1 episodes", out, flags=re.MULTILINE), out
        checkpoints = sorted(path.name for path in (folder / "checkpoints").iterdir())
        assert checkpoints == ["pertd3_100_steps.zip", "pertd3_200_steps.zip",
                               "pertd3_replay_buffer_100_steps.pkl", "pertd3_replay_buffer_200_steps.pkl"]
        assert (folder / "best_model.zip").is_file()
        evaluations = np.load(folder / "evaluations.npz")
        assert list(evaluations["timesteps"]) == [100, 200]


class TestRealtimeTrainExport:
    def test_a_policy_trained_on_a_plant_runs_at_a_fixed_rate_without_torch(
            self, tmp_path: Path, record_property: Callable[..., None]) -> None:
        out = run_example("realtime_train_export.py", "--episodes", "2", "--episode-steps", "50",
                          "--learning-starts", "50", cwd=tmp_path, timeout=150, record_property=record_property)
        assert re.search(r"^trained 2 episodes in runs/realtime: .* achieved period median \S+ ms, p99 \S+ ms; "
                         r"\d+ late steps; \d+ learner updates$", out, flags=re.MULTILINE), out
        episodes = rows(tmp_path / "runs" / "realtime" / "episodes.csv")
        # A late step's missed periods are plant steps, not decisions: an episode has at most its 50.
        assert len(episodes) == 2 and all(0 < int(row["steps"]) <= 50 for row in episodes), episodes
        # The timing columns of a real-time run, and a plant that kept to its 10 ms grid (never ahead of it).
        assert all(float(row["period_max_ms"]) >= 10.0 for row in episodes), episodes
        assert (tmp_path / "policy.onnx").stat().st_size > 0

        out = run_example("onnx_control_loop.py", "policy.onnx", "--hz", "100", "--seconds", "0.5", cwd=tmp_path,
                          timeout=60, blocked=WITHOUT_TORCH, record_property=record_property)
        found = re.search(r"^50 steps at 100 Hz in (\S+) s: (\d+) past their deadline .* mean reward (\S+) per step$",
                          out, flags=re.MULTILINE)
        assert found, out
        # Deadlines on a grid: the loop ends at its last one, not before.
        assert float(found[1]) >= 0.5
        assert -17 < float(found[3]) <= 0  # Pendulum's cost per step is at most about 16.3


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads Ray's processes from /proc")
class TestApexLocalCluster:
    @staticmethod
    def _ray_processes(seen: dict[int, str]) -> Callable[[int], None]:
        def watch(pid: int) -> None:
            seen.update({child: command for child, command in descendants(pid).items()
                         if "raylet" in command or "gcs_server" in command or command.startswith("ray::")})
        return watch

    @staticmethod
    def _left(seen: dict[int, str]) -> dict[int, str]:
        # Ray's workers end on their own soon after their raylet.
        deadline = time.monotonic() + 30
        left = {pid: command for pid, command in seen.items() if alive(pid)}
        while left and time.monotonic() < deadline:
            time.sleep(0.2)
            left = {pid: command for pid, command in left.items() if alive(pid)}
        return left

    def test_apex_trains_on_a_cluster_joined_by_address_and_leaves_no_process(
            self, tmp_path: Path, record_property: Callable[..., None]) -> None:
        pytest.importorskip("ray")
        seen: dict[int, str] = {}
        out = run_example("apex_local_cluster.py", "--actors", "1", "--nodes", "1", "--episodes", "2",
                          "--episode-steps", "50", "--learning-starts", "50", cwd=tmp_path, timeout=240,
                          record_property=record_property, watch=self._ray_processes(seen))
        found = re.search(r"^(\d+) episodes on the cluster at 127\.0\.0\.1:\d+: last return \S+; (\d+) learner "
                          r"updates for (\d+) inserted transitions", out, flags=re.MULTILINE)
        assert found, out
        episodes = rows(tmp_path / "runs" / "apex" / "episodes.csv")
        assert len(episodes) == int(found[1]) >= 2 and {row["actor"] for row in episodes} == {"0"}
        assert int(found[3]) >= 100  # two episodes of 50 steps, at least
        commands = " ".join(seen.values())
        assert "raylet" in commands and "gcs_server" in commands and "RolloutActor" in commands, seen
        assert self._left(seen) == {}

    @pytest.mark.slow  # a second Ray start; the fast tier's run above checks the same clean-up on success
    def test_a_run_that_fails_after_the_cluster_started_still_stops_it(self, tmp_path: Path) -> None:
        pytest.importorskip("ray")
        (tmp_path / "taken").write_text("a file where the run folder would go\n")
        seen: dict[int, str] = {}
        with example("apex_local_cluster.py", "--nodes", "1", "--out", "taken", cwd=tmp_path,
                     watch=self._ray_processes(seen)) as child:
            _, err = child.communicate(timeout=180)
        assert child.returncode == 1
        assert err.splitlines()[-1].startswith("apex_local_cluster.py: ") and "taken" in err.splitlines()[-1], err
        assert "Traceback" not in err, err
        assert "raylet" in " ".join(seen.values()), seen  # the cluster had started
        assert self._left(seen) == {}

    @pytest.mark.slow
    def test_sigterm_writes_a_checkpoint_and_stops_the_cluster(self, tmp_path: Path) -> None:
        pytest.importorskip("ray")
        from pe_ddpg.checkpoint import latest_checkpoint

        seen: dict[int, str] = {}
        run = tmp_path / "runs" / "apex"
        with example("apex_local_cluster.py", "--episodes", "100000", "--episode-steps", "50",
                     "--learning-starts", "50", cwd=tmp_path, watch=self._ray_processes(seen)) as child:
            deadline = time.monotonic() + 180
            while not ((run / "episodes.csv").exists() and len(rows(run / "episodes.csv")) >= 2):
                assert child.poll() is None and time.monotonic() < deadline, "the run never finished 2 episodes"
                time.sleep(0.2)
            child.send_signal(signal.SIGTERM)  # the script alone, as kill or a batch scheduler sends it
            _, err = child.communicate(timeout=120)
        assert child.returncode == 1 and err.splitlines()[-1].startswith("interrupted: "), err
        assert latest_checkpoint(run / "checkpoints") is not None
        assert "raylet" in " ".join(seen.values()), seen
        assert self._left(seen) == {}


class TestCustomTask:
    # Real-time training on a plant with no dt is in the fast tier already (tests/test_realtime_training.py).
    @pytest.mark.parametrize("realtime", [[], pytest.param(["--realtime", "0.005"], marks=pytest.mark.slow)],
                             ids=["simulated", "realtime"])
    def test_a_task_of_ones_own_trains_and_evaluates(self, realtime: list[str], tmp_path: Path,
                                                      record_property: Callable[..., None]) -> None:
        out = run_example("custom_task.py", "--episodes", "3", "--learning-starts", "100", "--eval-episodes", "2",
                          *realtime, cwd=tmp_path, timeout=120, record_property=record_property)
        found = re.search(r"^3 episodes trained in runs/heater; over 2 episodes, policy (\S+) \+- \S+, thermostat "
                          r"(\S+)$", out, flags=re.MULTILINE)
        assert found, out
        folder = tmp_path / "runs" / "heater"
        episodes = rows(folder / "episodes.csv")
        assert [row["episode"] for row in episodes] == ["1", "2", "3"]
        # A real-time run drives the plant as it is (it has no dt to change): the same 100-step episodes,
        # late steps aside, with the run's timing beside them.
        assert ("period_median_ms" in episodes[0]) == bool(realtime)
        steps = [int(row["steps"]) for row in episodes]
        assert all(0 < n <= 100 for n in steps) if realtime else steps == [100, 100, 100], steps
        # The evaluation at the run's end, in the folder; the script's own is of the agent loaded from it.
        (evaluation,) = rows(folder / "evaluations.csv")
        assert evaluation["total_steps"] == episodes[-1]["total_steps"]
        # The thermostat holds the setpoint within a degree or two after warming up: small costs, every episode.
        assert -60 < float(found[2]) < 0 and float(found[1]) < 0
