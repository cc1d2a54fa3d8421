"""The ``pe-ddpg`` command: train, evaluate, reproduce the thesis, sweep a setting, compare variants, export a
policy, plot runs."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import FrameType
from typing import Any, cast, get_args

from .buffers import BufferFileError
from .checkpoint import CheckpointError
from .config import PARTS, PRESETS, Algorithm, Config, ConfigError, Prioritization, preset, settings
from .errors import RunError
from .run_folder import require_folder_path, saved_config
from .scheduling import SchedulingError
from .study import StudyError

__all__ = ["main"]

# Errors that come from what the user asked for, or that end a run for a reason it can name: reported in one line,
# without a traceback.
USER_ERRORS = (ConfigError, RunError, CheckpointError, BufferFileError, FileNotFoundError, StudyError,
               SchedulingError)


def main(argv: Sequence[str] | None = None) -> int:
    arguments = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    if not arguments or (arguments[0].startswith("-") and arguments[0] not in ("-h", "--help", "--version")):
        arguments.insert(0, "train")  # `pe-ddpg` alone trains with the defaults
    options = parser.parse_args(arguments)
    _report_library_warnings()
    sigterm = _SigtermAsInterrupt()
    try:
        with sigterm.installed():
            return int(options.command(options) or 0)
    except USER_ERRORS as error:
        parser.exit(2, f"pe-ddpg: error: {error}\n")
    except OSError as error:  # a folder that cannot be made or written, a file that cannot be read
        where = f"{error.filename}: " if error.filename else ""
        parser.exit(1, f"pe-ddpg: error: {where}{error.strerror or error}\n")
    except KeyboardInterrupt:
        if sigterm.received:
            parser.exit(128 + signal.SIGTERM, f"pe-ddpg: terminated {_RESUMABLE}\n")
        parser.exit(130, f"pe-ddpg: interrupted {_RESUMABLE}\n")


_RESUMABLE = "(a run continues from its last checkpoint with --resume)"


class _SigtermAsInterrupt:
    """SIGTERM, as kill, a process manager or a batch scheduler sends it, raises KeyboardInterrupt where Ctrl-C
    would: a study's workers, a distributed run's actors and Ray's processes then end as an interrupt ends them,
    where the default action would end this process alone. Whether it came is kept here, not in the exception's
    type: Ray turns an exception raised by a signal handler during its calls into a plain KeyboardInterrupt."""

    def __init__(self) -> None:
        self.received = False

    @contextlib.contextmanager
    def installed(self) -> Iterator[None]:
        """The handler, while the command runs (in the main thread only: elsewhere none can be set)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = signal.signal(signal.SIGTERM, self._interrupt)
        try:
            yield
        finally:
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)

    def _interrupt(self, signum: int, frame: FrameType | None) -> None:
        self.received = True
        # Once: a second SIGTERM must not cut short the cleanup the first one started (that has timeouts).
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise KeyboardInterrupt


class _OneLinePerWarning(logging.Handler):
    """The library's warnings (a skipped checkpoint) as ``pe-ddpg: ...`` lines on the current standard error."""

    def emit(self, record: logging.LogRecord) -> None:
        sys.stderr.write(f"pe-ddpg: {record.getMessage()}\n")


_WARNINGS = _OneLinePerWarning(logging.WARNING)


def _report_library_warnings() -> None:
    logger = logging.getLogger("pe_ddpg")
    if _WARNINGS not in logger.handlers:
        logger.addHandler(_WARNINGS)
        logger.propagate = False


