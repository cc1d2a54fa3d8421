"""The ``pe-ddpg`` command: train, evaluate (and the thesis experiments)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import Any

from .buffers import BufferFileError
from .checkpoint import CheckpointError
from .config import PRESETS, Config, ConfigError, preset

__all__ = ["main"]

# Errors that come from what the user asked for: reported in one line, without a traceback.
USER_ERRORS = (ConfigError, CheckpointError, BufferFileError, FileNotFoundError)


def main(argv: Sequence[str] | None = None) -> int:
    arguments = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    if not arguments or arguments[0].startswith("-") and arguments[0] not in ("-h", "--help", "--version"):
        arguments.insert(0, "train")  # `pe-ddpg` alone trains with the defaults
    options = parser.parse_args(arguments)
    try:
        return int(options.command(options) or 0)
    except USER_ERRORS as error:
        parser.exit(2, f"pe-ddpg: error: {error}\n")
    except KeyboardInterrupt:
        parser.exit(130, "pe-ddpg: interrupted\n")


def config_from_options(options: argparse.Namespace) -> Config:
    """The preset, then the named options, then every --set, in that order."""
    changes: dict[str, Any] = {}
    for name, option in (("algo", "algo"), ("env_id", "env"), ("episodes", "episodes"), ("seed", "seed")):
        if getattr(options, option, None) is not None:
            changes[name] = getattr(options, option)
    for assignment in options.set or ():
        key, value = Config.parse_setting(assignment)
        changes[key] = value
    return preset(options.preset, **changes)


def _train(options: argparse.Namespace) -> int:
    from .train import train

    if options.list_settings:
        defaults = Config()
        for name, doc in Config.field_docs().items():
            print(f"{name} = {getattr(defaults, name)!r}\n    {doc}")
        return 0
    config = config_from_options(options)
    result = train(config, out=options.out, resume=options.resume,
                   progress=False if options.quiet else None)
    recent = result.returns[-10:]
    print(f"{config.algo} on {config.env_id}: {len(result.returns)} episodes, "
          f"mean return of the last {len(recent)}: {sum(recent) / max(len(recent), 1):.1f}")
    print(f"results in {result.run_dir}/ (episodes.csv, config.json, checkpoints/)")
    return 0


def _evaluate(options: argparse.Namespace) -> int:
    from .evaluate import evaluate, load_agent

    if options.episodes < 1:
        raise ConfigError(f"--episodes must be positive, got {options.episodes}")
    agent, config = load_agent(options.checkpoint)
    result = evaluate(agent, config, episodes=options.episodes, seed=options.seed)
    print(f"{config.algo} on {config.env_id}: mean return {result.mean:.1f} +- {result.std:.1f} "
          f"(std) over {options.episodes} episodes")
    return 0


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="pe-ddpg", description="DDPG with prioritized experience replay.")
    parser.add_argument("--version", action="version", version=f"pe-ddpg {__version__}")
    commands = parser.add_subparsers(dest="command_name", metavar="COMMAND")

    train = commands.add_parser("train", help="train an agent (the default command)",
                                description="Train DDPG or PE-DDPG; every setting is in pe_ddpg.Config.")
    train.add_argument("--algo", choices=("ddpg", "pe-ddpg"), help="default: pe-ddpg")
    train.add_argument("--env", help="a gymnasium environment id (default: Pendulum-v1)")
    train.add_argument("--preset", choices=tuple(PRESETS), default="default")
    train.add_argument("--episodes", type=int)
    train.add_argument("--seed", type=int)
    train.add_argument("--out", help="run folder (default: runs/<env>__<algo>__seed<seed>__<time>)")
    train.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    train.add_argument("--set", action="append", metavar="KEY=VALUE", help="change any setting (repeatable)")
    train.add_argument("--quiet", action="store_true", help="no progress line")
    train.add_argument("--list-settings", action="store_true", help="list every setting with its default")
    train.set_defaults(command=_train)

    evaluate = commands.add_parser("evaluate", help="run a trained policy without exploration noise")
    evaluate.add_argument("--checkpoint", required=True, help="a checkpoint folder, or a run folder")
    evaluate.add_argument("--episodes", type=int, default=10)
    evaluate.add_argument("--seed", type=int, default=0)
    evaluate.set_defaults(command=_evaluate)
    return parser
