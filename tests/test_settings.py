"""The settings as a parameter list: each declared with its part, described in one or two lines, checked once."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools

import pytest
from pe_ddpg import config as config_module
from pe_ddpg.cli import main
from pe_ddpg.config import PARTS, Config, ConfigError, check_setting, settings
from pe_ddpg.run_folder import RESUMABLE_CHANGES


def test_every_setting_is_declared_with_its_part() -> None:
    fields = dataclasses.fields(Config)
    for field in fields:
        assert field.metadata.get("part") in PARTS, f"{field.name}: declare it with setting(default, PART)"
    assert list(settings()) == [field.name for field in fields]
    assert {info.part for info in settings().values()} == set(PARTS)  # no empty part


def test_each_description_is_one_or_two_lines() -> None:
    tree = ast.parse(inspect.getsource(Config))
    body = tree.body[0].body  # type: ignore[attr-defined]
    described = {}
    for statement, following in itertools.pairwise(body):
        if isinstance(statement, ast.AnnAssign) and isinstance(following, ast.Expr):
            described[statement.target.id] = following.end_lineno - following.lineno + 1  # type: ignore[attr-defined]
    assert set(described) == set(settings())
    too_long = {name: lines for name, lines in described.items() if lines > 2}
    assert not too_long, too_long


def test_list_settings_groups_the_settings_by_part(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--list-settings", "--set", "alpha=0.3"]) == 0
    out = capsys.readouterr().out
    headings = [line for line in out.splitlines() if line.startswith("# ")]
    assert headings == [f"# {part.title}" for part in PARTS]
    sections = out.split("\n# ")
    for part, section in zip(PARTS, sections, strict=True):
        listed = [line.split(" = ")[0] for line in section.splitlines()[1:] if " = " in line
                  and not line.startswith(" ")]
        assert listed == [name for name, info in settings().items() if info.part is part], part.key
    assert "\nalpha = 0.3\n    Prioritization exponent" in out


def test_parts_decide_what_a_run_computes() -> None:
    ddpg, pe = Config(algo="ddpg"), Config()
    assert ddpg.computed_differences(ddpg.replace(alpha=0.3)) == []  # prioritized replay's part: unread by DDPG
    assert pe.computed_differences(pe.replace(alpha=0.3)) == ["alpha"]
    assert pe.computed_differences(pe.replace(eval_every=100, keep_checkpoints=5)) == []  # outputs
    assert pe.computed_differences(pe.replace(policy_delay=3)) == []  # TD3's part
    assert pe.computed_differences(pe.replace(chunk_size=10)) == []  # distributed, actors unset
    assert pe.computed_differences(pe.replace(actors=2)) == ["actors"]  # the switch itself counts
    distributed = pe.replace(actors=2)
    assert distributed.computed_differences(distributed.replace(chunk_size=10)) == ["chunk_size"]


def test_the_resume_check_reads_each_settings_own_flag() -> None:
    assert {"episodes", "steps", "device", "checkpoint_every", "eval_every", "actors"} <= RESUMABLE_CHANGES
    assert not {"tau", "alpha", "seed", "buffer_size", "realtime", "shards"} & RESUMABLE_CHANGES


@pytest.mark.parametrize(("name", "value"), [("policy_delay", 0), ("target_noise", -0.1), ("device", "tpu"),
                                             ("weight_normalization", "none"), ("target_noise_clip", float("nan"))])
def test_an_agent_checks_its_settings_with_configs_rules(name: str, value: object) -> None:
    from pe_ddpg import Agent

    with pytest.raises(ConfigError) as from_config:
        Config(**{name: value})
    with pytest.raises(ConfigError) as from_agent:
        Agent(3, 1, **{name: value})
    with pytest.raises(ConfigError) as alone:
        check_setting(name, value)
    assert str(from_agent.value) == str(from_config.value) == str(alone.value)


def test_the_realtime_module_uses_configs_rule_for_periods() -> None:
    from pe_ddpg import realtime

    assert realtime.positive_finite is config_module.positive_finite
    with pytest.raises(ConfigError, match=r"^realtime must be a finite number of seconds above 0, got -1.0$"):
        Config(realtime=-1.0)
    with pytest.raises(ConfigError, match=r"^period must be a finite number above 0, got 0$"):
        realtime.task_with_period("Pendulum-v1", 0)