def config_from_options(options: argparse.Namespace) -> Config:
    """The preset, then the named options, then every --set, in that order.

    With --resume and a run in --out, the run's own settings (its config.json) take the preset's place: a run
    continues as it was made, and what the command line gives again must agree with it, but for the budget
    (see pe_ddpg.run_folder.RESUMABLE_CHANGES). An explicit --preset is compared whole, as a fresh run's settings.
    """
    changes: dict[str, Any] = {}
    for name, option in (("algo", "algo"), ("env_id", "env"), ("episodes", "episodes"), ("seed", "seed"),
                         ("actors", "actors"), ("shards", "shards"), ("ray_address", "ray_address"),
                         ("ratio_tolerance", "ratio_tolerance"), ("realtime", "realtime"),
                         ("rt_priority", "rt_priority"), ("rt_learner_priority", "rt_learner_priority")):
        if getattr(options, option, None) is not None:
            changes[name] = getattr(options, option)
    if getattr(options, "free_actors", False):
        changes["ratio_tolerance"] = None
    if getattr(options, "tensorboard", False):
        changes["tensorboard"] = True
    for assignment in options.set or ():
        key, value = Config.parse_setting(assignment)
        changes[key] = value
    saved = None
    if getattr(options, "resume", False) and options.out is not None and options.preset is None:
        saved = saved_config(Path(options.out))
    if getattr(options, "sequential", False):
        if changes.get("realtime", saved.realtime if saved is not None else None) is None:
            raise ConfigError("--sequential: only for a real-time run (--realtime PERIOD)")
        changes["realtime_learner"] = "sequential"
    if changes.get("actors", saved.actors if saved is not None else None) is None:
        # A distributed option given alone would otherwise pass as the default.
        given = [flag for flag, option in (("--shards", "shards"), ("--ray-address", "ray_address"),
                                           ("--ratio-tolerance", "ratio_tolerance"))
                 if getattr(options, option, None) is not None]
        given += ["--free-actors"] if getattr(options, "free_actors", False) is True else []
        if given:
            raise ConfigError(f"{', '.join(given)}: only for a distributed run (--actors N)")
    if saved is not None:
        return saved.replace(**changes)
    return preset(options.preset or "default", **changes)


def settings_text(config: Config) -> str:
    """Every setting with its value in ``config`` and its description, grouped by part (``--list-settings``)."""
    lines: list[str] = []
    for part in PARTS:
        members = [info for info in settings().values() if info.part is part]
        lines += [f"# {part.title}", *(f"{info.name} = {getattr(config, info.name)!r}\n    {info.doc}"
                                       for info in members), ""]
    return "\n".join(lines)


def _train(options: argparse.Namespace) -> int:
    from .training import train

    config = config_from_options(options)
    if options.list_settings:
        print(settings_text(config), end="")
        return 0
    if options.resume and options.out is None:
        raise ConfigError("--resume needs --out, the run folder to continue")
    result = train(config, out=options.out, resume=options.resume,
                   progress=False if options.quiet else None)
    recent = result.returns[-10:]
    print(f"{config.algo} on {config.env_id}: {len(result.returns)} episodes, "
          f"mean return of the last {len(recent)}: {sum(recent) / max(len(recent), 1):.1f}")
    if config.realtime is not None:
        timing = result.metrics
        print(f"real time at {timing['period_ms']:g} ms: achieved period median {timing['period_median_ms']:.3f} ms, "
              f"p99 {timing['period_p99_ms']:.3f}, max {timing['period_max_ms']:.3f}; "
              f"{timing['late_per_1000']:.2f} late steps per 1000; learner {timing['updates_per_second']:.1f} "
              f"updates/s from its first ({config.realtime_learner})")
        priority = int(timing["rt_priority"])
        print(f"control loop's thread: {f'real-time priority {priority}' if priority else 'normal scheduling'}, "
              f"memory {'locked' if timing['memory_locked'] else 'not locked'}"
              + (f"; learner's thread: real-time priority {config.rt_learner_priority}"
                 if config.rt_learner_priority is not None else ""))
    elif result.metrics:
        metrics = result.metrics
        print(f"learner: {metrics['updates']:.0f} updates, {metrics['samples_per_insert']:.1f} "
              f"samples per inserted transition (target {metrics['target_samples_per_insert']:g})")
        if "stored" in metrics:
            failed = {key[len("calls_"):]: value for key, value in metrics.items() if key.startswith("calls_")}
            print(f"transitions: {metrics['inserts']:.0f} inserted = {metrics['stored']:.0f} stored + "
                  f"{metrics['overwritten']:.0f} overwritten + {metrics['lost']:.0f} lost with a shard"
                  + ("; remote calls " + ", ".join(f"{key.replace('_', ' ')} {value:.0f}"
                                                   for key, value in sorted(failed.items())) if failed else ""))
    print(f"results in {result.run_dir}/ (episodes.csv, config.json, checkpoints/)")
    return 0


