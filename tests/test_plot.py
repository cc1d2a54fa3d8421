"""pe-ddpg plot and pe-ddpg evaluate --video: the figure is a valid image of the expected size, its curves are the
runs' returns and running means (a study's as means over seeds with a band), the video has one frame per step
of the episode at the task's render size; bad input gets one line, exit code 2 and nothing written.

The plots read synthetic episodes.csv files (plotting reads nothing else); the videos come from a tiny run.
"""

from __future__ import annotations

import csv
import sys
from collections.abc import Sequence
from pathlib import Path

import imageio.v2 as imageio
import matplotlib.colors
import matplotlib.image
import numpy as np
import pytest
from pe_ddpg import ConfigError, evaluate, load_agent, make_env, preset, train
from pe_ddpg.evaluation import record_video
from pe_ddpg.plot import DPI, EVALUATION_COLUMNS, FIGURE_INCHES, learning_curves, read_run, read_study
from pe_ddpg.run_folder import EPISODE_COLUMNS, REALTIME_COLUMNS
from test_cli import one_line_error, run_cli, snapshot

WIDTH, HEIGHT = (round(inches * DPI) for inches in FIGURE_INCHES)
EPISODE_STEPS = 20


def write_run(folder: Path, returns: Sequence[float], steps: int = 200, seconds: float = 1.5) -> Path:
    """A run folder whose episodes.csv has these returns, ``steps`` steps and ``seconds`` of wall time each."""
    folder.mkdir(parents=True)
    with (folder / "episodes.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(EPISODE_COLUMNS)
        for index, value in enumerate(returns):
            row = {"episode": index + 1, "return": value, "steps": steps, "total_steps": steps * (index + 1),
                   "wall_seconds": seconds}
            writer.writerow([row.get(column, 0.5) for column in EPISODE_COLUMNS])
    return folder


def write_study(root: Path) -> Path:
    """A study folder as reproduce writes it: ddpg and pe-ddpg, seeds 0 and 1, 30 episodes each."""
    for variant, offset in (("ddpg", -800.0), ("pe-ddpg", -400.0)):
        for seed in (0, 1):
            write_run(root / "runs" / f"{variant}-seed{seed:02d}",
                      [offset + 10.0 * episode + 50.0 * seed for episode in range(30)])
    return root


def assert_png(path: Path) -> None:
    image = matplotlib.image.imread(path)
    assert image.shape[:2] == (HEIGHT, WIDTH)
    assert image[..., :3].min() < 0.5  # something is drawn on the white


def test_running_mean_and_axes_of_one_run(tmp_path: Path) -> None:
    run = read_run(write_run(tmp_path / "run", [1.0, 2.0, 3.0, 4.0, 10.0], steps=100, seconds=2.0))
    np.testing.assert_allclose(run.running_mean(3), [1.0, 1.5, 2.0, 3.0, 17.0 / 3.0])
    np.testing.assert_allclose(run.running_mean(1), run.returns)
    np.testing.assert_array_equal(run.x("episodes"), [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(run.x("steps"), [100, 200, 300, 400, 500])
    np.testing.assert_allclose(run.x("time"), [2.0, 4.0, 6.0, 8.0, 10.0])  # episodes.csv's seconds are per episode


def test_a_torn_last_line_is_left_out_and_a_damaged_one_is_an_error(tmp_path: Path) -> None:
    folder = write_run(tmp_path / "run", [1.0, 2.0, 3.0])
    with (folder / "episodes.csv").open("a") as handle:
        handle.write("4,5.0,200")  # a run still writing its fourth episode
    assert list(read_run(folder).returns) == [1.0, 2.0, 3.0]
    lines = (folder / "episodes.csv").read_text().splitlines()
    lines[2] = lines[2].replace("2.0", "two", 1)
    (folder / "episodes.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(ConfigError, match="line 3: not a row of numbers"):
        read_run(folder)


def test_several_runs_are_overlaid_each_with_its_running_mean(tmp_path: Path) -> None:
    first = write_run(tmp_path / "first", [float(value) for value in range(12)])
    second = write_run(tmp_path / "second", [-5.0] * 8)
    figure = learning_curves([first, second], window=4)
    (axes,) = figure.axes
    solid = {line.get_label(): line for line in axes.lines if not line.get_label().startswith("_")}
    assert set(solid) == {"first", "second"}
    np.testing.assert_allclose(solid["first"].get_ydata(), read_run(first).running_mean(4))
    np.testing.assert_allclose(solid["second"].get_ydata(), [-5.0] * 8)
    faint = [line for line in axes.lines if line.get_label().startswith("_")]
    assert [list(line.get_ydata()) for line in faint] == [list(range(12)), [-5.0] * 8]


def test_a_study_is_one_curve_per_variant_with_a_band_over_seeds(tmp_path: Path) -> None:
    root = write_study(tmp_path / "study")
    variants = read_study(root)
    assert {variant: len(seeds) for variant, seeds in variants.items()} == {"ddpg": 2, "pe-ddpg": 2}
    (axes,) = learning_curves([root], window=1).axes
    lines = {line.get_label(): line for line in axes.lines}
    assert set(lines) == {"ddpg (2 seeds)", "pe-ddpg (2 seeds)"}
    # Window 1: the curve is the mean of the two seeds' returns, which lie 50 apart.
    ddpg = lines["ddpg (2 seeds)"]
    episodes = np.asarray(ddpg.get_xdata(), dtype=int)
    np.testing.assert_allclose(ddpg.get_ydata(), -800.0 + 10.0 * (episodes - 1) + 25.0)
    bands = axes.collections
    assert len(bands) == 2
    low, high = bands[0].get_paths()[0].vertices[:, 1].min(), bands[0].get_paths()[0].vertices[:, 1].max()
    assert low >= -800.0 - 1e-9 and high <= -800.0 + 290.0 + 50.0 + 1e-9  # within the two seeds' values
    assert "95% bootstrap interval over seeds" in axes.get_title()


def test_a_studys_run_names_give_the_variant_without_the_seed(tmp_path: Path) -> None:
    for name in ("Hopper-v5__td3__seed00", "Hopper-v5__td3__seed01", "batch_size=64-seed00", "unseeded"):
        write_run(tmp_path / "runs" / name, [1.0])
    assert {variant: len(seeds) for variant, seeds in read_study(tmp_path).items()} == {
        "Hopper-v5__td3": 2, "batch_size=64": 1, "unseeded": 1}


def test_evaluations_are_drawn_where_a_run_has_them(tmp_path: Path) -> None:
    folder = write_run(tmp_path / "run", [float(value) for value in range(5)], steps=100)
    with (folder / "evaluations.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow([*EVALUATION_COLUMNS, "std_return"])
        writer.writerows([[150, -300.0, 5.0], [400, -200.0, 4.0]])
    for axis, positions in (("steps", [150.0, 400.0]), ("episodes", [1.5, 4.0])):
        (axes,) = learning_curves([folder], x=axis).axes
        (evaluation,) = [line for line in axes.lines if line.get_label() == "run: evaluation"]
        np.testing.assert_allclose(evaluation.get_xdata(), positions)
        np.testing.assert_allclose(evaluation.get_ydata(), [-300.0, -200.0])


def test_a_real_time_runs_achieved_period_is_drawn_below_its_returns(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "plant"
    folder.mkdir()
    (folder / "config.json").write_text('{"realtime": 0.01}')
    with (folder / "episodes.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow([*EPISODE_COLUMNS, *REALTIME_COLUMNS])
        for episode in (1, 2, 3):
            row = {"episode": episode, "return": -100.0 * episode, "steps": 1000, "total_steps": 1000 * episode,
                   "wall_seconds": 10.0, "period_median_ms": 10.0 + 0.01 * episode, "period_p99_ms": 10.5 + episode}
            writer.writerow([row.get(column, 0.5) for column in (*EPISODE_COLUMNS, *REALTIME_COLUMNS)])
    plain = write_run(tmp_path / "simulated", [-50.0, -40.0], steps=1000)
    returns, period = learning_curves([folder, plain], x="steps").axes
    median, p99 = (line for line in period.lines if line.get_linestyle() in ("-", ":"))
    np.testing.assert_allclose(median.get_xdata(), [1000, 2000, 3000])
    np.testing.assert_allclose(median.get_ydata(), [10.01, 10.02, 10.03])
    np.testing.assert_allclose(p99.get_ydata(), [11.5, 12.5, 13.5])
    (target,) = [line for line in period.lines if line.get_linestyle() == "--"]
    np.testing.assert_allclose(target.get_ydata(), [10.0, 10.0])
    # The run's color in both panels.
    assert matplotlib.colors.to_hex(median.get_color()) == matplotlib.colors.to_hex(returns.lines[0].get_color())
    assert period.get_ylabel() == "period (ms)"
    code, _, err = run_cli(["plot", str(folder), "--out", str(tmp_path / "plant.png")], capsys)
    assert code == 0, err
    assert_png(tmp_path / "plant.png")


@pytest.mark.parametrize("axis", ["episodes", "steps", "time"])
def test_plot_writes_a_png_of_one_run(axis: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = write_run(tmp_path / "run", [float(value) for value in range(20)])
    code, out, err = run_cli(["plot", str(run), "--out", str(tmp_path / "curve.png"), "--x", axis], capsys)
    assert code == 0, err
    assert str(tmp_path / "curve.png") in out
    assert_png(tmp_path / "curve.png")


@pytest.mark.parametrize("sources", ["runs", "study", "runs and study"])
def test_plot_writes_a_png_of_several_runs_or_a_study(sources: str, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    runs = [str(write_run(tmp_path / name, [float(value) for value in range(15)])) for name in ("a", "b", "c")]
    study = [str(write_study(tmp_path / "study"))]
    chosen = {"runs": runs, "study": study, "runs and study": [*runs, *study]}[sources]
    code, _, err = run_cli(["plot", *chosen, "--out", str(tmp_path / "curves.png"), "--x", "steps"], capsys)
    assert code == 0, err
    assert_png(tmp_path / "curves.png")


@pytest.mark.parametrize(("case", "message"), [
    ("no episodes.csv", "no episodes.csv, so not a run folder"),
    ("empty episodes.csv", "has no complete row yet"),
    ("study without runs", "its runs/ holds no run with an episodes.csv"),
    ("unknown x", "--x: unknown hours; choose from episodes, steps, time"),
    ("out under a file", "which is a file, not a folder"),
    ("out is a folder", "is a folder; name the file to write"),
    ("out in no folder", "make it first"),
    ("out without a known suffix", "matplotlib cannot write .gifx"),
    ("window 0", "--window must be positive, got 0"),
])
def test_bad_plot_input_is_one_line_and_writes_nothing(case: str, message: str, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    run = write_run(tmp_path / "run", [1.0, 2.0])
    (tmp_path / "a_file").write_text("not a folder")
    (tmp_path / "empty" / "runs").mkdir(parents=True)
    sources, out, extra = [str(run)], str(tmp_path / "curve.png"), []
    if case == "no episodes.csv":
        sources = [str(run), str(tmp_path / "a_file")]
    elif case == "empty episodes.csv":
        (tmp_path / "fresh").mkdir()
        (tmp_path / "fresh" / "episodes.csv").write_text(",".join(EPISODE_COLUMNS) + "\n")
        sources = [str(tmp_path / "fresh")]
    elif case == "study without runs":
        sources = [str(tmp_path / "empty")]
    elif case == "unknown x":
        extra = ["--x", "hours"]
    elif case == "out under a file":
        out = str(tmp_path / "a_file" / "curve.png")
    elif case == "out is a folder":
        out = str(tmp_path / "empty")
    elif case == "out in no folder":
        out = str(tmp_path / "missing" / "curve.png")
    elif case == "out without a known suffix":
        out = str(tmp_path / "curve.gifx")
    else:
        extra = ["--window", "0"]
    before = snapshot(tmp_path)
    code, _, err = run_cli(["plot", *sources, "--out", out, *extra], capsys)
    one_line_error(code, err, 2, message)
    assert snapshot(tmp_path) == before


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Pendulum run of one episode of EPISODE_STEPS steps."""
    folder = tmp_path_factory.mktemp("video") / "run"
    train(preset("thesis", episodes=1, max_episode_steps=EPISODE_STEPS, hidden_sizes=(8, 8), learning_starts=5,
                 checkpoint_every=1), out=folder, progress=False)
    return folder


def rendered_size(run: Path) -> tuple[int, int, int]:
    """The shape of one frame the run's task renders."""
    _, config = load_agent(run)
    env = make_env(config, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    env.close()
    assert isinstance(frame, np.ndarray)
    return (int(frame.shape[0]), int(frame.shape[1]), int(frame.shape[2]))


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_evaluate_writes_a_video_of_one_frame_per_step(suffix: str, tiny_run: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    video = tmp_path / f"policy{suffix}"
    code, out, err = run_cli(["evaluate", "--checkpoint", str(tiny_run), "--episodes", "2", "--video", str(video)],
                             capsys)
    assert code == 0, err
    assert f"{EPISODE_STEPS} frames) in {video}" in out
    with imageio.get_reader(video) as reader:
        # count_frames decodes the whole file (a GIF's length is in its header); the first frame gives the size.
        frames = reader.count_frames() if suffix == ".mp4" else reader.get_length()
        first = reader.get_data(0)
    assert frames == EPISODE_STEPS
    assert first.shape[:2] == rendered_size(tiny_run)[:2]
    assert [path.name for path in tmp_path.iterdir()] == [video.name]  # no temporary file left beside it


def test_the_video_is_the_first_evaluation_episode(tiny_run: Path, tmp_path: Path) -> None:
    agent, config = load_agent(tiny_run)
    recording = record_video(agent, config, tmp_path / "policy.gif", seed=3)
    assert recording.frames == EPISODE_STEPS
    assert recording.episode_return == evaluate(agent, config, episodes=1, seed=3).returns[0]


@pytest.mark.parametrize(("missing", "suffix"), [("imageio", ".gif"), ("imageio_ffmpeg", ".mp4"), ("pygame", ".gif")])
def test_a_missing_video_extra_is_one_line_naming_it(missing: str, suffix: str, tiny_run: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, missing, None)  # what an import finds when the package is not installed
    if missing == "imageio":
        monkeypatch.setitem(sys.modules, "imageio.v2", None)
    before = snapshot(tmp_path)
    code, _, err = run_cli(["evaluate", "--checkpoint", str(tiny_run), "--video", str(tmp_path / f"v{suffix}")],
                           capsys)
    one_line_error(code, err, 2, "pip install 'pe-ddpg[video]'")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(("name", "message"), [("v.avi", "must end in .gif or .mp4"),
                                               ("no_folder/v.gif", "make it first")])
def test_a_bad_video_name_is_one_line_and_writes_nothing(name: str, message: str, tiny_run: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    before = snapshot(tmp_path)
    code, _, err = run_cli(["evaluate", "--checkpoint", str(tiny_run), "--video", str(tmp_path / name)], capsys)
    one_line_error(code, err, 2, message)
    assert snapshot(tmp_path) == before
