"""The thesis tables recomputed from synthetic runs whose answers are known in closed form."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from pe_ddpg.report import (
    bootstrap_interval,
    interval_statistics,
    load_run_set,
    thesis_results,
    write_reproduction_report,
)
from pe_ddpg.run_folder import EPISODE_COLUMNS

EPISODES, BATCH = 500, 64


def write_run(folder: Path, returns: np.ndarray, td_abs_sum: np.ndarray, wall: float = 0.5) -> Path:
    folder.mkdir(parents=True)
    with (folder / "episodes.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(EPISODE_COLUMNS)
        for i, (ret, td) in enumerate(zip(returns, td_abs_sum, strict=True), start=1):
            writer.writerow([i, ret, 200, 200 * i, wall, td, 1.0, 0.1, 0.2, 1.0])
    return folder


def synthetic(tmp_path: Path, algo: str, offsets: list[float], slope: float, wall: float = 0.5) -> dict[int, Path]:
    """Return of episode e (1-based) for seed s: -1000 + slope * e + offsets[s]; td_abs_sum: 64 * e."""
    episodes = np.arange(1, EPISODES + 1, dtype=float)
    return {seed: write_run(tmp_path / f"{algo}-{seed}", -1000 + slope * episodes + offset, BATCH * episodes, wall)
            for seed, offset in enumerate(offsets)}


def test_tables_match_the_closed_form(tmp_path: Path) -> None:
    ddpg = load_run_set(synthetic(tmp_path, "ddpg", [0.0, 10.0, -10.0], slope=1.0))
    pe = load_run_set(synthetic(tmp_path, "pe", [5.0, 5.0, 5.0], slope=2.0))
    tables = interval_statistics({"ddpg": ddpg, "pe-ddpg": pe}, [(50, 100), (200, 300)])
    first = tables["mean_return"][0]
    # Episodes 51..100: the mean of e is 75.5; the seed offsets average to 0 (DDPG) and 5 (PE-DDPG).
    assert first["interval"] == "50-100"
    assert first["ddpg"]["value"] == pytest.approx(-1000 + 75.5)
    assert first["pe-ddpg"]["value"] == pytest.approx(-1000 + 2 * 75.5 + 5)
    assert first["difference"]["value"] == pytest.approx(75.5 + 5)
    # Pooled standard deviation over all 150 (seed, episode) values of DDPG's interval.
    values = np.concatenate([-1000 + np.arange(51, 101) + offset for offset in (0.0, 10.0, -10.0)])
    assert tables["std_return"][0]["ddpg"]["value"] == pytest.approx(np.std(values, ddof=1))
    # td_abs_sum = 64 e over episodes 201..300.
    assert tables["td_total"][1]["ddpg"]["value"] == pytest.approx(64 * 250.5)
    assert tables["td_std"][1]["pe-ddpg"]["value"] == pytest.approx(
        np.std(64 * np.tile(np.arange(201, 301), 3), ddof=1))


def test_bootstrap_interval_contains_the_estimate_and_collapses_without_spread() -> None:
    rng = np.random.default_rng(0)

    def mean(values: np.ndarray) -> np.ndarray:
        return np.asarray(values.mean(axis=(-2, -1)))

    identical = np.tile(np.arange(10.0), (5, 1))
    assert bootstrap_interval(identical, mean, rng) == pytest.approx((4.5, 4.5))
    spread = np.arange(5.0)[:, None] + np.zeros((5, 10))
    low, high = bootstrap_interval(spread, mean, rng)
    assert 0.0 <= low < 2.0 < high <= 4.0
    low, high = bootstrap_interval(spread + 3.0, mean, rng, other=spread)
    assert low < 3.0 < high


def test_the_report_writes_every_file_beside_the_thesis_values(tmp_path: Path) -> None:
    runs = {"ddpg": load_run_set(synthetic(tmp_path, "ddpg", [0.0, 1.0], slope=1.0, wall=0.6)),
            "pe-ddpg": load_run_set(synthetic(tmp_path, "pe", [2.0, 3.0], slope=1.0, wall=0.66))}
    write_reproduction_report(tmp_path, runs, title="synthetic", command="pe-ddpg reproduce ...")
    for name in ("tables.md", "summary.json", "fig_5_2_return.png", "fig_5_3_td_error.png"):
        assert (tmp_path / name).stat().st_size > 0
    tables = (tmp_path / "tables.md").read_text()
    assert "| 50-100 |" in tables and "-768.40" in tables and "-407.77" in tables
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["wall_minutes_per_episode"]["pe-ddpg"] == pytest.approx(0.66 / 60)
    assert summary["thesis"] == thesis_results()
    assert "| PE-DDPG / DDPG | 1.100 | 1.267 |" in tables


def test_runs_of_unequal_length_are_cut_to_the_shortest(tmp_path: Path) -> None:
    short = write_run(tmp_path / "short", np.zeros(3), np.zeros(3))
    long = write_run(tmp_path / "long", np.ones(5), np.ones(5))
    runs = load_run_set({0: short, 1: long})
    assert runs.returns.shape == (2, 3)
    # An interval past the end is reported as missing rather than computed from part of it.
    assert "ddpg" not in interval_statistics({"ddpg": runs}, [(50, 100)])["mean_return"][0]