def _evaluate(options: argparse.Namespace) -> int:
    from .evaluation import evaluate, load_agent, record_video

    if options.episodes < 1:
        raise ConfigError(f"--episodes must be positive, got {options.episodes}")
    if options.seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {options.seed}")
    video = _output_file(options.video, "--video") if options.video is not None else None
    agent, config = load_agent(options.checkpoint)
    # The video first: a missing extra or a task that cannot render is then reported before the evaluation's time.
    recording = record_video(agent, config, video, seed=options.seed) if video is not None else None
    result = evaluate(agent, config, episodes=options.episodes, seed=options.seed)
    print(f"{config.algo} on {config.env_id}: mean return {result.mean:.1f} +- {result.std:.1f} "
          f"(std) over {options.episodes} episodes")
    if recording is not None:
        print(f"video of the first episode (return {recording.episode_return:.1f}, {recording.frames} frames) "
              f"in {video}")
    return 0


def _export(options: argparse.Namespace) -> int:
    from .evaluation import load_agent
    from .export import EXPORT_FORMATS, ExportFormat, export_policy, require_onnx_exporter

    export_format = cast(ExportFormat, _choices([options.format], "--format", EXPORT_FORMATS)[0])
    out = _output_file(options.out, "--out")
    if export_format == "onnx":
        require_onnx_exporter()
    agent, config = load_agent(options.run)
    export_policy(agent, config, out, format=export_format)
    print(f"the policy of {config.algo} on {config.env_id} as {export_format} in {out} (raw observation in, "
          "the task's action out; docs/guide/evaluation.md)")
    return 0


def _plot(options: argparse.Namespace) -> int:
    from .plot import X_AXES, XAxis, plot_runs

    axis = cast(XAxis, _choices([options.x], "--x", X_AXES)[0])
    out = _output_file(options.out, "--out")
    plot_runs(options.runs, out, x=axis, window=options.window)
    print(f"figure in {out}")
    return 0


def _reproduce(options: argparse.Namespace) -> int:
    from .report import load_run_set, write_reproduction_report
    from .study import RunSpec, link_finished_runs, run_path, run_study

    algos = _list(options.algos, "--algos")
    unknown = sorted(set(algos) - {"ddpg", "pe-ddpg"})
    if unknown:
        raise ConfigError(f"--algos: unknown algorithm(s) {', '.join(unknown)}; choose from ddpg, pe-ddpg")
    base = _study_config(options, {"algo": "--algos"})
    root = _study_folder(options.out)
    # Seed by seed, the algorithms side by side: both then run under the same
    # load, which keeps their wall times comparable.
    specs = [RunSpec(f"{algo}-seed{seed:02d}", base.replace(algo=algo, seed=seed))
             for seed in range(options.seeds) for algo in algos]
    if options.reuse:
        source = Path(options.reuse)
        if not (source / "runs").is_dir():
            raise ConfigError(f"--reuse {source}: not a study folder (it has no runs/)")
        linked = link_finished_runs(specs, root, source)
        if linked and not options.quiet:
            print(f"reused {len(linked)} finished run(s) of {source} that compute the same: {', '.join(linked)}")
    run_study(specs, root, workers=options.workers, progress=False if options.quiet else None,
              ray_address=options.ray_address)
    runs = {algo: load_run_set({s.config.seed: run_path(root, s.name) for s in specs if s.config.algo == algo})
            for algo in algos}
    write_reproduction_report(root, runs, title=f"Thesis Tables 5.3-5.6 recomputed, preset {options.preset}",
                              command=_command_line())
    print(f"tables in {root / 'tables.md'}, numbers in {root / 'summary.json'}, figures fig_5_*.png")
    return 0


def _sweep(options: argparse.Namespace) -> int:
    from .report import load_run_set, write_sweep_report
    from .study import RunSpec, run_path, run_study

    param = options.param.replace("-", "_")
    if param not in Config.field_docs():
        raise ConfigError(f"--param: unknown setting {options.param!r} (pe-ddpg train --list-settings lists them)")
    if param == "seed":
        raise ConfigError("--param seed: every value already runs seeds 0 .. --seeds - 1; sweep another setting")
    base = _study_config(options, {"algo": "its algorithm (PE-DDPG)", param: "--values"}).replace(algo="pe-ddpg")
    values = [Config.parse_setting(f"{param}={text}", "--values")[1]
              for text in _list(options.values, "--values")]
    root = _study_folder(options.out)
    configs = {value: base.replace(**{param: value}) for value in values}
    specs = [RunSpec(f"{param}={value}-seed{seed:02d}", config.replace(seed=seed))
             for value, config in configs.items() for seed in range(options.seeds)]
    run_study(specs, root, workers=options.workers, progress=False if options.quiet else None,
              ray_address=options.ray_address)
    runs = {str(value): load_run_set({s.config.seed: run_path(root, s.name) for s in specs
                                      if getattr(s.config, param) == value})
            for value in configs}
    write_sweep_report(root, param, runs, command=_command_line())
    print(f"results in {root / 'sweep.md'} and {root / f'fig_sweep_{param}.png'}")
    return 0


def _study(options: argparse.Namespace) -> int:
    from .comparison import write_comparison_report
    from .envs import make_env
    from .study import comparison_specs, is_finished, run_path, run_study, variant_of

    tasks = _list(options.tasks, "--tasks")
    algos = _choices(_list(options.algos, "--algos"), "--algos", get_args(Algorithm))
    if options.prioritizations is not None and not any(algo.startswith("pe-") for algo in algos):
        raise ConfigError("--prioritizations: only for the pe- algorithms, and --algos names none")
    prioritizations = _choices(_list(options.prioritizations or "proportional", "--prioritizations"),
                               "--prioritizations", get_args(Prioritization))
    if options.steps < 1:
        raise ConfigError(f"--steps must be positive, got {options.steps}")
    base = _study_config(options, {"algo": "--algos", "prioritization": "--prioritizations", "env_id": "--tasks",
                                   "steps": "--steps"}, steps=options.steps)
    fixed = frozenset(Config.parse_setting(assignment)[0] for assignment in options.set or ())
    specs = comparison_specs(base, tasks, algos, prioritizations, options.seeds, fixed)
    root = _study_folder(options.out)
    if options.report_only:
        # A look at a study still running: its finished runs only, and nothing started or changed in runs/.
        if options.ray_address is not None:
            raise ConfigError("--ray-address: --report-only starts no run")
        missing = [spec.name for spec in specs if not is_finished(run_path(root, spec.name), spec.config)]
        if len(missing) == len(specs):
            raise ConfigError(f"--report-only: {root} holds no finished run of this study")
    else:
        for spec in {spec.config.env_id: spec for spec in specs}.values():
            make_env(spec.config).close()  # an unknown task or a missing extra fails before any run starts
        run_study(specs, root, workers=options.workers, progress=False if options.quiet else None,
                  ray_address=options.ray_address)
        missing = []
    # Every task and variant in the order of the command line, the first variant the baseline, whatever finished.
    runs: dict[str, dict[str, dict[int, Path]]] = {}
    for spec in specs:
        by_seed = runs.setdefault(spec.config.env_id, {}).setdefault(variant_of(spec), {})
        if spec.name not in missing:
            by_seed[spec.config.seed] = run_path(root, spec.name)
    write_comparison_report(root, runs, options.steps, command=_command_line(), missing=missing)
    finished = f" ({len(specs) - len(missing)} of {len(specs)} runs finished)" if missing else ""
    print(f"tables in {root / 'comparison.md'}{finished}, numbers in {root / 'comparison.json'}, figures fig_*.png")
    return 0


def _choices(values: list[str], option: str, allowed: tuple[str, ...]) -> list[str]:
    unknown = [value for value in values if value not in allowed]
    if unknown:
        raise ConfigError(f"{option}: unknown {', '.join(unknown)}; choose from {', '.join(allowed)}")
    return values


def _study_folder(out: str) -> Path:
    """--out of a study: a folder that exists or can be made, and not a training run's (its runs/ would mix with
    the run's own files)."""
    root = Path(out)
    require_folder_path(root)
    if (root / "episodes.csv").is_file():
        raise ConfigError(f"--out {root} holds a training run (episodes.csv), not a study; choose another folder")
    return root


def _study_config(options: argparse.Namespace, owned: Mapping[str, str], **budget: int) -> Config:
    """The preset with --set applied; ``owned`` maps the settings the command sets itself to the option that does,
    which --set may not change (it would be overridden)."""
    if options.seeds < 1:
        raise ConfigError(f"--seeds must be positive, got {options.seeds}")
    if options.workers < 1:
        raise ConfigError(f"--workers must be positive, got {options.workers}")
    changes = dict(Config.parse_setting(assignment) for assignment in options.set or ())
    owned = {"seed": "--seeds", **({} if budget else {"episodes": "--episodes"}), **owned}
    for key in changes:
        if key in owned:
            raise ConfigError(f"--set {key}: {options.command_name} sets {key} from {owned[key]}; use that")
    return preset(options.preset, **(budget or {"episodes": options.episodes}), **changes)


def _output_file(text: str, option: str) -> Path:
    """A file that ``option`` names to be written: its folder must exist and be writable, and it must not be a
    folder itself. Checked before any work, so that a long export or plot is not lost to a typo."""
    path = Path(text)
    folder = path.parent
    if path.is_dir():
        raise ConfigError(f"{option} {path} is a folder; name the file to write")
    for ancestor in (folder, *folder.parents):
        if ancestor.exists():
            if not ancestor.is_dir():
                raise ConfigError(f"{option} {path} lies under {ancestor}, which is a file, not a folder")
            break
    if not folder.is_dir():
        raise ConfigError(f"{option} {path}: no folder {folder}; make it first")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ConfigError(f"{option} {path}: the folder {folder} is not writable")
    return path


def _list(text: str, option: str) -> list[str]:
    items = [item.strip() for item in text.split(",") if item.strip()]
    if not items:
        raise ConfigError(f"{option} needs at least one value")
    return items


def _command_line() -> str:
    return " ".join(["pe-ddpg", *sys.argv[1:]])


def _add_study_options(command: argparse.ArgumentParser, *, preset_name: str = "thesis", seeds: int = 20,
                       episodes: bool = True) -> None:
    command.add_argument("--out", required=True, help="study folder (runs/ inside, results beside)")
    command.add_argument("--preset", choices=tuple(PRESETS), default=preset_name)
    command.add_argument("--seeds", type=int, default=seeds, help=f"seeds 0 .. N-1 (default: {seeds})")
    if episodes:
        command.add_argument("--episodes", type=int, default=500)
    command.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                         help="parallel runs, one process and one torch thread each (default: one per core)")
    command.add_argument("--set", action="append", metavar="KEY=VALUE", help="change any setting (repeatable)")
    command.add_argument("--ray-address", metavar="ADDR",
                         help="run each run as a Ray task on this cluster ('auto', host:port, ray://host:port) "
                              "instead of in local worker processes (--workers then does not apply: one run per "
                              "CPU of the cluster); the study folder must be one every node can write")
    command.add_argument("--quiet", action="store_true", help="no progress line")


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="pe-ddpg", description="DDPG with prioritized experience replay.")
    parser.add_argument("--version", action="version", version=f"pe-ddpg {__version__}")
    commands = parser.add_subparsers(dest="command_name", metavar="COMMAND")

    train = commands.add_parser("train", help="train an agent (the default command)",
                                description="Train DDPG, TD3 or their prioritized (PE-) variants; every setting is "
                                            "in pe_ddpg.Config.")
    train.add_argument("--algo", choices=get_args(Algorithm), help="default: pe-ddpg")
    train.add_argument("--env", help="a gymnasium environment id (default: Pendulum-v1)")
    train.add_argument("--preset", choices=tuple(PRESETS),
                       help="default: default (with --resume, the settings the run was made with)")
    train.add_argument("--episodes", type=int)
    train.add_argument("--seed", type=int)
    train.add_argument("--out", help="run folder (default: runs/<env>__<algo>__seed<seed>__<time>)")
    train.add_argument("--resume", action="store_true",
                       help="continue the run in --out from its last checkpoint, with the settings it was made with "
                            "(its config.json); a budget (--episodes, --set steps=N) given may be larger")
    train.add_argument("--set", action="append", metavar="KEY=VALUE", help="change any setting (repeatable)")
    train.add_argument("--actors", type=int, metavar="N",
                       help="Ape-X on Ray: N rollout actors feeding sharded prioritized replay, one learner "
                            "(needs pip install 'pe-ddpg[ray]'; docs/guide/distributed.md)")
    train.add_argument("--shards", type=int, metavar="K", help="with --actors: replay shards (default 1)")
    train.add_argument("--ray-address", metavar="ADDR",
                       help="with --actors: join this Ray cluster ('auto', host:port, ray://host:port) instead of "
                            "starting a local one for the run")
    pacing = train.add_mutually_exclusive_group()
    pacing.add_argument("--ratio-tolerance", type=float, metavar="TOL",
                        help="with --actors: actors wait while more than TOL transitions ahead of the learner's "
                             "replay ratio (default: 1000)")
    pacing.add_argument("--free-actors", action="store_true",
                        help="with --actors: actors never wait, as in Ape-X (for a plant that cannot pause; a fast "
                             "simulator then outruns the learner)")
    plant = train.add_argument_group("real time (docs/guide/realtime.md)")
    plant.add_argument("--realtime", type=float, metavar="PERIOD",
                       help="drive the task as a plant stepping every PERIOD seconds, with the learner in a thread "
                            "beside the control loop (Pendulum-v1 integrates over the period: 0.01 is 100 Hz)")
    plant.add_argument("--sequential", action="store_true",
                       help="with --realtime: Algorithm 1's updates inside the control loop instead, each step "
                            "waiting for its update (for comparison)")
    plant.add_argument("--rt-priority", type=int, metavar="N",
                       help="with --realtime: the control loop's thread under SCHED_FIFO at priority N (1-99; "
                            "Linux), the learner at normal priority; refused where the process may not")
    plant.add_argument("--rt-learner-priority", type=int, metavar="N",
                       help="with --rt-priority: the learner's thread under SCHED_FIFO too, at N below the loop's")
    train.add_argument("--tensorboard", action="store_true", help="also write TensorBoard scalars (<out>/tensorboard)")
    train.add_argument("--quiet", action="store_true", help="no progress line")
    train.add_argument("--list-settings", action="store_true",
                       help="list every setting with its value under --preset and the other options, and exit")
    train.set_defaults(command=_train)

    evaluate = commands.add_parser("evaluate", help="run a trained policy without exploration noise")
    evaluate.add_argument("--checkpoint", required=True, help="a checkpoint folder, or a run folder")
    evaluate.add_argument("--episodes", type=int, default=10)
    evaluate.add_argument("--seed", type=int, default=0)
    evaluate.add_argument("--video", metavar="FILE",
                          help="also render the first episode to FILE, a .gif or .mp4 (needs pip install "
                               "'pe-ddpg[video]')")
    evaluate.set_defaults(command=_evaluate)

    export = commands.add_parser("export", help="the trained policy alone, to deploy (ONNX or TorchScript)",
                                 description="Write the actor with the task's observation flattening and action "
                                             "scaling built in: raw observations in, the task's actions out "
                                             "(docs/guide/evaluation.md).")
    export.add_argument("run", help="a run folder (its newest checkpoint), or a checkpoint folder")
    export.add_argument("--format", default="onnx",
                        help="onnx (for ONNX Runtime; needs pip install 'pe-ddpg[export]') or torchscript "
                             "(for libtorch or torch.jit.load); default: onnx")
    export.add_argument("--out", required=True, metavar="FILE", help="the file to write")
    export.set_defaults(command=_export)

    plot = commands.add_parser("plot", help="learning curves of runs and studies, as a PNG",
                               description="Return per episode and its running mean, several runs overlaid; a "
                                           "study's folder as one curve per variant, with a 95% bootstrap band "
                                           "over seeds; evaluation returns where a run has evaluations.csv.")
    plot.add_argument("runs", nargs="+", metavar="RUN", help="run folders, or study folders (runs/ inside)")
    plot.add_argument("--out", required=True, metavar="FILE", help="the figure to write (.png; .pdf, .svg too)")
    plot.add_argument("--x", default="episodes", help="episodes, steps (environment steps) or time (wall-clock "
                                                     "seconds of training); default: episodes")
    plot.add_argument("--window", type=int, default=10, help="episodes in the running mean (default: 10)")
    plot.set_defaults(command=_plot)

    reproduce = commands.add_parser("reproduce", help="the thesis's comparison: Tables 5.3-5.6, Figures 5.2-5.3",
                                    description="Train every (algorithm, seed) pair, resumably, in parallel; "
                                                "then recompute the thesis's tables and figures.")
    _add_study_options(reproduce)
    reproduce.add_argument("--algos", default="ddpg,pe-ddpg")
    reproduce.add_argument("--reuse", metavar="STUDY",
                           help="link the finished runs of another study folder whose settings compute the same "
                                "(a DDPG run serves every weight_normalization, alpha and priority_eps) instead "
                                "of running them again")
    reproduce.set_defaults(command=_reproduce)

    sweep = commands.add_parser("sweep", help="PE-DDPG with several values of one setting (Figures 5.4-5.5)")
    _add_study_options(sweep)
    sweep.add_argument("--param", required=True, help="the setting, e.g. buffer_size or batch_size")
    sweep.add_argument("--values", required=True, help="comma-separated values, e.g. 1000,10000,100000")
    sweep.set_defaults(command=_sweep)

    study = commands.add_parser("study", help="compare learners and prioritizations across tasks",
                                description="Train every (task, variant, seed) run for a budget of steps, "
                                            "resumably, in parallel; then per-task final returns and areas under "
                                            "the curve with bootstrap intervals, and their across-task IQM.")
    _add_study_options(study, preset_name="mujoco", seeds=5, episodes=False)
    study.add_argument("--tasks", required=True, help="comma-separated gymnasium ids, e.g. Hopper-v5,HalfCheetah-v5")
    study.add_argument("--algos", default="td3,pe-td3", help="comma-separated, from " + ", ".join(get_args(Algorithm)))
    study.add_argument("--prioritizations",
                       help="for the PE- algorithms, comma-separated, from " + ", ".join(get_args(Prioritization))
                            + " (default: proportional)")
    study.add_argument("--steps", type=int, default=100_000, help="environment steps per run (default: 100,000)")
    study.add_argument("--report-only", action="store_true",
                       help="write the report from the runs finished so far (of a study still running, say) and "
                            "start none; the report names the runs it lacks")
    study.set_defaults(command=_study)
    return parser
